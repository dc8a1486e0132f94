//! `vips-train`: trains the pose-space denoiser on a folder of rigs.
//!
//! ```text
//! vips-train --rigs ../shared/data/rigs --out runs/dev --steps 6000 --budget-min 45
//! vips-train --rigs ../shared/data/rigs --out runs/full --include-dev --steps 6000
//! ```
//!
//! Checkpoints go to `OUT/checkpoint` and a run resumes from there when restarted with the
//! same arguments. At the end the EMA weights are written to `OUT/model` (model.safetensors +
//! model.json), ready for `vips-eval`, `vips-sample` or the server.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use models::data::{BuildOptions, load_or_build};
use models::net::RootLinks;
use models::rig::procedural::Creature;
use models::train::{TrainConfig, Trainer};

/// Command-line options.
#[derive(Parser, Debug)]
#[command(about = "Train the vips pose-space denoiser")]
struct Args {
    /// The rigs folder (with MANIFEST.tsv).
    #[arg(long, default_value = "../shared/data/rigs")]
    rigs: PathBuf,
    /// Output folder: checkpoint/ and model/.
    #[arg(long)]
    out: PathBuf,
    /// Dataset cache folder.
    #[arg(long, default_value = "cache")]
    cache: PathBuf,
    /// Rebuild the dataset cache.
    #[arg(long)]
    rebuild: bool,
    /// Total optimiser steps.
    #[arg(long, default_value_t = 6000)]
    steps: u64,
    /// Warm-up steps.
    #[arg(long, default_value_t = 300)]
    warmup: u64,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// AdamW decoupled weight decay (per unit learning rate).
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Rows per batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Model width.
    #[arg(long, default_value_t = 128)]
    d: usize,
    /// Transformer layers.
    #[arg(long, default_value_t = 4)]
    layers: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 4)]
    heads: usize,
    /// Feed-forward width.
    #[arg(long, default_value_t = 256)]
    ffn: usize,
    /// Weight of the bone-length term (0 = plain x0 loss).
    #[arg(long, default_value_t = 5.0)]
    bone_weight: f32,
    /// Cap on the x0 loss weight 1/c_out² (EDM weighting; higher trains the low noise levels
    /// harder).
    #[arg(long, default_value_t = 25.0)]
    weight_cap: f32,
    /// Probability per row of zeroing the whole mesh part of the node features.
    #[arg(long, default_value_t = 0.1)]
    mesh_dropout: f32,
    /// Probability per row and feature dimension of zeroing it.
    #[arg(long, default_value_t = 0.05)]
    feature_dropout: f32,
    /// Probability per row of new random limb proportions (bones rescaled, rotations kept; the
    /// row loses its mesh features).
    #[arg(long, default_value_t = 0.0)]
    proportions: f32,
    /// Probability per row of dropping some end effectors, and (separately) of inserting a
    /// mid-joint into a single-child bone.
    #[arg(long, default_value_t = 0.25)]
    topology: f32,
    /// Probability per row of tilting the whole pose about a random horizontal axis through
    /// the root (floor contact kept).
    #[arg(long, default_value_t = 0.0)]
    tilt: f32,
    /// Standard deviation of the tilt angle, in radians.
    #[arg(long, default_value_t = 0.3)]
    tilt_sigma: f32,
    /// Probability per row of rolling the whole pose onto its side (63°–90° about the rest
    /// pose's long horizontal axis, either side; floor contact kept).
    #[arg(long, default_value_t = 0.0)]
    fall: f32,
    /// Probability that a fall goes the way the shared rigs' deaths nearly all go (a
    /// quadruped onto its left side, a biped backwards); unset: either way, even odds.
    #[arg(long)]
    fall_side: Option<f32>,
    /// Give each rig as many falls as its own clips suggest: its fall probability is
    /// `--fall` × (F + (1 − F) × its share of frames that turn the whole body by more than
    /// 0.5 rad / the mean share), at most 0.5. F (in [0, 1]) is the floor every rig keeps;
    /// unset: every rig falls with probability `--fall`.
    #[arg(long, value_name = "F")]
    fall_floor: Option<f32>,
    /// Probability per row of turning the whole pose about the vertical through its root
    /// (30°–120°, either way; the rest pose and features keep their facing).
    #[arg(long, default_value_t = 0.0)]
    turn: f32,
    /// Probability per row of grafting a copy of one limb (a subtree of 2 to a third of the
    /// nodes) onto its parent or an ancestor, posed as the limb is (the row loses its mesh
    /// features)
    #[arg(long, default_value_t = 0.0)]
    graft: f32,
    /// Probability per row of mirroring the frame of a left–right symmetric rig through its
    /// mid-plane x = 0, each node taking its partner's reflected pose (frames that turn the
    /// whole body are kept as they are, so falls keep their side)
    #[arg(long, default_value_t = 0.0)]
    mirror: f32,
    /// The largest random yaw about +Y, in degrees: each row turns by a uniform angle in
    /// [−D, D]. 180 turns every row to any heading; 0 keeps the assets' own facing (glTF
    /// assets face +Z).
    #[arg(long, default_value_t = 180.0)]
    yaw_degrees: f32,
    /// Seeds of every procedural creature kind added to the training split (0: none).
    #[arg(long, default_value_t = 0)]
    procedural: u64,
    /// Give the procedural creatures their whole repertoire (idle, run, jump, attack, death
    /// beside the cycle), so training sees whole-body moves on made topologies.
    #[arg(long)]
    repertoire: bool,
    /// Decode the meshes of Draco-compressed files, as the service does (off: they train
    /// skeleton-only, as every dev run and every shipped model before session 26 did).
    #[arg(long)]
    draco_meshes: bool,
    /// The procedural creature kinds `--procedural` makes, comma-separated (quadruped, biped,
    /// snake, centipede, bird, theropod, sauropod); by default the first five.
    #[arg(long, value_delimiter = ',', value_parser = parse_creature)]
    creatures: Option<Vec<Creature>>,
    /// How the trees of a multi-root rig relate in the attention: `separate` (far apart) or
    /// `siblings` (roots as siblings under one virtual root).
    #[arg(long, default_value = "separate", value_parser = ["separate", "siblings"])]
    root_links: String,
    /// Rest-distance relation buckets in the attention (0 = off; up to 16): every node pair
    /// also gets a class for how far apart its two rest positions are.
    #[arg(long, default_value_t = 0)]
    spatial_buckets: usize,
    /// Signed rest-height relation classes in the attention: every node pair also gets a
    /// class for how far its second node sits above or below its first.
    #[arg(long)]
    height_relations: bool,
    /// Lateral relation classes in the attention: every node pair also gets a class for
    /// whether its two rest positions lie on one side of the mid-plane, on opposite sides,
    /// or one on it, and whether they are mirror partners.
    #[arg(long)]
    lateral_relations: bool,
    /// Signed rest front-to-back relation classes in the attention: every node pair also
    /// gets a class for how far its second node sits in front of or behind its first (+Z).
    #[arg(long)]
    forward_relations: bool,
    /// Share of rows trained at the lowest noise levels (`--low-t-levels` of them) rather
    /// than at a uniform level.
    #[arg(long, default_value_t = 0.0)]
    low_t_share: f32,
    /// How many of the lowest levels `--low-t-share` draws from.
    #[arg(long, default_value_t = 4)]
    low_t_levels: u32,
    /// Shift of the training timestep draw towards high noise (SD3's form; 1 is uniform,
    /// 2 puts the median level two thirds of the way up).
    #[arg(long, default_value_t = 1.0)]
    t_shift: f32,
    /// The same shift for the rows whose pose turns the whole body by more than 0.5 rad
    /// (falls, real or augmented); the other rows keep `--t-shift`. 1 is off.
    #[arg(long, default_value_t = 1.0)]
    turned_t_shift: f32,
    /// Give every node's token its bone as the noisy pose has it (length error and direction),
    /// so the network can see and undo the last noise level's bone stretch.
    #[arg(long)]
    bone_input: bool,
    /// Give the network every node's joint-name features (body-part words, side).
    #[arg(long)]
    names: bool,
    /// With `--names`: probability per row of dropping the names, so unnamed rigs work too.
    #[arg(long, default_value_t = 0.3)]
    name_dropout: f32,
    /// Probability of zeroing each value of every layer's attention and FFN branch output
    /// before the residual add (inverted dropout; 0 turns it off).
    #[arg(long, default_value_t = 0.0)]
    branch_dropout: f32,
    /// Draw each row's clip with probability proportional to its length to the power A, then
    /// one of its frames: 0 draws clips uniformly, 1 weighs every frame equally (the weighting
    /// `vips-eval` gives a rig's ground truth), below 0 the short clips weigh more (|A| ≤ 3)
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "A",
        allow_negative_numbers = true
    )]
    clip_length_power: f32,
    /// Frames per second at which the training clips are sampled (the dataset cache is keyed
    /// by it; `vips-eval` scores against 10 fps whatever the model trained on)
    #[arg(long, default_value_t = 10.0)]
    fps: f32,
    /// Self-conditioning: the network also reads the x̂0 its previous move predicted (half
    /// the training steps run a first pass to make one).
    #[arg(long)]
    self_condition: bool,
    /// A whole-body rigid-motion head: one rotation and shift per pose, read from the pooled
    /// tokens, turns the per-node prediction (`net::rigid`).
    #[arg(long)]
    rigid_motion: bool,
    /// Give every node's token the noisy pose's best rigid fit to the rest pose: its move
    /// under the fitted turn, and its offset with the turn taken out (skeleton-independent
    /// evidence of a whole-body turn).
    #[arg(long)]
    rigid_input: bool,
    /// Train on the dev split too.
    #[arg(long)]
    include_dev: bool,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Stop (with a checkpoint) after this many minutes of this invocation.
    #[arg(long, default_value_t = 600.0)]
    budget_min: f64,
    /// Threads for the tensor kernels.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// The DDIM η written into the model card as the weights' default sampler setting, in
    /// [0, 1] (chosen by evaluating the dev run: `vips-eval --sampler ddim --eta E`). The
    /// default is 1, the η every dev table scores and the shipped card keeps, so that a dev
    /// run's card samples as its table was scored (before session 31 it was 0).
    #[arg(long, default_value_t = 1.0)]
    ddim_eta: f32,
    /// The DDIM plan shift written into the model card as the weights' default, in
    /// [0.1, 10]; 1 is even spacing (chosen by evaluating the dev run:
    /// `vips-eval --sampler ddim --plan-shift S`).
    #[arg(long, default_value_t = 1.0)]
    ddim_plan_shift: f32,
    /// Extra power-law weight averages to keep beside the EMA, by warm-up constant k
    /// (comma-separated, at most 8): each lags the weights by about step/(k+1) steps (the
    /// EMA is k 9, capped at its decay) and is written to `OUT/model-ema-kK` at the end.
    #[arg(long, value_delimiter = ',')]
    extra_ema: Vec<f64>,
}

/// One `--creatures` entry: a [`Creature::name`].
fn parse_creature(name: &str) -> Result<Creature, String> {
    Creature::from_name(name).ok_or_else(|| {
        let known: Vec<&str> = Creature::ALL.iter().map(|k| k.name()).collect();
        format!("unknown creature {name:?}; known: {}", known.join(", "))
    })
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    for (name, p) in [
        ("--mesh-dropout", args.mesh_dropout),
        ("--feature-dropout", args.feature_dropout),
        ("--proportions", args.proportions),
        ("--topology", args.topology),
        ("--tilt", args.tilt),
        ("--fall", args.fall),
        ("--turn", args.turn),
        ("--graft", args.graft),
        ("--mirror", args.mirror),
        ("--fall-side", args.fall_side.unwrap_or(0.5)),
        ("--fall-floor", args.fall_floor.unwrap_or(0.0)),
        ("--low-t-share", args.low_t_share),
        ("--name-dropout", args.name_dropout),
        ("--branch-dropout", args.branch_dropout),
    ] {
        anyhow::ensure!(
            (0.0..=1.0).contains(&p),
            "{name} {p} is not a probability in [0, 1]"
        );
    }
    anyhow::ensure!(
        args.branch_dropout <= models::net::dropout::MAX_BRANCH_DROPOUT,
        "--branch-dropout {} is above the largest accepted rate, {}",
        args.branch_dropout,
        models::net::dropout::MAX_BRANCH_DROPOUT
    );
    anyhow::ensure!(
        args.weight_cap.is_finite() && args.weight_cap >= 1.0,
        "--weight-cap {} must be a finite number ≥ 1",
        args.weight_cap
    );
    anyhow::ensure!(
        args.tilt_sigma.is_finite() && (0.0..=std::f32::consts::PI).contains(&args.tilt_sigma),
        "--tilt-sigma {} must be an angle in [0, π] radians",
        args.tilt_sigma
    );
    anyhow::ensure!(
        args.yaw_degrees.is_finite() && (0.0..=180.0).contains(&args.yaw_degrees),
        "--yaw-degrees {} must be an angle in [0, 180]",
        args.yaw_degrees
    );
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.ddim_eta),
        "--ddim-eta {} is not in [0, 1]",
        args.ddim_eta
    );
    models::diffusion::check_plan_shift(args.ddim_plan_shift)
        .map_err(|msg| anyhow::anyhow!("--ddim-plan-shift: {msg}"))?;
    anyhow::ensure!(
        (1..=100).contains(&args.low_t_levels),
        "--low-t-levels {} is not in 1..=100",
        args.low_t_levels
    );
    for (flag, shift) in [
        ("--t-shift", args.t_shift),
        ("--turned-t-shift", args.turned_t_shift),
    ] {
        anyhow::ensure!(
            shift.is_finite() && (0.1..=10.0).contains(&shift),
            "{flag} {shift} is not in [0.1, 10]"
        );
    }
    anyhow::ensure!(
        args.fps.is_finite() && (1.0..=60.0).contains(&args.fps),
        "--fps {} is not in [1, 60]",
        args.fps
    );
    anyhow::ensure!(
        args.procedural <= 1000,
        "--procedural {} is more seeds than the 1000 allowed",
        args.procedural
    );
    // candle's CPU kernels size their pool from RAYON_NUM_THREADS; set it before any kernel
    // runs so the run uses exactly the cores asked for.
    // SAFETY: set before any other thread starts.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string()) };
    let started = std::time::Instant::now();
    let ds = load_or_build(
        &args.rigs,
        &args.cache,
        &BuildOptions {
            fps: args.fps,
            procedural_seeds: args.procedural,
            procedural_repertoire: args.repertoire,
            draco_meshes: args.draco_meshes,
            procedural_kinds: args
                .creatures
                .clone()
                .unwrap_or_else(|| Creature::CLASSIC.to_vec()),
            ..BuildOptions::default()
        },
        args.rebuild,
    )
    .context("building the dataset")?;
    let r = &ds.report;
    eprintln!(
        "dataset: {} files, {} imported, {} failed, {} without clips, {} clips kept, {} static clips dropped, {} frames, sigma_p {:.5} ({:.1} s)",
        r.files,
        r.imported,
        r.failed.len(),
        r.without_clips,
        r.clips_kept,
        r.clips_static,
        r.frames,
        ds.sigma_p,
        started.elapsed().as_secs_f64()
    );
    for (f, e) in &r.failed {
        eprintln!("  failed: {f}: {e}");
    }
    let mut cfg = TrainConfig {
        batch: args.batch,
        seed: args.seed,
        include_dev: args.include_dev,
        mesh_dropout: args.mesh_dropout,
        feature_dropout: args.feature_dropout,
        name_features: args.names,
        name_dropout: args.name_dropout,
        branch_dropout: args.branch_dropout,
        clip_length_power: args.clip_length_power,
        extra_ema: args.extra_ema.clone(),
        ..TrainConfig::default()
    };
    cfg.model.feature_dim = models::features::model_feature_dim(args.names);
    cfg.model.d_model = args.d;
    cfg.model.layers = args.layers;
    cfg.model.heads = args.heads;
    cfg.model.ffn = args.ffn;
    cfg.model.self_condition = args.self_condition;
    if args.bone_input {
        cfg.model.bone_input_scale = ds.sigma_p;
    }
    if args.rigid_motion {
        cfg.model.rigid_motion_scale = ds.sigma_p;
    }
    if args.rigid_input {
        cfg.model.rigid_input_scale = ds.sigma_p;
    }
    cfg.model.spatial_buckets = args.spatial_buckets;
    cfg.model.height_relations = args.height_relations;
    cfg.model.lateral_relations = args.lateral_relations;
    cfg.model.forward_relations = args.forward_relations;
    cfg.model.root_links = if args.root_links == "siblings" {
        RootLinks::Siblings
    } else {
        RootLinks::Separate
    };
    cfg.optim.total = args.steps;
    cfg.optim.warmup = args.warmup;
    cfg.optim.lr = args.lr;
    if !(args.weight_decay.is_finite() && (0.0..1.0).contains(&args.weight_decay)) {
        anyhow::bail!("--weight-decay {} is not in [0, 1)", args.weight_decay);
    }
    cfg.optim.weight_decay = args.weight_decay;
    cfg.bone_weight = args.bone_weight;
    cfg.augment.proportions = args.proportions;
    cfg.augment.drop_leaves = args.topology;
    cfg.augment.insert_mid = args.topology;
    cfg.weight_cap = args.weight_cap;
    cfg.low_t_share = args.low_t_share;
    cfg.low_t_levels = args.low_t_levels;
    cfg.t_shift = args.t_shift;
    cfg.turned_t_shift = args.turned_t_shift;
    cfg.augment.tilt = args.tilt;
    cfg.augment.tilt_sigma = args.tilt_sigma;
    cfg.augment.fall = args.fall;
    cfg.augment.turn = args.turn;
    cfg.augment.graft = args.graft;
    cfg.augment.mirror = args.mirror;
    cfg.augment.fall_side = args.fall_side;
    cfg.augment.fall_floor = args.fall_floor;
    cfg.augment.yaw = args.yaw_degrees > 0.0;
    // 180 maps to π exactly, so the full turn keeps its old random draws.
    cfg.augment.yaw_range = if args.yaw_degrees >= 180.0 {
        std::f32::consts::PI
    } else {
        args.yaw_degrees.to_radians()
    };
    let mut trainer = Trainer::new(&ds, cfg, &args.out)?;
    trainer.run(args.budget_min * 60.0)?;
    let notes = format!(
        "trained {} steps in {:.0} s wall on {} ({} split); data: {} rigs, {} frames; command: vips-train {}",
        trainer.step(),
        trainer.wall_s,
        args.rigs.display(),
        if args.include_dev {
            "train+dev"
        } else {
            "train only"
        },
        ds.rigs.len(),
        ds.report.frames,
        std::env::args().skip(1).collect::<Vec<_>>().join(" ")
    );
    trainer.export(
        &args.out.join("model"),
        &notes,
        args.ddim_eta,
        args.ddim_plan_shift,
    )?;
    eprintln!("wrote {}", args.out.join("model").display());
    for dir in trainer.export_extra_averages(
        &args.out.join("model"),
        &notes,
        args.ddim_eta,
        args.ddim_plan_shift,
    )? {
        eprintln!("wrote {}", dir.display());
    }
    Ok(())
}
