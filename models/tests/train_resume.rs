//! Checkpoints resume exactly, and a fine-tune on other data resumes at the σ_P its weights
//! were trained at rather than refusing the checkpoint.

mod train_common;
use models::data::Dataset;
use models::train::{TrainConfig, Trainer};
use train_common::{procedural_dataset, tiny_config, var_values};

/// The tiny configuration with the bone input on at `ds`'s σ_P, as `vips-train --bone-input`
/// sets it.
fn bone_input_config(ds: &Dataset) -> TrainConfig {
    let mut cfg = tiny_config(false);
    cfg.model.bone_input_scale = ds.sigma_p;
    cfg
}

/// Trains `steps` steps in `dir` and leaves a checkpoint there.
fn train_and_checkpoint(ds: &Dataset, cfg: TrainConfig, dir: &std::path::Path, steps: usize) {
    let mut t = Trainer::new(ds, cfg, dir).unwrap();
    for _ in 0..steps {
        t.train_step().unwrap();
    }
    t.checkpoint().unwrap();
}

#[test]
fn a_resumed_run_trains_the_same_weights_as_one_that_never_stopped() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let straight = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(&ds, bone_input_config(&ds), straight.path()).unwrap();
    for _ in 0..4 {
        t.train_step().unwrap();
    }
    let want = var_values(&t);

    let stopped = tempfile::tempdir().unwrap();
    train_and_checkpoint(&ds, bone_input_config(&ds), stopped.path(), 2);
    let mut t = Trainer::new(&ds, bone_input_config(&ds), stopped.path()).unwrap();
    assert_eq!(t.step(), 2, "the checkpoint's step count is restored");
    for _ in 0..2 {
        t.train_step().unwrap();
    }
    let got = var_values(&t);
    assert_eq!(got.len(), want.len());
    for ((name, a), (_, b)) in got.iter().zip(&want) {
        assert_eq!(a, b, "{name} differs after the resume");
    }
}

#[test]
fn a_fine_tune_on_data_with_another_sigma_p_keeps_the_trained_one() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let run = tempfile::tempdir().unwrap();
    train_and_checkpoint(&ds, bone_input_config(&ds), run.path(), 2);

    // The same rigs with another dataset-wide σ_P, as adding rigs or decoding meshes gives.
    let mut other = ds.clone();
    other.sigma_p = ds.sigma_p * 1.25;
    let t = Trainer::new(&other, bone_input_config(&other), run.path()).unwrap();
    assert_eq!(t.step(), 2);
    assert_eq!(t.meta.sigma_p, ds.sigma_p, "the card keeps the trained σ_P");
    assert_eq!(
        t.cfg.model.bone_input_scale, ds.sigma_p,
        "the bone input keeps the scale its weights learnt"
    );
}

#[test]
fn a_checkpoint_of_another_architecture_is_still_refused() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let run = tempfile::tempdir().unwrap();
    train_and_checkpoint(&ds, bone_input_config(&ds), run.path(), 1);

    let mut wider = bone_input_config(&ds);
    wider.model.d_model = 32;
    let err = Trainer::new(&ds, wider, run.path()).err().expect("refused");
    assert!(err.to_string().contains("architecture"), "{err}");

    // Bone input off against on is an architecture change too, not a data constant.
    let off = tiny_config(false);
    let err = Trainer::new(&ds, off, run.path()).err().expect("refused");
    assert!(err.to_string().contains("architecture"), "{err}");
}
