//! Would the held-out rigs score better if their samples fell over as often as the training
//! rigs are taught to? A diagnostic for the lead "sample the whole-body turn first, then the
//! articulation under it" (`models/MODEL_CARD.md`, "Session-33 experiments").
//!
//! For every dev rig: `vips-eval`'s plain DDIM-25 samples at η 1 (200, its seed), then a
//! share of them rolled onto their side as the trainer's fall augmentation rolls a frame
//! (`data::augment::fall_pose`, 63–90°, the rig's usual side 9 times in 10, as `--fall-side
//! 0.9`), noised to a level t of the DDIM-25 plan and denoised back with the rest of that
//! plan at η 1. The network then settles the rolled body (its feet, its contacts) from its
//! own prior: `fall_mode_check --augmented` shows that from t 50–65 it keeps such a roll.
//! Every variant is scored as `vips-eval` scores its rows, against the same baselines.
//!
//! `--oracle` rolls, per rig, the share of its ground-truth frames that turn past
//! [`TURN_THRESHOLD`] less the share of its plain samples that already do (none when the
//! samples turn as often): an upper bound that reads the held-out answer, for what knowing
//! each unseen rig's fall rate would buy.
//!
//! `--plausibility` scores no samples. It rolls every plain sample, noises the rolled and the
//! upright ones alike (the same noise) at each of `--levels`, and prints, per rig, the
//! network's x̂0 error on the rolled poses over that on the upright ones, beside the rig's
//! turned-frame share: whether the network itself can tell the rigs that fall from those
//! that do not, without reading the held-out frames.
//!
//! ```text
//! cargo build --release -p vips-models --example fall_refine_check
//! RAYON_NUM_THREADS=1 target/release/examples/fall_refine_check MODEL_DIR [--share 0.1 | --oracle | --plausibility] [--levels 51,63,79]
//! ```

mod common;

use std::sync::Arc;

use anyhow::Context;
use glam::Vec3;
use models::data::augment::{Sample, fall_pose, usual_fall_sign};
use models::data::rigid::{RigidRest, TURN_THRESHOLD};
use models::diffusion::{self, Sampler, step::ddim_moves};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Samples per rig, as `vips-eval --count 200`.
const COUNT: usize = 200;

fn main() -> anyhow::Result<()> {
    let args = common::ExampleArgs::from_env();
    let dir = args.first(
        "usage: fall_refine_check MODEL_DIR [--share P | --oracle | --plausibility] [--levels 51,63,79]",
    )?;
    let oracle = args.has("--oracle");
    let plausibility = args.has("--plausibility");
    let share: f32 = args.parsed("--share", 0.1)?;
    let levels: Vec<usize> = args
        .parsed("--levels", "51,63,79".to_string())?
        .split(',')
        .map(|s| {
            s.trim()
                .parse()
                .context("--levels: a comma-separated list of levels")
        })
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!((0.0..=1.0).contains(&share), "--share must be in [0, 1]");
    let (ds, loaded) = common::dataset_and_model(dir.as_ref())?;
    let sp = loaded.card.meta.sigma_p;
    let schedule = loaded.model.schedule().clone();
    let moves = ddim_moves(&schedule, 25, common::DIAGNOSTIC_ETA, 1.0)?;
    for &l in levels.iter().filter(|_| !plausibility) {
        anyhow::ensure!(
            moves.iter().any(|m| m.model_t() == l),
            "level {l} is not a step of the DDIM-25 plan (99, 95, …, 3)"
        );
    }
    if plausibility {
        println!("x̂0 error of the rolled samples over the upright ones, per level");
        println!("{:<20} {:>8} {}", "rig", "gt turn", header_levels(&levels));
    } else if oracle {
        println!("share rolled: the rig's turned frames less its turned samples (oracle)");
    } else {
        println!("share rolled {share}");
    }
    if !plausibility {
        println!("columns: FSD ratio (samples turned > {TURN_THRESHOLD} rad, of {COUNT})");
        let header: Vec<String> = levels.iter().map(|l| format!("from t{l}")).collect();
        println!("{:<20} {:>14} {}", "rig", "plain", header.join("  "));
    }
    let mut tallies = vec![common::Tally::default(); 1 + levels.len()];
    for sr in common::scored_dev_rigs(&ds)? {
        let r = sr.rig;
        let n = r.rest.len();
        let prep = Arc::new(r.prepare(&loaded)?);
        let sampler = Sampler::Ddim {
            steps: 25,
            eta: common::DIAGNOSTIC_ETA,
            shift: 1.0,
        };
        let base = diffusion::sample(&loaded.model, &prep, COUNT, sampler, sr.seed)?;
        let rest: Vec<Vec3> = r.rest.iter().map(|p| Vec3::from_array(*p)).collect();
        let fit = RigidRest::new(&rest);
        let turned = |x: &[f32]| {
            x.chunks(n * 3)
                .filter(|c| {
                    let pose: Vec<Vec3> = rest
                        .iter()
                        .enumerate()
                        .map(|(j, p)| *p + Vec3::from_slice(&c[j * 3..j * 3 + 3]) * sp)
                        .collect();
                    fit.turn_angle(&pose) > TURN_THRESHOLD
                })
                .count()
        };
        let gt = sr.gt.iter().filter(|f| {
            let pose: Vec<Vec3> = f.iter().map(|p| Vec3::from_array(*p)).collect();
            fit.turn_angle(&pose) > TURN_THRESHOLD
        });
        let gt_share = gt.count() as f32 / sr.gt.len().max(1) as f32;
        let share = if plausibility {
            1.0
        } else if oracle {
            (gt_share - turned(&base) as f32 / COUNT as f32).max(0.0)
        } else {
            share
        };
        // The rows to roll, and their rolled x0, drawn as the trainer draws a fall.
        let mut rng = ChaCha8Rng::seed_from_u64(10_000 + sr.seed);
        let usual = usual_fall_sign(&rest);
        let mut rows = Vec::new();
        let mut rolled = Vec::new();
        for (i, c) in base.chunks(n * 3).enumerate() {
            if rng.random::<f32>() >= share {
                continue;
            }
            let angle = rng.random_range(0.35 * std::f32::consts::PI..=0.5 * std::f32::consts::PI);
            let side = if rng.random::<f32>() < 0.9 {
                usual
            } else {
                -usual
            };
            let mut s = Sample {
                rest: rest.clone(),
                parents: r.parents.clone(),
                mesh: None,
                names: None,
                offsets: c.chunks(3).map(|v| Vec3::from_slice(v) * sp).collect(),
            };
            fall_pose(&mut s, side * angle);
            rows.push(i);
            rolled.extend(s.offsets.iter().flat_map(|o| (*o / sp).to_array()));
        }
        if plausibility {
            let mut cells = Vec::new();
            for &t in &levels {
                let errs = paired_errors(&loaded, &prep, &base, &rolled, t, sr.seed)?;
                cells.push(format!("{:>8.2}", errs.1 / errs.0));
            }
            let name = sr.name();
            println!("{name:<20} {:>7.0}% {}", gt_share * 100.0, cells.join(" "));
            continue;
        }
        let mut cells = vec![format!(
            "{:.3} ({:>3})",
            tallies[0].add(&sr.score(&base, sp)?, sr.denom),
            turned(&base)
        )];
        for (li, &level) in levels.iter().enumerate() {
            let mut x = base.clone();
            if !rows.is_empty() {
                let a = schedule.alpha_bar(Some(level))?;
                let (sa, sn) = (a.sqrt() as f32, (1.0 - a).sqrt() as f32);
                let mut noise = ChaCha8Rng::seed_from_u64(20_000 + sr.seed * 100 + level as u64);
                let mut z = || -> f32 { StandardNormal.sample(&mut noise) };
                let mut xt: Vec<f32> = rolled.iter().map(|v| sa * v + sn * z()).collect();
                for m in moves.iter().filter(|m| m.model_t() <= level) {
                    let c = m.coeffs(&schedule)?;
                    let pred = common::predict_x0(&loaded, &prep, &xt, rows.len(), m.model_t())?;
                    for (v, p) in xt.iter_mut().zip(&pred) {
                        *v = c.x0 * p + c.x * *v + c.noise * z();
                    }
                }
                for (k, &i) in rows.iter().enumerate() {
                    x[i * n * 3..(i + 1) * n * 3].copy_from_slice(&xt[k * n * 3..(k + 1) * n * 3]);
                }
            }
            cells.push(format!(
                "{:.3} ({:>3})",
                tallies[1 + li].add(&sr.score(&x, sp)?, sr.denom),
                turned(&x)
            ));
        }
        println!("{:<20} {}", sr.name(), cells.join("  "));
    }
    if plausibility {
        return Ok(());
    }
    println!("plain:      {}", tallies[0].summary()?);
    for (li, &level) in levels.iter().enumerate() {
        println!("from t{level:<3}:  {}", tallies[1 + li].summary()?);
    }
    Ok(())
}

/// `t12 t25 …`: the plausibility table's level columns.
fn header_levels(levels: &[usize]) -> String {
    levels
        .iter()
        .map(|l| format!("{:>8}", format!("t{l}")))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The mean squared x̂0 error (in units of σ_P) over the rows of `upright` and of `rolled`
/// (the same rows rolled), each noised to level `t` with the same noise.
fn paired_errors(
    loaded: &models::net::weights::LoadedModel,
    prep: &models::net::PreparedRig,
    upright: &[f32],
    rolled: &[f32],
    t: usize,
    seed: u64,
) -> anyhow::Result<(f64, f64)> {
    let a = loaded.model.schedule().alpha_bar(Some(t))?;
    let (sa, sn) = (a.sqrt() as f32, (1.0 - a).sqrt() as f32);
    let mut rng = ChaCha8Rng::seed_from_u64(30_000 + seed * 100 + t as u64);
    let z: Vec<f32> = (0..upright.len())
        .map(|_| StandardNormal.sample(&mut rng))
        .collect();
    let rows = upright.len() / (prep.len() * 3);
    let err = |x0: &[f32]| -> anyhow::Result<f64> {
        let xt: Vec<f32> = x0.iter().zip(&z).map(|(v, e)| sa * v + sn * e).collect();
        let pred = common::predict_x0(loaded, prep, &xt, rows, t)?;
        let sq: f64 = pred
            .iter()
            .zip(x0)
            .map(|(p, v)| f64::from(p - v).powi(2))
            .sum();
        Ok(sq / x0.len().max(1) as f64)
    };
    Ok((err(upright)?, err(rolled)?))
}
