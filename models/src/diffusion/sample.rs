//! One-request conveniences built on the step engine: sample, invert, guided sampling and
//! noise-space interpolation. Each builds a [`Job`] and runs [`step_jobs`] to completion,
//! so they share the engine's step math exactly.

use std::sync::Arc;

use super::DiffusionError;
use super::engine::{Job, JobKind, JobSpec, Sampler, step_jobs};
use super::guidance::Guidance;
use crate::net::{Denoiser, PreparedRig};

/// Largest number of interpolation points.
pub const MAX_POINTS: usize = 1024;

/// Runs `jobs` until all are done.
pub fn run_to_completion(model: &Denoiser, jobs: &mut [&mut Job]) -> Result<(), DiffusionError> {
    let schedule = model.schedule().clone();
    while jobs.iter().any(|j| !j.is_done()) {
        step_jobs(model, &schedule, jobs)?;
    }
    Ok(())
}

fn run_one(
    model: &Denoiser,
    rig: &Arc<PreparedRig>,
    spec: JobSpec,
) -> Result<Vec<f32>, DiffusionError> {
    let mut job = Job::new(rig.clone(), spec, model.schedule())?;
    run_to_completion(model, &mut [&mut job])?;
    job.into_output()
        .ok_or_else(|| DiffusionError::Plan("job did not finish".into()))
}

/// `count` poses (`count × n × 3` normalised offsets) from seeded noise.
pub fn sample(
    model: &Denoiser,
    rig: &Arc<PreparedRig>,
    count: usize,
    sampler: Sampler,
    seed: u64,
) -> Result<Vec<f32>, DiffusionError> {
    let spec = JobSpec {
        kind: JobKind::Sample(sampler),
        rows: count,
        seed,
        start: None,
    };
    run_one(model, rig, spec)
}

/// Decodes given noises (`rows × n × 3`) with deterministic DDIM (η = 0) of `steps` steps.
pub fn decode(
    model: &Denoiser,
    rig: &Arc<PreparedRig>,
    noise: Vec<f32>,
    rows: usize,
    steps: usize,
) -> Result<Vec<f32>, DiffusionError> {
    let kind = JobKind::Sample(Sampler::even_ddim(steps));
    run_one(
        model,
        rig,
        JobSpec {
            kind,
            rows,
            seed: 0,
            start: Some(noise),
        },
    )
}

/// DDIM inversion of poses (`rows × n × 3`) to their noises x_T with `steps` steps.
pub fn invert(
    model: &Denoiser,
    rig: &Arc<PreparedRig>,
    poses: Vec<f32>,
    rows: usize,
    steps: usize,
) -> Result<Vec<f32>, DiffusionError> {
    run_one(
        model,
        rig,
        JobSpec {
            kind: JobKind::Invert { steps },
            rows,
            seed: 0,
            start: Some(poses),
        },
    )
}

/// `count` guided poses. `start`: optional start noise (e.g. an inverted pose, so that the
/// edit stays close to it); seeded noise otherwise.
pub fn guided(
    model: &Denoiser,
    rig: &Arc<PreparedRig>,
    count: usize,
    sampler: Sampler,
    guidance: Guidance,
    seed: u64,
    start: Option<Vec<f32>>,
) -> Result<Vec<f32>, DiffusionError> {
    let kind = JobKind::Guided { sampler, guidance };
    run_one(
        model,
        rig,
        JobSpec {
            kind,
            rows: count,
            seed,
            start,
        },
    )
}

/// Spherical interpolation of two noise vectors; preserves the norm of Gaussian noise
/// (so the variance x_T is meant to have), unlike a linear blend.
pub fn slerp(a: &[f32], b: &[f32], alpha: f32) -> Vec<f32> {
    let dot: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| f64::from(*x) * f64::from(*y))
        .sum();
    let na: f64 = a.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    let cos = if na > 0.0 && nb > 0.0 {
        (dot / (na * nb)).clamp(-1.0, 1.0)
    } else {
        1.0
    };
    let theta = cos.acos();
    let al = f64::from(alpha);
    let (wa, wb) = if theta.sin().abs() < 1e-6 {
        (1.0 - al, al)
    } else {
        (
            ((1.0 - al) * theta).sin() / theta.sin(),
            (al * theta).sin() / theta.sin(),
        )
    };
    a.iter()
        .zip(b)
        .map(|(x, y)| (wa * f64::from(*x) + wb * f64::from(*y)) as f32)
        .collect()
}

/// Interpolates between poses `a` and `b` (each `n × 3`) through the pose space: invert both
/// with `steps`-step DDIM, slerp the noises at every `alphas` value (0 = a, 1 = b) and decode
/// each point with the same steps. Returns `alphas.len() × n × 3`.
pub fn interpolate(
    model: &Denoiser,
    rig: &Arc<PreparedRig>,
    a: &[f32],
    b: &[f32],
    alphas: &[f32],
    steps: usize,
) -> Result<Vec<f32>, DiffusionError> {
    let len = rig.len() * 3;
    let input = |field: &'static str, msg: String| DiffusionError::Input { field, msg };
    if a.len() != len || b.len() != len {
        return Err(input(
            "poses",
            format!("a has {}, b has {}; expected {len}", a.len(), b.len()),
        ));
    }
    if alphas.is_empty() || alphas.len() > MAX_POINTS {
        return Err(input(
            "alphas",
            format!("{} points are not in 1..={MAX_POINTS}", alphas.len()),
        ));
    }
    if let Some(i) = alphas.iter().position(|v| !v.is_finite()) {
        return Err(input("alphas", format!("value {i} is not finite")));
    }
    let mut ends = a.to_vec();
    ends.extend_from_slice(b);
    let noise = invert(model, rig, ends, 2, steps)?;
    let (za, zb) = noise.split_at(len);
    let mut points = Vec::with_capacity(alphas.len() * len);
    for &al in alphas {
        points.extend(slerp(za, zb, al));
    }
    decode(model, rig, points, alphas.len(), steps)
}
