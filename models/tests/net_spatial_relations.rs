//! The rest-distance relation classes (`DenoiserConfig::spatial_buckets`): their buckets,
//! their place in the relation tables, and the model paths that read them.

mod net_common;

use candle_core::{Device, IndexOp};
use models::net::{
    DenoiserConfig, ModelMeta, Ops, RelationKinds, RigCondition, RootLinks, spatial_bucket, weights,
};
use net_common::{max_abs_diff, noisy_batch, random_model, random_rig, small_config};

fn spatial_config() -> DenoiserConfig {
    DenoiserConfig {
        spatial_buckets: 4,
        ..small_config()
    }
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
    let c = RigCondition::new(&rest, &vec![vec![]; 4], &parents, &Device::Cpu).unwrap();
    let kinds = RelationKinds {
        max_hops: 5,
        links: RootLinks::Separate,
        spatial_buckets: 4,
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
    let cfg = spatial_config();
    let (model, _vm) = random_model(&cfg, 7);
    let a = model.prepare(&random_rig(6, cfg.feature_dim, 8)).unwrap();
    let b = model.prepare(&random_rig(11, cfg.feature_dim, 9)).unwrap();
    for rows in [vec![&a, &a], vec![&a, &b, &b]] {
        let (x, t) = noisy_batch(&rows, 11, 10);
        let f = model.forward_with(&rows, &x, &t, None, Ops::Fused).unwrap();
        let d = model
            .forward_with(&rows, &x, &t, None, Ops::Differentiable)
            .unwrap();
        let f: Vec<f32> = f.flatten_all().unwrap().to_vec1().unwrap();
        let d: Vec<f32> = d.flatten_all().unwrap().to_vec1().unwrap();
        let diff = max_abs_diff(&f, &d);
        assert!(diff < 1e-4, "fused vs differentiable differ by {diff}");
    }
}

#[test]
fn training_reaches_the_distance_embeddings_of_every_layer() {
    let cfg = spatial_config();
    let (model, varmap) = random_model(&cfg, 21);
    let a = model.prepare(&random_rig(6, cfg.feature_dim, 22)).unwrap();
    let b = model.prepare(&random_rig(10, cfg.feature_dim, 23)).unwrap();
    let rows = [&a, &b];
    let (x, t) = noisy_batch(&rows, 10, 24);
    let (target, _) = noisy_batch(&rows, 10, 25);
    let y = model.forward_train(&rows, &x, &t, None, None).unwrap();
    let loss = (y - target).unwrap().sqr().unwrap().mean_all().unwrap();
    let grads = loss.backward().unwrap();
    let data = varmap.data().lock().unwrap();
    let topo = RelationKinds::topological(cfg.max_hops, cfg.root_links).count();
    for layer in 0..cfg.layers {
        for side in ["rel_q", "rel_k"] {
            let name = format!("layers.{layer}.{side}");
            let var = data.get(&name).unwrap_or_else(|| panic!("{name} exists"));
            assert_eq!(var.dims(), &[cfg.relation_classes(), cfg.d_model]);
            let g = grads.get(var.as_tensor()).expect("a gradient");
            let rows = g.narrow(0, topo, cfg.spatial_buckets).unwrap();
            let per_class: Vec<f32> = rows.abs().unwrap().sum(1).unwrap().to_vec1().unwrap();
            // Random rigs in a unit box have pairs in the first and the last bucket at least.
            let reached = per_class.iter().filter(|&&v| v > 0.0).count();
            assert!(
                reached >= 2,
                "{name}: distance classes with a gradient {per_class:?}"
            );
        }
    }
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
