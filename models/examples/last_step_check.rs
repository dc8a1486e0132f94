//! Diagnostic: how much of the raw bone-length error is the last sampling step's leftover
//! noise?
//!
//! A sample's last step is the network's x̂0 at level `t` = 0, fed a pose that still carries
//! that level's noise (√(1 − ᾱ₀) ≈ 0.025 in σ_P units). For every dev rig this takes up to 64
//! ground-truth frames, noises them to level `t`, and prints the bone-length error of the
//! frames themselves, of the noisy frames, and of the network's x̂0 from them.
//!
//! ```text
//! cargo run --release -p vips-models --example last_step_check -- runs/dev5/model [t]
//! ```
//! It reads `../shared/data/rigs` through the dataset cache in `cache/`.

mod common;

use anyhow::Context;
use candle_core::{Device, Tensor};
use models::data::split::Split;
use models::eval::pose_error::bone_length_error;
use rand::SeedableRng;
use rand_distr::Distribution;

/// Frames per rig.
const FRAMES: usize = 64;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let model_dir = std::path::PathBuf::from(args.next().context("usage: MODEL_DIR [t]")?);
    let t: usize = args.next().map_or(Ok(0), |s| s.parse())?;
    let (ds, loaded) = common::dataset_and_model(&model_dir)?;
    let (meta, model) = (&loaded.card.meta, &loaded.model);
    let ab = model.schedule().alpha_bar(Some(t))? as f32;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut sums = [0f64; 3];
    let mut rigs = 0f64;
    for r in ds.rigs.iter().filter(|r| r.split == Split::Dev) {
        let prep = r.prepare(&loaded)?;
        let n = r.rest.len();
        let frames: Vec<&Vec<[f32; 3]>> = r
            .offsets
            .iter()
            .step_by((r.offsets.len() / FRAMES).max(1))
            .take(FRAMES)
            .collect();
        let pose = |x0: &[f32]| -> Vec<[f32; 3]> {
            (0..n)
                .map(|j| std::array::from_fn(|k| r.rest[j][k] + x0[j * 3 + k] * meta.sigma_p))
                .collect()
        };
        let (mut gt, mut noisy, mut x_t) = (Vec::new(), Vec::new(), Vec::new());
        for f in &frames {
            let x0: Vec<f32> = f.iter().flatten().map(|o| o / meta.sigma_p).collect();
            let xt: Vec<f32> = x0
                .iter()
                .map(|v| {
                    let e: f32 = rand_distr::StandardNormal.sample(&mut rng);
                    ab.sqrt() * v + (1.0 - ab).sqrt() * e
                })
                .collect();
            gt.push(pose(&x0));
            noisy.push(pose(&xt.iter().map(|v| v / ab.sqrt()).collect::<Vec<_>>()));
            x_t.extend(xt);
        }
        let b = frames.len();
        let rows: Vec<_> = (0..b).map(|_| &prep).collect();
        let y: Vec<f32> = model
            .forward(
                &rows,
                &Tensor::from_vec(x_t, (b, n, 3), &Device::Cpu)?,
                &Tensor::from_vec(vec![t as f32; b], b, &Device::Cpu)?,
            )?
            .flatten_all()?
            .to_vec1()?;
        let pred: Vec<_> = y.chunks(n * 3).map(pose).collect();
        let [g, no, p] = [&gt, &noisy, &pred]
            .map(|poses| bone_length_error(poses, &r.rest, &r.parents).unwrap_or(f64::NAN));
        let name = r.path.rsplit('/').next().unwrap_or(&r.path);
        println!(
            "{name:28} gt {:5.2}%  noisy {:5.2}%  x0hat {:5.2}%",
            g * 100.0,
            no * 100.0,
            p * 100.0
        );
        for (s, v) in sums.iter_mut().zip([g, no, p]) {
            *s += v;
        }
        rigs += 1.0;
    }
    println!(
        "mean over {rigs} dev rigs at t={t} (noise {:.4} σ_P): gt {:.2}%  noisy {:.2}%  x0hat {:.2}%",
        (1.0 - ab).sqrt(),
        sums[0] / rigs * 100.0,
        sums[1] / rigs * 100.0,
        sums[2] / rigs * 100.0
    );
    Ok(())
}
