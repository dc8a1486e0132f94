//! Diagnostic: where along the denoising trajectory a rig's whole-body falls are lost.
//!
//! The samples of the held-out dinosaurs almost never turn by more than 0.5 rad, where 9–18 %
//! of their frames do (`examples/rigid_motion`). This takes each dev rig's turned frames
//! (the ground truth's falls, rolls and rear-ups), noises them to timestep t with seeded
//! noise, and asks the model for x̂0. If x̂0 still turns at a level, the network knows the fall
//! once the noisy pose carries that much of it, and the mode is lost at the noisier levels
//! the sampler starts from; if it does not, the network does not know the fall on this rig.
//! Per level it prints the share of x̂0 still turned past the threshold and their mean turn
//! against the frames' own.
//!
//! With `--augmented` it probes the trainer's own kind of fall instead: the rig's unturned
//! frames (up to 64) rolled onto their usual side by 76.5° (the middle of the fall
//! augmentation's 63°–90°, [`models::data::augment::fall_pose`]). That separates two
//! failures on an unseen skeleton: not recognising a rolled pose at all, and not recognising
//! its real falls, whose articulation (a curled death pose) the augmentation does not make.
//!
//! ```text
//! cargo build --release -p vips-models --example fall_mode_check
//! RAYON_NUM_THREADS=1 target/release/examples/fall_mode_check MODEL_DIR [--rig SUBSTRING] [--augmented]
//! ```
//! Reads `../shared/data/rigs` through the dataset cache in `cache/`; the dev rigs unless
//! `--rig` names others (any split).
mod common;

use glam::Vec3;
use models::data::augment::{Sample, fall_pose, usual_fall_sign};
use models::data::rigid::{TURN_THRESHOLD, turn_angle};
use models::data::split::Split;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Timesteps probed, from nearly clean to nearly pure noise (T = 100).
const LEVELS: [usize; 8] = [2, 10, 20, 35, 50, 65, 80, 95];
/// At most this many turned frames per rig (evenly spaced through them).
const MAX_FRAMES: usize = 64;
/// The roll of `--augmented`, in radians: the middle of the trainer's fall angles.
const AUGMENTED_FALL: f32 = 0.425 * std::f32::consts::PI;

fn main() -> anyhow::Result<()> {
    let args = common::ExampleArgs::from_env();
    let dir = args.first("usage: fall_mode_check MODEL_DIR [--rig SUBSTRING] [--augmented]")?;
    let augmented = args.has("--augmented");
    let filter = args.value("--rig");
    let (ds, loaded) = common::dataset_and_model(dir.as_ref())?;
    let sp = loaded.card.meta.sigma_p;
    let schedule = loaded.model.schedule().clone();
    println!(
        "per level t: share of x̂0 turned > {TURN_THRESHOLD} rad / mean turn (rad), from the rig's turned frames noised to t"
    );
    for (ri, r) in ds.rigs.iter().enumerate() {
        let name = r.path.rsplit('/').next().unwrap_or(&r.path);
        let chosen = match filter {
            Some(f) => name.contains(f),
            None => r.split == Split::Dev,
        };
        if !chosen {
            continue;
        }
        let rest: Vec<Vec3> = r.rest.iter().map(|p| Vec3::from_array(*p)).collect();
        let posed = |o: &[[f32; 3]]| -> Vec<Vec3> {
            rest.iter()
                .zip(o)
                .map(|(a, b)| *a + Vec3::from_array(*b))
                .collect()
        };
        let is_turned = |o: &Vec<[f32; 3]>| turn_angle(&rest, &posed(o)) > TURN_THRESHOLD;
        // The probed frames: the rig's turned ones, or its unturned ones rolled onto their side.
        let turned: Vec<Vec<[f32; 3]>> = if augmented {
            let sign = usual_fall_sign(&rest);
            r.offsets
                .iter()
                .filter(|o| !is_turned(o))
                .map(|o| {
                    let mut s = Sample {
                        rest: rest.clone(),
                        parents: r.parents.clone(),
                        mesh: None,
                        names: None,
                        offsets: o.iter().map(|v| Vec3::from_array(*v)).collect(),
                    };
                    fall_pose(&mut s, sign * AUGMENTED_FALL);
                    s.offsets.iter().map(|v| v.to_array()).collect()
                })
                .collect()
        } else {
            r.offsets.iter().filter(|o| is_turned(o)).cloned().collect()
        };
        if turned.is_empty() {
            println!("{name:<20} no turned frames");
            continue;
        }
        let step = turned.len().div_ceil(MAX_FRAMES);
        let frames: Vec<&Vec<[f32; 3]>> = turned.iter().step_by(step).collect();
        let rows = frames.len();
        let gt_turn = frames
            .iter()
            .map(|o| turn_angle(&rest, &posed(o)))
            .sum::<f32>()
            / rows as f32;
        let x0: Vec<f32> = frames
            .iter()
            .flat_map(|o| o.iter().flat_map(|v| v.map(|c| c / sp)))
            .collect();
        let prep = r.prepare(&loaded)?;
        let n = rest.len();
        let mut cells = Vec::new();
        for &t in &LEVELS {
            let a = schedule.alpha_bar(Some(t))?;
            let (sa, sn) = (a.sqrt() as f32, (1.0 - a).sqrt() as f32);
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + ri as u64 * 100 + t as u64);
            let xt: Vec<f32> = x0
                .iter()
                .map(|v| {
                    let z: f32 = StandardNormal.sample(&mut rng);
                    sa * v + sn * z
                })
                .collect();
            let pred = common::predict_x0(&loaded, &prep, &xt, rows, t)?;
            let turns: Vec<f32> = pred
                .chunks(n * 3)
                .map(|c| {
                    let o: Vec<[f32; 3]> = c
                        .chunks(3)
                        .map(|v| [v[0] * sp, v[1] * sp, v[2] * sp])
                        .collect();
                    turn_angle(&rest, &posed(&o))
                })
                .collect();
            let share = turns.iter().filter(|&&a| a > TURN_THRESHOLD).count() as f32 / rows as f32;
            let mean = turns.iter().sum::<f32>() / rows as f32;
            cells.push(format!("t{t} {:.0}%/{mean:.2}", share * 100.0));
        }
        println!(
            "{name:<20} {rows} of {} turned frames (mean turn {gt_turn:.2}): {}",
            turned.len(),
            cells.join("  ")
        );
    }
    Ok(())
}
