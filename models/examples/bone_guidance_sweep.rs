//! Sweep of the bone-length guidance of plain sampling on the dev rigs: for each
//! `STRENGTH:MAX_RATIO:LAST_MOVES` configuration, the FSD ratio (against the better of the
//! gaussian and random-rotations baselines, as `vips-eval` computes it), precision, recall,
//! raw bone-length error, spread and sampling time, beside the plain sampler from the same
//! seeds. DDPM-100 unless `DDIM=STEPS` is set.
//!
//! ```text
//! cargo build --release -p vips-models --example bone_guidance_sweep
//! RAYON_NUM_THREADS=1 target/release/examples/bone_guidance_sweep runs/dev12/model 200 1:2:3 0.5:2:3
//! DDIM=25 RAYON_NUM_THREADS=1 target/release/examples/bone_guidance_sweep runs/dev12/model 200 1:2:3
//! ```
//! It reads `../shared/data/rigs` through the dataset cache in `cache/`; the seeds match
//! `vips-eval`'s defaults, so its plain row reproduces `vips-eval`'s `vips-plain` row.
mod common;

use anyhow::Context;

use models::data::split::Split;
use models::diffusion::{self, BoneTerm, GradientPath, Guidance, Sampler};
use models::eval;
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: MODEL_DIR COUNT STRENGTH:MAX_RATIO:LAST_MOVES...";
    let model_dir = std::path::PathBuf::from(args.next().context(usage)?);
    let count: usize = args.next().context(usage)?.parse()?;
    let configs: Vec<(f32, f32, usize)> = args
        .map(|a| -> anyhow::Result<(f32, f32, usize)> {
            let v: Vec<&str> = a.split(':').collect();
            anyhow::ensure!(v.len() == 3, "{a}: {usage}");
            Ok((v[0].parse()?, v[1].parse()?, v[2].parse()?))
        })
        .collect::<Result<_, _>>()?;
    let (ds, loaded) = common::dataset_and_model(&model_dir)?;
    let (meta, model) = (&loaded.card.meta, &loaded.model);
    let sampler = match std::env::var("DDIM").ok().and_then(|v| v.parse().ok()) {
        Some(steps) => Sampler::Ddim { steps, eta: 0.0 },
        None => Sampler::Ddpm,
    };
    let nc = configs.len() + 1;
    let mut ratios = vec![Vec::new(); nc];
    let mut sums = vec![[0f64; 4]; nc];
    let mut secs = vec![0f64; nc];
    for (ri, r) in ds.rigs.iter().filter(|r| r.split == Split::Dev).enumerate() {
        let prep = Arc::new(r.prepare(&loaded)?);
        let n = r.rest.len();
        let gt: Vec<Vec<[f32; 3]>> = r
            .offsets
            .iter()
            .map(|f| {
                f.iter()
                    .zip(&r.rest)
                    .map(|(o, q)| [q[0] + o[0], q[1] + o[1], q[2] + o[2]])
                    .collect()
            })
            .collect();
        let seed = 7 + ri as u64;
        let base = eval::score_baselines(&r.rest, &r.parents, &gt, seed)?;
        let denom = base
            .iter()
            .filter(|(k, _)| {
                matches!(
                    k,
                    eval::Baseline::Gaussian | eval::Baseline::RandomRotations
                )
            })
            .map(|(_, s)| s.fsd)
            .fold(f64::INFINITY, f64::min);
        let pairs: Vec<(usize, usize)> = r
            .parents
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|p| (i, p)))
            .filter(|&(i, p)| {
                let d: f32 = (0..3).map(|k| (r.rest[i][k] - r.rest[p][k]).powi(2)).sum();
                d > 1e-12
            })
            .collect();
        let name = r.path.rsplit('/').next().unwrap_or(&r.path);
        print!("{name:24}");
        for c in 0..nc {
            let t0 = std::time::Instant::now();
            let x = if c == 0 {
                diffusion::sample(model, &prep, count, sampler, seed)?
            } else {
                let (s, mr, lt) = configs[c - 1];
                let g = Guidance {
                    handles: vec![],
                    bones: Some(BoneTerm {
                        pairs: pairs.clone(),
                        weight: 1.0,
                        sigma_p: meta.sigma_p,
                    }),
                    scale: s,
                    max_ratio: mr,
                    impute: false,
                    last_moves: Some(lt),
                    gradient: GradientPath::Network,
                };
                diffusion::guided(model, &prep, count, sampler, g, seed, None)?
            };
            secs[c] += t0.elapsed().as_secs_f64();
            let poses: Vec<Vec<[f32; 3]>> = x
                .chunks(n * 3)
                .map(|x0| {
                    (0..n)
                        .map(|j| {
                            std::array::from_fn(|k| r.rest[j][k] + x0[j * 3 + k] * meta.sigma_p)
                        })
                        .collect()
                })
                .collect();
            let s = eval::score(&poses, &gt, &r.rest, &r.parents, seed)?;
            ratios[c].push(s.fsd / denom);
            for (a, v) in sums[c]
                .iter_mut()
                .zip([s.precision, s.recall, s.bone_err, s.spread])
            {
                *a += v;
            }
            print!("  {:.3}/{:.2}%", s.fsd / denom, s.bone_err * 100.0);
        }
        println!();
    }
    let m = ratios[0].len() as f64;
    for c in 0..nc {
        let label = if c == 0 {
            "unguided".to_string()
        } else {
            format!("{:?}", configs[c - 1])
        };
        println!(
            "{label:24} ratio {:.3} P {:.3} R {:.3} bone {:.2}% spread {:.3}  {:.1}s",
            eval::geometric_mean(&ratios[c])?,
            sums[c][0] / m,
            sums[c][1] / m,
            sums[c][2] / m * 100.0,
            sums[c][3] / m,
            secs[c]
        );
    }
    Ok(())
}
