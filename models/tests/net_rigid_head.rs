//! The whole-body rigid-motion head (`net::rigid`): it moves every node of a row by one
//! rotation about the rest centroid and one shift, leaves padding alone, survives a save and
//! load, its gain scales (and at 0 removes) its motion, and old configs without it load as
//! before.

mod net_common;

use candle_core::{Device, Tensor};
use models::net::{Denoiser, DenoiserConfig, ModelMeta, Ops, PreparedRig, weights};
use net_common::{max_abs_diff, random_model, random_rig, small_config};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SIGMA: f32 = 0.12;

fn rigid_config() -> DenoiserConfig {
    DenoiserConfig {
        rigid_motion_scale: SIGMA,
        bone_input_scale: SIGMA,
        ..small_config()
    }
}

fn noisy(rows: &[&PreparedRig], jmax: usize, seed: u64) -> (Tensor, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = vec![0f32; rows.len() * jmax * 3];
    for (b, r) in rows.iter().enumerate() {
        for x in &mut v[b * jmax * 3..(b * jmax + r.len()) * 3] {
            *x = rng.random_range(-1.5f32..1.5);
        }
    }
    let t: Vec<f32> = (0..rows.len()).map(|i| (20 + 30 * i) as f32).collect();
    (
        Tensor::from_vec(v, (rows.len(), jmax, 3), &Device::Cpu).unwrap(),
        Tensor::from_vec(t, rows.len(), &Device::Cpu).unwrap(),
    )
}

fn flat(y: Tensor) -> Vec<f32> {
    y.flatten_all().unwrap().to_vec1().unwrap()
}

/// Sets a variable of `varmap` by name.
fn set(varmap: &candle_nn::VarMap, name: &str, value: Tensor) {
    let data = varmap.data().lock().unwrap();
    data.get(name)
        .unwrap_or_else(|| panic!("no variable {name}"))
        .set(&value)
        .unwrap();
}

/// A model with the head (and its VarMap) and the same model without it. Seeded init draws
/// each variable by name, so the two share every other weight.
fn twins(seed: u64) -> (Denoiser, candle_nn::VarMap, Denoiser) {
    let with = rigid_config();
    let without = DenoiserConfig {
        rigid_motion_scale: 0.0,
        ..with.clone()
    };
    let (turned, vm) = random_model(&with, seed);
    let (plain, _) = random_model(&without, seed);
    (turned, vm, plain)
}

#[test]
fn the_head_turns_and_shifts_the_whole_predicted_pose() {
    let with = rigid_config();
    let (turned, vm, plain) = twins(3);
    // A quarter turn about +Y (R e_x = −e_z) and a shift, whatever the tokens say.
    set(
        &vm,
        "rigid2.weight",
        Tensor::zeros((9, 32), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let bias = vec![-1f32, 0., -1., 0., 0., 0., 0.5, 0.25, -0.75];
    set(
        &vm,
        "rigid2.bias",
        Tensor::from_vec(bias, 9, &Device::Cpu).unwrap(),
    );

    let ca = random_rig(7, with.feature_dim, 4);
    let cb = random_rig(4, with.feature_dim, 5);
    let (pa, pb) = (turned.prepare(&ca).unwrap(), turned.prepare(&cb).unwrap());
    let (qa, qb) = (plain.prepare(&ca).unwrap(), plain.prepare(&cb).unwrap());
    let (x, t) = noisy(&[&pa, &pb], 7, 6);
    for ops in [Ops::Differentiable, Ops::Fused] {
        let y = flat(turned.forward_with(&[&pa, &pb], &x, &t, None, ops).unwrap());
        let y0 = flat(plain.forward_with(&[&qa, &qb], &x, &t, None, ops).unwrap());
        for (b, rig) in [&pa, &pb].into_iter().enumerate() {
            let rest = rig.rest();
            let n = rest.len();
            let c: [f32; 3] =
                std::array::from_fn(|k| rest.iter().map(|p| p[k]).sum::<f32>() / n as f32);
            let pose = |y: &[f32], j: usize| -> [f32; 3] {
                std::array::from_fn(|k| rest[j][k] + SIGMA * y[(b * 7 + j) * 3 + k])
            };
            for j in 0..n {
                let (p, p0) = (pose(&y, j), pose(&y0, j));
                let a = [p0[0] - c[0], p0[1] - c[1], p0[2] - c[2]];
                // R·a for the quarter turn: (x, y, z) → (z, y, −x).
                let want = [
                    a[2] + c[0] + SIGMA * 0.5,
                    a[1] + c[1] + SIGMA * 0.25,
                    -a[0] + c[2] - SIGMA * 0.75,
                ];
                let err = max_abs_diff(&p, &want);
                assert!(err < 1e-4, "{ops:?} row {b} node {j}: {p:?} vs {want:?}");
            }
            for j in n..7 {
                assert_eq!(&y[(b * 7 + j) * 3..][..3], &[0.0; 3], "padding moved");
            }
        }
    }
}

#[test]
fn a_fresh_head_is_nearly_the_identity_and_fused_agrees_with_differentiable() {
    let with = rigid_config();
    let (mut turned, _, mut plain) = twins(8);
    let cond = random_rig(9, with.feature_dim, 9);
    let (p, q) = (
        turned.prepare(&cond).unwrap(),
        plain.prepare(&cond).unwrap(),
    );
    let (x, t) = noisy(&[&p, &p], 9, 10);
    let d = flat(
        turned
            .forward_with(&[&p, &p], &x, &t, None, Ops::Differentiable)
            .unwrap(),
    );
    let f = flat(
        turned
            .forward_with(&[&p, &p], &x, &t, None, Ops::Fused)
            .unwrap(),
    );
    let base = flat(
        plain
            .forward_with(&[&q, &q], &x, &t, None, Ops::Differentiable)
            .unwrap(),
    );
    assert!(max_abs_diff(&d, &f) < 1e-4, "fused vs differentiable");
    let moved = max_abs_diff(&d, &base);
    // The head's last layer starts at std 1e-3: a small motion, but a motion.
    assert!(
        moved > 0.0 && moved < 0.1,
        "fresh head moved the output by {moved}"
    );

    // Gain 0 switches the head's motion off: the head-free model's output, to rounding.
    turned.set_rigid_gain(0.0).unwrap();
    let off = flat(
        turned
            .forward_with(&[&p, &p], &x, &t, None, Ops::Differentiable)
            .unwrap(),
    );
    let diff = max_abs_diff(&off, &base);
    assert!(diff < 1e-5, "gain 0 differs from no head by {diff}");
    for bad in [-0.5, 5.0, f32::NAN] {
        let e = turned.set_rigid_gain(bad).unwrap_err().to_string();
        assert!(e.contains("rigid_gain"), "{bad}: {e}");
    }
    let e = plain.set_rigid_gain(1.0).unwrap_err().to_string();
    assert!(e.contains("no rigid-motion head"), "{e}");
}

#[test]
fn rigid_head_weights_round_trip_and_old_cards_load_without_it() {
    let cfg = rigid_config();
    let (model, varmap) = random_model(&cfg, 11);
    let meta = ModelMeta::untrained(cfg.feature_dim);
    let dir = tempfile::tempdir().unwrap();
    weights::save(&varmap, &cfg, &meta, dir.path()).unwrap();
    let loaded = weights::load_dir(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(loaded.card.config.rigid_motion_scale, SIGMA);
    let cond = random_rig(6, cfg.feature_dim, 12);
    let run = |m: &Denoiser| {
        let p = m.prepare(&cond).unwrap();
        let (x, t) = noisy(&[&p], 6, 13);
        flat(
            m.forward_with(&[&p], &x, &t, None, Ops::Differentiable)
                .unwrap(),
        )
    };
    assert_eq!(run(&model), run(&loaded.model));

    // A config written before the field existed reads as "no head".
    let mut old = serde_json::to_value(small_config()).unwrap();
    old.as_object_mut().unwrap().remove("rigid_motion_scale");
    let old: DenoiserConfig = serde_json::from_value(old).unwrap();
    assert_eq!(old.rigid_motion_scale, 0.0);
    // A bad value is refused by name.
    let bad = DenoiserConfig {
        rigid_motion_scale: f32::NAN,
        ..small_config()
    };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("rigid_motion_scale"), "{e}");
}
