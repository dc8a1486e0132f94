//! Training with joint-name features, end to end on the project's own procedural creatures:
//! the trainer refuses a feature width that does not fit, a trained model's card says it
//! takes names, its name statistics come from the data, and a node's name reaches the
//! network when the model samples.

use std::sync::Arc;

use models::features::{NAME_DIM, model_feature_dim, names::KNOWN};
use models::net::weights;
use models::pose_space::{JobOutput, JobRequest, PoseSpace, SamplerSpec};
use models::rig::procedural::{Creature, build};
use models::train::Trainer;

mod train_common;
use train_common::{procedural_dataset, tiny_config};

/// `count` DDIM poses of `rig` from `seed`.
fn sample(
    space: &PoseSpace,
    rig: &models::rig::Rig,
    count: usize,
    seed: u64,
) -> Vec<Vec<glam::Vec3>> {
    let prepared = space.prepare(Arc::new(rig.clone())).unwrap();
    let req = JobRequest::Sample {
        count,
        seed,
        sampler: SamplerSpec::Ddim {
            steps: 4,
            eta: 0.0,
            plan_shift: 1.0,
        },
        bone_guidance: 0.0,
    };
    match space.run(&prepared, req).unwrap() {
        JobOutput::Poses { poses } => poses,
        other => panic!("not poses: {other:?}"),
    }
}

#[test]
fn a_model_trained_with_names_takes_them() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    assert!(ds.rigs.iter().all(|r| r.names.len() == r.rest.len()));

    // A width that leaves the names out is refused by name.
    let run = tempfile::tempdir().unwrap();
    let mut bad = tiny_config(true);
    bad.model.feature_dim = model_feature_dim(false);
    let err = Trainer::new(&ds, bad, run.path()).err().expect("refused");
    assert!(err.to_string().contains("feature_dim"), "{err}");

    let mut t = Trainer::new(&ds, tiny_config(true), run.path()).unwrap();
    for _ in 0..4 {
        let (loss, _, _) = t.train_step().unwrap();
        assert!(loss.is_finite());
    }
    let out = run.path().join("model");
    t.export(&out, "test", 0.0, 1.0).unwrap();
    let loaded = weights::load_dir(&out, &candle_core::Device::Cpu).unwrap();
    let meta = &loaded.card.meta;
    assert!(meta.name_features);
    assert_eq!(loaded.model.config().feature_dim, model_feature_dim(true));
    // The name part's statistics come from the creatures' names: nearly every node's name is
    // recognised, so the KNOWN flag's mean is close to 1.
    let known_mean = meta.feature_mean[model_feature_dim(false) + KNOWN];
    assert!(known_mean > 0.8, "KNOWN mean {known_mean}");
    assert_eq!(meta.feature_mean.len(), model_feature_dim(false) + NAME_DIM);

    // Renaming every joint changes what the model samples from the same seed.
    let space = PoseSpace::from_loaded(loaded).unwrap();
    let named = build(Creature::Quadruped, 3).rig;
    let mut unnamed = named.clone();
    for (k, j) in unnamed.joints.iter_mut().enumerate() {
        j.name = format!("Bone.{k:03}");
    }
    let (a, a2, b) = (
        sample(&space, &named, 2, 5),
        sample(&space, &named, 2, 5),
        sample(&space, &unnamed, 2, 5),
    );
    assert_eq!(a, a2, "sampling is reproducible");
    let diff = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(p, q)| p.distance(*q))
        .fold(0f32, f32::max);
    assert!(diff > 1e-6, "names made no difference ({diff})");
}

#[test]
fn a_model_without_names_ignores_them() {
    let data = tempfile::tempdir().unwrap();
    let ds = procedural_dataset(data.path());
    let run = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(&ds, tiny_config(false), run.path()).unwrap();
    t.train_step().unwrap();
    let out = run.path().join("model");
    t.export(&out, "test", 0.0, 1.0).unwrap();
    let loaded = weights::load_dir(&out, &candle_core::Device::Cpu).unwrap();
    assert!(!loaded.card.meta.name_features);
    let space = PoseSpace::from_loaded(loaded).unwrap();
    let named = build(Creature::Biped, 1).rig;
    let mut renamed = named.clone();
    for j in &mut renamed.joints {
        j.name = format!("{}_x", j.name.to_uppercase());
    }
    assert_eq!(sample(&space, &named, 1, 2), sample(&space, &renamed, 1, 2));
}
