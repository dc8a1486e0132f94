//! What the training tests share: a dataset of the project's own procedural creatures and a
//! tiny trainer configuration that runs in milliseconds.

use models::data::{BuildOptions, Dataset, build_dataset};
use models::features::model_feature_dim;
use models::train::{TrainConfig, Trainer};

/// Every procedural creature once, built through the dataset builder with no files.
pub fn procedural_dataset(dir: &std::path::Path) -> Dataset {
    build_dataset(
        dir,
        &[],
        &BuildOptions {
            procedural_seeds: 1,
            ..BuildOptions::default()
        },
    )
    .unwrap()
}

/// A one-layer, 16-wide model on batches of 4, for 4 optimiser steps; `names` gives it the
/// joint-name features.
pub fn tiny_config(names: bool) -> TrainConfig {
    let mut cfg = TrainConfig {
        batch: 4,
        eval_every: 1000,
        checkpoint_every: 1000,
        name_features: names,
        name_dropout: 0.3,
        ..TrainConfig::default()
    };
    cfg.model.d_model = 16;
    cfg.model.layers = 1;
    cfg.model.heads = 2;
    cfg.model.ffn = 16;
    cfg.model.feature_dim = model_feature_dim(names);
    cfg.optim.total = 4;
    cfg.optim.warmup = 1;
    cfg
}

/// Every trainable variable's values, by name.
// Not every test binary that includes this module compares weights.
#[allow(dead_code)]
pub fn var_values(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    t.vars()
        .into_iter()
        .map(|(name, v)| {
            let values = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (name, values)
        })
        .collect()
}
