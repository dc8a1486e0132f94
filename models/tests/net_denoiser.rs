//! Denoiser: relations, shapes, masking, fused vs differentiable ops, gradients, weights I/O.

mod net_common;

use candle_core::{D, DType, Device, IndexOp, Tensor};
use models::net::{
    BranchDropout, Denoiser, DenoiserConfig, EdgeType, HEIGHT_CLASSES, LATERAL_CLASSES, ModelMeta,
    NetError, Ops, PreparedRig, RelationKinds, RigCondition, RootLinks, weights,
};
use net_common::{
    assert_fused_matches_differentiable, max_abs_diff, noisy_batch as batch, random_model,
    random_rig, small_config,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn relations_follow_the_documented_rules() {
    // 0 ─ 1 ─ 2 ─ 3 ─ 4 ─ 5 ─ 6 (a chain), and 7 a second child of 0.
    let parents = [
        None,
        Some(0),
        Some(1),
        Some(2),
        Some(3),
        Some(4),
        Some(5),
        Some(0),
    ];
    let rest = vec![[0.0f32; 3]; 8];
    let feats = vec![vec![]; 8];
    let c = RigCondition::new(&rest, &feats, &parents, &Device::Cpu).unwrap();
    assert_eq!(c.hop(0, 6, 5), Some(5), "6 hops clip to 5");
    assert_eq!(c.hop(0, 6, 10), Some(6));
    assert_eq!(c.hop(7, 1, 5), Some(2));
    assert_eq!(c.hop(3, 3, 5), Some(0));
    assert_eq!(c.edge(2, 2), Some(EdgeType::SelfLoop));
    assert_eq!(c.edge(2, 1), Some(EdgeType::Parent));
    assert_eq!(c.edge(1, 2), Some(EdgeType::Child));
    assert_eq!(c.edge(1, 7), Some(EdgeType::Sibling));
    assert_eq!(c.edge(2, 6), Some(EdgeType::EndEffector), "6 is a leaf");
    assert_eq!(c.edge(2, 4), Some(EdgeType::None));
    assert_eq!(
        c.edge(0, 7),
        Some(EdgeType::Child),
        "a leaf child stays a child"
    );
    assert_eq!(c.edge(8, 0), None);
    // Two ones per pair in the tables.
    let (q, k) = c
        .relation_tables(RelationKinds::topological(5, RootLinks::Separate))
        .unwrap();
    assert_eq!(q.dims(), &[8, 12, 8]);
    let sums: Vec<f32> = q.sum(1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(sums.iter().all(|&s| s == 2.0));
    let qv = q.i((2, .., 6)).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(qv[4], 1.0, "hop 4");
    assert_eq!(qv[6 + EdgeType::EndEffector as usize], 1.0);
    // key[j, r, i] = query[i, r, j]
    let kt = k.permute((2, 1, 0)).unwrap();
    let d = (kt - &q)
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(d, 0.0);
}

#[test]
fn sibling_root_links_join_the_trees_of_a_forest() {
    // Two trees, like legs under an unweighted body bone: 0 -> 1 -> 2 and 3 -> 4.
    let parents = [None, Some(0), Some(1), None, Some(3)];
    let c = RigCondition::new(&[[0.0; 3]; 5], &vec![vec![]; 5], &parents, &Device::Cpu).unwrap();
    let (sep, sib) = (RootLinks::Separate, RootLinks::Siblings);
    assert_eq!(c.relation(0, 3, 5, sep), Some((5, EdgeType::None)));
    assert_eq!(c.relation(0, 3, 5, sib), Some((2, EdgeType::Sibling)));
    assert_eq!(
        c.relation(2, 4, 5, sib),
        Some((5, EdgeType::EndEffector)),
        "2+1+2 hops"
    );
    assert_eq!(c.relation(1, 4, 10, sib), Some((4, EdgeType::EndEffector)));
    assert_eq!(c.relation(4, 0, 10, sib), Some((3, EdgeType::None)));
    // Inside one tree the two policies agree.
    for (i, j) in [(0, 2), (2, 1), (3, 4)] {
        assert_eq!(c.relation(i, j, 5, sep), c.relation(i, j, 5, sib));
    }
    assert_eq!(c.relation(5, 0, 5, sib), None);
    // The model reads the policy from its config: same weights, different outputs on a
    // forest, the same outputs on a single tree.
    let feats = vec![vec![0.1f32; 8]; 5];
    let forest = RigCondition::new(&[[0.0; 3]; 5], &feats, &parents, &Device::Cpu).unwrap();
    let chain = [None, Some(0), Some(1), Some(2), Some(3)];
    let tree = RigCondition::new(&[[0.0; 3]; 5], &feats, &chain, &Device::Cpu).unwrap();
    let out = |links, rig: &RigCondition| {
        let mut cfg = small_config();
        cfg.root_links = links;
        let (model, _vars) = random_model(&cfg, 7);
        let prepared = model.prepare(rig).unwrap();
        let (x, t) = batch(&[&prepared], 5, 3);
        let y = model.forward(&[&prepared], &x, &t).unwrap();
        y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert!(max_abs_diff(&out(sep, &forest), &out(sib, &forest)) > 1e-4);
    assert_eq!(max_abs_diff(&out(sep, &tree), &out(sib, &tree)), 0.0);
}

#[test]
fn rig_condition_rejects_bad_input() {
    let dev = Device::Cpu;
    let rest = vec![[0.0f32; 3]; 3];
    let f = vec![vec![0.0f32; 2]; 3];
    let err = |r: Result<RigCondition, NetError>| r.unwrap_err().to_string();
    assert!(err(RigCondition::new(&rest, &f, &[None, Some(5), None], &dev)).contains("parent 5"));
    assert!(
        err(RigCondition::new(
            &rest,
            &f,
            &[Some(2), Some(0), Some(1)],
            &dev
        ))
        .contains("cycle")
    );
    assert!(err(RigCondition::new(&rest, &f, &[None, Some(1), None], &dev)).contains("own parent"));
    assert!(err(RigCondition::new(&rest, &f[..2], &[None, None, None], &dev)).contains("features"));
    let mut bad = rest.clone();
    bad[1][2] = f32::NAN;
    assert!(err(RigCondition::new(&bad, &f, &[None, None, None], &dev)).contains("node 1"));
    let ragged = vec![vec![0.0f32; 2], vec![0.0; 3], vec![0.0; 2]];
    assert!(err(RigCondition::new(&rest, &ragged, &[None, None, None], &dev)).contains("node 1"));
    assert!(err(RigCondition::new(&[], &[], &[], &dev)).contains("at least one"));
}

#[test]
fn forward_shapes_padding_and_input_errors() {
    let cfg = small_config();
    let (model, _vm) = random_model(&cfg, 1);
    let a = model.prepare(&random_rig(5, cfg.feature_dim, 2)).unwrap();
    let b = model.prepare(&random_rig(9, cfg.feature_dim, 3)).unwrap();
    let rows = [&a, &b, &a];
    let (x, t) = batch(&rows, 9, 4);
    let y = model.forward(&rows, &x, &t).unwrap();
    assert_eq!(y.dims(), &[3, 9, 3]);
    let pad = y.i((0, 5.., ..)).unwrap().abs().unwrap().sum_all().unwrap();
    assert_eq!(
        pad.to_scalar::<f32>().unwrap(),
        0.0,
        "padded positions are 0"
    );
    let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));

    let bad_t = Tensor::from_vec(vec![0f32, 100.0, 3.0], 3, &Device::Cpu).unwrap();
    let e = model.forward(&rows, &x, &bad_t).unwrap_err().to_string();
    assert!(e.contains("row 1"), "{e}");
    let short = x.narrow(1, 0, 8).unwrap();
    assert!(
        model
            .forward(&rows, &short, &t)
            .unwrap_err()
            .to_string()
            .contains("row 1 has 9")
    );
    let bad_rig = model.prepare(&random_rig(4, cfg.feature_dim + 1, 5));
    assert!(bad_rig.unwrap_err().to_string().contains("feature"));
}

#[test]
fn fused_and_differentiable_ops_agree() {
    assert_fused_matches_differentiable(&small_config());
}

#[test]
fn the_rigid_fit_input_agrees_across_ops_and_ignores_padding() {
    let cfg = DenoiserConfig {
        rigid_input_scale: 0.12,
        ..small_config()
    };
    assert_fused_matches_differentiable(&cfg);
    let (model, _vm) = random_model(&cfg, 31);
    let small = model.prepare(&random_rig(7, cfg.feature_dim, 32)).unwrap();
    let big = model.prepare(&random_rig(20, cfg.feature_dim, 33)).unwrap();
    let (x1, t1) = batch(&[&small], 7, 34);
    let (xb, _) = batch(&[&big], 20, 35);
    // The padded row's centroid and fit must count its 7 nodes, not the 13 zeros after them.
    let x = Tensor::cat(&[&x1.pad_with_zeros(1, 0, 13).unwrap(), &xb], 0).unwrap();
    let t = Tensor::cat(&[&t1, &Tensor::new(&[40f32], &Device::Cpu).unwrap()], 0).unwrap();
    let flat = |y: Tensor| -> Vec<f32> { y.flatten_all().unwrap().to_vec1().unwrap() };
    for ops in [Ops::Differentiable, Ops::Fused] {
        let one = flat(model.forward_with(&[&small], &x1, &t1, None, ops).unwrap());
        let both = model
            .forward_with(&[&small, &big], &x, &t, None, ops)
            .unwrap();
        let diff = max_abs_diff(&one, &flat(both.i((0, ..7, ..)).unwrap()));
        assert!(diff < 1e-5, "{ops:?}: padding changed the output by {diff}");
    }
}

#[test]
fn sharded_forward_matches_the_single_threaded_one() {
    // With more than one compute thread, a fused forward of several rows runs as
    // concurrent single-threaded shards; it must give what one thread gives.
    let cfg = small_config();
    let (model, _vm) = random_model(&cfg, 17);
    let a = model.prepare(&random_rig(6, cfg.feature_dim, 18)).unwrap();
    let b = model.prepare(&random_rig(11, cfg.feature_dim, 19)).unwrap();
    let rows = vec![&a, &b, &b, &a, &b];
    let (x, t) = batch(&rows, 11, 20);
    let flat = |y: Tensor| -> Vec<f32> { y.flatten_all().unwrap().to_vec1().unwrap() };
    let sharded = flat(model.forward_with(&rows, &x, &t, None, Ops::Fused).unwrap());
    let serial = flat(
        models::net::single_threaded(|| model.forward_with(&rows, &x, &t, None, Ops::Fused))
            .unwrap(),
    );
    assert!(
        sharded.iter().any(|v| v.abs() > 1e-3),
        "output is all zeros"
    );
    let diff = max_abs_diff(&sharded, &serial);
    assert!(diff < 1e-6, "sharded vs single-threaded differ by {diff}");
    // Row order is kept: row 1 alone gives row 1 of the batch.
    let (x1, t1) = (x.narrow(0, 1, 1).unwrap(), t.narrow(0, 1, 1).unwrap());
    let one = flat(
        model
            .forward_with(&[&b], &x1, &t1, None, Ops::Fused)
            .unwrap(),
    );
    let per_row = 11 * 3;
    let diff = max_abs_diff(&one, &sharded[per_row..2 * per_row]);
    assert!(diff < 1e-5, "row 1 moved or changed by {diff}");
}

#[test]
fn padding_does_not_change_a_rows_output() {
    let cfg = small_config();
    let (model, _vm) = random_model(&cfg, 11);
    let small = model.prepare(&random_rig(7, cfg.feature_dim, 12)).unwrap();
    let big = model.prepare(&random_rig(20, cfg.feature_dim, 13)).unwrap();
    let (x1, t1) = batch(&[&small], 7, 14);
    // Same row padded to 20 next to the big rig.
    let (xb, _) = batch(&[&big], 20, 15);
    let x1p = x1.pad_with_zeros(1, 0, 13).unwrap();
    let x = Tensor::cat(&[&x1p, &xb], 0).unwrap();
    let t = Tensor::cat(&[&t1, &Tensor::new(&[40f32], &Device::Cpu).unwrap()], 0).unwrap();
    let mut alone = Vec::new();
    for ops in [Ops::Differentiable, Ops::Fused] {
        let one: Vec<f32> = model
            .forward_with(&[&small], &x1, &t1, None, ops)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let both = model
            .forward_with(&[&small, &big], &x, &t, None, ops)
            .unwrap();
        let mixed: Vec<f32> = both
            .i((0, ..7, ..))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let diff = max_abs_diff(&one, &mixed);
        assert!(diff < 1e-5, "{ops:?}: padding changed the output by {diff}");
        alone = one;
    }
    // And the relation bias matters: a different topology with the same everything else
    // changes the output (the check above is not trivially satisfied).
    let mut rest: Vec<[f32; 3]> = Vec::new();
    let c = random_rig(7, cfg.feature_dim, 12);
    rest.extend_from_slice(c.rest());
    let feats: Vec<Vec<f32>> = (0..7)
        .map(|i| c.features_tensor().i(i).unwrap().to_vec1().unwrap())
        .collect();
    let chain: Vec<Option<usize>> = (0..7usize).map(|i| i.checked_sub(1)).collect();
    let other = model
        .prepare(&RigCondition::new(&rest, &feats, &chain, &Device::Cpu).unwrap())
        .unwrap();
    let y2: Vec<f32> = model
        .forward(&[&other], &x1, &t1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(max_abs_diff(&alone, &y2) > 1e-3, "topology has no effect");
}

#[test]
fn every_variable_gets_a_gradient() {
    every_variable_gets_a_gradient_with(small_config(), None);
}

#[test]
fn every_variable_gets_a_gradient_through_branch_dropout() {
    every_variable_gets_a_gradient_with(small_config(), Some(0.3));
}

#[test]
fn every_variable_gets_a_gradient_with_the_bone_input() {
    let cfg = DenoiserConfig {
        bone_input_scale: 0.12,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

#[test]
fn every_variable_gets_a_gradient_with_the_rigid_fit_input() {
    let cfg = DenoiserConfig {
        rigid_input_scale: 0.12,
        bone_input_scale: 0.12,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

#[test]
fn every_variable_gets_a_gradient_with_self_conditioning() {
    let cfg = DenoiserConfig {
        self_condition: true,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

#[test]
fn every_variable_gets_a_gradient_with_the_rigid_motion_head() {
    let cfg = DenoiserConfig {
        rigid_motion_scale: 0.12,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

#[test]
fn every_variable_gets_a_gradient_with_distance_classes() {
    let cfg = DenoiserConfig {
        spatial_buckets: 4,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

#[test]
fn every_variable_gets_a_gradient_with_distance_and_height_classes() {
    let cfg = DenoiserConfig {
        spatial_buckets: 4,
        height_relations: true,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

#[test]
fn every_variable_gets_a_gradient_with_lateral_and_forward_classes() {
    let cfg = DenoiserConfig {
        spatial_buckets: 4,
        height_relations: true,
        lateral_relations: true,
        forward_relations: true,
        ..small_config()
    };
    every_variable_gets_a_gradient_with(cfg, None);
}

/// The loss goes through [`Denoiser::forward_train`]: with `dropout`, with masks of that
/// rate; with a self-conditioning config, with a random previous estimate.
fn every_variable_gets_a_gradient_with(cfg: DenoiserConfig, dropout: Option<f32>) {
    let (model, varmap) = random_model(&cfg, 21);
    let ca = random_rig(6, cfg.feature_dim, 22);
    let cb = random_rig(10, cfg.feature_dim, 23);
    // The trainer re-prepares per batch so gradients reach e_P and e_F.
    let a = model.prepare(&ca).unwrap();
    let b = model.prepare(&cb).unwrap();
    let rows = [&a, &b];
    let (x, t) = batch(&rows, 10, 24);
    let (target, _) = batch(&rows, 10, 25);
    let (prev, _) = batch(&rows, 10, 27);
    let prev = cfg.self_condition.then_some(&prev);
    let drop = dropout.map(|p| {
        let mut rng = ChaCha8Rng::seed_from_u64(26);
        BranchDropout::draw(p, cfg.layers, 2 * 10, cfg.d_model, &mut rng, &Device::Cpu).unwrap()
    });
    let y = model
        .forward_train(&rows, &x, &t, prev, drop.as_ref())
        .unwrap();
    let loss = (y - target).unwrap().sqr().unwrap().mean_all().unwrap();
    let grads = loss.backward().unwrap();
    let data = varmap.data().lock().unwrap();
    assert_eq!(
        data.values().map(|v| v.elem_count()).sum::<usize>(),
        cfg.parameter_count(),
        "parameter_count matches the variables"
    );
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        let ok = grads.get(var.as_tensor()).is_some_and(|g| {
            g.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        });
        if !ok {
            missing.push(name.clone());
        }
    }
    missing.sort();
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    // The distance, height, lateral and front-to-back classes share their layer's relation
    // tensors with the topological ones, so check their own rows: random rigs in a unit box
    // have pairs in the first and the last distance bucket, far above and far below, on one
    // side and on opposite sides, and far in front and far behind, at least.
    let kinds = cfg.relation_kinds();
    let topo = RelationKinds::topological(cfg.max_hops, cfg.root_links).count();
    let extra = [
        ("distance", topo, cfg.spatial_buckets),
        (
            "height",
            kinds.height_offset(),
            if kinds.height { HEIGHT_CLASSES } else { 0 },
        ),
        (
            "lateral",
            kinds.lateral_offset(),
            if kinds.lateral { LATERAL_CLASSES } else { 0 },
        ),
        (
            "forward",
            kinds.forward_offset(),
            if kinds.forward { HEIGHT_CLASSES } else { 0 },
        ),
    ];
    for name in (0..cfg.layers).flat_map(|l| ["rel_q", "rel_k"].map(|s| format!("layers.{l}.{s}")))
    {
        let g = grads.get(data[&name].as_tensor()).expect("a gradient");
        for &(what, start, len) in extra.iter().filter(|e| e.2 > 0) {
            let rows = g.narrow(0, start, len).unwrap();
            let per_class: Vec<f32> = rows.abs().unwrap().sum(1).unwrap().to_vec1().unwrap();
            let reached = per_class.iter().filter(|&&v| v > 0.0).count();
            assert!(
                reached >= 2,
                "{name}: {what} classes with a gradient {per_class:?}"
            );
        }
    }
}

#[test]
fn branch_dropout_off_is_the_plain_forward_and_on_changes_it() {
    let cfg = small_config();
    let (model, _varmap) = random_model(&cfg, 41);
    let a = model.prepare(&random_rig(7, cfg.feature_dim, 42)).unwrap();
    let b = model.prepare(&random_rig(4, cfg.feature_dim, 43)).unwrap();
    let rows = [&a, &b];
    let (x, t) = batch(&rows, 7, 44);
    let flat = |y: Tensor| -> Vec<f32> { y.flatten_all().unwrap().to_vec1().unwrap() };
    let plain = flat(
        model
            .forward_with(&rows, &x, &t, None, Ops::Differentiable)
            .unwrap(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(45);
    let dev = Device::Cpu;
    let off = BranchDropout::draw(0.0, cfg.layers, 14, cfg.d_model, &mut rng, &dev).unwrap();
    let y_off = flat(
        model
            .forward_train(&rows, &x, &t, None, Some(&off))
            .unwrap(),
    );
    assert_eq!(plain, y_off, "p = 0 must leave the forward unchanged");
    let on = BranchDropout::draw(0.5, cfg.layers, 14, cfg.d_model, &mut rng, &dev).unwrap();
    let y_on = flat(model.forward_train(&rows, &x, &t, None, Some(&on)).unwrap());
    assert!(max_abs_diff(&plain, &y_on) > 1e-3, "dropout had no effect");
    // Padding stays exactly zero under dropout too (row b has 4 of 7 nodes).
    assert!(y_on[(7 + 4) * 3..].iter().all(|&v| v == 0.0));
}

#[test]
fn branch_dropout_rejects_bad_rates_and_masks_of_the_wrong_shape() {
    let cfg = small_config();
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(51);
    for p in [-0.1, 0.9, f32::NAN] {
        let e = BranchDropout::draw(p, cfg.layers, 4, cfg.d_model, &mut rng, &dev).unwrap_err();
        assert!(
            matches!(
                e,
                NetError::Input {
                    field: "branch_dropout",
                    ..
                }
            ),
            "{p}: {e}"
        );
    }
    let (model, _varmap) = random_model(&cfg, 52);
    let a = model.prepare(&random_rig(5, cfg.feature_dim, 53)).unwrap();
    let (x, t) = batch(&[&a], 5, 54);
    // Drawn for 6 tokens, used on 5.
    let m = BranchDropout::draw(0.1, cfg.layers, 6, cfg.d_model, &mut rng, &dev).unwrap();
    let e = model
        .forward_train(&[&a], &x, &t, None, Some(&m))
        .unwrap_err();
    assert!(
        matches!(
            e,
            NetError::Input {
                field: "branch_dropout",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn self_conditioning_reads_the_previous_estimate_and_checks_it() {
    let cfg = DenoiserConfig {
        self_condition: true,
        ..small_config()
    };
    let (model, _varmap) = random_model(&cfg, 61);
    let a = model.prepare(&random_rig(7, cfg.feature_dim, 62)).unwrap();
    let b = model.prepare(&random_rig(4, cfg.feature_dim, 63)).unwrap();
    let rows = [&a, &b, &a];
    let (x, t) = batch(&rows, 7, 64);
    let (prev, _) = batch(&rows, 7, 65);
    let flat = |y: Tensor| -> Vec<f32> { y.flatten_all().unwrap().to_vec1().unwrap() };
    let run = |p: Option<&Tensor>, ops| flat(model.forward_with(&rows, &x, &t, p, ops).unwrap());
    // No estimate is an all-zero one, and the plain forward is the no-estimate forward.
    let zeros = prev.zeros_like().unwrap();
    let none = run(None, Ops::Differentiable);
    assert_eq!(none, run(Some(&zeros), Ops::Differentiable));
    // (A VarMap-backed model's default ops are the differentiable ones.)
    assert_eq!(none, flat(model.forward(&rows, &x, &t).unwrap()));
    // An estimate changes the prediction, identically under both ops and when sharded.
    let with = run(Some(&prev), Ops::Differentiable);
    assert!(
        max_abs_diff(&none, &with) > 1e-3,
        "the estimate had no effect"
    );
    let fused = run(Some(&prev), Ops::Fused);
    assert!(
        max_abs_diff(&with, &fused) < 1e-4,
        "fused vs differentiable"
    );
    let serial =
        models::net::single_threaded(|| model.forward_with(&rows, &x, &t, Some(&prev), Ops::Fused))
            .unwrap();
    assert!(
        max_abs_diff(&fused, &flat(serial)) < 1e-5,
        "sharded vs serial"
    );
    // Padding stays exactly zero (row b has 4 of 7 nodes).
    assert!(with[(7 + 4) * 3..2 * 7 * 3].iter().all(|&v| v == 0.0));

    let is_prev = |e: NetError| matches!(e, NetError::Input { field: "prev", .. });
    let short = prev.narrow(0, 0, 2).unwrap();
    let e = model
        .forward_with(&rows, &x, &t, Some(&short), Ops::Fused)
        .unwrap_err();
    assert!(is_prev(e), "a short estimate is refused by name");
    let plain_cfg = small_config();
    let (plain, _vm) = random_model(&plain_cfg, 66);
    let pa = plain
        .prepare(&random_rig(7, plain_cfg.feature_dim, 67))
        .unwrap();
    let (px, pt) = batch(&[&pa], 7, 68);
    let e = plain
        .forward_with(&[&pa], &px, &pt, Some(&px), Ops::Fused)
        .unwrap_err();
    assert!(is_prev(e), "a model without the input refuses an estimate");
}

#[test]
fn fused_ops_stop_gradients_which_is_why_training_must_not_use_them() {
    // Documents the candle pitfall: with Ops::Fused the qkv weights get no gradient.
    let cfg = small_config();
    let (model, varmap) = random_model(&cfg, 31);
    let a = model.prepare(&random_rig(5, cfg.feature_dim, 32)).unwrap();
    let (x, t) = batch(&[&a], 5, 33);
    let y = model.forward_with(&[&a], &x, &t, None, Ops::Fused).unwrap();
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let data = varmap.data().lock().unwrap();
    let qkv = data.get("layers.0.qkv.weight").unwrap();
    assert!(grads.get(qkv.as_tensor()).is_none());
}

#[test]
fn weights_round_trip_through_dir_and_bytes() {
    let cfg = small_config();
    let (model, varmap) = random_model(&cfg, 41);
    let mut meta = ModelMeta::untrained(cfg.feature_dim);
    meta.sigma_p = 0.042;
    meta.feature_mean[3] = 0.5;
    meta.ddim_eta = 0.75;
    meta.ddim_plan_shift = 0.4;
    let dir = tempfile::tempdir().unwrap();
    weights::save(&varmap, &cfg, &meta, dir.path()).unwrap();
    let loaded = weights::load_dir(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(loaded.card.meta, meta);
    assert_eq!(loaded.card.config, cfg);
    assert_eq!(loaded.model.ops(), Ops::Fused);
    assert_eq!(weights::read_card(dir.path()).unwrap(), loaded.card);
    let bytes = std::fs::read(dir.path().join(weights::WEIGHTS_FILE)).unwrap();
    let from_bytes = weights::load_bytes(&bytes, None, &Device::Cpu).unwrap();
    assert_eq!(from_bytes.card.meta.sigma_p, 0.042);

    let cond = random_rig(8, cfg.feature_dim, 42);
    let run = |m: &Denoiser| -> Vec<f32> {
        let p = m.prepare(&cond).unwrap();
        let (x, t) = batch(&[&p], 8, 43);
        m.forward_with(&[&p], &x, &t, None, Ops::Differentiable)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let orig = run(&model);
    assert_eq!(orig, run(&loaded.model), "load_dir reproduces the outputs");
    assert_eq!(
        orig,
        run(&from_bytes.model),
        "load_bytes reproduces the outputs"
    );

    // A card that does not match the tensors is rejected.
    let mut other = cfg.clone();
    other.ffn = 48;
    let card = weights::ModelCard {
        config: other,
        meta,
    };
    let json = serde_json::to_vec(&card).unwrap();
    let e = weights::load_bytes(&bytes, Some(&json), &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("config needs"), "{e}");

    // The card's DDIM η: out of [0, 1] is refused by name; a card from before it reads as 0.
    let mut card = weights::ModelCard {
        config: cfg.clone(),
        meta: card.meta,
    };
    card.meta.ddim_eta = 1.5;
    let json = serde_json::to_vec(&card).unwrap();
    let e = weights::load_bytes(&bytes, Some(&json), &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("meta.ddim_eta"), "{e}");
    card.meta.ddim_eta = 0.75;
    // The card's plan shift likewise; a card from before it reads as 1 (the even plan).
    for bad in [0.0, 20.0, -1.0] {
        card.meta.ddim_plan_shift = bad;
        let json = serde_json::to_vec(&card).unwrap();
        let e = weights::load_bytes(&bytes, Some(&json), &Device::Cpu).unwrap_err();
        assert!(e.to_string().contains("meta.ddim_plan_shift"), "{bad}: {e}");
    }
    card.meta.ddim_plan_shift = 0.4;
    let mut old = serde_json::to_value(&card).unwrap();
    old["meta"].as_object_mut().unwrap().remove("ddim_eta");
    old["meta"]
        .as_object_mut()
        .unwrap()
        .remove("ddim_plan_shift");
    let json = serde_json::to_vec(&old).unwrap();
    let loaded = weights::load_bytes(&bytes, Some(&json), &Device::Cpu).unwrap();
    assert_eq!(loaded.card.meta.ddim_eta, 0.0);
    assert_eq!(loaded.card.meta.ddim_plan_shift, 1.0);
    assert!(weights::load_bytes(b"not safetensors", None, &Device::Cpu).is_err());

    // A card file that does not parse, or does not validate, is refused naming the file or
    // the field, by read_card and load_dir alike.
    let card_path = dir.path().join(weights::CARD_FILE);
    std::fs::write(&card_path, b"{\"config\": 3}").unwrap();
    for e in [
        weights::read_card(dir.path()).unwrap_err(),
        weights::load_dir(dir.path(), &Device::Cpu).unwrap_err(),
    ] {
        assert!(e.to_string().contains(&*card_path.to_string_lossy()), "{e}");
    }
    card.meta.ddim_eta = -0.5;
    std::fs::write(&card_path, serde_json::to_vec(&card).unwrap()).unwrap();
    let e = weights::read_card(dir.path()).unwrap_err();
    assert!(e.to_string().contains("meta.ddim_eta"), "{e}");
    let e = weights::read_card(&dir.path().join("missing")).unwrap_err();
    assert!(e.to_string().contains("missing"), "{e}");
}

#[test]
fn feature_dropout_changes_only_through_features() {
    let cfg = small_config();
    let (model, _vm) = random_model(&cfg, 51);
    let c = random_rig(6, cfg.feature_dim, 52);
    let dropped = c
        .with_features_kept(&[true, false, true, true, false, true])
        .unwrap();
    let row1: Vec<f32> = dropped.features_tensor().i(1).unwrap().to_vec1().unwrap();
    assert!(row1.iter().all(|&v| v == 0.0));
    let a = model.prepare(&c).unwrap();
    let b = model.prepare(&dropped).unwrap();
    let (x, t) = batch(&[&a], 6, 53);
    let ya = model.forward(&[&a], &x, &t).unwrap();
    let yb = model.forward(&[&b], &x, &t).unwrap();
    let d = (ya - yb)
        .unwrap()
        .abs()
        .unwrap()
        .max_keepdim(D::Minus1)
        .unwrap();
    assert!(d.max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    assert!(c.with_features_kept(&[true]).is_err());
    let _ = DType::F32;
}

#[test]
fn seeded_init_is_reproducible_and_types_are_thread_safe() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<Denoiser>();
    send_sync::<PreparedRig>();
    send_sync::<models::diffusion::Job>();
    let cfg = small_config();
    let (a, _) = random_model(&cfg, 61);
    let (b, _) = random_model(&cfg, 61);
    let (c, _) = random_model(&cfg, 62);
    let cond = random_rig(5, cfg.feature_dim, 63);
    let out = |m: &Denoiser| -> Vec<f32> {
        let p = m.prepare(&cond).unwrap();
        let (x, t) = batch(&[&p], 5, 64);
        m.forward(&[&p], &x, &t)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    assert_eq!(out(&a), out(&b));
    assert!(max_abs_diff(&out(&a), &out(&c)) > 1e-4);
}

#[test]
fn on_one_thread_confines_rayon_work_to_one_thread() {
    let (pool, name, sum) = models::net::on_one_thread(|| {
        use rayon::prelude::*;
        (
            rayon::current_num_threads(),
            std::thread::current().name().map(String::from),
            (0..1000u64).into_par_iter().sum::<u64>(),
        )
    });
    assert_eq!(pool, 1);
    assert_eq!(name.as_deref(), Some("vips-one-thread"));
    assert_eq!(sum, 499_500);
}
