//! `vips-procedural`: writes the procedural test creatures as GLB files.
//!
//! `vips-procedural write DIR [--seed N] [--no-poses]` writes `<creature>.glb` for every
//! creature (mesh, skin and its animation clip) and, unless `--no-poses`, `<creature>_poses.glb`:
//! the same character with one more clip whose keyframes are poses solved from perturbed node
//! positions (exercising positions → rotations and export onto an existing GLB). With poses it
//! also writes two variants that cover the other export paths: `snake_from_gltf_poses.glb`
//! (poses appended to a .gltf JSON source, which gets a new BIN buffer) and
//! `bird_two_roots.glb` (a two-root skeleton, written with a common root node).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use glam::Vec3;
use models::rig::export::{ExportOptions, export_glb};
use models::rig::glb::glb_to_gltf_json;
use models::rig::kinematics::solve_pose;
use models::rig::normalize::Normalizer;
use models::rig::procedural::{self, Creature, ProceduralRig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser)]
#[command(about = "Write vips' procedural test creatures as GLB")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write every creature into DIR.
    Write {
        /// Output folder (created if missing).
        dir: PathBuf,
        /// Seed of the creatures' proportions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Leave out the `<creature>_poses.glb` files.
        #[arg(long)]
        no_poses: bool,
    },
}

/// Poses written per `<creature>_poses.glb`.
const POSES: usize = 5;
/// Node position noise, as a fraction of the rest bounding-box diagonal.
const NOISE: f32 = 0.02;

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Write {
            dir,
            seed,
            no_poses,
        } => write_all(&dir, seed, !no_poses),
    }
}

fn write_all(dir: &Path, seed: u64, poses: bool) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for kind in Creature::ALL {
        let built = procedural::build(kind, seed);
        let glb = built
            .glb()
            .with_context(|| format!("exporting {}", kind.name()))?;
        let path = dir.join(format!("{}.glb", kind.name()));
        std::fs::write(&path, &glb).with_context(|| format!("writing {}", path.display()))?;
        println!(
            "{}: {} joints, {} nodes, {} vertices, {} keyframes, {} bytes",
            path.display(),
            built.rig.joints.len(),
            built.rig.nodes.len(),
            built.rig.mesh.as_ref().map_or(0, |m| m.positions.len()),
            built.keyframes.len(),
            glb.len()
        );
        if poses {
            let posed = perturbed_poses_glb(&built, glb, seed)?;
            let path = dir.join(format!("{}_poses.glb", kind.name()));
            std::fs::write(&path, &posed).with_context(|| format!("writing {}", path.display()))?;
            println!(
                "{}: {POSES} solved poses, {} bytes",
                path.display(),
                posed.len()
            );
        }
    }
    if poses {
        write_variants(dir, seed)?;
    }
    Ok(())
}

fn write_variants(dir: &Path, seed: u64) -> Result<()> {
    let snake = procedural::build(Creature::Snake, seed);
    let json = glb_to_gltf_json(&snake.glb()?)?;
    let posed = perturbed_poses_glb(&snake, json, seed)?;
    let path = dir.join("snake_from_gltf_poses.glb");
    std::fs::write(&path, &posed).with_context(|| format!("writing {}", path.display()))?;
    println!("{}: {} bytes", path.display(), posed.len());

    let bird = procedural::build(Creature::Bird, seed);
    let two = procedural::with_detached_root(&bird, "tail1").context("bird has a tail1 joint")?;
    let glb = two.glb()?;
    let path = dir.join("bird_two_roots.glb");
    std::fs::write(&path, &glb).with_context(|| format!("writing {}", path.display()))?;
    println!("{}: {} bytes", path.display(), glb.len());
    Ok(())
}

/// Solves poses from noisy node positions of clip frames and appends them as a clip to
/// `source` (GLB or .gltf JSON bytes of the same character).
fn perturbed_poses_glb(built: &ProceduralRig, source: Vec<u8>, seed: u64) -> Result<Vec<u8>> {
    let mut rig = built.rig.clone();
    let scale = 1.0 / Normalizer::from_rig(&rig).scale;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x5eed));
    let frames = rig
        .clips
        .first()
        .map(|c| c.frames.clone())
        .unwrap_or_default();
    let mut locals = Vec::with_capacity(POSES);
    for k in 0..POSES {
        let frame = frames
            .get(k * frames.len().max(1) / POSES)
            .context("procedural rig has no clip frames")?;
        let nodes: Vec<Vec3> = rig
            .nodes
            .iter()
            .map(|&j| {
                let noise = Vec3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                frame[j] + noise * NOISE * scale
            })
            .collect();
        locals.push(solve_pose(&rig, &nodes)?.locals);
    }
    rig.source_glb = Some(Arc::from(source));
    let opts = ExportOptions {
        fps: 1.0,
        clip_name: "solved_poses".into(),
    };
    Ok(export_glb(&rig, &locals, &opts)?)
}
