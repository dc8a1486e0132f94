//! What the diagnostics share: the dataset from its default cache, a trained model, and that
//! model's samples.

use candle_core::Device;
use models::data::{BuildOptions, Dataset, RigRecord, load_or_build};
use models::diffusion::{self, Sampler};
use models::net::PreparedRig;
use models::net::weights::{self, LoadedModel};
use std::sync::Arc;

/// The dataset of `../shared/data/rigs` through the cache in `cache/` (built on first use).
pub fn dataset() -> anyhow::Result<Dataset> {
    Ok(load_or_build(
        "../shared/data/rigs".as_ref(),
        "cache".as_ref(),
        &BuildOptions::default(),
        false,
    )?)
}

/// [`dataset`], and the model in `model_dir`, on the CPU.
// Not every example loads a model (graft_check reads the data alone).
#[allow(dead_code)]
pub fn dataset_and_model(model_dir: &std::path::Path) -> anyhow::Result<(Dataset, LoadedModel)> {
    Ok((dataset()?, weights::load_dir(model_dir, &Device::Cpu)?))
}

/// The DDIM η of the diagnostics' samples: the η of every dev table since session 10
/// (`vips-eval --eta 1`) and of the shipped card. Not the card's own η, which a dev run's
/// card leaves at `vips-train`'s default of 0. Before session 30 the diagnostics sampled at
/// η 0, which falls far more often on some rigs (the Crab: 3.35 times its ground truth's
/// variance, against 0.71 at η 1), so their variances did not match `vips-eval`'s spread.
#[allow(dead_code)]
pub const DIAGNOSTIC_ETA: f32 = 1.0;

/// `count` DDIM-25 samples at [`DIAGNOSTIC_ETA`] of the rig `r` from `loaded`, seeded by
/// `seed`, as node offsets from rest in the normalised frame (σ_P applied). Plain sampler,
/// no bone guidance: with `vips-eval`'s seed these are its `vips-plain` rows.
// Each example compiles its own copy of this module, and not every example samples.
#[allow(dead_code)]
pub fn ddim_offsets(
    loaded: &LoadedModel,
    r: &RigRecord,
    count: usize,
    seed: u64,
) -> anyhow::Result<Vec<Vec<[f32; 3]>>> {
    let prep = Arc::new(r.prepare(loaded)?);
    let n = r.rest.len();
    let sp = loaded.card.meta.sigma_p;
    let x = diffusion::sample(
        &loaded.model,
        &prep,
        count,
        Sampler::Ddim {
            steps: 25,
            eta: DIAGNOSTIC_ETA,
            shift: 1.0,
        },
        seed,
    )?;
    Ok(x.chunks(n * 3)
        .map(|c| {
            (0..n)
                .map(|j| std::array::from_fn(|k| c[j * 3 + k] * sp))
                .collect()
        })
        .collect())
}

/// The model's x̂0 (`rows × n × 3`, in units of σ_P) for states `x` of one rig at timestep
/// `t`: one batched forward with the model's own kernels, no self-conditioning input.
#[allow(dead_code)]
pub fn predict_x0(
    loaded: &LoadedModel,
    prep: &PreparedRig,
    x: &[f32],
    rows: usize,
    t: usize,
) -> anyhow::Result<Vec<f32>> {
    let n = prep.len();
    let xt = candle_core::Tensor::from_vec(x.to_vec(), (rows, n, 3), &Device::Cpu)?;
    let tt = candle_core::Tensor::from_vec(vec![t as f32; rows], rows, &Device::Cpu)?;
    let preps = vec![prep; rows];
    let y = loaded
        .model
        .forward_with(&preps, &xt, &tt, None, loaded.model.ops())?;
    Ok(y.flatten_all()?.to_vec1()?)
}

/// One dev rig set up for scoring samples as `vips-eval` scores them: its ground-truth poses,
/// the FSD of the better of the gaussian and random-rotations baselines (the ratio's
/// denominator) and `vips-eval`'s seed for it.
// Not every example scores.
#[allow(dead_code)]
pub struct ScoredRig<'a> {
    /// The rig.
    pub rig: &'a RigRecord,
    /// Every ground-truth frame as node positions (normalised frame).
    pub gt: Vec<Vec<[f32; 3]>>,
    /// FSD of the better baseline.
    pub denom: f64,
    /// The sampling and scoring seed `vips-eval` uses for this rig.
    pub seed: u64,
}

/// The dev rigs of `ds`, in `vips-eval`'s order and with its seeds.
#[allow(dead_code)]
pub fn scored_dev_rigs(ds: &Dataset) -> anyhow::Result<Vec<ScoredRig<'_>>> {
    use models::eval;
    ds.rigs
        .iter()
        .filter(|r| r.split == models::data::split::Split::Dev)
        .enumerate()
        .map(|(ri, rig)| {
            let gt: Vec<Vec<[f32; 3]>> = rig
                .offsets
                .iter()
                .map(|f| {
                    f.iter()
                        .zip(&rig.rest)
                        .map(|(o, q)| [q[0] + o[0], q[1] + o[1], q[2] + o[2]])
                        .collect()
                })
                .collect();
            let seed = 7 + ri as u64;
            let denom = eval::score_baselines(&rig.rest, &rig.parents, &gt, seed)?
                .iter()
                .filter(|(k, _)| {
                    matches!(
                        k,
                        eval::Baseline::Gaussian | eval::Baseline::RandomRotations
                    )
                })
                .map(|(_, s)| s.fsd)
                .fold(f64::INFINITY, f64::min);
            Ok(ScoredRig {
                rig,
                gt,
                denom,
                seed,
            })
        })
        .collect()
}

#[allow(dead_code)]
impl ScoredRig<'_> {
    /// The file name of the rig.
    pub fn name(&self) -> &str {
        self.rig.path.rsplit('/').next().unwrap_or(&self.rig.path)
    }

    /// Scores flat samples `x` (`[count · n · 3]`, in units of σ_P, as the samplers return
    /// them) against the ground truth.
    pub fn score(&self, x: &[f32], sigma_p: f32) -> anyhow::Result<models::eval::RigScores> {
        let (rest, n) = (&self.rig.rest, self.rig.rest.len());
        let poses: Vec<Vec<[f32; 3]>> = x
            .chunks(n * 3)
            .map(|x0| {
                (0..n)
                    .map(|j| std::array::from_fn(|k| rest[j][k] + x0[j * 3 + k] * sigma_p))
                    .collect()
            })
            .collect();
        Ok(models::eval::score(
            &poses,
            &self.gt,
            rest,
            &self.rig.parents,
            self.seed,
        )?)
    }
}

/// Per-configuration totals over the dev rigs: FSD ratios (for the geometric mean) and the
/// sums of precision, recall, bone error and spread.
#[allow(dead_code)]
#[derive(Clone, Default)]
pub struct Tally {
    ratios: Vec<f64>,
    sums: [f64; 4],
}

#[allow(dead_code)]
impl Tally {
    /// Adds one rig's scores; returns its FSD ratio.
    pub fn add(&mut self, s: &models::eval::RigScores, denom: f64) -> f64 {
        let ratio = s.fsd / denom;
        self.ratios.push(ratio);
        for (a, v) in self
            .sums
            .iter_mut()
            .zip([s.precision, s.recall, s.bone_err, s.spread])
        {
            *a += v;
        }
        ratio
    }

    /// `ratio R P P R R bone B% spread S` over the rigs added so far.
    pub fn summary(&self) -> anyhow::Result<String> {
        let m = self.ratios.len().max(1) as f64;
        Ok(format!(
            "ratio {:.3} P {:.3} R {:.3} bone {:.2}% spread {:.3}",
            models::eval::geometric_mean(&self.ratios)?,
            self.sums[0] / m,
            self.sums[1] / m,
            self.sums[2] / m * 100.0,
            self.sums[3] / m
        ))
    }
}

/// The command line of a diagnostic: its words after the program name, with the small
/// lookups every example needs (a switch, a flag's value, the first positional word).
// Each example compiles its own copy of this module, and not every example reads flags.
#[allow(dead_code)]
pub struct ExampleArgs(Vec<String>);

#[allow(dead_code)]
impl ExampleArgs {
    /// The process's own arguments.
    pub fn from_env() -> Self {
        Self(std::env::args().skip(1).collect())
    }

    /// Whether the switch `flag` is present.
    pub fn has(&self, flag: &str) -> bool {
        self.0.iter().any(|a| a == flag)
    }

    /// The word after `flag`, if the flag is present and has one.
    pub fn value(&self, flag: &str) -> Option<&str> {
        let i = self.0.iter().position(|a| a == flag)?;
        self.0.get(i + 1).map(String::as_str)
    }

    /// The word after `flag` parsed as a `T`, or `default` without the flag; an error names
    /// the flag when its value is missing or does not parse.
    pub fn parsed<T: std::str::FromStr>(&self, flag: &str, default: T) -> anyhow::Result<T> {
        if !self.has(flag) {
            return Ok(default);
        }
        self.value(flag)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| anyhow::anyhow!("{flag} needs a value"))
    }

    /// The first word, which every model diagnostic takes as its model directory; `usage`
    /// is the error without it.
    pub fn first(&self, usage: &str) -> anyhow::Result<&str> {
        self.0
            .first()
            .map(String::as_str)
            .ok_or_else(|| anyhow::anyhow!("{usage}"))
    }

    /// The first word that is neither a flag nor the value of one of `valued` flags.
    pub fn positional(&self, valued: &[&str]) -> Option<&str> {
        self.0
            .iter()
            .enumerate()
            .find(|(i, a)| {
                !a.starts_with("--") && (*i == 0 || !valued.contains(&self.0[i - 1].as_str()))
            })
            .map(|(_, a)| a.as_str())
    }
}
