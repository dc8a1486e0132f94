//! Fused CPU kernels for the inference path ([`super::Ops::Fused`]).
//!
//! Profiling the plain candle forward on this 2-core machine showed the matrix products at
//! only ~15% of the time: candle's scalar `tanhf` GELU (~30%), spin-waiting in its
//! element-wise thread pool, and per-op allocation took the rest. These kernels cut a layer
//! from ~30 tensor ops to 7:
//!
//! - [`linear`]: `y = x·Wᵀ + b (+ residual) (→ GELU)` as one GEMM that accumulates onto a
//!   destination pre-filled with the bias (and residual), with the GELU applied in place.
//! - [`attention`]: skeletal attention for all rows and heads from the fused
//!   `[q | k | v | q·Eq | k·Ek]` projection, reading each rig's relation classes from its
//!   compact index table — no one-hot products, no `[B, H, J, J]` intermediates.
//!
//! They have no backward pass (candle custom ops without `bwd`); training uses
//! [`super::Ops::Differentiable`]. Tests check both paths agree.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::NetError;

/// Below this many output values an element-wise pass runs on one thread.
const PAR_MIN: usize = 1 << 15;

/// The relation classes of every ordered node pair of one rig, row-major n×n:
/// `[hop class, edge class]` as indices into the R relation embeddings.
#[derive(Debug)]
pub(crate) struct RelIndex {
    n: usize,
    relations: usize,
    classes: Vec<[u8; 2]>,
}

impl RelIndex {
    /// Checks that there are n² pairs and every class is below `relations` (the kernel
    /// relies on this to index without bounds checks).
    pub(crate) fn new(n: usize, relations: usize, classes: Vec<[u8; 2]>) -> Result<Self, NetError> {
        let ok = classes.len() == n * n
            && classes
                .iter()
                .all(|c| usize::from(c[0]) < relations && usize::from(c[1]) < relations);
        if !ok {
            return Err(NetError::Input {
                field: "relations",
                msg: format!(
                    "relation index of {n} nodes is inconsistent with {relations} classes"
                ),
            });
        }
        Ok(Self {
            n,
            relations,
            classes,
        })
    }
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: expected f32 storage");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{what}: expected a contiguous layout");
    };
    Ok(&v[a..b])
}

fn threads() -> usize {
    candle_core::utils::get_num_threads()
}

/// `a·b + c`: one fused instruction in the FMA builds (`F = true`), plain otherwise (where
/// `mul_add` would fall back to a slow software routine).
#[inline(always)]
fn fmadd<const F: bool>(a: f32, b: f32, c: f32) -> f32 {
    if F { a.mul_add(b, c) } else { a * b + c }
}

/// Fast GELU (tanh form, as candle's `gelu`): `0.5·x·(1 + tanh(u))` with
/// `u = √(2/π)·(x + 0.044715·x³)`, computed as the identical `x / (1 + e^(−2u))` with a
/// polynomial exp. Max abs error vs libm about 1e-6 (tested).
#[inline(always)]
fn gelu<const F: bool>(x: f32) -> f32 {
    const K2: f32 = 2.0 * 0.797_884_6; // 2·√(2/π)
    let u2 = K2 * x * fmadd::<F>(0.044_715 * x, x, 1.0);
    x / (1.0 + fast_exp::<F>(-u2))
}

/// exp(x), x clamped to [−87, 88] (results stay finite and normal): Cody–Waite reduction
/// and a degree-6 polynomial. Branch-free so loops over it vectorise.
#[inline(always)]
fn fast_exp<const F: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    // n = round(x·log2e) with the 1.5·2²³ trick: t's low mantissa bits hold n, so 2ⁿ is
    // built with integer ops only (a float→int cast would not vectorise).
    let t = x * LOG2E + 12_582_912.0;
    let n = t - 12_582_912.0;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 0.001_388_889f32;
    for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = fmadd::<F>(p, r, c);
    }
    let bits = t.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23;
    p * f32::from_bits(bits)
}

/// `y = x·Wᵀ + b (+ residual)`, then GELU if asked. `x: [m, k]`, `W: [n, k]`, all contiguous.
pub(crate) fn linear(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    residual: Option<&Tensor>,
    gelu: bool,
) -> Result<Tensor, NetError> {
    let op = LinearOp {
        bias: b.to_vec1()?,
        gelu,
    };
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    Ok(match residual {
        Some(r) => x.apply_op3_no_bwd(&w, &r.contiguous()?, &op)?,
        None => x.apply_op2_no_bwd(&w, &op)?,
    })
}

struct LinearOp {
    bias: Vec<f32>,
    gelu: bool,
}

impl LinearOp {
    fn run(
        &self,
        x: &[f32],
        xl: &Layout,
        w: &[f32],
        wl: &Layout,
        residual: Option<&[f32]>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (m, k) = xl.shape().dims2()?;
        let (n, k2) = wl.shape().dims2()?;
        if k != k2 || self.bias.len() != n {
            candle_core::bail!("linear: x {m}×{k}, W {n}×{k2}, bias {}", self.bias.len());
        }
        if residual.is_some() && self.gelu {
            candle_core::bail!("linear: GELU after a residual add is not supported");
        }
        if residual.is_some_and(|r| r.len() != m * n) {
            candle_core::bail!("linear: residual does not match {m}×{n}");
        }
        // Pre-fill the destination with bias (+ residual); the GEMM accumulates onto it.
        // With GELU the bias joins the activation pass instead (one pass fewer).
        let mut dst: Vec<f32> = Vec::with_capacity(m * n);
        match residual {
            Some(r) => {
                for row in r.chunks_exact(n) {
                    dst.extend(row.iter().zip(&self.bias).map(|(a, b)| a + b));
                }
            }
            None if self.gelu => dst.resize(m * n, 0.0),
            None => {
                for _ in 0..m {
                    dst.extend_from_slice(&self.bias);
                }
            }
        }
        let read_dst = residual.is_some() || !self.gelu;
        let t = threads();
        let par = if t > 1 {
            gemm::Parallelism::Rayon(t)
        } else {
            gemm::Parallelism::None
        };
        // SAFETY: dst is m×n row-major; x is m×k row-major; W is n×k row-major, read as
        // the k×n matrix Wᵀ (row stride 1, column stride k). All lengths were checked above.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst.as_mut_ptr(),
                1,
                n as isize,
                read_dst,
                x.as_ptr(),
                1,
                k as isize,
                w.as_ptr(),
                k as isize,
                1,
                1.0,
                1.0,
                false,
                false,
                false,
                par,
            );
        }
        if self.gelu {
            if m * n >= PAR_MIN {
                dst.par_chunks_mut(n * 64)
                    .for_each(|c| bias_gelu(c, &self.bias));
            } else {
                bias_gelu(&mut dst, &self.bias);
            }
        }
        Ok((CpuStorage::F32(dst), Shape::from((m, n))))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "vips-linear"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.run(slice(s1, l1, "x")?, l1, slice(s2, l2, "W")?, l2, None)
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "vips-linear-residual"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let r = slice(s3, l3, "residual")?;
        self.run(slice(s1, l1, "x")?, l1, slice(s2, l2, "W")?, l2, Some(r))
    }
}

/// Shapes of the fused attention.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AttnDims {
    pub joints: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub relations: usize,
}

/// Skeletal attention over `proj: [B·J, 3d + 2·H·R]` (per token `[q | k | v | Qe | Ke]`,
/// with Qe/Ke already scaled by 1/√dh), one [`RelIndex`] per batch row. Returns `[B·J, d]`;
/// rows past a rig's node count are 0.
pub(crate) fn attention(
    proj: &Tensor,
    rels: Vec<Arc<RelIndex>>,
    dims: AttnDims,
) -> Result<Tensor, NetError> {
    let op = AttentionOp { rels, dims };
    Ok(proj.contiguous()?.apply_op1_no_bwd(&op)?)
}

struct AttentionOp {
    rels: Vec<Arc<RelIndex>>,
    dims: AttnDims,
}

impl AttentionOp {
    /// One batch row: `p` is its `[J, width]` projection block, `out` its `[J, d]` block.
    fn row(&self, rel: &RelIndex, p: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
            unsafe { attention_row_avx2(self.dims, rel, p, out) };
            return;
        }
        attention_row::<false>(self.dims, rel, p, out);
    }
}

/// Whether this CPU runs the AVX2+FMA builds of the kernels.
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn attention_row_avx2(dims: AttnDims, rel: &RelIndex, p: &[f32], out: &mut [f32]) {
    attention_row::<true>(dims, rel, p, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn bias_gelu_avx2(v: &mut [f32], bias: &[f32]) {
    bias_gelu_rows::<true>(v, bias);
}

/// `v ← GELU(v + bias)` row by row (`v` holds whole rows of `bias.len()` values).
#[inline(always)]
fn bias_gelu_rows<const F: bool>(v: &mut [f32], bias: &[f32]) {
    for row in v.chunks_exact_mut(bias.len()) {
        for (x, &b) in row.iter_mut().zip(bias) {
            *x = gelu::<F>(*x + b);
        }
    }
}

fn bias_gelu(v: &mut [f32], bias: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
        unsafe { bias_gelu_avx2(v, bias) };
        return;
    }
    bias_gelu_rows::<false>(v, bias);
}

/// `acc += s · x` over 8 lanes (one vector register).
#[inline(always)]
fn axpy8<const F: bool>(acc: &mut [f32; 8], s: f32, x: &[f32; 8]) {
    for (a, &xv) in acc.iter_mut().zip(x) {
        *a = fmadd::<F>(s, xv, *a);
    }
}

/// Lane-parallel max and sum (fixed order, so results are deterministic) that vectorise.
#[inline(always)]
fn lanes_max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..8 {
            acc[k] = acc[k].max(c[k]);
        }
    }
    rest.iter().fold(
        acc.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)),
        |a, &b| a.max(b),
    )
}

#[inline(always)]
fn lanes_sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..8 {
            acc[k] += c[k];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

/// The attention of one batch row, all heads. Per head the row's keys and values are first
/// gathered into 8-wide blocks (`kᵀ` as `[key block][dim]`, `v` as `[dim block][key]`), so
/// both products run as unit-stride multiply-adds into register accumulators.
#[inline(always)]
fn attention_row<const F: bool>(dims: AttnDims, rel: &RelIndex, p: &[f32], out: &mut [f32]) {
    let (nh, dh, r) = (dims.heads, dims.head_dim, dims.relations);
    let d = nh * dh;
    let width = 3 * d + 2 * nh * r;
    let n = rel.n;
    let (nb, db) = (n.div_ceil(8), dh.div_ceil(8));
    let scale = 1.0 / (dh as f32).sqrt();
    let mut q = vec![0f32; n * dh];
    let mut kb = vec![[0f32; 8]; nb * dh]; // kb[jb·dh + e][t] = k[jb·8 + t][e]
    let mut vb = vec![[0f32; 8]; db * n]; // vb[cb·n + j][t] = v[j][cb·8 + t]
    let mut qe = vec![0f32; n * r];
    let mut ke = vec![0f32; n * r];
    let mut logits = vec![0f32; nb * 8];
    for h in 0..nh {
        let (qo, ko, vo) = (h * dh, d + h * dh, 2 * d + h * dh);
        let (qeo, keo) = (3 * d + h * r, 3 * d + nh * r + h * r);
        for (j, pj) in p.chunks_exact(width).take(n).enumerate() {
            for (dst, &src) in q[j * dh..(j + 1) * dh].iter_mut().zip(&pj[qo..qo + dh]) {
                *dst = src * scale;
            }
            let (jb, t) = (j / 8, j % 8);
            for (e, blk) in kb[jb * dh..(jb + 1) * dh].iter_mut().enumerate() {
                blk[t] = pj[ko + e];
            }
            for (e, &x) in pj[vo..vo + dh].iter().enumerate() {
                vb[(e / 8) * n + j][e % 8] = x;
            }
            qe[j * r..(j + 1) * r].copy_from_slice(&pj[qeo..qeo + r]);
            ke[j * r..(j + 1) * r].copy_from_slice(&pj[keo..keo + r]);
        }
        for (i, qi) in q.chunks_exact(dh).enumerate() {
            // Scores: per block of 8 keys.
            for (jb, lchunk) in logits.chunks_exact_mut(8).enumerate() {
                lchunk.copy_from_slice(&weighted_blocks::<F>(qi, &kb[jb * dh..(jb + 1) * dh]));
            }
            let qei = &qe[i * r..(i + 1) * r];
            let cls = &rel.classes[i * n..(i + 1) * n];
            for ((l, c), kej) in logits.iter_mut().zip(cls).zip(ke.chunks_exact(r)) {
                let (c0, c1) = (usize::from(c[0]), usize::from(c[1]));
                // SAFETY: RelIndex::new checked every class < relations = r, and qei, kej
                // both have length r.
                *l += unsafe {
                    qei.get_unchecked(c0)
                        + qei.get_unchecked(c1)
                        + kej.get_unchecked(c0)
                        + kej.get_unchecked(c1)
                };
            }
            let max = lanes_max(&logits[..n]);
            for l in logits.iter_mut() {
                *l = fast_exp::<F>(*l - max);
            }
            let w = &logits[..n];
            let inv = 1.0 / lanes_sum(w);
            // Outputs: per block of 8 head dimensions.
            let dst = &mut out[i * d + h * dh..i * d + (h + 1) * dh];
            for (cb, dchunk) in dst.chunks_mut(8).enumerate() {
                let acc = weighted_blocks::<F>(w, &vb[cb * n..(cb + 1) * n]);
                for (o, a) in dchunk.iter_mut().zip(acc) {
                    *o = a * inv;
                }
            }
        }
    }
}

/// `Σ_u s[u]·blocks[u]` over 8 lanes, with four independent accumulators so consecutive
/// multiply-adds do not wait on each other.
#[inline(always)]
fn weighted_blocks<const F: bool>(s: &[f32], blocks: &[[f32; 8]]) -> [f32; 8] {
    let mut a = [[0f32; 8]; 4];
    let (s4, b4) = (s.chunks_exact(4), blocks.chunks_exact(4));
    let (sr, br) = (s4.remainder(), b4.remainder());
    for (sv, bv) in s4.zip(b4) {
        for u in 0..4 {
            axpy8::<F>(&mut a[u], sv[u], &bv[u]);
        }
    }
    for (&sv, bv) in sr.iter().zip(br) {
        axpy8::<F>(&mut a[0], sv, bv);
    }
    std::array::from_fn(|t| (a[0][t] + a[1][t]) + (a[2][t] + a[3][t]))
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "vips-skeletal-attention"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let AttnDims {
            joints: jm,
            heads: nh,
            head_dim: dh,
            relations: r,
        } = self.dims;
        let d = nh * dh;
        let width = 3 * d + 2 * nh * r;
        let p = slice(s, l, "projection")?;
        let b = self.rels.len();
        if l.shape().dims() != [b * jm, width] {
            candle_core::bail!(
                "attention: projection {:?} is not [{}, {width}]",
                l.shape(),
                b * jm
            );
        }
        if let Some(bad) = self.rels.iter().find(|x| x.n > jm || x.relations != r) {
            candle_core::bail!(
                "attention: relation table of {} nodes / {} classes vs Jmax {jm} / {r}",
                bad.n,
                bad.relations
            );
        }
        let mut out = vec![0f32; b * jm * d];
        let work = |(row, o): (usize, &mut [f32])| {
            self.row(
                &self.rels[row],
                &p[row * jm * width..(row + 1) * jm * width],
                o,
            );
        };
        if b > 1 && threads() > 1 {
            out.par_chunks_mut(jm * d).enumerate().for_each(work);
        } else {
            out.chunks_mut(jm * d).enumerate().for_each(work);
        }
        Ok((CpuStorage::F32(out), Shape::from((b * jm, d))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_and_gelu_match_libm() {
        let mut worst_e = 0f32;
        let mut worst_g = 0f32;
        for i in 0..20_000 {
            let x = -87.0 + i as f32 * (175.0 / 20_000.0);
            let g = -10.0 + i as f32 * (20.0 / 20_000.0);
            let exact = 0.5 * g * (1.0 + (0.797_884_6 * g * (1.0 + 0.044_715 * g * g)).tanh());
            for (e, ge) in [
                (fast_exp::<false>(x), gelu::<false>(g)),
                (fast_exp::<true>(x), gelu::<true>(g)),
            ] {
                worst_e = worst_e.max((e - x.exp()).abs() / x.exp().max(1e-30));
                worst_g = worst_g.max((ge - exact).abs());
            }
        }
        assert!(worst_e < 1e-6, "exp relative error {worst_e}");
        assert!(worst_g < 2e-6, "gelu abs error {worst_g}");
    }
}
