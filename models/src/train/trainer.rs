//! The trainer behind `vips-train`: family-balanced batches of augmented (rig, frame) samples,
//! the diffusion loss on x0, AdamW with warm-up and cosine decay, EMA weights, gradient
//! clipping, checkpoints that resume exactly, progress lines and periodic dev evaluation.
//!
//! Reproducibility: the initial weights come from the seed ([`crate::net::init::seeded`]) and
//! the random state of step `s` is derived from `(seed, s)` alone, so one command trains the
//! same weights on the same machine, and a run resumed from a checkpoint draws the same
//! batches as one that never stopped.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::ema::Ema;
use super::optim::{AdamW, AdamWConfig};
use crate::data::augment::{AugmentOptions, Sample, augment, rig_fall};
use crate::data::builder::{ClipSpan, Dataset, RigRecord};
use crate::data::rigid::is_turned;
use crate::data::split::Split;
use crate::features::{FEATURE_DIM, model_feature_dim, model_features};
use crate::net::{BranchDropout, Denoiser, DenoiserConfig, ModelMeta, Ops, RigCondition, weights};

/// Errors of the trainer.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    /// The network refused its input.
    #[error("net: {0}")]
    Net(#[from] crate::net::NetError),
    /// A checkpoint could not be read or written.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// The dataset has nothing to train on.
    #[error("dataset: {0}")]
    Data(String),
    /// A field of the [`TrainConfig`] is out of range.
    #[error("config {field}: {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

/// Everything that defines a training run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The architecture.
    pub model: DenoiserConfig,
    /// The optimiser and its schedule (`optim.total` is the run's step count).
    pub optim: AdamWConfig,
    /// Rows per batch.
    pub batch: usize,
    /// Seed of every random draw.
    pub seed: u64,
    /// EMA decay.
    pub ema_decay: f64,
    /// Train on the dev split too (for the shipped model after the dev run).
    pub include_dev: bool,
    /// Probability per row of zeroing the whole mesh part of the features.
    pub mesh_dropout: f32,
    /// Probability per row and feature dimension of zeroing it.
    pub feature_dropout: f32,
    /// Steps between progress lines.
    pub log_every: u64,
    /// Steps between dev evaluations.
    pub eval_every: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Weight of the bone-length term beside the x0 loss (0 turns it off; checkpoints from
    /// before the term existed load as 0).
    #[serde(default)]
    pub bone_weight: f32,
    /// Cap on the per-row x0 loss weight `1/c_out²` (EDM's weighting, which makes the loss on
    /// the network's raw output equal at every noise level). A low cap spends little effort on
    /// the lowest noise levels, where the final poses' fine detail (bone lengths) is decided.
    /// Checkpoints from before the option load as 25, the value it replaced.
    #[serde(default = "default_weight_cap")]
    pub weight_cap: f32,
    /// Share of rows whose timestep is drawn from the `low_t_levels` lowest levels instead of
    /// all T. The sample's last step is the network's x̂0 at level 0, so how well the network
    /// removes that level's noise sets the raw pose's fine detail (bone lengths); a uniform
    /// draw gives those levels only a few % of the rows. Older checkpoints load as 0.
    #[serde(default)]
    pub low_t_share: f32,
    /// How many of the lowest levels [`TrainConfig::low_t_share`] draws from.
    #[serde(default = "default_low_t_levels")]
    pub low_t_levels: u32,
    /// Shift of the training timestep draw towards high noise ([`shifted_level`]; 1 draws
    /// uniformly). Whole-body moves (falls, turns) are decided at the high levels, where
    /// the held-out rigs' samples stay near rest. Older checkpoints load as 1.
    #[serde(default = "default_t_shift")]
    pub t_shift: f32,
    /// Shift of the timestep draw ([`shifted_level`]) for the rows whose pose, as augmented,
    /// turns the whole body by more than [`crate::data::rigid::TURN_THRESHOLD`]; the other rows keep
    /// [`TrainConfig::t_shift`]. 1 is off. Why: an unseen rig's turned frames keep their turn
    /// in the network's x̂0 to t 35–50 and lose it by t 65–80, while the training rigs keep
    /// it to t 80 (`examples/fall_mode_check`), so the turn is decided at levels that a
    /// uniform draw gives few turned rows. Older checkpoints load as 1.
    #[serde(default = "default_t_shift")]
    pub turned_t_shift: f32,
    /// Give the network each node's joint-name features ([`crate::features::names`]); the
    /// model's `feature_dim` must then be [`model_feature_dim`]`(true)`. Older checkpoints
    /// load as false.
    #[serde(default)]
    pub name_features: bool,
    /// Probability per row of dropping the names (the row trains as an unnamed rig would
    /// run: an auto-rig, or names in no known vocabulary). Older checkpoints load as 0.
    #[serde(default)]
    pub name_dropout: f32,
    /// Probability per value of dropping the attention and FFN branch outputs of every
    /// layer ([`crate::net::BranchDropout`]). Older checkpoints load as 0 (off).
    #[serde(default)]
    pub branch_dropout: f32,
    /// Warm-up constants `k` of extra weight averages kept beside the EMA: uncapped
    /// power-law averages ([`Ema::with_warmup`] with decay 1), each written by
    /// [`Trainer::export_extra_averages`] to its own model folder. They let one run compare
    /// averaging windows on the same trajectory. At most [`MAX_EXTRA_EMAS`]; older
    /// checkpoints load with none.
    #[serde(default)]
    pub extra_ema: Vec<f64>,
    /// How a row's clip is drawn within its rig ([`draw_frame`]): with probability
    /// proportional to the clip's length to this power. 0 draws a clip uniformly (a 5-frame
    /// hit gets as many rows as a 60-frame idle); 1 weighs every frame equally, as `vips-eval`
    /// weighs a rig's ground truth (on the median rig the two differ by a total variation of
    /// 0.21); below 0 the short clips weigh more still. At most
    /// [`MAX_CLIP_LENGTH_POWER`] either way. Older checkpoints load as 0.
    #[serde(default)]
    pub clip_length_power: f32,
    /// Topology and yaw augmentation.
    #[serde(skip, default)]
    pub augment: AugmentOptions,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: DenoiserConfig {
                d_model: 128,
                layers: 4,
                heads: 4,
                ffn: 256,
                feature_dim: FEATURE_DIM,
                ..DenoiserConfig::default()
            },
            optim: AdamWConfig::default(),
            batch: 32,
            seed: 1,
            ema_decay: 0.999,
            include_dev: false,
            mesh_dropout: 0.1,
            feature_dropout: 0.05,
            log_every: 50,
            eval_every: 1000,
            checkpoint_every: 500,
            bone_weight: 5.0,
            weight_cap: default_weight_cap(),
            low_t_share: 0.0,
            low_t_levels: default_low_t_levels(),
            t_shift: default_t_shift(),
            turned_t_shift: default_t_shift(),
            name_features: false,
            name_dropout: 0.0,
            branch_dropout: 0.0,
            extra_ema: Vec::new(),
            clip_length_power: 0.0,
            augment: AugmentOptions::default(),
        }
    }
}

/// The loss weight cap of the runs made before [`TrainConfig::weight_cap`] existed.
fn default_weight_cap() -> f32 {
    25.0
}

/// The default of [`TrainConfig::low_t_levels`].
fn default_low_t_levels() -> u32 {
    4
}

/// The default of [`TrainConfig::t_shift`]: a uniform draw.
fn default_t_shift() -> f32 {
    1.0
}

/// The noise level, of `levels`, that a uniform `u` in [0, 1) maps to under a timestep
/// shift (the SD3 form `s·u / (1 + (s − 1)·u)`): `shift` 1 keeps the uniform draw, and a
/// shift above 1 moves mass to the high levels (at 2 the median level is two thirds of the
/// way up; below 1, to the low ones).
pub fn shifted_level(u: f32, shift: f32, levels: u32) -> u32 {
    let u = u.clamp(0.0, 1.0);
    let v = shift * u / (1.0 + (shift - 1.0) * u);
    // The cast saturates, and the clamp keeps u = 1 (or rounding up) on the top level.
    ((v * levels as f32) as u32).min(levels.saturating_sub(1))
}

/// Whether a training row's pose (`rest` plus `x0`·`sigma_p`, in the rig's normalised frame)
/// turns the whole body by more than [`crate::data::rigid::TURN_THRESHOLD`].
fn row_turned(rest: &[[f32; 3]], x0: &[Vec3], sigma_p: f32) -> bool {
    let rest: Vec<Vec3> = rest.iter().map(|p| Vec3::from_array(*p)).collect();
    is_turned(&rest, x0.iter().map(|o| *o * sigma_p))
}

/// The training noise level of one row, of `levels`: a `low_t_share` of rows from the lowest
/// `low_t_levels`, the rest under `turned_t_shift` when the row is `turned`, else under
/// `t_shift` (a uniform draw at 1).
fn draw_level(cfg: &TrainConfig, turned: bool, levels: u32, rng: &mut ChaCha8Rng) -> u32 {
    let low = cfg.low_t_levels.clamp(1, levels);
    let shift = if turned {
        cfg.turned_t_shift
    } else {
        cfg.t_shift
    };
    // Guarded so that runs without the options draw the numbers they always drew.
    if cfg.low_t_share > 0.0 && rng.random::<f32>() < cfg.low_t_share {
        rng.random_range(0..low)
    } else if shift != 1.0 {
        shifted_level(rng.random::<f32>(), shift, levels)
    } else {
        rng.random_range(0..levels)
    }
}

/// Largest magnitude of [`TrainConfig::clip_length_power`].
pub const MAX_CLIP_LENGTH_POWER: f32 = 3.0;

/// A frame of a rig with `clips` (not empty, each clip at least one frame long, as the dataset
/// builder keeps them): a clip with probability proportional to its length to the `power`,
/// then one of its frames uniformly. Power 0 is a clip uniformly (the draw of every run before
/// the option, with the same random numbers); 1 is every frame equally likely, drawn as one
/// integer over all the frames.
fn draw_frame(clips: &[ClipSpan], power: f32, rng: &mut ChaCha8Rng) -> usize {
    if power == 1.0 {
        let total: usize = clips.iter().map(|c| c.len).sum();
        let mut k = rng.random_range(0..total.max(1));
        for c in clips {
            if k < c.len {
                return c.start + k;
            }
            k -= c.len;
        }
    } else if power != 0.0 {
        let weights: Vec<f64> = clips
            .iter()
            .map(|c| (c.len.max(1) as f64).powf(f64::from(power)))
            .collect();
        let mut u = rng.random::<f64>() * weights.iter().sum::<f64>();
        // Rounding can leave u at the very end: the last clip takes it.
        let mut chosen = clips.len() - 1;
        for (i, w) in weights.iter().enumerate() {
            if u < *w {
                chosen = i;
                break;
            }
            u -= w;
        }
        let clip = &clips[chosen];
        return clip.start + rng.random_range(0..clip.len);
    }
    let clip = &clips[rng.random_range(0..clips.len())];
    clip.start + rng.random_range(0..clip.len)
}

/// Mean and standard deviation of every feature dimension over the training rigs' nodes (the
/// standard deviation floored so constant dimensions do not blow up), with or without the
/// name part.
pub fn feature_stats<'a>(
    rigs: impl Iterator<Item = &'a RigRecord>,
    with_names: bool,
) -> (Vec<f32>, Vec<f32>) {
    let dim = model_feature_dim(with_names);
    let mut sum = vec![0f64; dim];
    let mut sq = vec![0f64; dim];
    let mut n = 0f64;
    for r in rigs {
        let rest: Vec<Vec3> = r.rest.iter().map(|p| Vec3::from_array(*p)).collect();
        let names = r.name_features();
        let feats = model_features(
            &rest,
            &r.parents,
            r.mesh.as_deref(),
            names.as_deref(),
            with_names,
        );
        for f in feats {
            for (k, v) in f.iter().enumerate() {
                sum[k] += *v as f64;
                sq[k] += (*v as f64).powi(2);
            }
            n += 1.0;
        }
    }
    let n = n.max(1.0);
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| ((s / n - (*m as f64).powi(2)).max(0.0).sqrt() as f32).max(1e-2))
        .collect();
    (mean, std)
}

/// One prepared batch: per-row conditions, clean targets and the row sizes.
struct Batch {
    conds: Vec<RigCondition>,
    x0: Tensor,
    mask: Tensor,
    t: Tensor,
    noise: Tensor,
    bones: Bones,
}

/// Every usable bone of a batch, indexing the flattened `(row · jmax + node)` positions; the
/// constants of the bone-length term.
struct Bones {
    /// Rest positions of every padded slot (zeros in padding), `(b·jmax, 3)`.
    rest: Tensor,
    /// Flattened index of each bone's child node.
    child: Tensor,
    /// Flattened index of each bone's parent node.
    parent: Tensor,
    /// Ground-truth bone length.
    target: Tensor,
    /// Per bone: `ᾱ_t of its row / max(rest length, BONE_FLOOR)² / bone count`, so the term is
    /// a mean squared *relative* error that fades out at high noise, where x̂0 is a posterior
    /// mean whose bones are legitimately short.
    scale: Tensor,
}

/// Rest bones shorter than this (normalised units) are left out of the bone-length term, and
/// the relative error of longer ones divides by at least this: tiny bones would otherwise
/// dominate with unstable ratios.
const BONE_FLOOR: f32 = 0.01;

/// Share of the steps of a self-conditioning model ([`DenoiserConfig::self_condition`]) that
/// train the refinement pass; the rest train the first pass, which sampling runs on its
/// first move. One half, as in Chen et al. 2023.
const SELF_CONDITION_RATE: f32 = 0.5;

impl Bones {
    /// The bone-length constants of a batch: `rows` are (condition, x0 in σ_P units),
    /// `alpha_bars` the ᾱ_t of each row, `jmax` the padded node count.
    fn new(
        rows: &[(RigCondition, Vec<Vec3>)],
        alpha_bars: &[f32],
        jmax: usize,
        sigma_p: f32,
        device: &Device,
    ) -> Result<Bones, TrainError> {
        let mut rest = vec![0f32; rows.len() * jmax * 3];
        let (mut child, mut parent, mut target, mut scale) = (vec![], vec![], vec![], vec![]);
        for (i, ((cond, x0), &a)) in rows.iter().zip(alpha_bars).enumerate() {
            let pos = |j: usize| Vec3::from_array(cond.rest()[j]) + x0[j] * sigma_p;
            for (j, r) in cond.rest().iter().enumerate() {
                rest[(i * jmax + j) * 3..(i * jmax + j) * 3 + 3].copy_from_slice(r);
                let Some(p) = cond.parents()[j] else { continue };
                let rest_len = (Vec3::from_array(*r) - Vec3::from_array(cond.rest()[p])).length();
                if rest_len < BONE_FLOOR {
                    continue;
                }
                child.push((i * jmax + j) as u32);
                parent.push((i * jmax + p) as u32);
                target.push((pos(j) - pos(p)).length());
                scale.push(a / rest_len.powi(2));
            }
        }
        let n = child.len().max(1) as f32;
        for s in &mut scale {
            *s /= n;
        }
        let k = child.len();
        Ok(Bones {
            rest: Tensor::from_vec(rest, (rows.len() * jmax, 3), device)?,
            child: Tensor::from_vec(child, k, device)?,
            parent: Tensor::from_vec(parent, k, device)?,
            target: Tensor::from_vec(target, k, device)?,
            scale: Tensor::from_vec(scale, k, device)?,
        })
    }

    /// The bone-length term: `Σ scale · (|b̂| − |b|)²` over the bones, with b̂ taken from the
    /// predicted x̂0 `(b, jmax, 3)` (differentiable: gathers, a sum of squares and a sqrt).
    fn loss(&self, pred: &Tensor, sigma_p: f32) -> Result<Tensor, TrainError> {
        if self.child.dim(0)? == 0 {
            return Ok(Tensor::zeros((), DType::F32, pred.device())?);
        }
        let (b, jmax, _) = pred.dims3()?;
        let pos = (pred.reshape((b * jmax, 3))? * f64::from(sigma_p))?.add(&self.rest)?;
        let vec = (pos.index_select(&self.child, 0)? - pos.index_select(&self.parent, 0)?)?;
        // The epsilon keeps the sqrt's gradient finite at zero length.
        let len = (vec.sqr()?.sum(1)? + 1e-10)?.sqrt()?;
        let err = (len - &self.target)?.sqr()?;
        Ok((err * &self.scale)?.sum_all()?)
    }
}

/// Persistent trainer state beside the checkpoint tensors.
#[derive(Serialize, Deserialize)]
struct CheckpointState {
    step: u64,
    config: TrainConfig,
    meta: ModelMeta,
    /// Wall seconds spent training so far, over every resume.
    wall_s: f64,
}

/// The trainer.
pub struct Trainer {
    /// The run's configuration.
    pub cfg: TrainConfig,
    /// σ_P, feature statistics and provenance written with the weights.
    pub meta: ModelMeta,
    device: Device,
    varmap: VarMap,
    model: Denoiser,
    opt: AdamW,
    ema: Ema,
    /// The [`TrainConfig::extra_ema`] averages, in its order.
    extra_emas: Vec<Ema>,
    /// Training rigs grouped by family (indices into `rigs`).
    families: Vec<Vec<usize>>,
    rigs: Vec<RigRecord>,
    /// Each training rig's fall probability (`cfg.augment.fall` for all of them unless
    /// `cfg.augment.fall_floor` is set; see [`rig_fall_probabilities`]).
    rig_falls: Vec<f32>,
    /// Each training rig's mirror map ([`crate::data::mirror::mirror_map`]), `None` for an
    /// asymmetric rig; all `None` unless `cfg.augment.mirror` is set.
    rig_mirrors: Vec<Option<Vec<usize>>>,
    dev: Vec<RigRecord>,
    dir: PathBuf,
    /// Wall seconds spent training so far.
    pub wall_s: f64,
}

impl Trainer {
    /// A trainer over `ds` writing to `dir`; resumes from `dir/checkpoint` when it exists.
    ///
    /// A fine-tune on other data (a different σ_P: more rigs, Draco meshes decoded) resumes
    /// at the σ_P its weights were trained at: see [`keep_trained_scale`].
    pub fn new(ds: &Dataset, mut cfg: TrainConfig, dir: &Path) -> Result<Trainer, TrainError> {
        // Refused before any data is copied or a model built.
        check_extra_ema(&cfg.extra_ema)?;
        if !cfg.clip_length_power.is_finite() || cfg.clip_length_power.abs() > MAX_CLIP_LENGTH_POWER
        {
            return Err(TrainError::Config {
                field: "clip_length_power",
                reason: format!(
                    "{} is not a number in [-{MAX_CLIP_LENGTH_POWER}, {MAX_CLIP_LENGTH_POWER}]",
                    cfg.clip_length_power
                ),
            });
        }
        let device = Device::Cpu;
        let saved = read_checkpoint_state(&dir.join("checkpoint"))?;
        if let Some(state) = &saved {
            keep_trained_scale(&mut cfg.model, &state.config.model);
        }
        let rigs: Vec<RigRecord> = ds
            .rigs
            .iter()
            .filter(|r| cfg.include_dev || r.split == Split::Train)
            .cloned()
            .collect();
        let dev: Vec<RigRecord> = ds.split(Split::Dev).cloned().collect();
        if rigs.is_empty() {
            return Err(TrainError::Data("no training rigs".into()));
        }
        let mut by_family: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for (i, r) in rigs.iter().enumerate() {
            by_family.entry(r.family.as_str()).or_default().push(i);
        }
        let families: Vec<Vec<usize>> = by_family.into_values().collect();
        let rig_falls = rig_fall_probabilities(&rigs, &families, &cfg.augment);
        let rig_mirrors = if cfg.augment.mirror > 0.0 {
            rig_mirror_maps(&rigs)
        } else {
            vec![None; rigs.len()]
        };
        let want = model_feature_dim(cfg.name_features);
        if cfg.model.feature_dim != want {
            return Err(TrainError::Data(format!(
                "model.feature_dim is {}, the features have {want} values (name_features {})",
                cfg.model.feature_dim, cfg.name_features
            )));
        }
        let (feature_mean, feature_std) = feature_stats(rigs.iter(), cfg.name_features);
        let mut meta = ModelMeta::untrained(want);
        meta.name_features = cfg.name_features;
        meta.sigma_p = ds.sigma_p;
        meta.feature_mean = feature_mean;
        meta.feature_std = feature_std;
        meta.name = "vips-posespace".into();
        meta.version = env!("CARGO_PKG_VERSION").into();
        let varmap = VarMap::new();
        // Seeded: candle's own VarMap initialisation draws from an unseeded generator, so two
        // runs of one command would start from different weights.
        let vb = crate::net::init::seeded(&varmap, cfg.seed, &device);
        let mut model = Denoiser::new(vb, &cfg.model)?;
        // Training needs the differentiable ops (candle's fused softmax/layer norm have no
        // backward pass).
        model.set_ops(Ops::Differentiable);
        let vars = named_vars(&varmap);
        let opt = AdamW::new(vars.clone(), cfg.optim.clone())?;
        let ema = Ema::new(&vars, cfg.ema_decay)?;
        let extra_emas = cfg
            .extra_ema
            .iter()
            .map(|&k| Ema::with_warmup(&vars, 1.0, k))
            .collect::<candle_core::Result<_>>()?;
        let mut t = Trainer {
            cfg,
            meta,
            device,
            varmap,
            model,
            opt,
            ema,
            extra_emas,
            families,
            rigs,
            rig_falls,
            rig_mirrors,
            dev,
            dir: dir.to_path_buf(),
            wall_s: 0.0,
        };
        if let Some(state) = saved {
            t.resume(state)?;
        }
        Ok(t)
    }

    /// Steps taken so far.
    pub fn step(&self) -> u64 {
        self.opt.step
    }

    /// Turns a stored rig and one of its frames into network inputs: augmented with
    /// `augment_with` (the options and the rig's mirror map), and with the feature dropouts,
    /// when it is given (training rows); as stored otherwise (the dev loss).
    fn row(
        &self,
        rig: &RigRecord,
        frame: usize,
        rng: &mut ChaCha8Rng,
        augment_with: Option<(&AugmentOptions, Option<&[usize]>)>,
    ) -> Result<(RigCondition, Vec<Vec3>), TrainError> {
        let train = augment_with.is_some();
        let mut s = Sample {
            rest: rig.rest.iter().map(|p| Vec3::from_array(*p)).collect(),
            parents: rig.parents.clone(),
            mesh: rig.mesh.clone(),
            names: if self.cfg.name_features {
                rig.name_features()
            } else {
                None
            },
            offsets: rig.offsets[frame]
                .iter()
                .map(|p| Vec3::from_array(*p))
                .collect(),
        };
        if let Some((opts, mirror)) = augment_with {
            augment(&mut s, opts, mirror, rng);
            if rng.random::<f32>() < self.cfg.mesh_dropout {
                s.mesh = None;
            }
            // Guarded so that runs without names draw the numbers they always drew.
            if self.cfg.name_features && rng.random::<f32>() < self.cfg.name_dropout {
                s.names = None;
            }
        }
        let raw = model_features(
            &s.rest,
            &s.parents,
            s.mesh.as_deref(),
            s.names.as_deref(),
            self.cfg.name_features,
        );
        let mut feats = Vec::with_capacity(raw.len());
        for f in &raw {
            let mut f = self.meta.normalise_features(f)?;
            if train {
                for v in f.iter_mut() {
                    if rng.random::<f32>() < self.cfg.feature_dropout {
                        *v = 0.0;
                    }
                }
            }
            feats.push(f);
        }
        let rest: Vec<[f32; 3]> = s.rest.iter().map(|p| p.to_array()).collect();
        let cond = RigCondition::new(&rest, &feats, &s.parents, &self.device)?;
        let x0 = s.offsets.iter().map(|o| *o / self.meta.sigma_p).collect();
        Ok((cond, x0))
    }

    /// Draws a family-balanced batch: family uniform, then rig, clip and frame uniform.
    fn draw(&self, rng: &mut ChaCha8Rng) -> Result<Batch, TrainError> {
        let mut rows = Vec::with_capacity(self.cfg.batch);
        for _ in 0..self.cfg.batch {
            let fam = &self.families[rng.random_range(0..self.families.len())];
            let index = fam[rng.random_range(0..fam.len())];
            let rig = &self.rigs[index];
            let frame = draw_frame(&rig.clips, self.cfg.clip_length_power, rng);
            let opts = AugmentOptions {
                fall: self.rig_falls[index],
                ..self.cfg.augment.clone()
            };
            let mirror = self.rig_mirrors[index].as_deref();
            rows.push(self.row(rig, frame, rng, Some((&opts, mirror)))?);
        }
        let levels = self.cfg.model.timesteps as u32;
        let t: Vec<u32> = rows
            .iter()
            .map(|(cond, x0)| {
                // Guarded so that runs without the option do the work they always did.
                let turned = self.cfg.turned_t_shift != 1.0
                    && row_turned(cond.rest(), x0, self.meta.sigma_p);
                draw_level(&self.cfg, turned, levels, rng)
            })
            .collect();
        self.assemble(rows, t, rng)
    }

    /// Pads rows into batch tensors and draws their noise.
    fn assemble(
        &self,
        rows: Vec<(RigCondition, Vec<Vec3>)>,
        t: Vec<u32>,
        rng: &mut ChaCha8Rng,
    ) -> Result<Batch, TrainError> {
        let b = rows.len();
        let jmax = rows.iter().map(|r| r.1.len()).max().unwrap_or(1);
        let mut x0 = vec![0f32; b * jmax * 3];
        let mut mask = vec![0f32; b * jmax * 3];
        let mut noise = vec![0f32; b * jmax * 3];
        for (i, (_, pose)) in rows.iter().enumerate() {
            for (j, o) in pose.iter().enumerate() {
                let k = (i * jmax + j) * 3;
                x0[k..k + 3].copy_from_slice(&o.to_array());
                mask[k..k + 3].fill(1.0);
                for n in &mut noise[k..k + 3] {
                    *n = StandardNormal.sample(rng);
                }
            }
        }
        let alpha_bars = t
            .iter()
            .map(|&t| {
                self.model
                    .schedule()
                    .alpha_bar(Some(t as usize))
                    .map(|a| a as f32)
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| TrainError::Data(e.to_string()))?;
        let bones = Bones::new(&rows, &alpha_bars, jmax, self.meta.sigma_p, &self.device)?;
        let shape = (b, jmax, 3);
        Ok(Batch {
            conds: rows.into_iter().map(|r| r.0).collect(),
            x0: Tensor::from_vec(x0, shape, &self.device)?,
            mask: Tensor::from_vec(mask, shape, &self.device)?,
            noise: Tensor::from_vec(noise, shape, &self.device)?,
            t: Tensor::from_vec(t, b, &self.device)?,
            bones,
        })
    }

    /// The weighted x0 loss of a batch (EDM weighting 1/c_out², capped at
    /// [`TrainConfig::weight_cap`]).
    ///
    /// With `self_cond`, the network first predicts x̂0 without an estimate, and the loss is
    /// taken on a second forward that reads that prediction, detached (Chen et al. 2023):
    /// the gradient trains the refinement, and the first pass learns from the other half of
    /// the batches, where `self_cond` is false.
    fn loss(
        &self,
        batch: &Batch,
        drop: Option<&BranchDropout>,
        self_cond: bool,
    ) -> Result<Tensor, TrainError> {
        let prepared = batch
            .conds
            .iter()
            .map(|c| self.model.prepare(c))
            .collect::<Result<Vec<_>, _>>()?;
        let refs: Vec<_> = prepared.iter().collect();
        let ts: Vec<u32> = batch.t.to_vec1()?;
        let schedule = self.model.schedule();
        let mut sa = Vec::with_capacity(ts.len());
        let mut sb = Vec::with_capacity(ts.len());
        let mut w = Vec::with_capacity(ts.len());
        for &t in &ts {
            let a = schedule
                .alpha_bar(Some(t as usize))
                .map_err(|e| TrainError::Data(e.to_string()))?;
            sa.push(a.sqrt() as f32);
            sb.push((1.0 - a).sqrt() as f32);
            let (_, _, c_out) = self.model.precondition(t as f32)?;
            w.push((1.0 / (c_out * c_out).max(1e-6)).min(self.cfg.weight_cap));
        }
        let col = |v: Vec<f32>| Tensor::from_vec(v, (ts.len(), 1, 1), &self.device);
        let x_t = (batch.x0.broadcast_mul(&col(sa)?)? + batch.noise.broadcast_mul(&col(sb)?)?)?;
        let prev = if self_cond {
            let first = self
                .model
                .forward_train(&refs, &x_t, &batch.t, None, None)?;
            Some(first.detach())
        } else {
            None
        };
        let pred = self
            .model
            .forward_train(&refs, &x_t, &batch.t, prev.as_ref(), drop)?;
        let err = ((&pred - &batch.x0)?.sqr()? * &batch.mask)?;
        let per_row = err.sum((1, 2))?;
        let weighted = (per_row * Tensor::from_vec(w, ts.len(), &self.device)?)?;
        let count = batch.mask.sum_all()?;
        let x0_loss = weighted.sum_all()?.broadcast_div(&count)?;
        if self.cfg.bone_weight == 0.0 {
            return Ok(x0_loss);
        }
        let bone = batch.bones.loss(&pred, self.meta.sigma_p)?;
        Ok((x0_loss + (bone * f64::from(self.cfg.bone_weight))?)?)
    }

    /// One optimiser step; returns the loss, gradient norm and learning rate.
    pub fn train_step(&mut self) -> Result<(f32, f64, f64), TrainError> {
        let step = self.opt.step;
        let mut rng = step_rng(self.cfg.seed, step);
        let batch = self.draw(&mut rng)?;
        // Drawn after the batch, and only when on, so runs without it keep their streams.
        let drop = if self.cfg.branch_dropout > 0.0 {
            let (b, jmax, _) = batch.x0.dims3()?;
            let m = &self.cfg.model;
            Some(BranchDropout::draw(
                self.cfg.branch_dropout,
                m.layers,
                b * jmax,
                m.d_model,
                &mut rng,
                &self.device,
            )?)
        } else {
            None
        };
        // Drawn last, and only when on, for the same reason.
        let self_cond = self.cfg.model.self_condition && rng.random::<f32>() < SELF_CONDITION_RATE;
        let loss = self.loss(&batch, drop.as_ref(), self_cond)?;
        let grads = loss.backward()?;
        let stats = self.opt.step(&grads)?;
        self.ema.update(step)?;
        for e in self.extra_emas.iter_mut() {
            e.update(step)?;
        }
        Ok((loss.to_scalar::<f32>()?, stats.grad_norm, stats.lr))
    }

    /// The mean loss on a fixed set of dev samples (no augmentation, fixed timesteps), with the
    /// current weights. `None` when there is no dev split in the data.
    pub fn dev_loss(&self) -> Result<Option<f32>, TrainError> {
        if self.dev.is_empty() {
            return Ok(None);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0xDE5);
        let levels = [5u32, 25, 50, 75, 95];
        let mut total = 0f32;
        let mut n = 0;
        for (k, rig) in self.dev.iter().enumerate() {
            let rows: Vec<_> = (0..4)
                .map(|i| {
                    let frame = (i * 7919 + k * 104_729) % rig.offsets.len();
                    self.row(rig, frame, &mut rng, None)
                })
                .collect::<Result<_, _>>()?;
            let t = (0..rows.len())
                .map(|i| levels[(i + k) % levels.len()])
                .collect();
            let batch = self.assemble(rows, t, &mut rng)?;
            total += self.loss(&batch, None, false)?.to_scalar::<f32>()?;
            n += 1;
        }
        Ok(Some(total / n as f32))
    }

    /// Runs until `optim.total` steps or until `budget_s` wall seconds pass, logging,
    /// evaluating and checkpointing on the way; always leaves a checkpoint behind.
    pub fn run(&mut self, budget_s: f64) -> Result<(), TrainError> {
        let start = Instant::now();
        let wall0 = self.wall_s;
        let mut window = Instant::now();
        let mut window_steps = 0u64;
        let mut smooth = None::<f32>;
        while self.opt.step < self.cfg.optim.total {
            if start.elapsed().as_secs_f64() > budget_s {
                eprintln!(
                    "time budget of {budget_s:.0} s reached at step {}",
                    self.opt.step
                );
                break;
            }
            let (loss, gnorm, lr) = self.train_step()?;
            window_steps += 1;
            smooth = Some(smooth.map_or(loss, |s| 0.98 * s + 0.02 * loss));
            self.wall_s = wall0 + start.elapsed().as_secs_f64();
            let step = self.opt.step;
            if step.is_multiple_of(self.cfg.log_every) {
                let rate = window_steps as f64 / window.elapsed().as_secs_f64().max(1e-9);
                let total = self.cfg.optim.total;
                let bar = progress_bar(step, total, 24);
                eprintln!(
                    "{bar} step {step}/{total} loss {:.4} (avg {:.4}) |g| {gnorm:.3} lr {lr:.2e} {rate:.2} steps/s",
                    loss,
                    smooth.unwrap_or(loss)
                );
                window = Instant::now();
                window_steps = 0;
            }
            if step.is_multiple_of(self.cfg.eval_every)
                && let Some(d) = self.dev_loss()?
            {
                eprintln!("eval step {step}: dev loss {d:.4}");
            }
            if step.is_multiple_of(self.cfg.checkpoint_every) {
                self.checkpoint()?;
            }
        }
        self.checkpoint()
    }

    fn ckpt_dir(&self) -> PathBuf {
        self.dir.join("checkpoint")
    }

    /// Writes weights, EMA, optimiser moments and state to `dir/checkpoint` (via a temporary
    /// folder renamed into place, so a kill mid-write leaves the previous checkpoint intact).
    pub fn checkpoint(&self) -> Result<(), TrainError> {
        let dir = self.ckpt_dir();
        let tmp = self.dir.join("checkpoint.tmp");
        let err = |p: &Path, e: &dyn std::fmt::Display| TrainError::Checkpoint {
            path: p.display().to_string(),
            reason: e.to_string(),
        };
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| err(&tmp, &e))?;
        self.varmap
            .save(tmp.join("weights.safetensors"))
            .map_err(|e| err(&tmp, &e))?;
        candle_core::safetensors::save(&self.ema.tensors(), tmp.join("ema.safetensors"))?;
        for e in &self.extra_emas {
            candle_core::safetensors::save(&e.tensors(), tmp.join(extra_ema_file(e.warmup)))?;
        }
        candle_core::safetensors::save(&self.opt.state(), tmp.join("optim.safetensors"))?;
        let state = CheckpointState {
            step: self.opt.step,
            config: self.cfg.clone(),
            meta: self.meta.clone(),
            wall_s: self.wall_s,
        };
        let text = serde_json::to_string_pretty(&state).map_err(|e| err(&tmp, &e))?;
        std::fs::write(tmp.join("state.json"), text).map_err(|e| err(&tmp, &e))?;
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir).map_err(|e| err(&dir, &e))?;
        Ok(())
    }

    /// Loads the weights, EMA and optimiser state of `dir/checkpoint`, whose `state` was read
    /// before the model was built.
    fn resume(&mut self, state: CheckpointState) -> Result<(), TrainError> {
        let dir = self.ckpt_dir();
        let err = |e: &dyn std::fmt::Display| TrainError::Checkpoint {
            path: dir.display().to_string(),
            reason: e.to_string(),
        };
        if state.config.model != self.cfg.model {
            return Err(err(
                &"checkpoint architecture differs from the requested one",
            ));
        }
        self.varmap
            .load(dir.join("weights.safetensors"))
            .map_err(|e| err(&e))?;
        let ema: HashMap<String, Tensor> =
            candle_core::safetensors::load(dir.join("ema.safetensors"), &self.device)?;
        self.ema.restore(&ema);
        for e in self.extra_emas.iter_mut() {
            let file = dir.join(extra_ema_file(e.warmup));
            // An average the checkpoint lacks (added on resume) starts from today's weights.
            if file.exists() {
                e.restore(&candle_core::safetensors::load(file, &self.device)?);
            } else {
                eprintln!(
                    "{} is not in the checkpoint: it starts at step {}",
                    file.display(),
                    state.step
                );
            }
        }
        let opt: HashMap<String, Tensor> =
            candle_core::safetensors::load(dir.join("optim.safetensors"), &self.device)?;
        self.opt.restore(&opt, state.step)?;
        if state.meta.sigma_p != self.meta.sigma_p {
            eprintln!(
                "this data's sigma_p is {}; the run keeps the checkpoint's {}",
                self.meta.sigma_p, state.meta.sigma_p
            );
        }
        self.meta = state.meta;
        self.wall_s = state.wall_s;
        eprintln!("resumed from {} at step {}", dir.display(), state.step);
        Ok(())
    }

    /// Writes the EMA weights with their card to `out` (the shippable model); `ddim_eta` and
    /// `ddim_plan_shift` are the card's default DDIM η and plan shift
    /// ([`ModelMeta::ddim_eta`], [`ModelMeta::ddim_plan_shift`]).
    pub fn export(
        &self,
        out: &Path,
        notes: &str,
        ddim_eta: f32,
        ddim_plan_shift: f32,
    ) -> Result<(), TrainError> {
        self.write_model(&self.ema.tensors(), out, notes, ddim_eta, ddim_plan_shift)
    }

    /// Writes each [`TrainConfig::extra_ema`] average, like [`Trainer::export`], to
    /// `model_dir` with `-` and its label appended (`runs/x/model-ema-k3`); returns the folders.
    pub fn export_extra_averages(
        &self,
        model_dir: &Path,
        notes: &str,
        ddim_eta: f32,
        ddim_plan_shift: f32,
    ) -> Result<Vec<PathBuf>, TrainError> {
        let mut written = Vec::new();
        for e in &self.extra_emas {
            let label = extra_ema_label(e.warmup);
            let mut name = model_dir.as_os_str().to_owned();
            name.push(format!("-{label}"));
            let out = PathBuf::from(name);
            let notes = format!("{notes}; weights: the {label} power-law average, not the EMA");
            self.write_model(&e.tensors(), &out, &notes, ddim_eta, ddim_plan_shift)?;
            written.push(out);
        }
        Ok(written)
    }

    fn write_model(
        &self,
        tensors: &HashMap<String, Tensor>,
        out: &Path,
        notes: &str,
        ddim_eta: f32,
        ddim_plan_shift: f32,
    ) -> Result<(), TrainError> {
        let mut meta = self.meta.clone();
        meta.train_steps = self.opt.step;
        meta.notes = notes.to_string();
        meta.ddim_eta = ddim_eta;
        meta.ddim_plan_shift = ddim_plan_shift;
        weights::save_tensors(tensors, &self.cfg.model, &meta, out)?;
        Ok(())
    }

    /// The variables that receive gradients, by name (for tests).
    pub fn vars(&self) -> Vec<(String, Var)> {
        named_vars(&self.varmap)
    }
}

/// The most extra weight averages one run keeps ([`TrainConfig::extra_ema`]); each costs a
/// copy of the weights and an update per step.
pub const MAX_EXTRA_EMAS: usize = 8;

/// Refuses extra averages that are too many, repeated, or whose warm-up constant is not a
/// finite number in (0, 10⁴].
fn check_extra_ema(ks: &[f64]) -> Result<(), TrainError> {
    let bad = |reason: String| TrainError::Config {
        field: "extra_ema",
        reason,
    };
    if ks.len() > MAX_EXTRA_EMAS {
        return Err(bad(format!(
            "{} averages, at most {MAX_EXTRA_EMAS}",
            ks.len()
        )));
    }
    for (i, &k) in ks.iter().enumerate() {
        if !(k.is_finite() && k > 0.0 && k <= 1e4) {
            return Err(bad(format!("{k} is not a warm-up constant in (0, 10000]")));
        }
        if ks[..i]
            .iter()
            .any(|&o| extra_ema_label(o) == extra_ema_label(k))
        {
            return Err(bad(format!("{k} is given twice")));
        }
    }
    Ok(())
}

/// The name of the extra average with warm-up constant `k` (`ema-k3`, `ema-k2.5`), used for
/// its checkpoint file and its model folder.
pub fn extra_ema_label(k: f64) -> String {
    format!("ema-k{k}")
}

/// The checkpoint file of the extra average with warm-up constant `k`.
fn extra_ema_file(k: f64) -> String {
    format!("{}.safetensors", extra_ema_label(k))
}

/// Each rig's fall probability: `opts.fall` for every rig, or, with `opts.fall_floor` set,
/// [`rig_fall`] of the rig's share of turned frames against the mean share the batches see
/// (a family uniformly, then one of its rigs, as the trainer draws them).
pub fn rig_fall_probabilities(
    rigs: &[RigRecord],
    families: &[Vec<usize>],
    opts: &AugmentOptions,
) -> Vec<f32> {
    let Some(floor) = opts.fall_floor else {
        return vec![opts.fall; rigs.len()];
    };
    let shares: Vec<f32> = rigs
        .iter()
        .map(|r| crate::data::rigid::turned_share(&r.rest, &r.offsets))
        .collect();
    let mean_share = family_mean(families, &shares);
    let falls: Vec<f32> = shares
        .iter()
        .map(|&share| rig_fall(opts.fall, floor, share, mean_share))
        .collect();
    for (r, (share, p)) in rigs.iter().zip(shares.iter().zip(&falls)) {
        tracing::debug!(rig = %r.path, share, fall = p, "fall probability");
    }
    let expected = family_mean(families, &falls);
    let (lo, hi) = falls
        .iter()
        .fold((f32::INFINITY, 0f32), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    eprintln!(
        "falls follow the rig (floor {floor}): mean turned share {mean_share:.4}, fall probability {lo:.3}–{hi:.3}, {expected:.3} per row on average"
    );
    falls
}

/// Each rig's mirror map ([`crate::data::mirror::mirror_map`]), `None` for an asymmetric rig:
/// worked out once, since it depends only on the rest pose and parents. Says how many rigs
/// have one, the ones whose frames `--mirror` can reflect; the others train as they are.
fn rig_mirror_maps(rigs: &[RigRecord]) -> Vec<Option<Vec<usize>>> {
    let maps: Vec<Option<Vec<usize>>> = rigs
        .iter()
        .map(|r| {
            let rest: Vec<Vec3> = r.rest.iter().map(|p| Vec3::from_array(*p)).collect();
            let map = crate::data::mirror::mirror_map(&rest, &r.parents);
            tracing::debug!(rig = %r.path, symmetric = map.is_some(), "mirror map");
            map
        })
        .collect();
    let symmetric = maps.iter().filter(|m| m.is_some()).count();
    eprintln!(
        "mirror: {symmetric} of {} training rigs are left-right symmetric",
        rigs.len()
    );
    maps
}

/// The mean of per-rig `values` as family-balanced batches see it: the mean over the
/// non-empty families of each family's mean (0 with no families).
fn family_mean(families: &[Vec<usize>], values: &[f32]) -> f32 {
    let members: Vec<&Vec<usize>> = families.iter().filter(|f| !f.is_empty()).collect();
    members
        .iter()
        .map(|f| f.iter().map(|&i| values[i]).sum::<f32>() / f.len() as f32)
        .sum::<f32>()
        / members.len().max(1) as f32
}

/// The state of the checkpoint in `dir`, or `None` when there is none.
fn read_checkpoint_state(dir: &Path) -> Result<Option<CheckpointState>, TrainError> {
    let Ok(text) = std::fs::read_to_string(dir.join("state.json")) else {
        return Ok(None);
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| TrainError::Checkpoint {
            path: dir.display().to_string(),
            reason: e.to_string(),
        })
}

/// Gives `requested` the bone-input (and rigid-fit input) scale of the checkpoint's `saved`
/// config when both have that input on. The scale is the training data's σ_P, a constant of the data rather
/// than of the architecture; the weights learnt it, and resuming keeps the checkpoint's card
/// (σ_P and feature statistics) too. Bone input on against off stays an architecture change,
/// which resuming refuses.
fn keep_trained_scale(requested: &mut DenoiserConfig, saved: &DenoiserConfig) {
    for (want, had) in [
        (&mut requested.bone_input_scale, saved.bone_input_scale),
        (&mut requested.rigid_input_scale, saved.rigid_input_scale),
    ] {
        if *want > 0.0 && had > 0.0 {
            *want = had;
        }
    }
}

/// The VarMap's variables with their names, sorted.
fn named_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().map(|d| d.clone()).unwrap_or_default();
    let mut v: Vec<(String, Var)> = data.into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The random state of step `step` of a run seeded with `seed`.
fn step_rng(seed: u64, step: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(step);
    rng
}

/// A text progress bar `[#####.....]`.
fn progress_bar(done: u64, total: u64, width: usize) -> String {
    let filled = ((done as f64 / total.max(1) as f64) * width as f64).round() as usize;
    let filled = filled.min(width);
    format!("[{}{}]", "#".repeat(filled), ".".repeat(width - filled))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clip_draw_follows_the_length_power() {
        // A one-frame hit at frame 0 and a nine-frame idle at frames 1..=9.
        let clips = [
            ClipSpan {
                name: "hit".into(),
                start: 0,
                len: 1,
            },
            ClipSpan {
                name: "idle".into(),
                start: 1,
                len: 9,
            },
        ];
        let share_of_hit = |power: f32| {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let draws: Vec<usize> = (0..4000)
                .map(|_| draw_frame(&clips, power, &mut rng))
                .collect();
            assert!(draws.iter().all(|&f| f < 10), "a frame outside the clips");
            draws.iter().filter(|&&f| f == 0).count() as f64 / draws.len() as f64
        };
        // The hit's share is 1 / (1 + 9^power).
        for (power, want) in [(1.0, 0.1), (0.0, 0.5), (-1.0, 0.9), (0.5, 0.25)] {
            let got = share_of_hit(power);
            assert!(
                (got - want).abs() < 0.03,
                "power {power}: hit share {got}, want {want}"
            );
        }
    }

    #[test]
    fn timestep_shift_keeps_the_range_and_moves_mass_up() {
        let levels = 100;
        let draw = |shift: f32| -> Vec<u32> {
            (0..1000)
                .map(|i| shifted_level(i as f32 / 1000.0, shift, levels))
                .collect()
        };
        // Shift 1 is the uniform draw: u maps to floor(u·T), so an even grid of u fills
        // every level about equally (f32 rounding moves a u at a level's edge by one).
        let mut counts = [0u32; 100];
        for t in draw(1.0) {
            counts[t as usize] += 1;
        }
        assert!(counts.iter().all(|&c| (9..=11).contains(&c)), "{counts:?}");
        let mean = |v: &[u32]| v.iter().map(|&t| t as f64).sum::<f64>() / v.len() as f64;
        let (up, down) = (draw(2.0), draw(0.5));
        assert!(mean(&up) > 60.0, "shift 2 mean level {}", mean(&up));
        assert!(mean(&down) < 40.0, "shift 0.5 mean level {}", mean(&down));
        // Every level stays in range, the ends included.
        for shift in [0.1, 0.5, 1.0, 2.0, 10.0] {
            assert_eq!(shifted_level(0.0, shift, levels), 0);
            assert_eq!(shifted_level(1.0, shift, levels), levels - 1);
            assert_eq!(shifted_level(0.999_999, shift, levels), levels - 1);
        }
        // The shifted draw is monotone in u.
        assert!(up.windows(2).all(|w| w[0] <= w[1]));
    }

    /// A 4-node rig of `family` with `frames` frames, the first `turned` of them rolled by
    /// 1.2 rad about X (the rest unposed).
    fn rolling_rig(family: &str, frames: usize, turned: usize) -> RigRecord {
        let rest = vec![
            [0.0, 0.5, 0.0],
            [0.0, 0.5, 0.4],
            [0.1, 0.0, 0.0],
            [-0.1, 0.0, 0.4],
        ];
        let q = glam::Quat::from_rotation_x(1.2);
        let rolled: Vec<[f32; 3]> = rest
            .iter()
            .map(|p| {
                let p = Vec3::from_array(*p);
                (q * p - p).to_array()
            })
            .collect();
        RigRecord {
            path: format!("{family}.glb"),
            family: family.into(),
            lineage: family.into(),
            split: Split::Train,
            parents: vec![None, Some(0), Some(0), Some(1)],
            rest: rest.clone(),
            mesh: None,
            clips: Vec::new(),
            offsets: (0..frames)
                .map(|i| {
                    if i < turned {
                        rolled.clone()
                    } else {
                        vec![[0.0; 3]; 4]
                    }
                })
                .collect(),
            names: Vec::new(),
        }
    }

    #[test]
    fn falls_follow_each_rig_turned_share_when_asked() {
        // Family "a": one rig turning in half its frames. Family "b": two rigs that never
        // turn. The batches' mean share is (0.5 + 0) / 2.
        let rigs = vec![
            rolling_rig("a", 10, 5),
            rolling_rig("b", 10, 0),
            rolling_rig("b", 4, 0),
        ];
        let families = vec![vec![0], vec![1, 2]];
        let mut opts = AugmentOptions {
            fall: 0.1,
            ..AugmentOptions::default()
        };
        assert_eq!(
            rig_fall_probabilities(&rigs, &families, &opts),
            vec![0.1; 3]
        );
        opts.fall_floor = Some(0.0);
        let falls = rig_fall_probabilities(&rigs, &families, &opts);
        assert!((falls[0] - 0.2).abs() < 1e-6, "{falls:?}");
        assert_eq!(&falls[1..], &[0.0, 0.0]);
        opts.fall_floor = Some(0.5);
        let falls = rig_fall_probabilities(&rigs, &families, &opts);
        assert!((falls[0] - 0.15).abs() < 1e-6, "{falls:?}");
        assert!((falls[1] - 0.05).abs() < 1e-6, "{falls:?}");
    }

    #[test]
    fn turned_rows_draw_their_level_under_their_own_shift() {
        let rig = rolling_rig("a", 2, 1);
        let sigma_p = 0.5;
        let x0 = |frame: usize| -> Vec<Vec3> {
            rig.offsets[frame]
                .iter()
                .map(|o| Vec3::from_array(*o) / sigma_p)
                .collect()
        };
        assert!(row_turned(&rig.rest, &x0(0), sigma_p));
        assert!(!row_turned(&rig.rest, &x0(1), sigma_p));
        let mean_level = |cfg: &TrainConfig, turned: bool| -> f64 {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            (0..2000)
                .map(|_| f64::from(draw_level(cfg, turned, 100, &mut rng)))
                .sum::<f64>()
                / 2000.0
        };
        let mut cfg = TrainConfig::default();
        // Off (the default): turned rows draw exactly what every row always drew.
        let mut a = ChaCha8Rng::seed_from_u64(3);
        let mut b = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            assert_eq!(
                draw_level(&cfg, true, 100, &mut a),
                b.random_range(0..100u32)
            );
        }
        cfg.turned_t_shift = 3.0;
        let (turned, still) = (mean_level(&cfg, true), mean_level(&cfg, false));
        assert!(turned > 65.0, "turned rows' mean level {turned}");
        assert!((still - 49.5).abs() < 3.0, "other rows' mean level {still}");
    }

    /// A 3-node chain 0 → 1 → 2 along +Y with bones of 0.2, plus a 0.001 stub bone (node 3)
    /// that the term must skip.
    fn chain() -> RigCondition {
        let rest = [
            [0.0, 0.0, 0.0],
            [0.0, 0.2, 0.0],
            [0.0, 0.4, 0.0],
            [0.0, 0.401, 0.0],
        ];
        let feats = vec![vec![0.0; 2]; 4];
        RigCondition::new(
            &rest,
            &feats,
            &[None, Some(0), Some(1), Some(2)],
            &Device::Cpu,
        )
        .unwrap()
    }

    #[test]
    fn bone_term_is_zero_at_the_target_and_grows_with_stretch() {
        let sigma = 0.1;
        // The GT frame bends node 2 sideways, keeping both bone lengths.
        let gt = vec![
            Vec3::ZERO,
            Vec3::ZERO,
            Vec3::new(2.0, -2.0, 0.0),
            Vec3::ZERO,
        ];
        let rows = vec![(chain(), gt.clone())];
        let bones = Bones::new(&rows, &[1.0], 5, sigma, &Device::Cpu).unwrap();
        assert_eq!(bones.child.dim(0).unwrap(), 2, "the stub bone is skipped");
        let as_pred = |x: &[Vec3]| {
            let mut v = vec![0f32; 15];
            for (j, p) in x.iter().enumerate() {
                v[j * 3..j * 3 + 3].copy_from_slice(&p.to_array());
            }
            Tensor::from_vec(v, (1, 5, 3), &Device::Cpu).unwrap()
        };
        let at_target = bones.loss(&as_pred(&gt), sigma).unwrap();
        assert!(at_target.to_scalar::<f32>().unwrap() < 1e-8);
        // Stretch the first bone by 10 % (0.02 = 0.2 σ): relative error² 0.01 over 2 bones
        // for bone 1, and bone 2 keeps its length only if node 2 moves too — it does not.
        let mut stretched = gt.clone();
        stretched[1].y += 0.2;
        let var = candle_core::Var::from_tensor(&as_pred(&stretched)).unwrap();
        let loss = bones.loss(var.as_tensor(), sigma).unwrap();
        let value = loss.to_scalar::<f32>().unwrap();
        assert!(value > 0.004, "stretching must cost: {value}");
        let grad = loss.backward().unwrap();
        let g = grad
            .get(var.as_tensor())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap();
        assert!(
            g.to_scalar::<f32>().unwrap() > 0.0,
            "the term must pass gradients"
        );
    }

    #[test]
    fn bone_term_fades_with_noise_level() {
        let rows = vec![(chain(), vec![Vec3::ZERO; 4])];
        let pred = Tensor::zeros((1, 4, 3), DType::F32, &Device::Cpu).unwrap();
        let pred = (pred + 0.5).unwrap();
        let loss_at = |a: f32| {
            let bones = Bones::new(&rows, &[a], 4, 0.1, &Device::Cpu).unwrap();
            bones.loss(&pred, 0.1).unwrap().to_scalar::<f32>().unwrap()
        };
        // A uniform shift keeps bone lengths: zero at any level.
        assert!(loss_at(1.0) < 1e-8);
        let mut bent = vec![Vec3::ZERO; 4];
        bent[2] = Vec3::new(0.0, 1.0, 0.0);
        let rows = vec![(chain(), bent)];
        let at = |a: f32| {
            let bones = Bones::new(&rows, &[a], 4, 0.1, &Device::Cpu).unwrap();
            bones.loss(&pred, 0.1).unwrap().to_scalar::<f32>().unwrap()
        };
        let (low, high) = (at(1.0), at(0.1));
        assert!(low > 0.0 && (high / low - 0.1).abs() < 1e-4, "{low} {high}");
    }
}
