//! Energy guidance (DESIGN.md §4, paper "Sampling with sparse constraints").
//!
//! At every step of a guided plan, with x = Pᵗ:
//!
//! ```text
//! g      = ∇ₓ E(f(x, t))            (through the network)
//! P̂ᵗ     = x − clip(s·g)
//! x_next = step(x, f(P̂ᵗ, t))          (paper: a_t Pᵗ + b_t f(P̂ᵗ) + σ_t z)
//! ```
//!
//! `clip` follows Motion Modes: the guidance displacement of a row is rescaled so that its
//! norm never exceeds `max_ratio` times the norm of that row's unguided update
//! `step_mean(x, f(x)) − x`. Far from the data the network makes large moves and guidance
//! may follow; near the end both shrink together, so guidance cannot throw a pose off the
//! learned manifold in one step.
//!
//! E, per row, in the network's normalised offset space (x0 = offset / σ_P):
//!
//! ```text
//! E = Σ_handles w_h · |x̂0[node_h] − target_h|²
//!   + w_b · Σ_bones ((|p_i − p_j| − L_ij) / L_ij)²,   p = rest + σ_P · x̂0
//! ```
//!
//! A pin is a handle whose target is the node's current offset.
//!
//! [`GradientPath::Input`] replaces the first two lines for bone terms: P̂ᵗ is x with the
//! bones of the pose x / √ᾱₜ moved towards their rest lengths ([`BoneTerm::projection`]),
//! scaled back by √ᾱₜ and clipped the same way. That takes the network's Jacobian as
//! `I / √ᾱₜ`, which holds where the bone-length guidance of plain sampling acts: in the last
//! low-noise moves the network passes its input's bone noise through to x̂0
//! (models/MODEL_CARD.md, "Why the bone error is high"). Such a move costs no differentiable
//! forward and backward, only the shared forward.

use candle_core::{Device, Tensor};

use super::DiffusionError;

/// Largest number of handles or bones accepted in one guidance spec.
pub const MAX_TERMS: usize = 4096;

/// One handle: drive `node`'s predicted x0 offset towards `target`.
#[derive(Clone, Debug, PartialEq)]
pub struct Handle {
    /// Node index in the rig.
    pub node: usize,
    /// Target normalised offset (x0 space: (position − rest) / σ_P, normalised frame).
    pub target: [f32; 3],
    /// Weight (≥ 0).
    pub weight: f32,
}

/// The optional bone-length term.
#[derive(Clone, Debug, PartialEq)]
pub struct BoneTerm {
    /// Node pairs whose rest distance should be kept (usually (node, parent)).
    pub pairs: Vec<(usize, usize)>,
    /// Weight of the summed squared relative length errors.
    pub weight: f32,
    /// σ_P of the model, mapping x0 back to normalised positions.
    pub sigma_p: f32,
}

/// Jacobi passes of [`BoneTerm::projection`]: each bone's correction is shared with its
/// neighbours', so one pass leaves part of the error; eight remove nearly all of it.
const PROJECTION_PASSES: usize = 8;

impl BoneTerm {
    /// The displacement, in x0 units (offset / σ_P, `n × 3` row-major), that moves the pose
    /// `x0` towards the rest lengths of this term's bones: each pass moves both ends of every
    /// bone along it by half its length error times `strength` (clamped to 1), averaged over
    /// the bones at each node (position-based dynamics, a Gauss–Newton step per bone).
    pub fn projection(&self, x0: &[f32], rest: &[[f32; 3]], strength: f32) -> Vec<f32> {
        let n = rest.len().min(x0.len() / 3);
        let rate = strength.clamp(0.0, 1.0);
        let mut p: Vec<[f32; 3]> = (0..n)
            .map(|k| std::array::from_fn(|c| rest[k][c] + self.sigma_p * x0[k * 3 + c]))
            .collect();
        let start = p.clone();
        for _ in 0..PROJECTION_PASSES {
            let mut corr = vec![[0f32; 3]; n];
            let mut count = vec![0u32; n];
            for &(i, j) in &self.pairs {
                if i >= n || j >= n {
                    continue;
                }
                let len = dist(&rest[i], &rest[j]);
                let cur = dist(&p[i], &p[j]);
                if len <= 0.0 || cur <= 1e-9 {
                    continue;
                }
                let f = 0.5 * (cur - len) / cur;
                for c in 0..3 {
                    let d = f * (p[i][c] - p[j][c]);
                    corr[i][c] -= d;
                    corr[j][c] += d;
                }
                count[i] += 1;
                count[j] += 1;
            }
            for k in 0..n {
                if count[k] > 0 {
                    for c in 0..3 {
                        p[k][c] += rate * corr[k][c] / count[k] as f32;
                    }
                }
            }
        }
        let mut out = vec![0f32; x0.len()];
        for k in 0..n {
            for c in 0..3 {
                out[k * 3 + c] = (p[k][c] - start[k][c]) / self.sigma_p;
            }
        }
        out
    }
}

/// The bone-length guidance strength of plain sampling when the caller does not choose one.
///
/// The last sampling step is the network's x̂0 from a pose that still carries the lowest
/// level's noise, and most of that noise's bone-length error passes through the network
/// (`models/examples/last_step_check.rs`). Guiding the last moves towards the rest bone
/// lengths removes most of it. Since session 12 the guidance projects the input's bones
/// ([`GradientPath::Input`]): on the dev split (fs9s1 weights) the raw bone-length error
/// falls from 3.78 % to 1.43 % with DDPM-100 and from 3.25 % to 1.97 % with DDIM-25 at η 1,
/// with the FSD unchanged, at no cost in speed. The gradient through the network
/// (DESIGN.md §4), the default in sessions 6–11, gave 2.12 % and 1.93 % at 2.5 times the
/// DDIM-25 time (`models/MODEL_CARD.md`, `models/BENCHMARKS.md`).
pub const DEFAULT_BONE_GUIDANCE: f32 = 1.0;

/// The largest bone-length guidance strength accepted.
pub const MAX_BONE_GUIDANCE: f32 = 8.0;

/// Bone-length guidance of plain sampling runs on this many moves at the end of the plan.
pub const BONE_GUIDANCE_MOVES: usize = 3;

/// Bone-length guidance displacement ≤ this × the unguided update (the Motion Modes clip).
const BONE_GUIDANCE_MAX_RATIO: f32 = 2.0;

/// Bones shorter than this (normalised units) are not kept by [`BoneTerm::rest_bones`].
const MIN_BONE_LENGTH: f32 = 1e-6;

impl BoneTerm {
    /// The term that keeps every (node, parent) bone of non-zero rest length, at `weight`;
    /// `None` when the rig has no such bone.
    pub fn rest_bones(
        rest: &[[f32; 3]],
        parents: &[Option<usize>],
        sigma_p: f32,
        weight: f32,
    ) -> Option<BoneTerm> {
        let pairs: Vec<(usize, usize)> = parents
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|p| (i, p)))
            .filter(|&(i, p)| match (rest.get(i), rest.get(p)) {
                (Some(a), Some(b)) => dist(a, b) > MIN_BONE_LENGTH,
                _ => false,
            })
            .collect();
        (!pairs.is_empty()).then_some(BoneTerm {
            pairs,
            weight,
            sigma_p,
        })
    }
}

/// Where a guided move takes the gradient of the energy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GradientPath {
    /// Through the network, `∇ₓ E(f(x, t))` (paper, DESIGN.md §4): one differentiable
    /// forward and one backward per guided move, on top of the shared forward.
    #[default]
    Network,
    /// At the input: the bones of x / √ᾱₜ projected towards their rest lengths, the
    /// network's Jacobian taken as `I / √ᾱₜ`, as it nearly is at the lowest noise levels. A
    /// guided move then costs what a plain one does. Bone terms only: a spec with handles is
    /// refused.
    Input,
}

/// A guidance specification for one job (applies to each of its rows).
#[derive(Clone, Debug, PartialEq)]
pub struct Guidance {
    /// Handle and pin targets.
    pub handles: Vec<Handle>,
    /// Optional bone-length preservation.
    pub bones: Option<BoneTerm>,
    /// s: the step along −∇E before clipping.
    pub scale: f32,
    /// Largest ratio of the guidance displacement's norm to the unguided update's norm.
    pub max_ratio: f32,
    /// Also impute: in every update, replace the handle nodes' x̂0 by their targets
    /// (inpainting-style). The state then carries the handles, the network moves the rest of
    /// the body to match them in the following steps, and the final pose meets them. Without
    /// it, the clipped gradient alone may stop short of a far target.
    pub impute: bool,
    /// Guide only the last this many moves of the plan (every move when `None`). Bone-length
    /// guidance of plain sampling needs only the last low-noise moves, where the leftover
    /// noise would otherwise pass through to the pose; each guided move costs a forward and a
    /// backward more. Counting moves, not timesteps, keeps coarse DDIM plans guided too.
    pub last_moves: Option<usize>,
    /// Where the energy's gradient is taken.
    pub gradient: GradientPath,
}

impl Guidance {
    /// Bone-length guidance of plain sampling at `strength` (0..=[`MAX_BONE_GUIDANCE`]) over
    /// the last [`BONE_GUIDANCE_MOVES`] moves: it keeps every (node, parent) bone of non-zero
    /// rest length, projecting the input's bones ([`GradientPath::Input`]; set `gradient` to
    /// [`GradientPath::Network`] for the gradient through the network). `None` when
    /// `strength` is 0 or the rig has no such bone.
    pub fn bone_lengths(
        rest: &[[f32; 3]],
        parents: &[Option<usize>],
        sigma_p: f32,
        strength: f32,
    ) -> Result<Option<Guidance>, DiffusionError> {
        if !(strength.is_finite() && (0.0..=MAX_BONE_GUIDANCE).contains(&strength)) {
            return Err(DiffusionError::Input {
                field: "bone_guidance",
                msg: format!("{strength} is not in [0, {MAX_BONE_GUIDANCE}]"),
            });
        }
        if strength == 0.0 {
            return Ok(None);
        }
        Ok(
            BoneTerm::rest_bones(rest, parents, sigma_p, 1.0).map(|bones| Guidance {
                handles: Vec::new(),
                bones: Some(bones),
                scale: strength,
                max_ratio: BONE_GUIDANCE_MAX_RATIO,
                impute: false,
                last_moves: Some(BONE_GUIDANCE_MOVES),
                gradient: GradientPath::Input,
            }),
        )
    }

    /// Checks the spec against a rig of `n` nodes with the given rest positions.
    pub fn validate(&self, rest: &[[f32; 3]]) -> Result<(), DiffusionError> {
        let n = rest.len();
        let bad = |field: &'static str, msg: String| Err(DiffusionError::Input { field, msg });
        if self.gradient == GradientPath::Input && !self.handles.is_empty() {
            return bad(
                "guidance.gradient",
                "the input path keeps bone lengths only; handles need the network path".into(),
            );
        }
        if self.handles.len() > MAX_TERMS {
            return bad(
                "guidance.handles",
                format!("{} exceed {MAX_TERMS}", self.handles.len()),
            );
        }
        for (i, h) in self.handles.iter().enumerate() {
            if h.node >= n {
                return bad(
                    "guidance.handles",
                    format!("handle {i}: node {} ≥ {n}", h.node),
                );
            }
            if h.target.iter().any(|v| !v.is_finite()) {
                return bad(
                    "guidance.handles",
                    format!("handle {i}: target is not finite"),
                );
            }
            if !(h.weight.is_finite() && h.weight >= 0.0) {
                return bad(
                    "guidance.handles",
                    format!("handle {i}: weight {}", h.weight),
                );
            }
        }
        if let Some(b) = &self.bones {
            if b.pairs.len() > MAX_TERMS {
                return bad(
                    "guidance.bones",
                    format!("{} pairs exceed {MAX_TERMS}", b.pairs.len()),
                );
            }
            if !(b.weight.is_finite() && b.weight >= 0.0) {
                return bad("guidance.bones.weight", format!("{}", b.weight));
            }
            if !(b.sigma_p.is_finite() && b.sigma_p > 0.0) {
                return bad("guidance.bones.sigma_p", format!("{}", b.sigma_p));
            }
            for (k, &(i, j)) in b.pairs.iter().enumerate() {
                let (Some(pi), Some(pj)) = (rest.get(i), rest.get(j)) else {
                    return bad(
                        "guidance.bones",
                        format!("pair {k}: ({i}, {j}) out of 0..{n}"),
                    );
                };
                if dist(pi, pj) <= 1e-9 {
                    return bad("guidance.bones", format!("pair {k}: rest length is zero"));
                }
            }
        }
        if !(self.scale.is_finite() && self.scale >= 0.0) {
            return bad(
                "guidance.scale",
                format!("{} must be finite and ≥ 0", self.scale),
            );
        }
        if !(self.max_ratio.is_finite() && self.max_ratio > 0.0) {
            return bad(
                "guidance.max_ratio",
                format!("{} must be finite and > 0", self.max_ratio),
            );
        }
        Ok(())
    }

    /// Overwrites the handle nodes of one row's x̂0 (`n×3` offsets) with their targets (the
    /// weighted mean target where several handles share a node), when [`Guidance::impute`]
    /// is set. Nodes were validated against the rig when the job was built.
    pub(crate) fn impute_into(&self, x0: &mut [f32]) {
        if !self.impute {
            return;
        }
        let mut acc: Vec<(usize, [f32; 4])> = Vec::new();
        for h in self.handles.iter().filter(|h| h.weight > 0.0) {
            let i = match acc.iter().position(|(n, _)| *n == h.node) {
                Some(i) => i,
                None => {
                    acc.push((h.node, [0.0; 4]));
                    acc.len() - 1
                }
            };
            let a = &mut acc[i].1;
            for (ak, tk) in a.iter_mut().zip(&h.target) {
                *ak += h.weight * tk;
            }
            a[3] += h.weight;
        }
        for (node, a) in acc {
            if let Some(slot) = x0.get_mut(node * 3..node * 3 + 3) {
                for (sk, ak) in slot.iter_mut().zip(&a) {
                    *sk = ak / a[3];
                }
            }
        }
    }

    /// E of one pose (`x0`: n×3 offsets) evaluated on the host; used by tests and callers
    /// that report constraint error.
    pub fn energy(&self, x0: &[f32], rest: &[[f32; 3]]) -> f32 {
        let at = |i: usize| [x0[3 * i], x0[3 * i + 1], x0[3 * i + 2]];
        let mut e = 0.0;
        for h in &self.handles {
            let p = at(h.node);
            e += h.weight * (0..3).map(|k| (p[k] - h.target[k]).powi(2)).sum::<f32>();
        }
        if let Some(b) = &self.bones {
            for &(i, j) in &b.pairs {
                let l = dist(&rest[i], &rest[j]);
                let (xi, xj) = (at(i), at(j));
                let pi: [f32; 3] = std::array::from_fn(|k| rest[i][k] + b.sigma_p * xi[k]);
                let pj: [f32; 3] = std::array::from_fn(|k| rest[j][k] + b.sigma_p * xj[k]);
                e += b.weight * ((dist(&pi, &pj) - l) / l).powi(2);
            }
        }
        e
    }
}

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// One guided row of a batch: its guidance and rest pose.
pub(crate) struct GuidedRow<'a> {
    pub guidance: &'a Guidance,
    pub rest: &'a [[f32; 3]],
}

/// The summed energy of a guided batch, differentiable with respect to `x0`
/// (`[B, Jmax, 3]`).
pub(crate) fn batch_energy(
    x0: &Tensor,
    rows: &[GuidedRow<'_>],
    jmax: usize,
    device: &Device,
) -> Result<Tensor, DiffusionError> {
    let b = rows.len();
    let mut w = vec![0f32; b * jmax * 3];
    let mut tgt = vec![0f32; b * jmax * 3];
    // Several handles on one node combine into their weighted mean target: same gradient.
    for (r, row) in rows.iter().enumerate() {
        let mut acc = vec![[0f32; 4]; jmax];
        for h in &row.guidance.handles {
            // Nodes were validated against the rig (n ≤ jmax) when the job was built.
            let Some(a) = acc.get_mut(h.node) else {
                continue;
            };
            for (ak, tk) in a.iter_mut().zip(&h.target) {
                *ak += h.weight * tk;
            }
            a[3] += h.weight;
        }
        for (j, a) in acc.iter().enumerate() {
            if a[3] > 0.0 {
                for k in 0..3 {
                    let p = (r * jmax + j) * 3 + k;
                    w[p] = a[3];
                    tgt[p] = a[k] / a[3];
                }
            }
        }
    }
    let shape = (b, jmax, 3);
    let w = Tensor::from_vec(w, shape, device)?;
    let tgt = Tensor::from_vec(tgt, shape, device)?;
    let mut energy = x0.sub(&tgt)?.sqr()?.mul(&w)?.sum_all()?;

    let (mut ii, mut jj, mut rd, mut sig, mut len, mut wb) = (
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
    );
    for (r, row) in rows.iter().enumerate() {
        if let Some(bt) = &row.guidance.bones {
            for &(i, j) in &bt.pairs {
                let l = dist(&row.rest[i], &row.rest[j]);
                ii.push((r * jmax + i) as u32);
                jj.push((r * jmax + j) as u32);
                rd.extend((0..3).map(|k| row.rest[i][k] - row.rest[j][k]));
                sig.push(bt.sigma_p);
                len.push(l);
                wb.push(bt.weight);
            }
        }
    }
    if !ii.is_empty() {
        let nb = ii.len();
        let flat = x0.reshape((b * jmax, 3))?;
        let xi = flat.index_select(&Tensor::from_vec(ii, nb, device)?, 0)?;
        let xj = flat.index_select(&Tensor::from_vec(jj, nb, device)?, 0)?;
        let d = xi
            .sub(&xj)?
            .broadcast_mul(&Tensor::from_vec(sig, (nb, 1), device)?)?
            .add(&Tensor::from_vec(rd, (nb, 3), device)?)?;
        let l = Tensor::from_vec(len, nb, device)?;
        let cur = (d.sqr()?.sum(1)? + 1e-12)?.sqrt()?;
        let rel = cur.sub(&l)?.div(&l)?;
        let e_b = rel
            .sqr()?
            .mul(&Tensor::from_vec(wb, nb, device)?)?
            .sum_all()?;
        energy = (energy + e_b)?;
    }
    Ok(energy)
}
