//! Training is reproducible: one seed gives the same initial weights and the same weights
//! after some steps, bit for bit; another seed gives others.

mod train_common;
use models::train::Trainer;
use train_common::{procedural_dataset, tiny_config, var_values};

/// Every trainable variable's values, by name, after `steps` optimiser steps from `seed`.
/// With `self_condition`, the model reads its previous estimate and half the steps train
/// that refinement pass.
fn weights_after(
    ds: &models::data::Dataset,
    seed: u64,
    steps: usize,
    self_condition: bool,
) -> Vec<(String, Vec<f32>)> {
    let run = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(false);
    cfg.seed = seed;
    cfg.model.self_condition = self_condition;
    let mut t = Trainer::new(ds, cfg, run.path()).unwrap();
    for _ in 0..steps {
        t.train_step().unwrap();
    }
    var_values(&t)
}

#[test]
fn one_seed_trains_the_same_weights_bit_for_bit() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let start = weights_after(&ds, 7, 0, false);
    assert!(!start.is_empty());
    assert_eq!(
        start,
        weights_after(&ds, 7, 0, false),
        "initial weights differ"
    );
    let trained = weights_after(&ds, 7, 3, false);
    assert_ne!(trained, start, "three steps changed nothing");
    assert_eq!(
        trained,
        weights_after(&ds, 7, 3, false),
        "trained weights differ"
    );
    assert_ne!(
        weights_after(&ds, 8, 0, false),
        start,
        "another seed, the same start"
    );
}

#[test]
fn self_conditioning_training_is_seeded_too() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    // Six steps: with one step in two training the refinement, seed 7 draws both kinds.
    let trained = weights_after(&ds, 7, 6, true);
    assert!(
        trained.iter().any(|(name, _)| name.starts_with("in_sc")),
        "no self-conditioning input"
    );
    assert_eq!(
        trained,
        weights_after(&ds, 7, 6, true),
        "trained weights differ"
    );
    let plain = weights_after(&ds, 7, 6, false);
    let shared = |w: &[(String, Vec<f32>)]| -> Vec<(String, Vec<f32>)> {
        w.iter()
            .filter(|(n, _)| !n.starts_with("in_sc"))
            .cloned()
            .collect()
    };
    assert_ne!(shared(&trained), plain, "the flag changed no training");
}
