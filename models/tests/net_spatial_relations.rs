//! The rest-distance and rest-height relation classes (`DenoiserConfig::spatial_buckets`,
//! `DenoiserConfig::height_relations`): their buckets, their place in the relation tables,
//! and the model paths that read them.

mod net_common;

use candle_core::{Device, IndexOp};
use models::net::{
    DenoiserConfig, HEIGHT_CLASSES, HEIGHT_EDGES, ModelMeta, Ops, RelationKinds, RigCondition,
    RootLinks, height_class, spatial_bucket, weights,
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
        max_hops: 5,
        links: RootLinks::Separate,
        spatial_buckets: 4,
        height: false,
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
    let kt = k.permute((2, 1, 0)).unwrap();
    let d = (kt - &q).unwrap().abs().unwrap().sum_all().unwrap();
    assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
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
    let (model, varmap) = random_model(&cfg, 41);
    let meta = ModelMeta::untrained(cfg.feature_dim);
    let dir = tempfile::tempdir().unwrap();
    weights::save(&varmap, &cfg, &meta, dir.path()).unwrap();
    let loaded = weights::load_dir(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(loaded.card.config.spatial_buckets, 4);
    let cond = random_rig(8, cfg.feature_dim, 42);
    let run = |m: &models::net::Denoiser| -> Vec<f32> {
        let p = m.prepare(&cond).unwrap();
        let (x, t) = noisy_batch(&[&p], 8, 43);
        m.forward_with(&[&p], &x, &t, None, Ops::Differentiable)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    assert_eq!(run(&model), run(&loaded.model));

    let bad = DenoiserConfig {
        spatial_buckets: 17,
        ..small_config()
    };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("spatial_buckets"), "{e}");
    // A config written before the option reads as "no distance classes".
    let mut old = serde_json::to_value(small_config()).unwrap();
    old.as_object_mut().unwrap().remove("spatial_buckets");
    let back: DenoiserConfig = serde_json::from_value(old).unwrap();
    assert_eq!(back.spatial_buckets, 0);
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
    let kt = k.permute((2, 1, 0)).unwrap();
    let d = (kt - &q).unwrap().abs().unwrap().sum_all().unwrap();
    assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
    // The classes before the height are the distance-only tables.
    let (q0, _) = c
        .relation_tables(RelationKinds {
            height: false,
            ..kinds
        })
        .unwrap();
    let d = (q.narrow(1, 0, 16).unwrap() - &q0)
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap();
    assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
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
    let (_, varmap) = random_model(&cfg, 51);
    let dir = tempfile::tempdir().unwrap();
    weights::save(
        &varmap,
        &cfg,
        &ModelMeta::untrained(cfg.feature_dim),
        dir.path(),
    )
    .unwrap();
    let loaded = weights::load_dir(dir.path(), &Device::Cpu).unwrap();
    assert!(loaded.card.config.height_relations);
    let mut old = serde_json::to_value(small_config()).unwrap();
    old.as_object_mut().unwrap().remove("height_relations");
    let back: DenoiserConfig = serde_json::from_value(old).unwrap();
    assert!(!back.height_relations);
}
