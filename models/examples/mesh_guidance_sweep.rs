//! Experiment: classifier-free guidance on the mesh features, scored on the dev rigs.
//!
//! Training drops a row's mesh features 10 % of the time (`--mesh-dropout`), so one network
//! holds both a mesh-conditioned and a skeleton-only denoiser. With mesh guidance of weight w
//! every move uses `x̂0 = x̂0(mesh) + w·(x̂0(mesh) − x̂0(no mesh))` (Ho & Salimans 2022, on
//! x̂0): w > 0 leans harder on what the mesh says about the pose, w < 0 towards the
//! skeleton-only model. Session 7 found the skeleton-only model worse on unseen families
//! (w = −1), so the mesh features do carry over; this measures whether extrapolating them
//! helps further. Every configuration samples from the same start noise and step noise, so
//! the rows are a paired comparison on one set of weights.
//!
//! ```text
//! cargo build --release -p vips-models --example mesh_guidance_sweep
//! RAYON_NUM_THREADS=2 target/release/examples/mesh_guidance_sweep runs/RUN/model 200 0 0.5 1 -0.5
//! ```
//! DDIM-25 with η 1 (the shipped card's sampler); `STEPS=N` and `ETA=E` change it. It reads
//! `../shared/data/rigs` through the dataset cache in `cache/`.
mod common;

use anyhow::Context;
use candle_core::Tensor;
use models::data::RigRecord;
use models::diffusion::step::ddim_moves;
use models::net::{Denoiser, PreparedRig};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// DDIM samples of `count` poses with mesh guidance of weight `w` (0: the plain sampler).
fn sample(
    model: &Denoiser,
    rigs: (&PreparedRig, &PreparedRig),
    count: usize,
    (steps, eta, w): (usize, f32, f32),
    seed: u64,
) -> anyhow::Result<Vec<f32>> {
    let n = rigs.0.len();
    let dev = model.device();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut noise =
        |len: usize| -> Vec<f32> { (0..len).map(|_| StandardNormal.sample(&mut rng)).collect() };
    let mut x = noise(count * n * 3);
    let x0_of = |rig: &PreparedRig, x: &Tensor, t: &Tensor| -> anyhow::Result<Vec<f32>> {
        let rows = vec![rig; count];
        Ok(model.forward(&rows, x, t)?.flatten_all()?.to_vec1()?)
    };
    for mv in ddim_moves(model.schedule(), steps, eta, 1.0)? {
        let xt = Tensor::from_slice(&x, (count, n, 3), dev)?;
        let t = Tensor::full(mv.model_t() as f32, count, dev)?;
        let mut x0 = x0_of(rigs.0, &xt, &t)?;
        if w != 0.0 {
            let bare = x0_of(rigs.1, &xt, &t)?;
            for (a, b) in x0.iter_mut().zip(bare) {
                *a += w * (*a - b);
            }
        }
        let c = mv.coeffs(model.schedule())?;
        // Drawn on every move, used or not, so every w sees the same noise.
        let z = noise(x.len());
        for ((xi, a), zi) in x.iter_mut().zip(&x0).zip(z) {
            *xi = c.x0 * a + c.x * *xi + c.noise * zi;
        }
    }
    Ok(x)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: MODEL_DIR COUNT W...";
    let model_dir = std::path::PathBuf::from(args.next().context(usage)?);
    let count: usize = args.next().context(usage)?.parse()?;
    let weights: Vec<f32> = args.map(|a| a.parse()).collect::<Result<_, _>>()?;
    anyhow::ensure!(!weights.is_empty(), "{usage}");
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f32>().ok());
    let steps = env("STEPS").map_or(25, |v| v as usize);
    let eta = env("ETA").unwrap_or(1.0);
    let (ds, loaded) = common::dataset_and_model(&model_dir)?;
    let sigma_p = loaded.card.meta.sigma_p;
    println!("DDIM-{steps}, eta {eta}, {count} samples per rig; columns: w = {weights:?}");
    let mut tallies = vec![common::Tally::default(); weights.len()];
    for sr in common::scored_dev_rigs(&ds)? {
        let cond = sr.rig.prepare(&loaded)?;
        let bare = RigRecord {
            mesh: None,
            ..sr.rig.clone()
        }
        .prepare(&loaded)?;
        print!("{:24}", sr.name());
        for (tally, &w) in tallies.iter_mut().zip(&weights) {
            let x = sample(
                &loaded.model,
                (&cond, &bare),
                count,
                (steps, eta, w),
                sr.seed,
            )?;
            let s = sr.score(&x, sigma_p)?;
            print!("  {:.3} ({:.2})", tally.add(&s, sr.denom), s.spread);
        }
        println!();
    }
    for (tally, w) in tallies.iter().zip(&weights) {
        println!("w {w:<6} {}", tally.summary()?);
    }
    Ok(())
}
