//! vips-bench: speed of the pose denoiser and its samplers on this CPU.
//!
//! Runs a model of any size with random weights (a trained one with `--weights DIR`, or random
//! weights in a trained one's shape with `--like DIR`) on a random tree rig and reports, as
//! medians over `--repeats` runs: 10 poses DDPM-100 and DDIM-25 wall time, DDIM-25
//! throughput at several batch sizes, the analytic model FLOPs per pose-step, achieved
//! GFLOP/s, a measured candle f32 GEMM peak (2048³) and the GEMM rate on the model's own
//! shapes, and resident memory.
//!
//! The thread count is set before candle starts: candle's GEMM uses a rayon pool sized by
//! RAYON_NUM_THREADS and its element-wise ops a barrier pool sized by CANDLE_NUM_THREADS
//! (falling back to RAYON_NUM_THREADS, then to the physical core count).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use clap::Parser;
use glam::Vec3;
use models::data::builder::NormalisedRig;
use models::diffusion::{self, DEFAULT_BONE_GUIDANCE, GradientPath, Guidance, Sampler};
use models::features::node_features;
use models::net::{Denoiser, DenoiserConfig, PreparedRig, RigCondition, weights};
use models::rig::{Rig, procedural};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser, Debug)]
#[command(about = "Benchmark the vips pose denoiser")]
struct Args {
    /// Token width.
    #[arg(long, default_value_t = 128)]
    d: usize,
    /// Transformer layers.
    #[arg(long, default_value_t = 4)]
    layers: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 4)]
    heads: usize,
    /// FFN width.
    #[arg(long, default_value_t = 1024)]
    ffn: usize,
    /// Feature length per node.
    #[arg(long, default_value_t = 32)]
    features: usize,
    /// Joints of the benchmark rig.
    #[arg(long, default_value_t = 50)]
    joints: usize,
    /// Benchmark a trained model directory instead of random weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Random weights with the architecture in this model directory's card (its
    /// `model.json`) instead of the size flags: the cost of a trained model's shape with no
    /// need for its weights. The work per step does not depend on the weights' values.
    #[arg(long, conflicts_with = "weights")]
    like: Option<PathBuf>,
    /// With random weights, turn the rigid-fit input on (> 0, the σ_P it scales by) or off
    /// (0), whatever the architecture says: an A/B of that input's cost on one shape.
    #[arg(long, conflicts_with = "weights")]
    rigid_input_scale: Option<f32>,
    /// Compute threads (sets RAYON_NUM_THREADS and CANDLE_NUM_THREADS).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Repeats per measurement (the median is reported).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Batch sizes for the DDIM-25 throughput table.
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,128")]
    batches: Vec<usize>,
    /// Side of the square GEMM used as the peak reference (0 skips the GEMM measurements).
    /// GEMM rates use the fastest repeat: the least disturbed by other processes.
    #[arg(long, default_value_t = 2048)]
    gemm: usize,
    /// Skip the throughput table (quick latency check).
    #[arg(long)]
    latency_only: bool,
    /// Only time feature extraction (normalisation, mesh and skeleton features) on the
    /// 50-joint procedural centipede with its mesh densified to this many vertices.
    #[arg(long)]
    features_only: Option<usize>,
}

struct Stats {
    /// Median wall seconds.
    median: f64,
    min: f64,
    max: f64,
    /// Median CPU seconds (user + system, all threads) per run: on a shared machine this
    /// is the work done, while wall time also counts waiting for a core.
    cpu: f64,
}

/// CPU time of this process in seconds: the sum of every thread's run time from
/// /proc/self/task/*/schedstat (nanoseconds; /proc/self/stat only counts 10 ms ticks).
fn cpu_seconds() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    let mut ns = 0u64;
    for task in dir.flatten() {
        let stat = std::fs::read_to_string(task.path().join("schedstat")).unwrap_or_default();
        ns += stat
            .split_whitespace()
            .next()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
    }
    ns as f64 / 1e9
}

fn time<F: FnMut() -> Result<()>>(repeats: usize, mut f: F) -> Result<Stats> {
    f()?; // warm-up: allocator, thread pools, caches
    let mut v = Vec::with_capacity(repeats);
    let mut c = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let c0 = cpu_seconds();
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64());
        c.push(cpu_seconds() - c0);
    }
    v.sort_by(f64::total_cmp);
    c.sort_by(f64::total_cmp);
    Ok(Stats {
        median: v[v.len() / 2],
        min: v[0],
        max: v[v.len() - 1],
        cpu: c[c.len() / 2],
    })
}

fn rss_kib(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// σ_P of a random-weight model's bone guidance (near the trained models' 0.116; it only
/// scales the guidance's clip, not the work).
const RANDOM_SIGMA_P: f32 = 0.1;

/// A random tree: node i hangs under a random node among the previous four (long limbs with
/// branches, like real skeletons).
fn bench_rig(model: &Denoiser, joints: usize) -> Result<Arc<PreparedRig>> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let f = model.config().feature_dim;
    let parents: Vec<Option<usize>> = (0..joints)
        .map(|i| {
            if i == 0 {
                None
            } else {
                Some(rng.random_range(i.saturating_sub(4)..i))
            }
        })
        .collect();
    let rest: Vec<[f32; 3]> = (0..joints)
        .map(|_| std::array::from_fn(|_| rng.random_range(-0.5..0.5)))
        .collect();
    let feats: Vec<Vec<f32>> = (0..joints)
        .map(|_| (0..f).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect();
    let cond = RigCondition::new(&rest, &feats, &parents, model.device())?;
    Ok(Arc::new(model.prepare(&cond)?))
}

/// The architecture, σ_P and label of a random-weight benchmark model: a trained model's card
/// (`--like`) or the size flags, then `--rigid-input-scale` on top.
fn random_shape(args: &Args) -> Result<(DenoiserConfig, f32, String)> {
    let (mut cfg, sigma_p, mut label) = match &args.like {
        Some(dir) => {
            let card = weights::read_card(dir)?;
            (
                card.config,
                card.meta.sigma_p,
                format!("random weights shaped like {}", dir.display()),
            )
        }
        None => (
            DenoiserConfig {
                d_model: args.d,
                layers: args.layers,
                heads: args.heads,
                ffn: args.ffn,
                feature_dim: args.features,
                ..DenoiserConfig::default()
            },
            RANDOM_SIGMA_P,
            "random weights".to_string(),
        ),
    };
    if let Some(scale) = args.rigid_input_scale {
        if !(scale.is_finite() && scale >= 0.0) {
            bail!("--rigid-input-scale must be a finite number ≥ 0, got {scale}");
        }
        cfg.rigid_input_scale = scale;
        label.push_str(&format!(", rigid-fit input scale {scale}"));
    }
    Ok((cfg, sigma_p, label))
}

/// A GEMM's rate: wall GFLOP/s of the fastest repeat (the least disturbed by other
/// processes) and GFLOP per CPU-second (median), the load-robust per-core rate.
struct Rate {
    wall: f64,
    per_cpu: f64,
}

/// `part` as a whole percentage of `whole`, or a dash where there is no reference rate
/// (`--gemm 0` skips the GEMM measurement).
fn percent_of(part: f64, whole: f64) -> String {
    if whole.is_finite() && whole > 0.0 {
        format!("{:.0}%", 100.0 * part / whole)
    } else {
        "—".to_string()
    }
}

fn gemm_rate(m: usize, k: usize, n: usize, repeats: usize) -> Result<Rate> {
    let dev = Device::Cpu;
    let a = Tensor::ones((m, k), DType::F32, &dev)?.affine(0.5, 0.1)?;
    let b = Tensor::ones((k, n), DType::F32, &dev)?.affine(0.25, 0.2)?;
    // Enough products per timed run for ≥ ~50 ms of work at 250 GFLOP/s.
    let flop1 = 2.0 * (m * k * n) as f64;
    let reps = ((12.5e9 / flop1).ceil() as usize).max(1);
    let s = time(repeats, || {
        for _ in 0..reps {
            let c = a.matmul(&b)?;
            std::hint::black_box(c);
        }
        Ok(())
    })?;
    let flop = flop1 * reps as f64;
    Ok(Rate {
        wall: flop / s.min / 1e9,
        per_cpu: flop / s.cpu / 1e9,
    })
}

/// The 50-joint procedural centipede with every vertex copied (slightly jittered, same
/// influences) until the mesh has at least `vertices` vertices.
fn dense_centipede(vertices: usize) -> Rig {
    let mut rig = procedural::centipede(9, 1).rig;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    if let Some(mesh) = rig.mesh.as_mut() {
        let base = mesh.clone();
        let n0 = base.positions.len();
        while mesh.positions.len() < vertices {
            let shift = mesh.positions.len() as u32;
            for v in 0..n0 {
                let jitter =
                    Vec3::from_array(std::array::from_fn(|_| rng.random_range(-1e-3..1e-3)));
                mesh.positions.push(base.positions[v] + jitter);
                mesh.normals.push(base.normals[v]);
                for (j, w) in base.influences.of(v) {
                    mesh.influences.joints.push(j as u16);
                    mesh.influences.weights.push(w);
                }
                let end = mesh.influences.joints.len() as u32;
                mesh.influences.offsets.push(end);
            }
            mesh.triangles
                .extend(base.triangles.iter().map(|t| t.map(|i| i + shift)));
        }
    }
    rig
}

/// Times feature extraction for one rig: normalisation + mesh features + skeleton features
/// (what the facade computes once per rig before any denoising).
fn bench_features(vertices: usize, repeats: usize) -> Result<()> {
    let rig = dense_centipede(vertices);
    let v = rig.mesh.as_ref().map_or(0, |m| m.positions.len());
    let s = time(repeats, || {
        let norm = NormalisedRig::new(&rig);
        let rest: Vec<Vec3> = norm.rest.clone();
        let f = node_features(&rest, &rig.node_parents, norm.mesh.as_deref());
        std::hint::black_box(f);
        Ok(())
    })?;
    println!(
        "feature extraction, {} nodes, {v} vertices: median {:.2} ms (min {:.2}, max {:.2}; CPU {:.2} ms) over {repeats} runs",
        rig.nodes.len(),
        s.median * 1e3,
        s.min * 1e3,
        s.max * 1e3,
        s.cpu * 1e3
    );
    Ok(())
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.threads == 0 {
        bail!("--threads must be ≥ 1");
    }
    if let Some(v) = args.features_only {
        return bench_features(v, args.repeats);
    }
    // SAFETY: set before any other thread exists (candle's pools start lazily on first use).
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
        std::env::set_var("CANDLE_NUM_THREADS", args.threads.to_string());
    }
    let device = Device::Cpu;
    let (model, sigma_p, label) = match &args.weights {
        Some(dir) => {
            let m =
                weights::load_dir(dir, &device).with_context(|| format!("{}", dir.display()))?;
            let sigma_p = m.card.meta.sigma_p;
            (m.model, sigma_p, format!("trained model {}", dir.display()))
        }
        None => {
            let (cfg, sigma_p, label) = random_shape(&args)?;
            (weights::random_model(&cfg, 1, &device)?, sigma_p, label)
        }
    };
    let cfg = model.config().clone();
    let rig = bench_rig(&model, args.joints)?;
    let rss_model = rss_kib("VmRSS:");
    let fps = cfg.flops_per_pose_step(args.joints);
    println!("# vips-bench");
    println!(
        "model: {label}; d {} layers {} heads {} ffn {} features {}; {} parameters",
        cfg.d_model,
        cfg.layers,
        cfg.heads,
        cfg.ffn,
        cfg.feature_dim,
        cfg.parameter_count()
    );
    println!(
        "rig: {} joints; threads {}; repeats {}",
        args.joints, args.threads, args.repeats
    );
    println!(
        "model FLOPs per pose-step (matmuls, analytic): {:.3} MFLOP",
        fps as f64 / 1e6
    );

    let tokens = 32 * args.joints;
    // The reference rate for the % GEMM columns; NaN (printed as a dash) when skipped.
    let peak = if args.gemm == 0 {
        println!("GEMM reference skipped (--gemm 0): the % GEMM columns are left empty");
        Rate {
            wall: f64::NAN,
            per_cpu: f64::NAN,
        }
    } else {
        let peak = gemm_rate(args.gemm, args.gemm, args.gemm, args.repeats)?;
        let ffn_shape = gemm_rate(tokens, cfg.d_model, cfg.ffn, args.repeats.max(5))?;
        println!(
            "candle f32 GEMM {g}³: {:.1} GFLOP/s wall (best), {:.1} GFLOP per CPU-s; \
             FFN shape [{tokens}×{d}]·[{d}×{f}]: {:.1} GFLOP/s wall, {:.1} per CPU-s",
            peak.wall,
            peak.per_cpu,
            ffn_shape.wall,
            ffn_shape.per_cpu,
            g = args.gemm,
            d = cfg.d_model,
            f = cfg.ffn,
        );
        peak
    };

    let run = |rows: usize, sampler: Sampler| -> Result<Stats> {
        time(args.repeats, || {
            let out = diffusion::sample(&model, &rig, rows, sampler, 1)?;
            std::hint::black_box(out);
            Ok(())
        })
    };
    // The shipped sampling: the same plan with the default bone-length guidance.
    let bones = Guidance::bone_lengths(rig.rest(), rig.parents(), sigma_p, DEFAULT_BONE_GUIDANCE)?
        .context("the bench rig has no bones")?;
    // The same guidance with its gradient through the network, the default until session 12.
    let bones_net = Guidance {
        gradient: GradientPath::Network,
        ..bones.clone()
    };
    let run_guided = |rows: usize, sampler: Sampler, g: &Guidance| -> Result<Stats> {
        time(args.repeats, || {
            let out = diffusion::guided(&model, &rig, rows, sampler, g.clone(), 1, None)?;
            std::hint::black_box(out);
            Ok(())
        })
    };
    // One table row: wall and CPU-time rates against the GEMM's.
    let row = |first: String, poses: usize, steps: usize, s: &Stats| -> String {
        let flop = (fps * (poses * steps) as u64) as f64;
        let wall = flop / s.median / 1e9;
        let per_cpu = flop / s.cpu / 1e9;
        format!(
            "| {first} | {:.4} | {:.4}–{:.4} | {:.2} | {:.1} | {wall:.1} | {} | {} |",
            s.median,
            s.min,
            s.max,
            s.cpu,
            poses as f64 / s.median,
            percent_of(wall, peak.wall),
            percent_of(per_cpu, peak.per_cpu),
        )
    };
    let header =
        "| median s | min–max s | CPU s | poses/s | GFLOP/s | % GEMM (wall) | % GEMM (per CPU-s) |";
    let ddim25 = Sampler::Ddim {
        steps: 25,
        eta: 0.0,
        shift: 1.0,
    };
    println!();
    println!("| measurement {header}");
    println!("|---|---|---|---|---|---|---|---|");
    let ddpm = run(10, Sampler::Ddpm)?;
    println!("{}", row("10 poses DDPM-100".into(), 10, 100, &ddpm));
    let ddim = run(10, ddim25)?;
    println!("{}", row("10 poses DDIM-25".into(), 10, 25, &ddim));
    // FLOP columns count the plain forwards only; a network-path guided move's differentiable
    // forward and backward are extra work.
    for (sampler, name, steps) in [(Sampler::Ddpm, "DDPM-100", 100), (ddim25, "DDIM-25", 25)] {
        for (g, how) in [
            (&bones, "bone guidance (default)"),
            (&bones_net, "bone guidance through the network"),
        ] {
            let s = run_guided(10, sampler, g)?;
            println!("{}", row(format!("10 poses {name}, {how}"), 10, steps, &s));
        }
    }
    if !args.latency_only {
        println!();
        println!("| batch, DDIM-25 {header}");
        println!("|---|---|---|---|---|---|---|---|");
        for &b in &args.batches {
            if b == 0 || b > diffusion::MAX_ROWS {
                bail!("batch {b} is not in 1..={}", diffusion::MAX_ROWS);
            }
            let s = run(b, ddim25)?;
            println!("{}", row(b.to_string(), b, 25, &s));
        }
    }
    println!();
    println!(
        "memory: RSS after model + one prepared rig {} MiB (rig cache {} KiB); peak RSS {} MiB",
        rss_model.map_or("?".into(), |k| format!("{:.1}", k as f64 / 1024.0)),
        rig.tensor_bytes() / 1024,
        rss_kib("VmHWM:").map_or("?".into(), |k| format!("{:.1}", k as f64 / 1024.0)),
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/default")
    }

    #[test]
    fn like_takes_the_cards_shape_and_the_rigid_input_adds_its_parameters() {
        let dir = shipped_dir();
        let card = weights::read_card(&dir).unwrap();
        let like = Args::parse_from(["vips-bench", "--like", dir.to_str().unwrap()]);
        let (cfg, sigma_p, label) = random_shape(&like).unwrap();
        assert_eq!(cfg, card.config);
        assert_eq!(sigma_p, card.meta.sigma_p);
        assert!(label.contains("shaped like"), "{label}");

        let on = Args::parse_from([
            "vips-bench",
            "--like",
            dir.to_str().unwrap(),
            "--rigid-input-scale",
            "0.1",
        ]);
        let (cfg_on, _, label_on) = random_shape(&on).unwrap();
        assert_eq!(cfg_on.rigid_input_scale, 0.1);
        assert!(label_on.contains("rigid-fit input scale 0.1"), "{label_on}");
        // The input's projection is real work: more parameters and more FLOPs per step.
        assert!(cfg_on.parameter_count() > cfg.parameter_count());
        assert!(cfg_on.flops_per_pose_step(50) > cfg.flops_per_pose_step(50));
        // And a random model of that shape really is built with it.
        let model = weights::random_model(&cfg_on, 1, &Device::Cpu).unwrap();
        assert_eq!(model.config().rigid_input_scale, 0.1);
    }

    #[test]
    fn bad_like_and_scale_are_refused_by_name() {
        let missing = Args::parse_from(["vips-bench", "--like", "/nonexistent/vips-model"]);
        let err = format!("{:#}", random_shape(&missing).unwrap_err());
        assert!(err.contains("/nonexistent/vips-model/model.json"), "{err}");

        let nan = Args::parse_from(["vips-bench", "--rigid-input-scale", "NaN"]);
        let err = random_shape(&nan).unwrap_err().to_string();
        assert!(err.contains("--rigid-input-scale"), "{err}");

        assert!(Args::try_parse_from(["vips-bench", "--weights", "a", "--like", "b"]).is_err());
    }
}
