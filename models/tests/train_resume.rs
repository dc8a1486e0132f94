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

/// The tiny bone-input configuration with one extra power-law average, k 3.
fn with_extra_average(ds: &Dataset) -> TrainConfig {
    let mut cfg = bone_input_config(ds);
    cfg.extra_ema = vec![3.0];
    cfg
}

/// The tensors of the model folder `dir`, by name, as flat values.
fn model_values(dir: &std::path::Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    let t = candle_core::safetensors::load(
        dir.join(models::net::weights::WEIGHTS_FILE),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    t.into_iter()
        .map(|(n, v)| (n, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

/// Trains `cfg` for 4 steps in `dir` (resuming there if a checkpoint exists, after `first`
/// steps of a previous trainer) and exports the EMA and the extra averages to `dir/model*`.
fn export_after_four(ds: &Dataset, dir: &std::path::Path, first: usize) -> Vec<std::path::PathBuf> {
    if first > 0 {
        train_and_checkpoint(ds, with_extra_average(ds), dir, first);
    }
    let mut t = Trainer::new(ds, with_extra_average(ds), dir).unwrap();
    for _ in first..4 {
        t.train_step().unwrap();
    }
    let model = dir.join("model");
    t.export(&model, "test", 1.0, 1.0).unwrap();
    t.export_extra_averages(&model, "test", 1.0, 1.0).unwrap()
}

#[test]
fn an_extra_weight_average_is_exported_beside_the_ema_and_survives_a_resume() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let straight = tempfile::tempdir().unwrap();
    let written = export_after_four(&ds, straight.path(), 0);
    assert_eq!(written, vec![straight.path().join("model-ema-k3")]);
    let ema = model_values(&straight.path().join("model"));
    let extra = model_values(&written[0]);
    assert_eq!(
        ema.keys().collect::<Vec<_>>(),
        extra.keys().collect::<Vec<_>>()
    );
    assert!(
        ema.iter().any(|(n, v)| extra[n] != *v),
        "a longer average differs from the EMA after 4 steps"
    );
    let card = models::net::weights::read_card(&written[0]).unwrap();
    assert!(card.meta.notes.contains("ema-k3"), "{}", card.meta.notes);

    let stopped = tempfile::tempdir().unwrap();
    let resumed = export_after_four(&ds, stopped.path(), 2);
    assert_eq!(
        model_values(&resumed[0]),
        extra,
        "the average is checkpointed and restored"
    );
}

#[test]
fn bad_extra_averages_are_refused_by_field() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    for bad in [vec![0.0], vec![f64::NAN], vec![3.0, 3.0], vec![1.0; 9]] {
        let mut cfg = bone_input_config(&ds);
        cfg.extra_ema = bad.clone();
        let run = tempfile::tempdir().unwrap();
        let err = Trainer::new(&ds, cfg, run.path()).err().expect("refused");
        assert!(err.to_string().contains("extra_ema"), "{bad:?}: {err}");
    }
}

#[test]
fn a_bad_clip_length_power_is_refused_by_field_and_a_good_one_trains() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    for bad in [f32::NAN, f32::INFINITY, 3.5, -4.0] {
        let mut cfg = bone_input_config(&ds);
        cfg.clip_length_power = bad;
        let run = tempfile::tempdir().unwrap();
        let err = Trainer::new(&ds, cfg, run.path()).err().expect("refused");
        assert!(
            err.to_string().contains("clip_length_power"),
            "{bad}: {err}"
        );
    }
    // Both new draws reach the training step (the frame-uniform one and a negative power),
    // here with every symmetric row mirrored as well.
    for good in [1.0, -1.0] {
        let mut cfg = bone_input_config(&ds);
        cfg.clip_length_power = good;
        cfg.augment.mirror = 1.0;
        let run = tempfile::tempdir().unwrap();
        let mut t = Trainer::new(&ds, cfg, run.path()).unwrap();
        let (loss, _, _) = t.train_step().unwrap();
        assert!(loss.is_finite() && loss > 0.0, "power {good}: loss {loss}");
    }
}
