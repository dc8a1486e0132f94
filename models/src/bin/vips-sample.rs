//! `vips-sample`: samples poses of a rig offline, without a server, and writes Pose JSON
//! (DESIGN.md §2) — the same format `vips sample` writes through the service.
//!
//! ```text
//! vips-sample FILE.glb --count 200 --seed 1 [--sampler ddim --steps 25] --out poses.json
//! ```

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use models::pose_json::PoseJson;
use models::pose_space::{DEFAULT_BONE_GUIDANCE, JobOutput, JobRequest, PoseSpace, SamplerSpec};
use models::rig::import::{ImportOptions, import_rig};

/// Command-line options.
#[derive(Parser, Debug)]
#[command(about = "Sample poses of a rig with the vips model, offline")]
struct Args {
    /// The rig: GLB, or .gltf with data: URIs.
    file: PathBuf,
    /// Poses to sample.
    #[arg(long, default_value_t = 16)]
    count: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// ddpm or ddim.
    #[arg(long, default_value = "ddpm")]
    sampler: String,
    /// DDIM steps.
    #[arg(long, default_value_t = 25)]
    steps: usize,
    /// DDIM η in [0, 1]; the model card's `ddim_eta` (the weights' tuned default) when absent.
    #[arg(long)]
    eta: Option<f32>,
    /// DDIM plan shift in [0.1, 10] (1 = even steps); the model card's `ddim_plan_shift` when
    /// absent.
    #[arg(long)]
    plan_shift: Option<f32>,
    /// Bone-length guidance strength over the last steps (0 = the plain sampler)
    #[arg(long, default_value_t = DEFAULT_BONE_GUIDANCE)]
    bone_guidance: f32,
    /// Model folder (model.safetensors + model.json); the embedded default when absent.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Output Pose JSON file; standard output when absent.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Threads for the tensor kernels.
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    // SAFETY: set before any other thread starts.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string()) };
    let space = match &args.model {
        Some(dir) => PoseSpace::load_dir(dir)?,
        None => PoseSpace::load_default()?,
    };
    let sampler = match args.sampler.as_str() {
        "ddpm" => SamplerSpec::Ddpm,
        "ddim" => SamplerSpec::ddim_or_card(args.steps, args.eta, args.plan_shift, space.meta()),
        other => anyhow::bail!("--sampler: {other:?} is not ddpm or ddim"),
    };
    let bytes = std::fs::read(&args.file).with_context(|| args.file.display().to_string())?;
    let name = args.file.display().to_string();
    let rig = Arc::new(import_rig(&bytes, &name, &ImportOptions::default())?);
    for w in &rig.warnings {
        eprintln!("warning [{}]: {}", w.code, w.message);
    }
    let prepared = space.prepare(rig.clone())?;
    let out = space.run(
        &prepared,
        JobRequest::Sample {
            count: args.count,
            seed: args.seed,
            sampler,
            bone_guidance: args.bone_guidance,
        },
    )?;
    let JobOutput::Poses { poses } = out else {
        anyhow::bail!("the model returned no poses");
    };
    let json = serde_json::to_string(&PoseJson::from_rig(&rig, &poses))?;
    match &args.out {
        Some(p) => std::fs::write(p, json).with_context(|| p.display().to_string())?,
        None => println!("{json}"),
    }
    Ok(())
}
