//! `vips-eval`: scores a trained model on the dev split's held-out rig families, beside the
//! baselines of DESIGN.md §7, and writes the table to a Markdown file.
//!
//! ```text
//! vips-eval --model runs/dev/model --rigs ../shared/data/rigs --out models/EVAL.md
//! ```
//!
//! Per held-out rig: FSD, precision/recall (k = 3), O_NN and raw bone-length error of 200
//! samples against the rig's ground-truth frames; inversion error (Invert → re-sample, MPJPE in
//! normalised units); edit quality (ProjectEdit from 1–3 handles taken from held-out GT poses,
//! error of the other joints against GT, beside FABRIK from rest given the same handles).
//! Everything runs through the same facade the server uses, on rigs imported from their files.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use glam::Vec3;
use models::data::split::Split;
use models::data::{BuildOptions, load_or_build};
use models::eval::{self, EvalRow};
use models::pose_space::{Handle, JobOutput, JobRequest, PoseSpace, SamplerSpec};
use models::rig::import::import_rig;

/// Command-line options.
#[derive(Parser, Debug)]
#[command(about = "Evaluate a vips model on the held-out dev families")]
struct Args {
    /// Model folder (model.safetensors + model.json); the embedded default when absent.
    #[arg(long)]
    model: Option<PathBuf>,
    /// The rigs folder (with MANIFEST.tsv).
    #[arg(long, default_value = "../shared/data/rigs")]
    rigs: PathBuf,
    /// Dataset cache folder.
    #[arg(long, default_value = "cache")]
    cache: PathBuf,
    /// Markdown output.
    #[arg(long, default_value = "models/EVAL.md")]
    out: PathBuf,
    /// Sampler: ddpm or ddim.
    #[arg(long, default_value = "ddpm")]
    sampler: String,
    /// DDIM steps (also used for inversion and edits).
    #[arg(long, default_value_t = 25)]
    steps: usize,
    /// DDIM η, in [0, 1]: 0 is deterministic, 1 adds the ancestral (DDPM-like) noise. The
    /// model card's `ddim_eta` (what the service samples with) when absent.
    #[arg(long)]
    eta: Option<f32>,
    /// DDIM plan shift of the distribution rows, in [0.1, 10] (1 = even steps; below 1 =
    /// finer steps near the clean end). The model card's `ddim_plan_shift` when absent.
    /// Inversion and edits always use the even plan, as the service does.
    #[arg(long)]
    plan_shift: Option<f32>,
    /// Samples per rig.
    #[arg(long, default_value_t = 200)]
    count: usize,
    /// Edits per rig.
    #[arg(long, default_value_t = 12)]
    edits: usize,
    /// Guidance strength for edits.
    #[arg(long, default_value_t = 1.0)]
    strength: f32,
    /// Bone-length guidance strength of the model's samples (0 = the plain sampler).
    #[arg(long, default_value_t = models::pose_space::DEFAULT_BONE_GUIDANCE)]
    bone_guidance: f32,
    /// Seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Threads for the tensor kernels.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Which split to score: `dev` (held-out families, the real evaluation) or `train` (an
    /// in-distribution check that separates under-fitting from poor generalisation).
    #[arg(long, default_value = "dev")]
    split: String,
    /// Rename every joint "Bone.NNN" before the model sees the rig: how a model trained with
    /// name features (`vips-train --names`) does on an unnamed rig, such as an auto-rig.
    #[arg(long)]
    strip_names: bool,
    /// Score at most this many rigs of the split (every `n/limit`-th, so families spread).
    #[arg(long)]
    limit: Option<usize>,
    /// Decode the meshes of Draco-compressed files for the ground truth and the model alike,
    /// as the service does and as the shipped fine-tune trained on them (`vips-train
    /// --draco-meshes`). Off, those files are scored skeleton-only, as the dev runs trained on
    /// them. No dev-split file is Draco-compressed.
    #[arg(long)]
    draco_meshes: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    // SAFETY: set before any other thread starts.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string()) };
    let space = match &args.model {
        Some(dir) => PoseSpace::load_dir(dir)?,
        None => PoseSpace::load_default()?,
    };
    let sigma = space.meta().sigma_p;
    let build = BuildOptions {
        draco_meshes: args.draco_meshes,
        ..BuildOptions::default()
    };
    let ds = load_or_build(&args.rigs, &args.cache, &build, false)?;
    // The model's input must come from the import the ground truth came from.
    let import_opts = build.import_options();
    let sampler = match args.sampler.as_str() {
        "ddpm" => SamplerSpec::Ddpm,
        "ddim" => SamplerSpec::ddim_or_card(args.steps, args.eta, args.plan_shift, space.meta()),
        other => anyhow::bail!("--sampler: {other:?} is not ddpm or ddim"),
    };
    let split = match args.split.as_str() {
        "dev" => Split::Dev,
        "train" => Split::Train,
        other => anyhow::bail!("--split: {other:?} is not dev or train"),
    };
    let pool: Vec<_> = ds.split(split).collect();
    let stride = args
        .limit
        .map_or(1, |l| pool.len().div_ceil(l.max(1)).max(1));
    let mut rows = Vec::new();
    let mut edit_lines = Vec::new();
    let started = std::time::Instant::now();
    for (ri, rec) in pool.into_iter().step_by(stride).enumerate() {
        let bytes = std::fs::read(args.rigs.join(&rec.path))?;
        let mut rig = import_rig(&bytes, &rec.path, &import_opts).context(rec.path.clone())?;
        if args.strip_names {
            for (k, j) in rig.joints.iter_mut().enumerate() {
                j.name = format!("Bone.{k:03}");
            }
        }
        let rig = Arc::new(rig);
        let prepared = space.prepare(rig.clone())?;
        let model_rest: Vec<[f32; 3]> = prepared
            .rest_normalised()
            .iter()
            .map(|p| p.to_array())
            .collect();
        eval::same_rest(&model_rest, &rec.rest).context(rec.path.clone())?;
        let rest: Vec<[f32; 3]> = rec.rest.clone();
        let parents = rec.parents.clone();
        let gt: Vec<Vec<[f32; 3]>> = rec
            .offsets
            .iter()
            .map(|f| {
                f.iter()
                    .zip(&rest)
                    .map(|(o, r)| [r[0] + o[0], r[1] + o[1], r[2] + o[2]])
                    .collect()
            })
            .collect();
        let seed = args.seed.wrapping_add(ri as u64);
        let name = rec
            .path
            .rsplit('/')
            .next()
            .unwrap_or(&rec.path)
            .trim_end_matches(".glb")
            .to_string();
        // The model as shipped (with its bone-length guidance), then the plain sampler
        // beside it so the guidance's effect stays visible.
        let mut methods = vec![("vips", args.bone_guidance)];
        if args.bone_guidance > 0.0 {
            methods.push(("vips-plain", 0.0));
        }
        let mut scores = None;
        for (method, bone_guidance) in methods {
            let t0 = std::time::Instant::now();
            let JobOutput::Poses { poses } = space.run(
                &prepared,
                JobRequest::Sample {
                    count: args.count,
                    seed,
                    sampler,
                    bone_guidance,
                },
            )?
            else {
                anyhow::bail!("sample returned no poses");
            };
            let sample_s = t0.elapsed().as_secs_f64();
            let generated: Vec<Vec<[f32; 3]>> =
                poses.iter().map(|p| prepared.nodes_normalised(p)).collect();
            let s = eval::score(&generated, &gt, &rest, &parents, seed)?;
            rows.push(EvalRow {
                rig: name.clone(),
                family: rec.family.clone(),
                method: method.into(),
                scores: s,
                extra: vec![("sample_s".into(), sample_s)],
            });
            scores.get_or_insert(s);
        }
        let scores = scores.context("no method scored")?;

        // Inversion: invert up to 16 GT poses and re-sample them.
        let picks = eval::subsample(&gt, 16, seed);
        let inv_poses: Vec<Vec<Vec3>> = picks
            .iter()
            .map(|p| {
                let nodes: Vec<Vec3> = p
                    .iter()
                    .map(|q| prepared.normalizer().from_model(Vec3::from_array(*q)))
                    .collect();
                models::rig::kinematics::joint_positions_from_nodes(&rig, &nodes)
                    .map_err(|e| anyhow::anyhow!("{e}"))
            })
            .collect::<Result<_, _>>()?;
        let JobOutput::Latents {
            reconstruction_error,
            ..
        } = space.run(
            &prepared,
            JobRequest::Invert {
                poses: inv_poses.clone(),
                steps: args.steps,
            },
        )?
        else {
            anyhow::bail!("invert returned no latents");
        };
        let scale = prepared.normalizer().scale as f64;
        let inv_err = reconstruction_error.iter().map(|e| *e as f64).sum::<f64>()
            / reconstruction_error.len().max(1) as f64
            * scale;
        let mean_offset = gt
            .iter()
            .flat_map(|f| f.iter().zip(&rest))
            .map(|(p, r)| (Vec3::from_array(*p) - Vec3::from_array(*r)).length() as f64)
            .sum::<f64>()
            / (gt.len() * rest.len()).max(1) as f64;

        // Edits: 1–3 handles from held-out GT poses; ProjectEdit from the rest pose (its
        // default start, and FABRIK's).
        let (mut e_model, mut e_ik, mut e_rest, mut n_e) = (0f64, 0f64, 0f64, 0usize);
        let edit_poses = eval::subsample(&gt, args.edits, seed ^ 0xED17);
        for (k, pose) in edit_poses.iter().enumerate() {
            let handles_n = 1 + k % 3;
            let targets = eval::edit_targets(pose, &parents, handles_n, seed + k as u64)?;
            let handles: Vec<Handle> = targets
                .iter()
                .map(|(node, t)| Handle {
                    joint: rig.nodes[*node],
                    target: prepared.normalizer().from_model(Vec3::from_array(*t)),
                    weight: 1.0,
                })
                .collect();
            let edit = || -> anyhow::Result<Vec<[f32; 3]>> {
                let JobOutput::Edited { poses, .. } = space.run(
                    &prepared,
                    JobRequest::Edit {
                        handles: handles.clone(),
                        pins: vec![],
                        start: None,
                        strength: args.strength,
                        steps: args.steps,
                        count: 1,
                        seed: seed + k as u64,
                    },
                )?
                else {
                    anyhow::bail!("edit returned no poses");
                };
                Ok(prepared.nodes_normalised(&poses[0]))
            };
            let from_rest = edit()?;
            let constrained: Vec<usize> = targets.iter().map(|t| t.0).collect();
            let ik = eval::fabrik(&rest, &parents, &targets, 50)?;
            e_model += eval::edit_error(&from_rest, pose, &constrained)?;
            e_ik += eval::edit_error(&ik, pose, &constrained)?;
            e_rest += eval::edit_error(&rest, pose, &constrained)?;
            n_e += 1;
        }
        // With no edits run (`--edits 0`) the edit columns say so rather than show a zero.
        let edit_cell = |sum: f64| {
            if n_e == 0 {
                "—".to_string()
            } else {
                format!("{:.4}", sum / n_e as f64)
            }
        };
        edit_lines.push(format!(
            "| {name} | {} | {} | {} | {} | {:.4} | {:.4} |",
            rec.family,
            edit_cell(e_model),
            edit_cell(e_ik),
            edit_cell(e_rest),
            inv_err,
            mean_offset
        ));
        for (b, s) in eval::score_baselines(&rest, &parents, &gt, seed)? {
            rows.push(EvalRow {
                rig: name.clone(),
                family: rec.family.clone(),
                method: b.name().into(),
                scores: s,
                extra: vec![],
            });
        }
        eprintln!(
            "{name}: fsd {:.4} P {:.2} R {:.2} onn {:.2} bone {:.4} | inv {:.4} | edit {} vs ik {}",
            scores.fsd,
            scores.precision,
            scores.recall,
            scores.o_nn,
            scores.bone_err,
            inv_err,
            edit_cell(e_model),
            edit_cell(e_ik)
        );
    }
    let mut md = String::new();
    match split {
        Split::Dev => writeln!(md, "# vips evaluation on the held-out dev families\n")?,
        Split::Train => writeln!(
            md,
            "# vips in-distribution check on training rigs (not an evaluation)\n"
        )?,
    }
    writeln!(
        md,
        "Command: `vips-eval {}`\n",
        std::env::args().skip(1).collect::<Vec<_>>().join(" ")
    )?;
    let meta = space.meta();
    writeln!(
        md,
        "Model: {} {} ({} steps; σ_P {:.5}). Notes: {}\n",
        meta.name, meta.version, meta.train_steps, sigma, meta.notes
    )?;
    let sampler_text = match sampler {
        SamplerSpec::Ddpm => "DDPM (every one of the T steps)".to_string(),
        SamplerSpec::Ddim {
            steps,
            eta,
            plan_shift,
        } => format!("DDIM, {steps} steps, η {eta}, plan shift {plan_shift}"),
    };
    writeln!(md, "Sampler of the distribution rows: {sampler_text}.\n")?;
    writeln!(
        md,
        "Distribution metrics use {} samples per rig against every ground-truth frame of that rig \
         (normalised frame: bbox diagonal 1). FSD ratio = FSD ÷ min(gaussian, random-rotations) \
         on the same rig; its mean is geometric. Wall time: {:.0} s.\n",
        args.count,
        started.elapsed().as_secs_f64()
    )?;
    if args.bone_guidance > 0.0 {
        writeln!(
            md,
            "Model rows: `vips` samples with bone-length guidance of strength {} over the last \
             moves (the service default); `vips-plain` is the plain sampler from the same seeds.\n",
            args.bone_guidance
        )?;
    }
    md.push_str(&eval::markdown_table(&rows));
    writeln!(
        md,
        "\n## Edits and inversion\n\nEdit error: mean error of the unconstrained nodes against the \
         held-out GT pose (normalised units), {} edits per rig with 1–3 handles; ProjectEdit \
         (DDIM {} steps, strength {}) from its default start, the rest pose (inverted, then \
         guided decoding), FABRIK from rest with the same handles, and the \
         rest pose itself. Inversion: MPJPE of Invert → re-sample (DDIM {} steps) on 16 GT poses, beside \
         the mean GT offset from rest for scale.\n",
        args.edits, args.steps, args.strength, args.steps
    )?;
    writeln!(
        md,
        "| rig | family | ProjectEdit | FABRIK | rest | inversion MPJPE | mean GT offset |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|")?;
    for l in &edit_lines {
        writeln!(md, "{l}")?;
    }
    std::fs::write(&args.out, md)?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}
