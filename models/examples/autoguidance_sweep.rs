//! Experiment: autoguidance (Karras et al. 2024, "Guiding a diffusion model with a bad version
//! of itself") on the held-out dev rigs.
//!
//! Every move of a DDIM sampler asks two models for x̂0 from the same noisy pose: the trained
//! model (`GOOD`) and a weaker one of the same data and conditioning (`BAD`: the same recipe
//! trained for fewer steps, or smaller). The move then uses
//! `x̂0 = x̂0_bad + w · (x̂0_good − x̂0_bad)`. w = 1 is the good model alone, and reproduces
//! the `vips-plain` rows of `vips-eval` (same seeds, same noise streams); w > 1 pushes each
//! step away from where the weak model would go. Why try it here: on unseen skeletons the
//! samples are under-dispersed (they stay near rest), and a weaker model is more so, so the
//! difference points along what the good model has learnt to move.
//!
//! Each weight is scored with `vips-eval`'s per-rig seeds on one set of noises, so the rows
//! are a paired comparison. No bone guidance (the plain sampler).
//!
//! ```text
//! cargo build --release -p vips-models --example autoguidance_sweep
//! RAYON_NUM_THREADS=1 target/release/examples/autoguidance_sweep GOOD_DIR BAD_DIR COUNT ETA W...
//! ```
//! Reads `../shared/data/rigs` through the dataset cache in `cache/`.
mod common;

use anyhow::{Context, ensure};
use candle_core::Device;
use models::diffusion::Sampler;
use models::net::PreparedRig;
use models::net::weights::{self, LoadedModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The two models' x̂0 for states `x` (`rows × n × 3`) at timestep `t`.
fn predict_pair(
    models: [(&LoadedModel, &PreparedRig); 2],
    x: &[f32],
    rows: usize,
    t: usize,
) -> anyhow::Result<[Vec<f32>; 2]> {
    let [(good, pg), (bad, pb)] = models;
    Ok([
        common::predict_x0(good, pg, x, rows, t)?,
        common::predict_x0(bad, pb, x, rows, t)?,
    ])
}

/// `rows` samples of one rig under weight `w`, from the noise streams the engine would draw
/// for `seed` (one ChaCha8 stream per row).
fn sample(
    models: [(&LoadedModel, &PreparedRig); 2],
    rows: usize,
    sampler: Sampler,
    seed: u64,
    w: f32,
) -> anyhow::Result<Vec<f32>> {
    let schedule = models[0].0.model.schedule().clone();
    let n = models[0].1.len();
    let mut rngs: Vec<ChaCha8Rng> = (0..rows)
        .map(|r| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(r as u64);
            rng
        })
        .collect();
    let mut x = Vec::with_capacity(rows * n * 3);
    for rng in &mut rngs {
        x.extend((0..n * 3).map(|_| -> f32 { StandardNormal.sample(rng) }));
    }
    for m in sampler.moves(&schedule)? {
        let c = m.coeffs(&schedule)?;
        let [good, bad] = predict_pair(models, &x, rows, m.model_t())?;
        for (r, rng) in rngs.iter_mut().enumerate() {
            let span = r * n * 3..(r + 1) * n * 3;
            for ((xv, g), b) in x[span.clone()]
                .iter_mut()
                .zip(&good[span.clone()])
                .zip(&bad[span])
            {
                let x0 = b + w * (g - b);
                let mut v = c.x0 * x0 + c.x * *xv;
                if c.noise > 0.0 {
                    let z: f32 = StandardNormal.sample(rng);
                    v += c.noise * z;
                }
                *xv = v;
            }
        }
    }
    Ok(x)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: autoguidance_sweep GOOD_DIR BAD_DIR COUNT ETA W...";
    let good_dir = args.next().context(usage)?;
    let bad_dir = args.next().context(usage)?;
    let count: usize = args.next().context("COUNT")?.parse()?;
    let eta: f32 = args.next().context("ETA")?.parse()?;
    let ws: Vec<f32> = args.map(|a| a.parse()).collect::<Result<_, _>>()?;
    let (ds, good) = common::dataset_and_model(good_dir.as_ref())?;
    let bad = weights::load_dir(bad_dir.as_ref(), &Device::Cpu)?;
    ensure!(
        good.card.meta.sigma_p == bad.card.meta.sigma_p,
        "the two models were trained at different σ_P"
    );
    ensure!(
        good.model.schedule() == bad.model.schedule(),
        "the two models have different schedules"
    );
    let rigs = common::scored_dev_rigs(&ds)?;
    let sp = good.card.meta.sigma_p;
    let sampler = Sampler::Ddim {
        steps: 25,
        eta,
        shift: 1.0,
    };
    for w in ws {
        let mut tally = common::Tally::default();
        let mut per_rig = Vec::new();
        for r in &rigs {
            let (pg, pb) = (r.rig.prepare(&good)?, r.rig.prepare(&bad)?);
            let x = sample([(&good, &pg), (&bad, &pb)], count, sampler, r.seed, w)?;
            let s = r.score(&x, sp)?;
            let ratio = tally.add(&s, r.denom);
            per_rig.push(format!("{} {ratio:.3} ({:.2})", r.name(), s.spread));
        }
        println!("w {w}: {}", tally.summary()?);
        println!("  {}", per_rig.join(", "));
    }
    Ok(())
}
