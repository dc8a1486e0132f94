//! The pose denoiser f_θ(x_t; E, P, F, t) → x̂0 (DESIGN.md §3, paper §3.2).

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::NetError;
use super::attention::{Block, Dims, RelTables};
use super::config::DenoiserConfig;
use super::dropout::BranchDropout;
use super::fast::{self, RelIndex};
use super::layers::{LayerNorm, Linear, Ops};
use super::relations::RigCondition;
use super::rigid::RigidHead;
use crate::data::rigid::RigidRest;
use crate::diffusion::Schedule;

/// Most tokens per shard of a data-parallel fused forward (at least one row per shard):
/// small enough that a shard's activations stay in a core's L2 cache (512 tokens: ~1 MB for
/// the fused QKV projection at d 128), large enough that each GEMM amortises its packing.
/// `VIPS_SHARD_TOKENS` overrides it (for benchmarks).
const SHARD_TOKENS: usize = 512;

/// [`SHARD_TOKENS`] or its override, read once (it is consulted on every forward).
fn shard_tokens() -> usize {
    static TOKENS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *TOKENS.get_or_init(|| {
        std::env::var("VIPS_SHARD_TOKENS")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&v| v > 0)
            .unwrap_or(SHARD_TOKENS)
    })
}

/// Values per token of the bone input ([`DenoiserConfig::bone_input_scale`]).
pub const BONE_INPUTS: usize = 10;

/// Values per token of the rigid-fit input ([`DenoiserConfig::rigid_input_scale`]).
pub const RIGID_INPUTS: usize = 6;

/// Rest bones shorter than this (normalised units) give no bone input: their direction is
/// noise.
const BONE_FLOOR: f32 = 0.01;

/// Additive logit for padded keys: far below any real logit, yet finite so that a fully
/// padded query row (whose output is discarded) cannot produce NaN.
const MASKED: f32 = -1e9;

/// Everything about one rig that is constant over the denoising steps, computed once by
/// [`Denoiser::prepare`]: the rig part of every input token and the relation tables.
///
/// Share it between requests and steps with an [`Arc`]; it is immutable.
#[derive(Debug)]
pub struct PreparedRig {
    n: usize,
    /// `[n, d]`: `(0 | e_P(P)) + e_F(F)`.
    token: Tensor,
    /// `[n, R, n]` query-side relation one-hots.
    rel_query: Tensor,
    /// `[n, R, n]` key-side relation one-hots.
    rel_key: Tensor,
    /// Relation class indices for the fused attention.
    rel_index: Arc<RelIndex>,
    rest: Vec<[f32; 3]>,
    parents: Vec<Option<usize>>,
    /// The rig's constants of the bone input, when the model has one.
    bones: Option<BoneConsts>,
    /// The rest lever arms of the rigid-motion head ([`super::rigid::rest_arms`]), when the
    /// model has one.
    rigid_arms: Option<Vec<[f32; 3]>>,
    /// The rest pose prepared for the rigid-fit input's fits, when the model has that input.
    rigid_rest: Option<RigidRest>,
}

/// The per-rig constants of [`Denoiser::bone_inputs`], computed once by
/// [`Denoiser::prepare`] (they depend on the rest pose and the parents only).
#[derive(Debug)]
struct BoneConsts {
    /// Per node, its parent when the node has a usable bone (rest length ≥ [`BONE_FLOOR`]),
    /// else `None`.
    parent: Vec<Option<usize>>,
    /// Per node, its rest bone vector (zeros without a usable bone).
    rest_bone: Vec<[f32; 3]>,
    /// Per node, 1 / rest bone length (0 without a usable bone).
    inv_len: Vec<f32>,
    /// Per node, the rest bone length in x units (length / σ_P; 0 without a usable bone).
    len_x: Vec<f32>,
    /// `ancestors[j·n + a]` = 1 when `a` lies on the path from `j` up to its root.
    ancestors: Vec<f32>,
}

impl BoneConsts {
    fn new(rest: &[[f32; 3]], parents: &[Option<usize>], scale: f32) -> Self {
        let n = rest.len();
        let mut out = BoneConsts {
            parent: vec![None; n],
            rest_bone: vec![[0.0; 3]; n],
            inv_len: vec![0.0; n],
            len_x: vec![0.0; n],
            ancestors: vec![0.0; n * n],
        };
        for j in 0..n {
            let mut cur = Some(j);
            // Parents form a forest (checked by RigCondition), so the walk ends.
            while let Some(a) = cur.filter(|&a| a < n) {
                out.ancestors[j * n + a] = 1.0;
                cur = parents[a];
            }
            let Some(p) = parents[j].filter(|&p| p < n) else {
                continue;
            };
            let v: [f32; 3] = std::array::from_fn(|c| rest[j][c] - rest[p][c]);
            let len = v.iter().map(|c| c * c).sum::<f32>().sqrt();
            out.parent[j] = Some(p);
            if len >= BONE_FLOOR {
                out.rest_bone[j] = v;
                out.inv_len[j] = 1.0 / len;
                out.len_x[j] = len / scale;
            }
        }
        out
    }
}

impl PreparedRig {
    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Always false: a rig has at least one node.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Normalised rest positions (used by the bone-length guidance term).
    pub fn rest(&self) -> &[[f32; 3]] {
        &self.rest
    }

    /// The rest lever arms of the rigid-motion head, when the preparing model has one.
    pub(crate) fn rigid_arms(&self) -> Option<&[[f32; 3]]> {
        self.rigid_arms.as_deref()
    }

    /// Parent of every node.
    pub fn parents(&self) -> &[Option<usize>] {
        &self.parents
    }

    /// The device of the cached tensors.
    pub fn device(&self) -> &Device {
        self.token.device()
    }

    /// Bytes held by the cached tensors (for cache accounting).
    pub fn tensor_bytes(&self) -> usize {
        4 * (self.token.elem_count() + self.rel_query.elem_count() + self.rel_key.elem_count())
            + self.rel_index.bytes()
    }
}

/// The pose denoiser. It predicts the clean normalised offsets x0 of every node.
///
/// Per node, the input token is `x_in = (e_x(c_in·x_t) | e_P(P)) + e_F(F) + e_t(t)`
/// (`|` concatenates two halves of width d/2; e_t is a two-layer MLP on the sinusoidal
/// embedding of t). L pre-norm transformer layers with skeletal attention
/// ([`super::attention`]) follow, then a final layer norm and an MLP head to 3 values F.
///
/// With `precondition` on (default), the output is
/// `x̂0 = c_skip(t)·x_t + c_out(t)·F`, with `c_skip = √ᾱ σ²/(ᾱσ² + 1 − ᾱ)`,
/// `c_out = σ√(1−ᾱ)/√(ᾱσ² + 1 − ᾱ)` and `c_in = 1/√(ᾱσ² + 1 − ᾱ)` (σ = `sigma_data`):
/// the Bayes-optimal linear estimate of x0 plus a unit-scale learned correction. At low
/// noise the prediction is then close to x_t by construction, which keeps DDIM inversion
/// well conditioned. With it off, `x̂0 = F`.
///
/// With [`DenoiserConfig::bone_input_scale`] set, a linear map `in_bone` of each node's bone
/// as the noisy pose has it (`Denoiser::bone_inputs`) is added to its token.
///
/// With [`DenoiserConfig::rigid_input_scale`] set, a linear map `in_rigid` of each node's
/// place under the noisy pose's best rigid fit (`Denoiser::rigid_inputs`) is added too.
///
/// With [`DenoiserConfig::self_condition`] on, a linear map `in_sc` of the previous move's
/// x̂0 for the node ([`Denoiser::forward_with`]; zeros when there is none) is added too.
///
/// Weight names (under the VarBuilder's prefix): `in_x`, `in_p`, `in_f`, `in_bone`,
/// `in_rigid`, `in_sc`,
/// `time1`, `time2`,
/// `layers.{l}.{ln1,qkv,rel_q,rel_k,out,ln2,ff1,ff2}`, `final_ln`, `head1`, `head2`, and with
/// the rigid-motion head `rigid1`, `rigid2`.
#[derive(Clone, Debug)]
pub struct Denoiser {
    cfg: DenoiserConfig,
    in_x: Linear,
    in_p: Linear,
    in_f: Option<Linear>,
    /// The bone input's embedding ([`BONE_INPUTS`] → d), when the config turns it on.
    in_bone: Option<Linear>,
    /// The rigid-fit input's embedding ([`RIGID_INPUTS`] → d), when the config turns it on.
    in_rigid: Option<Linear>,
    /// The self-conditioning input's embedding (3 → d), when the config turns it on.
    in_sc: Option<Linear>,
    time1: Linear,
    time2: Linear,
    layers: Vec<Block>,
    final_ln: LayerNorm,
    head1: Linear,
    head2: Linear,
    /// The whole-body rigid-motion head, when the config turns it on.
    rigid: Option<RigidHead>,
    /// `[1, time_freqs]`.
    freqs: Tensor,
    /// `[H, 1, H, 1]` identity for the block-diagonal relation projections.
    eye: Tensor,
    schedule: Arc<Schedule>,
    ops: Ops,
    device: Device,
}

impl Denoiser {
    /// Builds the network from `vb`: loads the weights from a safetensors-backed VarBuilder,
    /// or creates freshly initialised variables from a `VarMap`-backed one (training).
    ///
    /// The forward pass starts in [`Ops::Differentiable`] mode (safe for training); weights
    /// loaded through [`super::weights`] switch to [`Ops::Fused`].
    pub fn new(vb: VarBuilder, cfg: &DenoiserConfig) -> Result<Self, NetError> {
        cfg.validate()?;
        let d = cfg.d_model;
        let half = d / 2;
        let r = cfg.relation_classes();
        let device = vb.device().clone();
        let in_f = if cfg.feature_dim > 0 {
            Some(Linear::new(vb.pp("in_f"), cfg.feature_dim, d)?)
        } else {
            None
        };
        let in_bone = if cfg.bone_input_scale > 0.0 {
            Some(Linear::new(vb.pp("in_bone"), BONE_INPUTS, d)?)
        } else {
            None
        };
        let in_rigid = if cfg.rigid_input_scale > 0.0 {
            Some(Linear::new(vb.pp("in_rigid"), RIGID_INPUTS, d)?)
        } else {
            None
        };
        let in_sc = if cfg.self_condition {
            Some(Linear::new(vb.pp("in_sc"), 3, d)?)
        } else {
            None
        };
        let layers = (0..cfg.layers)
            .map(|l| Block::new(vb.pp("layers").pp(l), d, cfg.ffn, r, cfg.ln_eps))
            .collect::<Result<Vec<_>, _>>()?;
        let freqs: Vec<f32> = (0..cfg.time_freqs)
            .map(|k| (-(10_000f64.ln()) * k as f64 / cfg.time_freqs as f64).exp() as f32)
            .collect();
        let h = cfg.heads;
        let mut eye = vec![0f32; h * h];
        for i in 0..h {
            eye[i * h + i] = 1.0;
        }
        Ok(Self {
            in_x: Linear::new(vb.pp("in_x"), 3, half)?,
            in_p: Linear::new(vb.pp("in_p"), 3, d - half)?,
            in_f,
            in_bone,
            in_rigid,
            in_sc,
            time1: Linear::new(vb.pp("time1"), 2 * cfg.time_freqs, d)?,
            time2: Linear::new(vb.pp("time2"), d, d)?,
            layers,
            final_ln: LayerNorm::new(vb.pp("final_ln"), d, cfg.ln_eps)?,
            head1: Linear::new(vb.pp("head1"), d, d)?,
            head2: Linear::new(vb.pp("head2"), d, 3)?,
            rigid: (cfg.rigid_motion_scale > 0.0)
                .then(|| RigidHead::new(vb.clone(), d))
                .transpose()?,
            freqs: Tensor::from_vec(freqs, (1, cfg.time_freqs), &device)?,
            eye: Tensor::from_vec(eye, (h, 1, h, 1), &device)?,
            schedule: Arc::new(Schedule::cosine(cfg.timesteps)?),
            ops: Ops::Differentiable,
            device,
            cfg: cfg.clone(),
        })
    }

    /// The architecture.
    pub fn config(&self) -> &DenoiserConfig {
        &self.cfg
    }

    /// The noise schedule the network is parametrised for. Samplers must use this one.
    pub fn schedule(&self) -> &Arc<Schedule> {
        &self.schedule
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The default [`Ops`] of [`Denoiser::forward`].
    pub fn ops(&self) -> Ops {
        self.ops
    }

    /// Sets the default [`Ops`] of [`Denoiser::forward`].
    pub fn set_ops(&mut self, ops: Ops) {
        self.ops = ops;
    }

    /// Scales the rigid-motion head's predicted motion by `gain` ([`RigidHead::set_gain`]).
    /// Refuses a model without the head.
    pub fn set_rigid_gain(&mut self, gain: f32) -> Result<(), NetError> {
        match self.rigid.as_mut() {
            Some(r) => r.set_gain(gain),
            None => Err(NetError::Input {
                field: "rigid_gain",
                msg: "the model has no rigid-motion head".into(),
            }),
        }
    }

    /// Computes the per-rig cache. Differentiable: under a `VarMap`, gradients flow from a
    /// later forward into e_P and e_F through it, so a trainer may call this per batch.
    pub fn prepare(&self, cond: &RigCondition) -> Result<PreparedRig, NetError> {
        if cond.feature_dim() != self.cfg.feature_dim {
            return Err(NetError::Input {
                field: "features",
                msg: format!(
                    "rig has {} feature values per node, the model expects {}",
                    cond.feature_dim(),
                    self.cfg.feature_dim
                ),
            });
        }
        if cond.rest_tensor().device().location() != self.device.location() {
            return Err(NetError::Input {
                field: "device",
                msg: "rig condition and model are on different devices".into(),
            });
        }
        let n = cond.len();
        let half = self.cfg.d_model / 2;
        let p = self.in_p.forward(cond.rest_tensor())?;
        let zeros = Tensor::zeros((n, half), DType::F32, &self.device)?;
        let mut token = Tensor::cat(&[&zeros, &p], 1)?;
        if let Some(in_f) = &self.in_f {
            token = (token + in_f.forward(cond.features_tensor())?)?;
        }
        let kinds = self.cfg.relation_kinds();
        // One classification of every pair feeds both the tables and the fused index.
        let classes = cond.relation_index(kinds)?;
        let (rel_query, rel_key) = cond.tables_from_index(&classes, kinds)?;
        Ok(PreparedRig {
            n,
            token,
            rel_query,
            rel_key,
            rel_index: Arc::new(RelIndex::new(n, kinds.count(), &classes, kinds.per_pair())?),
            rest: cond.rest().to_vec(),
            parents: cond.parents().to_vec(),
            bones: (self.cfg.bone_input_scale > 0.0)
                .then(|| BoneConsts::new(cond.rest(), cond.parents(), self.cfg.bone_input_scale)),
            rigid_arms: (self.cfg.rigid_motion_scale > 0.0)
                .then(|| super::rigid::rest_arms(cond.rest(), self.cfg.rigid_motion_scale)),
            rigid_rest: (self.cfg.rigid_input_scale > 0.0).then(|| {
                let rest: Vec<glam::Vec3> = cond
                    .rest()
                    .iter()
                    .map(|p| glam::Vec3::from_array(*p))
                    .collect();
                RigidRest::new(&rest)
            }),
        })
    }

    /// `(c_in, c_skip, c_out)` at timestep `t` (fractional t interpolates ᾱ linearly).
    /// Without preconditioning: `(1, 0, 1)`.
    pub fn precondition(&self, t: f32) -> Result<(f32, f32, f32), NetError> {
        if !self.cfg.precondition {
            return Ok((1.0, 0.0, 1.0));
        }
        let a = self.schedule.alpha_bar_frac(t)?;
        let s2 = f64::from(self.cfg.sigma_data).powi(2);
        let denom = a * s2 + (1.0 - a);
        Ok((
            (1.0 / denom.sqrt()) as f32,
            (a.sqrt() * s2 / denom) as f32,
            ((s2 * (1.0 - a)).sqrt() / denom.sqrt()) as f32,
        ))
    }

    /// Predicts x0 for a batch with the default [`Ops`].
    ///
    /// - `rows`: the rig of every batch row (rows may differ in rig and size).
    /// - `x_t`: `[B, Jmax, 3]` noisy normalised offsets; Jmax ≥ every row's node count;
    ///   positions past a row's node count are padding.
    /// - `t`: `[B]` per-row timesteps in `[0, T−1]`, f32 or u32.
    ///
    /// Returns `[B, Jmax, 3]`; padded positions are exactly 0. A row's result does not
    /// depend on the other rows (up to float rounding in differently shaped products).
    pub fn forward(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        t: &Tensor,
    ) -> Result<Tensor, NetError> {
        self.forward_with(rows, x_t, t, None, self.ops)
    }

    /// [`Denoiser::forward`] with an explicit [`Ops`] choice and, for a self-conditioning
    /// model ([`DenoiserConfig::self_condition`]), `prev`: the x̂0 that the previous move
    /// predicted, `[B, Jmax, 3]` like `x_t`, or `None` (zeros) on a first move. A model
    /// without the input refuses a `prev`.
    pub fn forward_with(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        t: &Tensor,
        prev: Option<&Tensor>,
        ops: Ops,
    ) -> Result<Tensor, NetError> {
        self.forward_inner(rows, x_t, t, prev, ops, None)
    }

    /// The training forward: [`Ops::Differentiable`], with the self-conditioning estimate
    /// `prev` (as in [`Denoiser::forward_with`]) and, when `drop` is given, each layer's
    /// attention and FFN branch scaled by its masks (drawn for `[B·Jmax, d]`).
    pub fn forward_train(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        t: &Tensor,
        prev: Option<&Tensor>,
        drop: Option<&BranchDropout>,
    ) -> Result<Tensor, NetError> {
        self.forward_inner(rows, x_t, t, prev, Ops::Differentiable, drop)
    }

    fn forward_inner(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        t: &Tensor,
        prev: Option<&Tensor>,
        ops: Ops,
        drop: Option<&BranchDropout>,
    ) -> Result<Tensor, NetError> {
        let (b, jmax) = self.check_inputs(rows, x_t, t, prev)?;
        // Inside a shard fast::threads() is 1, so this splits once.
        let threads = fast::threads();
        if ops == Ops::Fused && threads > 1 {
            if b > 1 {
                // A multiple of the thread count, so every core gets the same number of shards.
                let rounds = (b * jmax).div_ceil(threads * shard_tokens());
                return self.forward_sharded(rows, x_t, t, prev, (rounds * threads).min(b));
            }
            if jmax < shard_tokens() {
                // One small pose: splitting its GEMMs across cores costs more in hand-offs
                // than it saves (measured 2× slower than one thread at 50 nodes).
                return fast::serial(|| self.forward_with(rows, x_t, t, prev, ops));
            }
        }
        let d = self.cfg.d_model;
        let ts: Vec<f32> = t.to_dtype(DType::F32)?.to_vec1()?;
        let mut c_in: Vec<f32> = Vec::with_capacity(b);
        let mut c_skip = Vec::with_capacity(b);
        let mut c_out = Vec::with_capacity(b);
        for (i, &tv) in ts.iter().enumerate() {
            let (ci, cs, co) = self.precondition(tv).map_err(|e| NetError::Input {
                field: "t",
                msg: format!("row {i}: {e}"),
            })?;
            c_in.push(ci);
            c_skip.push(cs);
            c_out.push(co);
        }
        let col = |v: &[f32]| Tensor::from_slice(v, (b, 1, 1), &self.device);
        // `c_in_rows` stays as numbers for the rigid-fit input, which scales by c_in per row.
        let (c_in_rows, c_skip, c_out) = (c_in, col(&c_skip)?, col(&c_out)?);
        let c_in = col(&c_in_rows)?;

        // Timestep embedding [B, d].
        // The bone and rigid-fit inputs read the naive clean estimate x_t/√ᾱ_t.
        let inv_sqrt_ab = if self.in_bone.is_some() || self.in_rigid.is_some() {
            ts.iter()
                .map(|&t| {
                    let ab = self.schedule.alpha_bar_frac(t)?;
                    Ok((1.0 / ab.sqrt().max(1e-3)) as f32)
                })
                .collect::<Result<Vec<f32>, NetError>>()?
        } else {
            Vec::new()
        };
        let t_col = Tensor::from_vec(ts, (b, 1), &self.device)?;
        let args = t_col.broadcast_mul(&self.freqs)?;
        let sincos = Tensor::cat(&[args.sin()?, args.cos()?], 1)?;
        let temb = self.time2.forward(&self.time1.forward(&sincos)?.silu()?)?;

        // e_x writes the first half of the token: widen its weight with zero rows (kept
        // inside the forward so the trainer's updated variables are always used).
        let half = d / 2;
        let zw = Tensor::zeros((d - half, 3), DType::F32, &self.device)?;
        let zb = Tensor::zeros(d - half, DType::F32, &self.device)?;
        let wx = Tensor::cat(&[self.in_x.weight(), &zw], 0)?;
        let bx = Tensor::cat(&[self.in_x.bias(), &zb], 0)?;
        let xin = x_t.broadcast_mul(&c_in)?.reshape((b * jmax, 3))?;
        let ex = xin
            .matmul(&wx.t()?)?
            .broadcast_add(&bx)?
            .reshape((b, jmax, d))?;

        let runs = runs_of(rows);
        let padded = rows.iter().any(|r| r.n < jmax);
        let rig_tokens = self.rig_tokens(rows, &runs, jmax)?;
        let mut h = ex
            .broadcast_add(&rig_tokens)?
            .broadcast_add(&temb.unsqueeze(1)?)?
            .reshape((b * jmax, d))?;
        if let Some(in_rigid) = &self.in_rigid {
            let inputs = self.rigid_inputs(rows, x_t, &inv_sqrt_ab, &c_in_rows, jmax)?;
            h = (h + in_rigid.forward(&inputs)?)?;
        }
        if let Some(in_bone) = &self.in_bone {
            let inputs = self.bone_inputs(rows, x_t, inv_sqrt_ab, jmax)?;
            h = (h + in_bone.forward(&inputs)?)?;
        }
        if let Some(in_sc) = &self.in_sc {
            let prev = match prev {
                Some(p) => p.reshape((b * jmax, 3))?,
                None => Tensor::zeros((b * jmax, 3), DType::F32, &self.device)?,
            };
            h = (h + in_sc.forward(&prev)?)?;
        }

        let dims = Dims {
            batch: b,
            joints: jmax,
            heads: self.cfg.heads,
            head_dim: d / self.cfg.heads,
            relations: self.cfg.relation_classes(),
        };
        let (key_mask, valid) = if padded {
            let (m, v) = masks(rows, jmax, &self.device)?;
            (Some(m), Some(v))
        } else {
            (None, None)
        };
        let mut h = h;
        let f = match ops {
            Ops::Differentiable => {
                let tables = relation_tables(rows, &runs, jmax)?;
                let nl = self.layers.len();
                for (l, layer) in self.layers.iter().enumerate() {
                    let masks = drop.map(|m| m.layer(l, nl, b * jmax, d)).transpose()?;
                    h = layer.forward(
                        &h,
                        dims,
                        &tables,
                        key_mask.as_ref(),
                        &self.eye,
                        ops,
                        masks,
                    )?;
                }
                h = self.final_ln.forward(&h, ops)?;
                let g = fast::gelu_differentiable(&self.head1.forward(&h)?)?;
                self.head2.forward(&g)?
            }
            Ops::Fused => {
                let rels: Vec<Arc<RelIndex>> = rows.iter().map(|r| r.rel_index.clone()).collect();
                for layer in &self.layers {
                    h = layer.forward_fused(&h, dims, &rels, &self.eye)?;
                }
                h = self.final_ln.forward(&h, ops)?;
                let g = self.head1.forward_fused(&h, None, true)?;
                self.head2.forward_fused(&g, None, false)?
            }
        };
        let f = f.reshape((b, jmax, 3))?;
        let mut out = f.broadcast_mul(&c_out)?;
        if self.cfg.precondition {
            out = (out + x_t.broadcast_mul(&c_skip)?)?;
        }
        if let Some(rigid) = &self.rigid {
            out = rigid.apply(rows, &h, &out, valid.as_ref())?;
        }
        if let Some(v) = valid {
            out = out.broadcast_mul(&v)?;
        }
        Ok(out)
    }

    /// The bone input of every token, `[B·Jmax, BONE_INPUTS]`: for a node with a parent and
    /// a rest bone of at least [`BONE_FLOOR`], the bone it has in the naive clean estimate
    /// `x_t/√ᾱ_t` (in normalised units, `b = rest bone + σ_P·(x̃_j − x̃_parent)`), as
    /// - `e = 2·tanh((|b|/|rest bone| − 1)/2)`, its bounded relative length error;
    /// - `b/|b|`, its direction;
    /// - `u = e·|rest bone|/σ_P · b/|b|`, the move along the bone (in x units) that undoes it;
    /// - `Σ u` over the node and its ancestors: where the node goes when every bone above it
    ///   takes back its stretch and keeps its direction (an FK sum no 3-layer attention
    ///   stack computes exactly).
    ///
    /// Zeros elsewhere (roots, stub bones, padding). Near t = 0 this is the rigid-bone
    /// evidence the network needs to remove the last level's noise; at high noise it is
    /// noise and the timestep embedding lets the network ignore it. Built from tensor
    /// operations, so guidance gradients pass through it.
    fn bone_inputs(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        inv_sqrt_ab: Vec<f32>,
        jmax: usize,
    ) -> Result<Tensor, NetError> {
        let b = rows.len();
        let scale = self.cfg.bone_input_scale;
        let mut parent = Vec::with_capacity(b * jmax);
        let mut rest_bone = vec![0f32; b * jmax * 3];
        let mut inv_len = vec![0f32; b * jmax];
        let mut len_x = vec![0f32; b * jmax];
        let mut ancestors = vec![0f32; b * jmax * jmax];
        for (i, r) in rows.iter().enumerate() {
            let c = r.bones.as_ref().ok_or_else(|| NetError::Input {
                field: "rows",
                msg: "a rig was prepared by a model without the bone input".into(),
            })?;
            let n = r.n.min(jmax);
            for j in 0..jmax {
                let k = i * jmax + j;
                parent.push(
                    c.parent
                        .get(j)
                        .copied()
                        .flatten()
                        .map_or(k, |p| i * jmax + p) as u32,
                );
                if j < n {
                    rest_bone[k * 3..k * 3 + 3].copy_from_slice(&c.rest_bone[j]);
                    inv_len[k] = c.inv_len[j];
                    len_x[k] = c.len_x[j];
                    ancestors[k * jmax..k * jmax + n]
                        .copy_from_slice(&c.ancestors[j * r.n..j * r.n + n]);
                }
            }
        }
        let dev = &self.device;
        let n = b * jmax;
        let x = x_t
            .broadcast_mul(&Tensor::from_vec(inv_sqrt_ab, (b, 1, 1), dev)?)?
            .reshape((n, 3))?;
        let xp = x.index_select(&Tensor::from_vec(parent, n, dev)?, 0)?;
        let inv_len = Tensor::from_vec(inv_len, (n, 1), dev)?;
        let valid = inv_len.gt(0f32)?.to_dtype(DType::F32)?;
        let bone = (Tensor::from_vec(rest_bone, (n, 3), dev)? + ((x - xp)? * f64::from(scale))?)?;
        let len = (bone.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
        let err = ((((&len * &inv_len)? - 1.0)? * 0.5)?.tanh()? * 2.0)?.broadcast_mul(&valid)?;
        let dir = bone.broadcast_div(&len)?.broadcast_mul(&valid)?;
        let undo = dir.broadcast_mul(&(&err * Tensor::from_vec(len_x, (n, 1), dev)?)?)?;
        let chain = Tensor::from_vec(ancestors, (b, jmax, jmax), dev)?
            .matmul(&undo.reshape((b, jmax, 3))?)?
            .reshape((n, 3))?;
        Ok(Tensor::cat(&[&err, &dir, &undo, &chain], 1)?)
    }

    /// The rigid-fit input of every token, `[B·Jmax, RIGID_INPUTS]`. Per row, R is the
    /// rotation of the best rigid fit of the rest pose P onto the naive clean estimate
    /// `P + σ_P·x̃` (`x̃ = x_t/√ᾱ_t`; [`crate::data::rigid::fit_rigid`]), and `a_j = P_j − P̄`
    /// is node j's rest place about the rest centroid. The input is, in x units:
    /// - `(Rᵀ − I)·a_j/σ_P + Rᵀ·(x̃_j − mean x̃)`, scaled by `c_in·√ᾱ_t` (so it has x_t's
    ///   scale): the node's noisy offset with the fitted turn taken out, the articulation
    ///   the pose has in the rest pose's own frame;
    /// - `(R − I)·a_j/σ_P`: where the fitted turn alone moves the node.
    ///
    /// Zeros for padding. Why: `fall_mode_check --augmented` shows that the network keeps a
    /// rolled pose of a training skeleton to t 80 but loses an unseen skeleton's roll by t
    /// 65, so it reads a whole-body turn from skeleton-specific cues. The fit reads it the
    /// same way for every skeleton. R is a constant of the gradient (guidance differentiates
    /// through the rotated offsets, not through the fit itself).
    fn rigid_inputs(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        inv_sqrt_ab: &[f32],
        c_in: &[f32],
        jmax: usize,
    ) -> Result<Tensor, NetError> {
        use glam::{Mat3, Vec3};
        let b = rows.len();
        let sigma = self.cfg.rigid_input_scale;
        let xs: Vec<f32> = x_t.flatten_all()?.to_vec1()?;
        let mut rot = vec![0f32; b * 9];
        let mut turned = vec![0f32; b * jmax * 3];
        let mut moved = vec![0f32; b * jmax * 3];
        let mut mean_weight = vec![0f32; b * jmax];
        let mut scale = vec![0f32; b];
        for (i, r) in rows.iter().enumerate() {
            let n = r.n.min(jmax);
            let fit = r.rigid_rest.as_ref().ok_or_else(|| NetError::Input {
                field: "rows",
                msg: "a rig was prepared by a model without the rigid-fit input".into(),
            })?;
            let pose: Vec<Vec3> = r.rest[..n]
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    let k = (i * jmax + j) * 3;
                    Vec3::from_array(*p)
                        + Vec3::from_slice(&xs[k..k + 3]) * (sigma * inv_sqrt_ab[i])
                })
                .collect();
            let (m, _) = fit.fit(&pose);
            // Row-major R, so that a row vector times it is Rᵀ applied to the vector.
            for (row, col) in (0..3).flat_map(|a| (0..3).map(move |c| (a, c))) {
                rot[i * 9 + row * 3 + col] = m.col(col)[row];
            }
            let back: Mat3 = m.transpose();
            for (j, a) in fit.arms()[..n].iter().enumerate() {
                let k = (i * jmax + j) * 3;
                turned[k..k + 3].copy_from_slice(&((back * *a - *a) / sigma).to_array());
                moved[k..k + 3].copy_from_slice(&((m * *a - *a) / sigma).to_array());
                mean_weight[i * jmax + j] = 1.0 / n as f32;
            }
            scale[i] = c_in[i] / inv_sqrt_ab[i];
        }
        let dev = &self.device;
        let col = |v: Vec<f32>| Tensor::from_vec(v, (b, 1, 1), dev);
        let x = x_t.broadcast_mul(&col(inv_sqrt_ab.to_vec())?)?;
        let weight = Tensor::from_vec(mean_weight, (b, jmax, 1), dev)?;
        let mean = x.broadcast_mul(&weight)?.sum_keepdim(1)?;
        let valid = weight.gt(0f32)?.to_dtype(DType::F32)?;
        let centred = x.broadcast_sub(&mean)?.broadcast_mul(&valid)?;
        let rotated = centred.matmul(&Tensor::from_vec(rot, (b, 3, 3), dev)?)?;
        let turned = (rotated + Tensor::from_vec(turned, (b, jmax, 3), dev)?)?
            .broadcast_mul(&col(scale)?)?;
        let moved = Tensor::from_vec(moved, (b, jmax, 3), dev)?;
        Ok(Tensor::cat(&[&turned, &moved], 2)?.reshape((b * jmax, RIGID_INPUTS))?)
    }

    /// The fused forward as `shards` concurrent single-threaded forwards over contiguous
    /// groups of rows, concatenated back in order. Rows are independent, so this changes no
    /// result; it replaces ~20 thread hand-offs per forward (each GEMM, attention and
    /// element-wise pass split across the cores) by one, and keeps both cores busy on the
    /// small products (a few hundred tokens × 128) that a split GEMM cannot fill.
    fn forward_sharded(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        t: &Tensor,
        prev: Option<&Tensor>,
        shards: usize,
    ) -> Result<Tensor, NetError> {
        let b = rows.len();
        let bounds: Vec<(usize, usize)> = (0..shards)
            .map(|s| (s * b / shards, (s + 1) * b / shards))
            .collect();
        let parts: Vec<Result<Tensor, NetError>> = bounds
            .par_iter()
            .map(|&(lo, hi)| {
                fast::serial(|| {
                    let prev = prev.map(|p| p.narrow(0, lo, hi - lo)).transpose()?;
                    self.forward_with(
                        &rows[lo..hi],
                        &x_t.narrow(0, lo, hi - lo)?,
                        &t.narrow(0, lo, hi - lo)?,
                        prev.as_ref(),
                        Ops::Fused,
                    )
                })
            })
            .collect();
        let parts = parts.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(Tensor::cat(&parts, 0)?)
    }

    fn check_inputs(
        &self,
        rows: &[&PreparedRig],
        x_t: &Tensor,
        t: &Tensor,
        prev: Option<&Tensor>,
    ) -> Result<(usize, usize), NetError> {
        let input = |field: &'static str, msg: String| NetError::Input { field, msg };
        if rows.is_empty() {
            return Err(input("rows", "a batch needs at least one row".into()));
        }
        let (b, jmax, c) = x_t
            .dims3()
            .map_err(|_| input("x_t", format!("shape {:?} is not [B, Jmax, 3]", x_t.dims())))?;
        if b != rows.len() || c != 3 {
            return Err(input(
                "x_t",
                format!(
                    "shape {:?} does not match {} rows × Jmax × 3",
                    x_t.dims(),
                    rows.len()
                ),
            ));
        }
        if x_t.dtype() != DType::F32 {
            return Err(input("x_t", format!("dtype {:?} is not f32", x_t.dtype())));
        }
        if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.n > jmax) {
            return Err(input(
                "x_t",
                format!("row {i} has {} nodes but Jmax is {jmax}", r.n),
            ));
        }
        if t.dims() != [b] {
            return Err(input("t", format!("shape {:?} is not [{b}]", t.dims())));
        }
        if !matches!(t.dtype(), DType::F32 | DType::U32) {
            return Err(input(
                "t",
                format!("dtype {:?} is not f32 or u32", t.dtype()),
            ));
        }
        if let Some(p) = prev {
            if self.in_sc.is_none() {
                return Err(input(
                    "prev",
                    "the model has no self-conditioning input".into(),
                ));
            }
            if p.dims() != x_t.dims() || p.dtype() != DType::F32 {
                return Err(input(
                    "prev",
                    format!(
                        "{:?} {:?} is not f32 of x_t's shape {:?}",
                        p.dtype(),
                        p.dims(),
                        x_t.dims()
                    ),
                ));
            }
        }
        Ok((b, jmax))
    }

    /// The rig part of every token, `[B or 1, Jmax, d]`.
    fn rig_tokens(
        &self,
        rows: &[&PreparedRig],
        runs: &[(usize, usize)],
        jmax: usize,
    ) -> Result<Tensor, NetError> {
        let d = self.cfg.d_model;
        if let [(start, _)] = runs {
            let r = rows[*start];
            return Ok(r.token.pad_with_zeros(0, 0, jmax - r.n)?.unsqueeze(0)?);
        }
        let parts = runs
            .iter()
            .map(|&(start, len)| {
                let r = rows[start];
                r.token
                    .pad_with_zeros(0, 0, jmax - r.n)?
                    .unsqueeze(0)?
                    .broadcast_as((len, jmax, d))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Tensor::cat(&parts, 0)?)
    }
}

/// Consecutive rows sharing one `PreparedRig` (by address): `(first row, count)`.
fn runs_of(rows: &[&PreparedRig]) -> Vec<(usize, usize)> {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        match runs.last_mut() {
            Some((s, len)) if std::ptr::eq(rows[*s], *r) => *len += 1,
            _ => runs.push((i, 1)),
        }
    }
    runs
}

fn relation_tables(
    rows: &[&PreparedRig],
    runs: &[(usize, usize)],
    jmax: usize,
) -> Result<RelTables, NetError> {
    let pad = |t: &Tensor, n: usize| -> candle_core::Result<Tensor> {
        t.pad_with_zeros(0, 0, jmax - n)?
            .pad_with_zeros(2, 0, jmax - n)
    };
    if let [(start, _)] = runs {
        let r = rows[*start];
        return Ok(RelTables::Shared {
            query: pad(&r.rel_query, r.n)?,
            key: pad(&r.rel_key, r.n)?,
        });
    }
    let mut q = Vec::with_capacity(rows.len());
    let mut k = Vec::with_capacity(rows.len());
    for &(start, len) in runs {
        let r = rows[start];
        let (pq, pk) = (
            pad(&r.rel_query, r.n)?.unsqueeze(0)?,
            pad(&r.rel_key, r.n)?.unsqueeze(0)?,
        );
        let shape = (len, pq.dim(1)?, pq.dim(2)?, pq.dim(3)?);
        q.push(pq.broadcast_as(shape)?);
        k.push(pk.broadcast_as(shape)?);
    }
    Ok(RelTables::Stacked {
        query: Tensor::cat(&q, 0)?,
        key: Tensor::cat(&k, 0)?,
    })
}

/// `[B, 1, 1, Jmax]` additive key mask and `[B, Jmax, 1]` validity mask.
fn masks(
    rows: &[&PreparedRig],
    jmax: usize,
    device: &Device,
) -> Result<(Tensor, Tensor), NetError> {
    let b = rows.len();
    let mut key = vec![0f32; b * jmax];
    let mut valid = vec![1f32; b * jmax];
    for (i, r) in rows.iter().enumerate() {
        for j in r.n..jmax {
            key[i * jmax + j] = MASKED;
            valid[i * jmax + j] = 0.0;
        }
    }
    Ok((
        Tensor::from_vec(key, (b, 1, 1, jmax), device)?,
        Tensor::from_vec(valid, (b, jmax, 1), device)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// A one-layer, width-16 model without features, with the given bone-input and
    /// rigid-fit-input scales (0 = off).
    fn tiny_model(bone: f32, rigid: f32, seed: u64) -> (Denoiser, VarMap) {
        let cfg = DenoiserConfig {
            d_model: 16,
            layers: 1,
            heads: 2,
            ffn: 16,
            feature_dim: 0,
            bone_input_scale: bone,
            rigid_input_scale: rigid,
            ..DenoiserConfig::default()
        };
        let varmap = VarMap::new();
        let model = Denoiser::new(
            super::super::init::seeded(&varmap, seed, &Device::Cpu),
            &cfg,
        )
        .expect("model");
        (model, varmap)
    }

    #[test]
    fn rigid_input_reads_the_turn_and_the_articulation_apart() {
        use glam::{Quat, Vec3};
        let sigma = 0.1f32;
        let (model, _vm) = tiny_model(0.0, sigma, 2);
        let rest = [
            [0.0, 0.5, 0.0],
            [0.0, 0.5, 0.4],
            [0.1, 0.0, 0.0],
            [-0.1, 0.0, 0.4],
            [0.0, 0.8, 0.5],
        ];
        let parents = [None, Some(0), Some(0), Some(1), Some(1)];
        let cond = RigCondition::new(&rest, &vec![vec![]; 5], &parents, &Device::Cpu).unwrap();
        let prep = model.prepare(&cond).unwrap();
        let rest: Vec<Vec3> = rest.iter().map(|p| Vec3::from_array(*p)).collect();
        let rc = crate::data::rigid::centroid(&rest);
        // x_t of a pose (padded to 6 nodes) whose naive estimate is the pose itself.
        let x_of = |pose: &[Vec3]| -> Tensor {
            let mut x = vec![0f32; 18];
            for (j, (p, r)) in pose.iter().zip(&rest).enumerate() {
                x[j * 3..j * 3 + 3].copy_from_slice(&((*p - *r) / sigma).to_array());
            }
            Tensor::from_vec(x, (1, 6, 3), &Device::Cpu).unwrap()
        };
        let inputs = |pose: &[Vec3]| -> Vec<Vec<f32>> {
            model
                .rigid_inputs(&[&prep], &x_of(pose), &[1.0], &[0.5], 6)
                .unwrap()
                .to_vec2()
                .unwrap()
        };
        // A pure roll of 1.2 rad: the move part is the whole offset, the articulation none.
        let q = Quat::from_rotation_z(1.2);
        let rolled: Vec<Vec3> = rest.iter().map(|p| q * (*p - rc) + rc).collect();
        let v = inputs(&rolled);
        for (j, (p, r)) in rolled.iter().zip(&rest).enumerate() {
            let want = (*p - *r) / sigma;
            assert!(
                Vec3::from_slice(&v[j][3..6]).abs_diff_eq(want, 1e-3),
                "node {j}: {:?} against {want}",
                v[j]
            );
            assert!(
                v[j][..3].iter().all(|e| e.abs() < 1e-3),
                "node {j}: {:?}",
                v[j]
            );
        }
        assert!(v[5].iter().all(|&e| e == 0.0), "padding reads nothing");
        // A bent pose reads the same articulation however the whole body turns and shifts,
        // and the articulation part is scaled by c_in·√ᾱ (here 0.5).
        let mut bent = rest.clone();
        bent[4] += Vec3::new(0.05, -0.03, 0.02);
        bent[2] += Vec3::new(-0.02, 0.0, 0.04);
        let q2 = Quat::from_euler(glam::EulerRot::XYZ, 1.4, -0.3, 0.7);
        let turned: Vec<Vec3> = bent
            .iter()
            .map(|p| q2 * (*p - rc) + rc + Vec3::new(0.2, 0.1, -0.3))
            .collect();
        let (a, b) = (inputs(&bent), inputs(&turned));
        for j in 0..5 {
            let (a, b) = (Vec3::from_slice(&a[j][..3]), Vec3::from_slice(&b[j][..3]));
            assert!(a.abs_diff_eq(b, 1e-3), "node {j}: {a} against {b}");
        }
        assert!(
            Vec3::from_slice(&a[4][..3]).length() > 0.1,
            "the bend is read"
        );
    }

    #[test]
    fn bone_input_reads_the_stretch_of_each_bone_and_nothing_at_roots() {
        let sigma = 0.1f32;
        let (model, _vm) = tiny_model(sigma, 0.0, 1);
        // A chain 0 -> 1 -> 2 along +Y with 0.2 bones, and a 0.001 stub 2 -> 3.
        let rest = [
            [0.0, 0.0, 0.0],
            [0.0, 0.2, 0.0],
            [0.0, 0.4, 0.0],
            [0.0, 0.401, 0.0],
        ];
        let parents = [None, Some(0), Some(1), Some(2)];
        let cond = RigCondition::new(&rest, &vec![vec![]; 4], &parents, &Device::Cpu).unwrap();
        let prep = model.prepare(&cond).unwrap();
        // Node 1 moves up 0.02 (0.2 σ): bone 1 is 10 % long, bone 2 10 % short. Padded to 5.
        let mut x = vec![0f32; 15];
        x[4] = 0.02 / sigma;
        let x = Tensor::from_vec(x, (1, 5, 3), &Device::Cpu).unwrap();
        let ab0 = model.schedule().alpha_bar_frac(0.0).unwrap();
        let inv = vec![(1.0 / ab0.sqrt()) as f32];
        let inputs = model.bone_inputs(&[&prep], &x, inv, 5).unwrap();
        let v: Vec<Vec<f32>> = inputs.to_vec2().unwrap();
        let ab = model.schedule().alpha_bar(Some(0)).unwrap() as f32;
        let stretch = (0.2 + 0.02 / ab.sqrt()) / 0.2 - 1.0;
        assert!(
            (v[1][0] - 2.0 * (stretch / 2.0).tanh()).abs() < 1e-4,
            "{:?}",
            v[1]
        );
        assert!(v[2][0] < -0.09, "the next bone is short: {:?}", v[2]);
        assert!((v[1][2] - 1.0).abs() < 1e-5, "the bone points along +Y");
        // Undoing it moves node 1 down by about the stretch, in x units.
        assert!((v[1][5] - v[1][0] * 0.2 / sigma).abs() < 1e-4);
        // The chain sum: node 2 inherits node 1's move and adds its own (opposite) one.
        assert!((v[1][8] - v[1][5]).abs() < 1e-6);
        assert!((v[2][8] - (v[1][5] + v[2][5])).abs() < 1e-5, "{:?}", v[2]);
        for row in [0, 4] {
            assert!(
                v[row].iter().all(|&e| e == 0.0),
                "row {row} is a root or pad"
            );
        }
        assert!(
            v[3][..8].iter().all(|&e| e == 0.0),
            "the stub bone has no input of its own"
        );
    }
}
