//! The rest-distance, rest-height, lateral and front-to-back relation classes
//! (`DenoiserConfig::spatial_buckets`, `height_relations`, `lateral_relations` and
//! `forward_relations`): their buckets, their place in the relation tables, and the model
//! paths that read them.

mod net_common;

use candle_core::{Device, IndexOp, Tensor};
use models::net::{
    Denoiser, DenoiserConfig, HEIGHT_CLASSES, HEIGHT_EDGES, LATERAL_CLASSES, LoadedModel,
    MIDLINE_HALF_WIDTH, ModelMeta, Ops, RelationKinds, RigCondition, RootLinks, height_class,
    lateral_class, spatial_bucket, weights,
};
use net_common::{
    assert_fused_matches_differentiable, noisy_batch, random_model, random_rig, small_config,
};

fn spatial_config() -> DenoiserConfig {
    DenoiserConfig {
        spatial_buckets: 4,
        ..small_config()
    }
}

/// A random model of `cfg` (weights seeded by `seed`), and the same weights saved to a
/// folder and loaded back.
fn saved_and_loaded(cfg: &DenoiserConfig, seed: u64) -> (Denoiser, LoadedModel) {
    let (model, varmap) = random_model(cfg, seed);
    let dir = tempfile::tempdir().unwrap();
    let meta = ModelMeta::untrained(cfg.feature_dim);
    weights::save(&varmap, cfg, &meta, dir.path()).unwrap();
    (model, weights::load_dir(dir.path(), &Device::Cpu).unwrap())
}

/// The model's x0 prediction for one noisy batch (seeded by `seed`) of `cond`, flattened.
fn outputs(model: &Denoiser, cond: &RigCondition, seed: u64, ops: Ops) -> Vec<f32> {
    let p = model.prepare(cond).unwrap();
    let (x, t) = noisy_batch(&[&p], cond.len(), seed);
    model
        .forward_with(&[&p], &x, &t, None, ops)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// The small config as a config file written before `fields` existed would read.
fn config_without(fields: &[&str]) -> DenoiserConfig {
    let mut old = serde_json::to_value(small_config()).unwrap();
    let map = old.as_object_mut().unwrap();
    for f in fields {
        assert!(map.remove(*f).is_some(), "the config has {f}");
    }
    serde_json::from_value(old).unwrap()
}

/// Asserts that two relation tables hold the same ones.
fn assert_same_table(a: &Tensor, b: &Tensor) {
    let d = (a - b).unwrap().abs().unwrap().sum_all().unwrap();
    assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
}

/// A condition without node features, for the relation-table tests.
fn featureless(rest: &[[f32; 3]], parents: &[Option<usize>]) -> RigCondition {
    RigCondition::new(rest, &vec![vec![]; rest.len()], parents, &Device::Cpu).unwrap()
}

#[test]
fn buckets_double_from_the_first_edge_and_saturate() {
    // Edges of 4 buckets: 0.02, 0.04, 0.08.
    for (d, want) in [
        (0.0, 0),
        (0.0199, 0),
        (0.02, 1),
        (0.039, 1),
        (0.04, 2),
        (0.079, 2),
        (0.08, 3),
        (5.0, 3),
    ] {
        assert_eq!(spatial_bucket(d, 4), want, "distance {d}");
    }
    assert_eq!(spatial_bucket(5.0, 1), 0, "one bucket holds everything");
    assert_eq!(spatial_bucket(f32::NAN, 4), 0, "NaN fails every edge");
}

#[test]
fn every_pair_gets_its_distance_class_in_the_tables() {
    // A chain 0 -> 1 -> 2 and an IK-style bone 3 under the root, sitting on node 2.
    let rest = [
        [0.0, 0.5, 0.0],
        [0.0, 0.3, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.01, 0.0],
    ];
    let parents = [None, Some(0), Some(1), Some(0)];
    let c = featureless(&rest, &parents);
    let kinds = RelationKinds {
        spatial_buckets: 4,
        ..RelationKinds::topological(5, RootLinks::Separate)
    };
    assert_eq!(kinds.count(), 6 + 6 + 4);
    let (q, k) = c.relation_tables(kinds).unwrap();
    assert_eq!(q.dims(), &[4, 16, 4]);
    let sums: Vec<f32> = q.sum(1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        sums.iter().all(|&s| s == 3.0),
        "three classes per pair: {sums:?}"
    );
    let spatial = |i: usize, j: usize| -> usize {
        let col: Vec<f32> = q.i((i, 12.., j)).unwrap().to_vec1().unwrap();
        col.iter().position(|&v| v == 1.0).unwrap()
    };
    assert_eq!(spatial(2, 3), 0, "the IK bone is 0.01 from the leg's end");
    assert_eq!(spatial(3, 2), 0, "the distance is symmetric");
    assert_eq!(spatial(2, 2), 0, "a node is 0 from itself");
    assert_eq!(spatial(0, 1), 3, "0.2 apart is past the last edge");
    // Hop 3 along the hierarchy between the IK bone and the leg's end, as before.
    assert_eq!(c.hop(2, 3, 5), Some(3));
    // key[j, r, i] = query[i, r, j]
    assert_same_table(&k.permute((2, 1, 0)).unwrap(), &q);
    // Without the distance the tables are the topological ones.
    let (q0, _) = c
        .relation_tables(RelationKinds::topological(5, RootLinks::Separate))
        .unwrap();
    let top = q.narrow(1, 0, 12).unwrap();
    let d = (top - &q0).unwrap().abs().unwrap().sum_all().unwrap();
    assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
}

#[test]
fn fused_and_differentiable_ops_agree_with_distance_classes() {
    assert_fused_matches_differentiable(&spatial_config());
}

#[test]
fn weights_with_distance_classes_round_trip_and_bad_counts_are_refused() {
    let cfg = spatial_config();
    assert_eq!(
        cfg.parameter_count(),
        small_config().parameter_count() + 2 * cfg.layers * 4 * cfg.d_model,
        "two d-wide embeddings per layer and distance class"
    );
    let (model, loaded) = saved_and_loaded(&cfg, 41);
    assert_eq!(loaded.card.config.spatial_buckets, 4);
    let cond = random_rig(8, cfg.feature_dim, 42);
    assert_eq!(
        outputs(&model, &cond, 43, Ops::Differentiable),
        outputs(&loaded.model, &cond, 43, Ops::Differentiable)
    );

    let bad = DenoiserConfig {
        spatial_buckets: 17,
        ..small_config()
    };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("spatial_buckets"), "{e}");
    // A config written before the option reads as "no distance classes".
    assert_eq!(config_without(&["spatial_buckets"]).spatial_buckets, 0);
}

#[test]
fn height_classes_split_at_the_edges_and_mirror() {
    let [near, far] = HEIGHT_EDGES;
    for (dy, want) in [
        (-1.0, 0),
        (-far - 1e-4, 0),
        (-far, 1),
        (-near - 1e-4, 1),
        (-near, 2),
        (0.0, 2),
        (near, 2),
        (near + 1e-4, 3),
        (far, 3),
        (far + 1e-4, 4),
        (1.0, 4),
    ] {
        assert_eq!(height_class(dy), want, "dy {dy}");
    }
    assert_eq!(height_class(f32::NAN), 2, "NaN is level");
    for dy in [-0.5, -0.1, 0.0, 0.07, 0.4] {
        assert_eq!(
            height_class(dy) + height_class(-dy),
            HEIGHT_CLASSES - 1,
            "below is the mirror of above at {dy}"
        );
    }
}

#[test]
fn every_pair_gets_its_height_class_after_its_distance_class() {
    // A hip above a knee above a foot, and a toe level with the foot.
    let rest = [
        [0.0, 0.5, 0.0],
        [0.0, 0.4, 0.0],
        [0.0, 0.0, 0.0],
        [0.1, 0.01, 0.0],
    ];
    let parents = [None, Some(0), Some(1), Some(2)];
    let c = featureless(&rest, &parents);
    let kinds = DenoiserConfig {
        spatial_buckets: 4,
        height_relations: true,
        ..small_config()
    }
    .relation_kinds();
    assert_eq!(kinds.count(), 6 + 6 + 4 + HEIGHT_CLASSES);
    assert_eq!(kinds.per_pair(), 4);
    assert_eq!(kinds.height_offset(), 16);
    let (q, k) = c.relation_tables(kinds).unwrap();
    let sums: Vec<f32> = q.sum(1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        sums.iter().all(|&s| s == 4.0),
        "four classes per pair: {sums:?}"
    );
    let height = |i: usize, j: usize| -> usize {
        let col: Vec<f32> = q.i((i, 16.., j)).unwrap().to_vec1().unwrap();
        col.iter().position(|&v| v == 1.0).unwrap()
    };
    assert_eq!(height(0, 2), 0, "the foot is far below the hip");
    assert_eq!(height(2, 0), 4, "the hip is far above the foot");
    assert_eq!(height(0, 1), 1, "the knee is 0.1 below the hip");
    assert_eq!(height(2, 3), 2, "the toe is level with the foot");
    assert_eq!(height(1, 1), 2, "a node is level with itself");
    assert_same_table(&k.permute((2, 1, 0)).unwrap(), &q);
    // The classes before the height are the distance-only tables.
    let (q0, _) = c
        .relation_tables(RelationKinds {
            height: false,
            ..kinds
        })
        .unwrap();
    assert_same_table(&q.narrow(1, 0, 16).unwrap(), &q0);
}

#[test]
fn fused_and_differentiable_ops_agree_with_height_classes() {
    assert_fused_matches_differentiable(&DenoiserConfig {
        height_relations: true,
        ..spatial_config()
    });
    assert_fused_matches_differentiable(&DenoiserConfig {
        height_relations: true,
        ..small_config()
    });
}

#[test]
fn weights_with_height_classes_round_trip_and_old_configs_read_without() {
    let cfg = DenoiserConfig {
        height_relations: true,
        ..small_config()
    };
    assert_eq!(
        cfg.parameter_count(),
        small_config().parameter_count() + 2 * cfg.layers * HEIGHT_CLASSES * cfg.d_model,
        "two d-wide embeddings per layer and height class"
    );
    let (_, loaded) = saved_and_loaded(&cfg, 51);
    assert!(loaded.card.config.height_relations);
    assert!(!config_without(&["height_relations"]).height_relations);
}

#[test]
fn lateral_classes_split_at_the_midline_and_partners_come_first() {
    let m = MIDLINE_HALF_WIDTH;
    for (xi, xj, want) in [
        (0.0, 0.2, 0),
        (0.2, 0.0, 0),
        (m - 1e-4, 0.3, 0),
        (0.2, -m + 1e-4, 0),
        (m, 0.3, 1),
        (-0.2, -0.1, 1),
        (0.2, -0.2, 2),
        (-m, m, 2),
        (f32::NAN, 0.2, 0),
    ] {
        assert_eq!(lateral_class(xi, xj, false), want, "x {xi} and {xj}");
        assert_eq!(lateral_class(xj, xi, false), want, "the class is symmetric");
    }
    assert_eq!(lateral_class(0.2, -0.2, true), 3, "partners before sides");
    assert_eq!(lateral_class(0.0, 0.0, true), 3);
}

/// A root and a spine on the mid-plane, a hip to each side in front of the root and a foot
/// under each hip (the mirror map pairs 2 with 3 and 4 with 5), as a featureless condition.
fn two_legged(shift_left_foot: f32) -> RigCondition {
    let rest = [
        [0.0, 0.5, 0.0],
        [0.0, 0.8, 0.0],
        [0.2, 0.4, 0.05],
        [-0.2, 0.4, 0.05],
        [0.25 + shift_left_foot, 0.0, 0.25],
        [-0.25, 0.0, 0.25],
    ];
    featureless(&rest, &[None, Some(0), Some(0), Some(0), Some(2), Some(3)])
}

#[test]
fn every_pair_gets_its_lateral_and_forward_classes_after_the_rest() {
    let kinds = DenoiserConfig {
        spatial_buckets: 4,
        height_relations: true,
        lateral_relations: true,
        forward_relations: true,
        ..small_config()
    }
    .relation_kinds();
    let lateral_at = 6 + 6 + 4 + HEIGHT_CLASSES;
    assert_eq!(kinds.lateral_offset(), lateral_at);
    assert_eq!(kinds.forward_offset(), lateral_at + LATERAL_CLASSES);
    assert_eq!(kinds.count(), lateral_at + LATERAL_CLASSES + HEIGHT_CLASSES);
    assert_eq!(kinds.per_pair(), 6);
    let c = two_legged(0.0);
    let (q, k) = c.relation_tables(kinds).unwrap();
    let sums: Vec<f32> = q.sum(1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        sums.iter().all(|&s| s == 6.0),
        "six classes per pair: {sums:?}"
    );
    assert_same_table(&k.permute((2, 1, 0)).unwrap(), &q);
    let class_in = |q: &Tensor, i: usize, j: usize, start: usize, len: usize| {
        let col: Vec<f32> = q.i((i, start..start + len, j)).unwrap().to_vec1().unwrap();
        assert_eq!(col.iter().sum::<f32>(), 1.0, "one class of ({i}, {j})");
        col.iter().position(|&v| v == 1.0).unwrap()
    };
    let lateral = |q: &Tensor, i, j| class_in(q, i, j, lateral_at, LATERAL_CLASSES);
    for (i, j, want, why) in [
        (2, 3, 3, "the hips are partners"),
        (5, 4, 3, "the feet are partners"),
        (2, 4, 1, "a hip and its own foot are on one side"),
        (2, 5, 2, "a hip and the other foot are on opposite sides"),
        (0, 4, 0, "the root is on the mid-plane"),
        (1, 1, 0, "the spine is its own partner, on the mid-plane"),
        (4, 4, 1, "a side node is on its own side, not its partner"),
    ] {
        assert_eq!(lateral(&q, i, j), want, "({i}, {j}): {why}");
    }
    let forward = |i, j| class_in(&q, i, j, lateral_at + LATERAL_CLASSES, HEIGHT_CLASSES);
    assert_eq!(forward(0, 4), 4, "the foot is 0.25 in front of the root");
    assert_eq!(forward(4, 0), 0, "the root is far behind the foot");
    assert_eq!(forward(0, 2), 3, "the hip is a little in front of the root");
    assert_eq!(forward(4, 5), 2, "the feet are level front to back");

    // An asymmetric rig has no mirror map: its sides stay, its partners go.
    let a = two_legged(0.05);
    let (qa, _) = a.relation_tables(kinds).unwrap();
    assert_eq!(lateral(&qa, 2, 3), 2, "no partners without a mirror map");
    assert_eq!(lateral(&qa, 2, 4), 1);

    // The classes before the new ones are the distance-and-height tables.
    let (q0, _) = c
        .relation_tables(RelationKinds {
            lateral: false,
            forward: false,
            ..kinds
        })
        .unwrap();
    assert_same_table(&q.narrow(1, 0, lateral_at).unwrap(), &q0);
    // Without the lateral classes, the front-to-back ones follow the height classes.
    let only_forward = RelationKinds {
        lateral: false,
        ..kinds
    };
    assert_eq!(only_forward.forward_offset(), lateral_at);
    let (qf, _) = c.relation_tables(only_forward).unwrap();
    assert_eq!(class_in(&qf, 0, 4, lateral_at, HEIGHT_CLASSES), 4);
}

#[test]
fn fused_and_differentiable_ops_agree_with_lateral_and_forward_classes() {
    assert_fused_matches_differentiable(&DenoiserConfig {
        spatial_buckets: 4,
        height_relations: true,
        lateral_relations: true,
        forward_relations: true,
        ..small_config()
    });
    assert_fused_matches_differentiable(&DenoiserConfig {
        lateral_relations: true,
        ..small_config()
    });
}

#[test]
fn weights_with_lateral_and_forward_classes_round_trip_and_old_configs_read_without() {
    let cfg = DenoiserConfig {
        lateral_relations: true,
        forward_relations: true,
        ..small_config()
    };
    assert_eq!(
        cfg.parameter_count(),
        small_config().parameter_count()
            + 2 * cfg.layers * (LATERAL_CLASSES + HEIGHT_CLASSES) * cfg.d_model,
        "two d-wide embeddings per layer and class"
    );
    let (model, loaded) = saved_and_loaded(&cfg, 61);
    assert!(loaded.card.config.lateral_relations && loaded.card.config.forward_relations);
    // The symmetric rig, so the partner classes are in play.
    let rig = two_legged(0.0);
    let cond = RigCondition::new(
        rig.rest(),
        &vec![vec![0.5; cfg.feature_dim]; rig.len()],
        rig.parents(),
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(
        outputs(&model, &cond, 62, Ops::Fused),
        outputs(&loaded.model, &cond, 62, Ops::Fused)
    );
    let back = config_without(&["lateral_relations", "forward_relations"]);
    assert!(!back.lateral_relations && !back.forward_relations);
}
