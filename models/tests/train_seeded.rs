//! Training is reproducible: one seed gives the same initial weights and the same weights
//! after some steps, bit for bit; another seed gives others.

mod train_common;
use models::train::Trainer;
use train_common::{procedural_dataset, tiny_config};

/// Every trainable variable's values, by name, after `steps` optimiser steps from `seed`.
fn weights_after(ds: &models::data::Dataset, seed: u64, steps: usize) -> Vec<(String, Vec<f32>)> {
    let run = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(false);
    cfg.seed = seed;
    let mut t = Trainer::new(ds, cfg, run.path()).unwrap();
    for _ in 0..steps {
        t.train_step().unwrap();
    }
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

#[test]
fn one_seed_trains_the_same_weights_bit_for_bit() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let start = weights_after(&ds, 7, 0);
    assert!(!start.is_empty());
    assert_eq!(start, weights_after(&ds, 7, 0), "initial weights differ");
    let trained = weights_after(&ds, 7, 3);
    assert_ne!(trained, start, "three steps changed nothing");
    assert_eq!(trained, weights_after(&ds, 7, 3), "trained weights differ");
    assert_ne!(
        weights_after(&ds, 8, 0),
        start,
        "another seed, the same start"
    );
}
