//! Shared fixtures of the net_* and diffusion_* tests: small random rigs and random-weight
//! denoisers. (Random weights test the machinery, not the trained product.)

#![allow(dead_code)]

use std::sync::Arc;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use models::net::{Denoiser, DenoiserConfig, Ops, PreparedRig, RigCondition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A small architecture for fast tests.
pub fn small_config() -> DenoiserConfig {
    DenoiserConfig {
        d_model: 32,
        layers: 2,
        heads: 4,
        ffn: 64,
        feature_dim: 8,
        max_hops: 5,
        time_freqs: 16,
        ..DenoiserConfig::default()
    }
}

/// A random-weight denoiser and the VarMap holding its variables.
pub fn random_model(cfg: &DenoiserConfig, seed: u64) -> (Denoiser, VarMap) {
    let varmap = VarMap::new();
    let vb = models::net::init::seeded(&varmap, seed, &Device::Cpu);
    let model = Denoiser::new(vb, cfg).expect("model");
    (model, varmap)
}

/// A random tree rig of `n` nodes: node i's parent is a random earlier node.
pub fn random_rig(n: usize, feature_dim: usize, seed: u64) -> RigCondition {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let parents: Vec<Option<usize>> = (0..n)
        .map(|i| {
            if i == 0 {
                None
            } else {
                Some(rng.random_range(0..i))
            }
        })
        .collect();
    let rest: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            [
                rng.random_range(-0.5..0.5),
                rng.random_range(0.0..1.0),
                rng.random_range(-0.5..0.5),
            ]
        })
        .collect();
    let features: Vec<Vec<f32>> = (0..n)
        .map(|_| {
            (0..feature_dim)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect()
        })
        .collect();
    RigCondition::new(&rest, &features, &parents, &Device::Cpu).expect("rig")
}

/// A prepared random rig behind an Arc.
pub fn prepared(model: &Denoiser, n: usize, seed: u64) -> Arc<PreparedRig> {
    let cfg = model.config();
    Arc::new(
        model
            .prepare(&random_rig(n, cfg.feature_dim, seed))
            .expect("prepare"),
    )
}

/// Largest absolute difference.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Root mean square.
pub fn rms(a: &[f32]) -> f32 {
    (a.iter().map(|v| v * v).sum::<f32>() / a.len() as f32).sqrt()
}

/// A batch of random noisy poses for `rows` padded to `jmax` nodes (padding zeroed, as the
/// engine does), with per-row timesteps spread over 0..100.
pub fn noisy_batch(rows: &[&PreparedRig], jmax: usize, seed: u64) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v: Vec<f32> = (0..rows.len() * jmax * 3)
        .map(|_| rng.random_range(-1.5f32..1.5))
        .collect();
    // Zero the padding, as the engine does.
    for (b, r) in rows.iter().enumerate() {
        for j in r.len()..jmax {
            v[(b * jmax + j) * 3..][..3].fill(0.0);
        }
    }
    let x = Tensor::from_vec(v, (rows.len(), jmax, 3), &dev).unwrap();
    let t: Vec<f32> = (0..rows.len())
        .map(|i| ((i * 37 + 11) % 100) as f32)
        .collect();
    (x, Tensor::from_vec(t, rows.len(), &dev).unwrap())
}

/// Checks that a random-weight model of `cfg` gives the same x̂0 through the fused kernels
/// and through the differentiable ops, on a one-rig batch and on a padded two-rig batch.
pub fn assert_fused_matches_differentiable(cfg: &DenoiserConfig) {
    let (model, _vm) = random_model(cfg, 7);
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
