//! Diagnostic: how much of a rig's pose variance is whole-body rigid motion, and which way the
//! rigs fall.
//!
//! Every frame is fitted with the rigid motion (rotation about the rest centroid, then a
//! shift) that best maps the rest pose onto it (`data::rigid::fit_rigid`, Horn's quaternion form).
//! Per dev rig it prints the ground truth's total variance (the FSD's `tr Σ`) and the shares
//! of it that the rigid part and the non-rigid rest carry (the two may sum past 100 %: they
//! are correlated), with each clip's share. Given a model, it does the same for 200 DDIM-25
//! samples per rig at η 1 (`common::DIAGNOSTIC_ETA`; η 0 before session 30), so a
//! missing whole-body motion shows as a small rigid share.
//!
//! ```text
//! cargo build --release -p vips-models --example rigid_motion
//! RAYON_NUM_THREADS=1 target/release/examples/rigid_motion [MODEL_DIR]
//! target/release/examples/rigid_motion --deaths     # every rig's death-clip roll axis
//! target/release/examples/rigid_motion --deaths --clip attack  # the same for other clips
//! target/release/examples/rigid_motion --library    # a baseline: rest + training rigid motions
//! RAYON_NUM_THREADS=1 target/release/examples/rigid_motion MODEL_DIR --rig Horse  # any split
//! ```
//! `--no-mesh` samples with the mesh features dropped (as training's mesh dropout does): a
//! test of whether an unseen rig's mesh features are what narrows its samples.
//! `--rig SUBSTRING` takes the rigs of any split whose file name contains it, in place of the
//! dev rigs (a training rig is then in distribution: a check, not an evaluation).
//! `--library` scores, on every dev rig, the rest pose moved by the rigid motions of 200
//! random training frames (rotation only, centroid kept): a test of whether whole-body motion
//! transfers across rigs without the model.
//!
//! Reads `../shared/data/rigs` through the dataset cache in `cache/`; positions are in the
//! normalised frame (bbox diagonal 1).
mod common;
use glam::{Quat, Vec3};
use models::data::RigRecord;
use models::data::rigid::{RigidRest, TURN_THRESHOLD, centroid};
use models::data::split::Split;
use models::eval::{Baseline, geometric_mean, score, score_baselines};
use rand::{Rng, SeedableRng};

/// Total variance of a set of per-node offset fields (the trace of their covariance).
fn total_variance(sets: &[Vec<Vec3>]) -> f32 {
    let n = sets.first().map_or(0, Vec::len);
    let f = sets.len().max(1) as f32;
    let mut mean = vec![Vec3::ZERO; n];
    for o in sets {
        for (m, x) in mean.iter_mut().zip(o) {
            *m += *x / f;
        }
    }
    sets.iter()
        .map(|o| {
            o.iter()
                .zip(&mean)
                .map(|(x, m)| (*x - *m).length_squared())
                .sum::<f32>()
        })
        .sum::<f32>()
        / f
}

/// Total variance, and the shares (in %) of its rigid and non-rigid parts, of `poses` of a
/// rig with rest pose `rest`.
fn rigid_shares(rest: &[Vec3], poses: &[Vec<Vec3>]) -> (f32, f32, f32) {
    let mut offsets = Vec::new();
    let mut rigid = Vec::new();
    let mut residual = Vec::new();
    let fit = RigidRest::new(rest);
    let rc = fit.centroid();
    for pose in poses {
        let (r, shift) = fit.fit(pose);
        let o: Vec<Vec3> = pose.iter().zip(rest).map(|(p, a)| *p - *a).collect();
        let g: Vec<Vec3> = rest
            .iter()
            .map(|a| r * (*a - rc) + rc + shift - *a)
            .collect();
        residual.push(o.iter().zip(&g).map(|(a, b)| *a - *b).collect());
        offsets.push(o);
        rigid.push(g);
    }
    let t = total_variance(&offsets);
    let pct = |v: f32| if t > 0.0 { 100.0 * v / t } else { 0.0 };
    (
        t,
        pct(total_variance(&rigid)),
        pct(total_variance(&residual)),
    )
}

fn vec3s(p: &[[f32; 3]]) -> Vec<Vec3> {
    p.iter().map(|v| Vec3::from(*v)).collect()
}

/// Poses from offset fields: `rest` plus each set of `offsets`.
fn posed(rest: &[Vec3], offsets: &[Vec<[f32; 3]>]) -> Vec<Vec<Vec3>> {
    offsets
        .iter()
        .map(|o| {
            rest.iter()
                .zip(o)
                .map(|(a, b)| *a + Vec3::from(*b))
                .collect()
        })
        .collect()
}

/// The rig's ground-truth frames as positions.
fn frames(r: &RigRecord) -> Vec<Vec<Vec3>> {
    posed(&vec3s(&r.rest), &r.offsets)
}

fn file_name(r: &RigRecord) -> &str {
    r.path.rsplit('/').next().unwrap_or(&r.path)
}

fn main() -> anyhow::Result<()> {
    let args = common::ExampleArgs::from_env();
    let rig_filter = args.value("--rig");
    let model_dir = args.positional(&["--rig", "--clip"]);
    if args.has("--deaths") || args.has("--library") {
        let ds = common::dataset()?;
        if args.has("--deaths") {
            let clip = args.value("--clip").unwrap_or("death");
            clip_turns(&ds.rigs, &clip.to_lowercase());
        } else {
            library(&ds.rigs)?;
        }
        return Ok(());
    }
    let (ds, loaded) = match model_dir {
        Some(dir) => {
            let (ds, m) = common::dataset_and_model(dir.as_ref())?;
            (ds, Some(m))
        }
        None => (common::dataset()?, None),
    };
    let chosen = ds.rigs.iter().filter(|r| match rig_filter {
        Some(f) => file_name(r).contains(f),
        None => r.split == Split::Dev,
    });
    for (ri, r) in chosen.enumerate() {
        let rest = vec3s(&r.rest);
        let gt = frames(r);
        let (t, rigid, resid) = rigid_shares(&rest, &gt);
        let clips: Vec<String> = r
            .clips
            .iter()
            .map(|c| {
                let part = rigid_shares(&rest, &gt[c.start..c.start + c.len]).0;
                let share = part * c.len as f32 / gt.len() as f32;
                format!(
                    "{} {:.0}%",
                    c.name.rsplit('|').next().unwrap_or(&c.name),
                    100.0 * share / t
                )
            })
            .collect();
        println!(
            "{:<20} gt: tr {t:.4} rigid {rigid:.0}% non-rigid {resid:.0}% | within clips: {}",
            file_name(r),
            clips.join(", ")
        );
        if let Some(loaded) = &loaded {
            let unmeshed;
            let r = if args.has("--no-mesh") {
                unmeshed = RigRecord {
                    mesh: None,
                    ..r.clone()
                };
                &unmeshed
            } else {
                r
            };
            let samples = posed(&rest, &common::ddim_offsets(loaded, r, 200, 7 + ri as u64)?);
            let (ts, rs, ns) = rigid_shares(&rest, &samples);
            let fit = RigidRest::new(&rest);
            let turned = |poses: &[Vec<Vec3>]| {
                poses
                    .iter()
                    .filter(|s| fit.turn_angle(s) > TURN_THRESHOLD)
                    .count()
            };
            println!(
                "{:<20} gt: {:.0}% of frames turned > 0.5 rad",
                "",
                100.0 * turned(&gt) as f32 / gt.len().max(1) as f32
            );
            let big = turned(&samples);
            println!(
                "{:<20} model: tr {ts:.4} ({:.2} of gt) rigid {rs:.0}% non-rigid {ns:.0}%; {big} of 200 turned > 0.5 rad",
                "",
                ts / t
            );
        }
    }
    Ok(())
}

/// Prints, for every clip whose name contains `clip` (lower case), the rotation axis and angle
/// of its last frame and of its most-turned frame, and the largest shift of the centroid.
fn clip_turns(rigs: &[RigRecord], clip: &str) {
    for r in rigs {
        let fit = RigidRest::new(&vec3s(&r.rest));
        let gt = frames(r);
        for c in r
            .clips
            .iter()
            .filter(|c| c.name.to_lowercase().contains(clip))
        {
            let fits: Vec<(Vec3, f32, f32)> = gt[c.start..c.start + c.len]
                .iter()
                .map(|f| {
                    let (rot, shift) = fit.fit(f);
                    let (axis, angle) = Quat::from_mat3(&rot).to_axis_angle();
                    (axis, angle, shift.length())
                })
                .collect();
            let Some(&(axis, angle, _)) = fits.last() else {
                continue;
            };
            let (max_axis, max_angle, _) = fits
                .iter()
                .copied()
                .fold((Vec3::Y, 0.0, 0.0), |m, f| if f.1 > m.1 { f } else { m });
            let shift = fits.iter().map(|f| f.2).fold(0.0f32, f32::max);
            println!(
                "{:?}\t{}\t{}\t{}\tlast: axis ({:+.2}, {:+.2}, {:+.2}) {:.0}°\tmost: axis ({:+.2}, {:+.2}, {:+.2}) {:.0}°\tshift {:.2}",
                r.split,
                r.family,
                file_name(r),
                c.name,
                axis.x,
                axis.y,
                axis.z,
                angle.to_degrees(),
                max_axis.x,
                max_axis.y,
                max_axis.z,
                max_angle.to_degrees(),
                shift
            );
        }
    }
}

/// Scores the rest pose moved by random training frames' rigid rotations on every dev rig.
fn library(rigs: &[RigRecord]) -> anyhow::Result<()> {
    let mut rotations = Vec::new();
    for r in rigs.iter().filter(|r| r.split == Split::Train) {
        let fit = RigidRest::new(&vec3s(&r.rest));
        rotations.extend(frames(r).iter().map(|p| fit.fit(p).0));
    }
    println!("{} training frames", rotations.len());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut ratios = Vec::new();
    for r in rigs.iter().filter(|r| r.split == Split::Dev) {
        let rest = vec3s(&r.rest);
        let rc = centroid(&rest);
        let gt: Vec<Vec<[f32; 3]>> = frames(r)
            .iter()
            .map(|p| p.iter().map(|v| v.to_array()).collect())
            .collect();
        let moved: Vec<Vec<[f32; 3]>> = (0..200)
            .map(|_| {
                let rot = rotations[rng.random_range(0..rotations.len())];
                rest.iter()
                    .map(|a| (rot * (*a - rc) + rc).to_array())
                    .collect()
            })
            .collect();
        let s = score(&moved, &gt, &r.rest, &r.parents, 1)?;
        let best = score_baselines(&r.rest, &r.parents, &gt, 1)?
            .into_iter()
            .filter(|(k, _)| matches!(k, Baseline::Gaussian | Baseline::RandomRotations))
            .map(|(_, s)| s.fsd)
            .fold(f64::INFINITY, f64::min);
        ratios.push(s.fsd / best);
        println!(
            "{:<20} FSD ratio {:.3} spread {:.2} precision {:.2} recall {:.2}",
            file_name(r),
            s.fsd / best,
            s.spread,
            s.precision,
            s.recall
        );
    }
    println!("geometric mean FSD ratio {:.3}", geometric_mean(&ratios)?);
    Ok(())
}
