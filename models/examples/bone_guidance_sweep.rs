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

use models::diffusion::{self, BoneTerm, GradientPath, Guidance, Sampler};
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
        Some(steps) => Sampler::Ddim {
            steps,
            eta: 0.0,
            shift: 1.0,
        },
        None => Sampler::Ddpm,
    };
    let nc = configs.len() + 1;
    let mut tallies = vec![common::Tally::default(); nc];
    let mut secs = vec![0f64; nc];
    for sr in common::scored_dev_rigs(&ds)? {
        let r = sr.rig;
        let prep = Arc::new(r.prepare(&loaded)?);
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
        print!("{:24}", sr.name());
        for c in 0..nc {
            let t0 = std::time::Instant::now();
            let x = if c == 0 {
                diffusion::sample(model, &prep, count, sampler, sr.seed)?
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
                diffusion::guided(model, &prep, count, sampler, g, sr.seed, None)?
            };
            secs[c] += t0.elapsed().as_secs_f64();
            let s = sr.score(&x, meta.sigma_p)?;
            let ratio = tallies[c].add(&s, sr.denom);
            print!("  {ratio:.3}/{:.2}%", s.bone_err * 100.0);
        }
        println!();
    }
    for c in 0..nc {
        let label = if c == 0 {
            "unguided".to_string()
        } else {
            format!("{:?}", configs[c - 1])
        };
        println!("{label:24} {}  {:.1}s", tallies[c].summary()?, secs[c]);
    }
    Ok(())
}
