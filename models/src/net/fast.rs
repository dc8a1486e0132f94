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

use std::cell::Cell;
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::NetError;

/// Below this many output values an element-wise pass runs on one thread.
const PAR_MIN: usize = 1 << 15;

/// The relation classes of every ordered node pair of one rig, as the one-hot table the
/// attention kernel multiplies by: `onehot[(i·R + c)·npad + j]` = how many of the pair
/// (i, j)'s classes (hop class, edge class, and the distance class when the model has it)
/// equal c, zero for `j ≥ n`.
/// Rows are padded to `npad`, a multiple of 16, so every vector width reads whole blocks.
#[derive(Debug)]
pub(crate) struct RelIndex {
    n: usize,
    npad: usize,
    relations: usize,
    onehot: Vec<f32>,
}

impl RelIndex {
    /// Builds the table from the n² pairs' classes, `per_pair` of them per pair in row-major
    /// pair order, checking that there are n² pairs and every class is below `relations`.
    pub(crate) fn new(
        n: usize,
        relations: usize,
        classes: &[u8],
        per_pair: usize,
    ) -> Result<Self, NetError> {
        let ok = per_pair > 0
            && classes.len() == n * n * per_pair
            && classes.iter().all(|&c| usize::from(c) < relations);
        if !ok {
            return Err(NetError::Input {
                field: "relations",
                msg: format!(
                    "relation index of {n} nodes is inconsistent with {relations} classes"
                ),
            });
        }
        let npad = n.div_ceil(16) * 16;
        let mut onehot = vec![0f32; n * relations * npad];
        for (pair, c) in classes.chunks_exact(per_pair).enumerate() {
            let (i, j) = (pair / n, pair % n);
            for &class in c {
                onehot[(i * relations + usize::from(class)) * npad + j] += 1.0;
            }
        }
        Ok(Self {
            n,
            npad,
            relations,
            onehot,
        })
    }

    /// Bytes held by the table (for cache accounting).
    pub(crate) fn bytes(&self) -> usize {
        4 * self.onehot.len()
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

thread_local! {
    /// Set while this thread runs one shard of a data-parallel forward ([`serial`]).
    static SERIAL: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with every kernel of this module single-threaded on the calling thread.
///
/// A data-parallel forward runs one shard of batch rows per core; kernels that split their
/// own work across the pool as well would only add hand-offs between the same two cores.
pub(crate) fn serial<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            SERIAL.set(self.0);
        }
    }
    let _restore = Restore(SERIAL.replace(true));
    f()
}

/// Threads a kernel may use: 1 inside [`serial`], else candle's compute thread count, read
/// once (candle re-resolves it from the environment, or /proc/cpuinfo, on every call).
pub(crate) fn threads() -> usize {
    static POOL: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    if SERIAL.get() {
        1
    } else {
        *POOL.get_or_init(candle_core::utils::get_num_threads)
    }
}

/// The instruction sets the kernels are built for, best first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// AVX-512F + FMA: 16-lane vectors.
    Avx512,
    /// AVX2 + FMA: 8-lane vectors.
    Avx2,
    /// Portable code (8-lane arrays the compiler may vectorise; no fused multiply-add).
    Scalar,
}

/// The best [`Isa`] this CPU runs, detected once. `VIPS_KERNEL_ISA=avx2|scalar` caps it
/// (for A/B benchmarks of the kernels; the GEMM crate dispatches on its own).
pub(crate) fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        let cap = std::env::var("VIPS_KERNEL_ISA").unwrap_or_default();
        #[cfg(target_arch = "x86_64")]
        {
            let fma = is_x86_feature_detected!("fma");
            if cap != "avx2" && cap != "scalar" && fma && is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if cap != "scalar" && fma && is_x86_feature_detected!("avx2") {
                return Isa::Avx2;
            }
        }
        let _ = cap;
        Isa::Scalar
    })
}

/// Defines `$name`, which runs the generic kernel `$generic::<F, W>` built for the best
/// instruction set of this CPU ([`isa`]): `<true, 16>` under AVX-512, `<true, 8>` under
/// AVX2, `<false, 8>` otherwise.
macro_rules! isa_kernel {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),* $(,)?) => $generic:ident) => {
        $(#[$m])*
        fn $name($($a: $t),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn v4($($a: $t),*) {
                    $generic::<true, 16>($($a),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($a: $t),*) {
                    $generic::<true, 8>($($a),*)
                }
                match isa() {
                    // SAFETY: isa() detected AVX-512F and FMA on this CPU.
                    Isa::Avx512 => return unsafe { v4($($a),*) },
                    // SAFETY: isa() detected AVX2 and FMA on this CPU.
                    Isa::Avx2 => return unsafe { v3($($a),*) },
                    Isa::Scalar => {}
                }
            }
            $generic::<false, 8>($($a),*)
        }
    };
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

/// `y = x·Wᵀ + b (+ residual)`, then GELU if asked. `x: [m, k]`, `wt = Wᵀ: [k, n]`, all
/// contiguous.
pub(crate) fn linear(
    x: &Tensor,
    wt: &Tensor,
    b: &Tensor,
    residual: Option<&Tensor>,
    gelu: bool,
) -> Result<Tensor, NetError> {
    let op = LinearOp {
        bias: b.to_vec1()?,
        gelu,
    };
    let (x, w) = (x.contiguous()?, wt.contiguous()?);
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
        let (k2, n) = wl.shape().dims2()?;
        if k != k2 || self.bias.len() != n {
            candle_core::bail!("linear: x {m}×{k}, Wᵀ {k2}×{n}, bias {}", self.bias.len());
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
        // SAFETY: dst is m×n row-major; x is m×k row-major; Wᵀ is k×n row-major. All
        // lengths were checked above.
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
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                par,
            );
        }
        if self.gelu {
            if m * n >= PAR_MIN && t > 1 {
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

/// Layer norm over the last dimension (any rank, read as rows of `w.len()` values):
/// `(x − mean)/√(var + eps)·w + b`, with the two-pass variance.
///
/// candle_nn's fused `layer_norm` hands every 128-value row to rayon separately; this one
/// splits only large inputs, in blocks of rows, and runs serially inside a [`serial`] shard.
pub(crate) fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor, NetError> {
    let op = LayerNormOp {
        weight: w.to_vec1()?,
        bias: b.to_vec1()?,
        eps,
    };
    Ok(x.contiguous()?.apply_op1_no_bwd(&op)?)
}

struct LayerNormOp {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f32,
}

/// `out ← layer_norm(x)` row by row (`x` holds whole rows of `w.len()` values).
#[inline(always)]
fn layer_norm_rows<const F: bool, const W: usize>(
    x: &[f32],
    out: &mut [f32],
    w: &[f32],
    b: &[f32],
    eps: f32,
) {
    let n = w.len();
    for (xr, or) in x.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
        let mean = lanes_sum::<W>(xr) / n as f32;
        let mut acc = [0f32; W];
        let chunks = xr.chunks_exact(W);
        let rest = chunks.remainder();
        for c in chunks {
            for k in 0..W {
                let dv = c[k] - mean;
                acc[k] = fmadd::<F>(dv, dv, acc[k]);
            }
        }
        let var = (acc.iter().sum::<f32>()
            + rest.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>())
            / n as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &g), &bb) in or.iter_mut().zip(xr).zip(w).zip(b) {
            *o = fmadd::<F>((v - mean) * inv, g, bb);
        }
    }
}

isa_kernel!(
    /// [`layer_norm_rows`] built for this CPU.
    fn layer_norm_block(x: &[f32], out: &mut [f32], w: &[f32], b: &[f32], eps: f32)
        => layer_norm_rows
);

impl CustomOp1 for LayerNormOp {
    fn name(&self) -> &'static str {
        "vips-layer-norm"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "layer norm input")?;
        let n = self.weight.len();
        if n == 0 || self.bias.len() != n || l.shape().dims().last() != Some(&n) {
            candle_core::bail!(
                "layer norm: input {:?}, weight {n}, bias {}",
                l.shape(),
                self.bias.len()
            );
        }
        let mut out = vec![0f32; x.len()];
        if x.len() >= PAR_MIN && threads() > 1 {
            let rows = 64 * n;
            out.par_chunks_mut(rows)
                .zip(x.par_chunks(rows))
                .for_each(|(o, xi)| layer_norm_block(xi, o, &self.weight, &self.bias, self.eps));
        } else {
            layer_norm_block(x, &mut out, &self.weight, &self.bias, self.eps);
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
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
        attention_row_isa(self.dims, rel, p, out);
    }
}

isa_kernel!(
    /// [`attention_row`] built for this CPU.
    fn attention_row_isa(dims: AttnDims, rel: &RelIndex, p: &[f32], out: &mut [f32])
        => attention_row
);

/// `v ← GELU(v + bias)` row by row (`v` holds whole rows of `bias.len()` values).
#[inline(always)]
fn bias_gelu_rows<const F: bool, const W: usize>(v: &mut [f32], bias: &[f32]) {
    for row in v.chunks_exact_mut(bias.len()) {
        for (x, &b) in row.iter_mut().zip(bias) {
            *x = gelu::<F>(*x + b);
        }
    }
}

isa_kernel!(
    /// [`bias_gelu_rows`] built for this CPU.
    fn bias_gelu(v: &mut [f32], bias: &[f32]) => bias_gelu_rows
);

/// GELU (tanh form, [`gelu`]) with a backward pass, for the differentiable path (training
/// and guided sampling). candle's own `gelu` evaluates libm `tanhf` forward and again, with
/// `powf`, backward: about a fifth of a guided step's time in a profile.
pub(crate) fn gelu_differentiable(x: &Tensor) -> Result<Tensor, NetError> {
    Ok(x.contiguous()?.apply_op1(GeluOp)?)
}

struct GeluOp;

/// The derivative of [`gelu`]: with `s = σ(2u)`, `g = x·s` and
/// `g' = s + x·s·(1 − s)·2·du/dx`, `du/dx = √(2/π)·(1 + 3·0.044715·x²)`.
#[inline(always)]
fn gelu_grad<const F: bool>(x: f32) -> f32 {
    const K2: f32 = 2.0 * 0.797_884_6;
    let u2 = K2 * x * fmadd::<F>(0.044_715 * x, x, 1.0);
    let s = 1.0 / (1.0 + fast_exp::<F>(-u2));
    let du2 = K2 * fmadd::<F>(3.0 * 0.044_715 * x, x, 1.0);
    fmadd::<F>(x * s * (1.0 - s), du2, s)
}

#[inline(always)]
fn gelu_rows<const F: bool, const W: usize>(v: &mut [f32], grad: bool) {
    if grad {
        v.iter_mut().for_each(|x| *x = gelu_grad::<F>(*x));
    } else {
        v.iter_mut().for_each(|x| *x = gelu::<F>(*x));
    }
}

isa_kernel!(
    /// [`gelu_rows`] built for this CPU: `v ← GELU(v)`, or `v ← GELU'(v)` with `grad`.
    fn gelu_in_place(v: &mut [f32], grad: bool) => gelu_rows
);

/// `GELU'(x)`, element-wise (no backward of its own: second derivatives are not needed).
struct GeluGradOp;

fn map_gelu(s: &CpuStorage, l: &Layout, grad: bool) -> candle_core::Result<(CpuStorage, Shape)> {
    let mut v = slice(s, l, "gelu input")?.to_vec();
    if v.len() >= PAR_MIN && threads() > 1 {
        v.par_chunks_mut(PAR_MIN / 4)
            .for_each(|c| gelu_in_place(c, grad));
    } else {
        gelu_in_place(&mut v, grad);
    }
    Ok((CpuStorage::F32(v), l.shape().clone()))
}

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "vips-gelu"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map_gelu(s, l, false)
    }
    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let d = arg.contiguous()?.apply_op1_no_bwd(&GeluGradOp)?;
        Ok(Some(grad_res.mul(&d)?))
    }
}

impl CustomOp1 for GeluGradOp {
    fn name(&self) -> &'static str {
        "vips-gelu-grad"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map_gelu(s, l, true)
    }
}

/// `acc += s · x` over W lanes (one vector register).
#[inline(always)]
fn axpy<const F: bool, const W: usize>(acc: &mut [f32; W], s: f32, x: &[f32; W]) {
    for (a, &xv) in acc.iter_mut().zip(x) {
        *a = fmadd::<F>(s, xv, *a);
    }
}

/// Lane-parallel max and sum (fixed order, so results are deterministic) that vectorise.
#[inline(always)]
fn lanes_max<const W: usize>(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; W];
    let chunks = v.chunks_exact(W);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..W {
            acc[k] = acc[k].max(c[k]);
        }
    }
    rest.iter().fold(
        acc.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)),
        |a, &b| a.max(b),
    )
}

#[inline(always)]
fn lanes_sum<const W: usize>(v: &[f32]) -> f32 {
    let mut acc = [0f32; W];
    let chunks = v.chunks_exact(W);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..W {
            acc[k] += c[k];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

/// The attention of one batch row, all heads. Per head the row's keys are first gathered
/// into W-wide blocks (one vector register: 8 lanes for AVX2, 16 for AVX-512; `kᵀ` as
/// `[key block][dim]`), so the scores run as unit-stride multiply-adds into register
/// accumulators. The x86 FMA builds then run each query in intrinsics ([`simd`]), reading
/// the values in place; the portable loop also gathers the queries and the values (`v` as
/// `[dim block][key]`).
#[inline(always)]
fn attention_row<const F: bool, const W: usize>(
    dims: AttnDims,
    rel: &RelIndex,
    p: &[f32],
    out: &mut [f32],
) {
    let (nh, dh, r) = (dims.heads, dims.head_dim, dims.relations);
    let d = nh * dh;
    let width = 3 * d + 2 * nh * r;
    let n = rel.n;
    let (nb, db) = (n.div_ceil(W), dh.div_ceil(W));
    let scale = 1.0 / (dh as f32).sqrt();
    // The x86 query loop ([`simd`]) reads q, its relation projections and v straight from
    // `p`; only the keys need gathering into blocks. 16 lanes need AVX-512; 8 lanes need
    // AVX2, which every AVX-512 CPU detected by [`isa`] also has.
    #[cfg(target_arch = "x86_64")]
    let wide = F
        && match W {
            16 => isa() == Isa::Avx512,
            8 => isa() != Isa::Scalar,
            _ => false,
        };
    #[cfg(not(target_arch = "x86_64"))]
    let wide = false;
    let (qlen, vlen) = if wide { (0, 0) } else { (n * dh, db * n) };
    let mut q = vec![0f32; qlen];
    let mut kb = vec![[0f32; W]; nb * dh]; // kb[jb·dh + e][t] = k[jb·W + t][e]
    let mut vb = vec![[0f32; W]; vlen]; // vb[cb·n + j][t] = v[j][cb·W + t]
    let mut qe = vec![0f32; if wide { 0 } else { n * r }];
    let npad = rel.npad;
    let mut ke = vec![0f32; r * npad]; // ke[c·npad + j] = k_j·E_k[c], zero for j ≥ n
    let mut logits = vec![0f32; nb * W];
    for h in 0..nh {
        let (qo, ko, vo) = (h * dh, d + h * dh, 2 * d + h * dh);
        let (qeo, keo) = (3 * d + h * r, 3 * d + nh * r + h * r);
        for (j, pj) in p.chunks_exact(width).take(n).enumerate() {
            let (jb, t) = (j / W, j % W);
            for (e, blk) in kb[jb * dh..(jb + 1) * dh].iter_mut().enumerate() {
                blk[t] = pj[ko + e];
            }
            for (c, &x) in pj[keo..keo + r].iter().enumerate() {
                ke[c * npad + j] = x;
            }
            if wide {
                continue;
            }
            for (dst, &src) in q[j * dh..(j + 1) * dh].iter_mut().zip(&pj[qo..qo + dh]) {
                *dst = src * scale;
            }
            for (e, &x) in pj[vo..vo + dh].iter().enumerate() {
                vb[(e / W) * n + j][e % W] = x;
            }
            qe[j * r..(j + 1) * r].copy_from_slice(&pj[qeo..qeo + r]);
        }
        #[cfg(target_arch = "x86_64")]
        if wide {
            for i in 0..n {
                let pi = &p[i * width..(i + 1) * width];
                let q = simd::Query {
                    q: &pi[qo..qo + dh],
                    scale,
                    qe: &pi[qeo..qeo + r],
                    kb: kb.as_flattened(),
                    ke: &ke,
                    onehot: &rel.onehot[i * r * npad..(i + 1) * r * npad],
                    npad,
                    v: &p[vo..],
                    stride: width,
                    n,
                };
                let dst = &mut out[i * d + h * dh..i * d + (h + 1) * dh];
                // SAFETY: `wide` is set only when isa() detected the width's instruction
                // set (AVX-512F for 16 lanes, AVX2 for 8) and FMA.
                unsafe {
                    if W == 16 {
                        q.run_avx512(&mut logits, dst)
                    } else {
                        q.run_avx2(&mut logits, dst)
                    }
                };
            }
            continue;
        }
        for (i, qi) in q.chunks_exact(dh).enumerate() {
            let qei = &qe[i * r..(i + 1) * r];
            let onehot = &rel.onehot[i * r * npad..(i + 1) * r * npad];
            // Scores, per block of W keys: q·k plus the relation bias
            // Σ_c (q·E_q[c] + k·E_k[c])·onehot[i, c, j] (R multiply-adds per block, where
            // looking the classes up would cost 4 scalar loads per key).
            for (jb, lchunk) in logits.chunks_exact_mut(W).enumerate() {
                let qk = weighted_blocks::<F, W>(qi, &kb[jb * dh..(jb + 1) * dh]);
                // Two accumulators over alternating classes, to halve the FMA chain.
                let (mut b0, mut b1) = ([0f32; W], [0f32; W]);
                let block = |c: usize| {
                    let at = c * npad + jb * W;
                    (block_of::<W>(&ke[at..]), block_of::<W>(&onehot[at..]))
                };
                for c in (0..r).step_by(2) {
                    let (k, m) = block(c);
                    relation_fma::<F, W>(&mut b0, qei[c], k, m);
                    if c + 1 < r {
                        let (k, m) = block(c + 1);
                        relation_fma::<F, W>(&mut b1, qei[c + 1], k, m);
                    }
                }
                for (t, l) in lchunk.iter_mut().enumerate() {
                    *l = qk[t] + (b0[t] + b1[t]);
                }
            }
            let max = lanes_max::<W>(&logits[..n]);
            for l in logits.iter_mut() {
                *l = fast_exp::<F>(*l - max);
            }
            let w = &logits[..n];
            let inv = 1.0 / lanes_sum::<W>(w);
            // Outputs: per block of W head dimensions.
            let dst = &mut out[i * d + h * dh..i * d + (h + 1) * dh];
            for (cb, dchunk) in dst.chunks_mut(W).enumerate() {
                let acc = weighted_blocks::<F, W>(w, &vb[cb * n..(cb + 1) * n]);
                for (o, a) in dchunk.iter_mut().zip(acc) {
                    *o = a * inv;
                }
            }
        }
    }
}

/// The per-query loop of [`attention_row`] in x86 intrinsics, for 16-lane (AVX-512) and
/// 8-lane (AVX2) vectors: one generic body over [`simd::Lanes`].
///
/// The portable loop works one key block at a time, with two to four accumulators, so its
/// multiply-adds wait on each other (perf showed the relation-bias chain as the hottest
/// spot).
/// Here four key blocks, and two output blocks, are worked at once, two accumulators each:
/// eight independent chains, which the compiler would not keep in registers from the
/// portable array code.
#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    /// One x86 f32 vector type and the few operations the query loop needs. Each method
    /// is compiled for its type's instruction set, so it inlines only into the matching
    /// entry point ([`Query::run_avx512`], [`Query::run_avx2`]).
    ///
    /// # Safety
    /// Every method needs the CPU features its implementation names.
    pub(super) trait Lanes: Copy {
        /// f32 lanes per vector.
        const W: usize;
        /// Which lanes of a partial block are live.
        type Mask: Copy;
        /// All lanes 0.
        unsafe fn zero() -> Self;
        /// All lanes `x`.
        unsafe fn splat(x: f32) -> Self;
        /// W floats from `p` (unaligned).
        unsafe fn load(p: *const f32) -> Self;
        /// W floats to `p` (unaligned).
        unsafe fn store(p: *mut f32, v: Self);
        /// `a + b`.
        unsafe fn add(a: Self, b: Self) -> Self;
        /// `a · b`.
        unsafe fn mul(a: Self, b: Self) -> Self;
        /// `a · b + c`, fused.
        unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self;
        /// The first `len` (≤ W) lanes.
        unsafe fn mask(len: usize) -> Self::Mask;
        /// The masked lanes from `p`, 0 elsewhere; masked-off lanes are not read.
        unsafe fn load_masked(m: Self::Mask, p: *const f32) -> Self;
        /// The masked lanes to `p`; masked-off lanes are not written.
        unsafe fn store_masked(m: Self::Mask, p: *mut f32, v: Self);
    }

    /// Implements [`Lanes`] for one vector type: each operation is one expression over that
    /// type's intrinsics, compiled with its `$feat` features.
    macro_rules! lanes {
        ($v:ty, $w:literal, $mask:ty, $feat:literal,
         zero $zero:ident, splat $splat:ident, load $load:ident, store $store:ident,
         add $add:ident, mul $mul:ident, fmadd $fmadd:ident, mask_store $mstore:ident,
         mask |$len:ident| $mk:expr, mask_load |$m:ident, $p:ident| $mload:expr) => {
            impl Lanes for $v {
                const W: usize = $w;
                type Mask = $mask;
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn zero() -> Self {
                    $zero()
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn splat(x: f32) -> Self {
                    $splat(x)
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn load(p: *const f32) -> Self {
                    // SAFETY: the caller keeps p..p+W inside one allocation.
                    unsafe { $load(p) }
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn store(p: *mut f32, v: Self) {
                    // SAFETY: as for load.
                    unsafe { $store(p, v) }
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn add(a: Self, b: Self) -> Self {
                    $add(a, b)
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn mul(a: Self, b: Self) -> Self {
                    $mul(a, b)
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self {
                    $fmadd(a, b, c)
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn mask($len: usize) -> Self::Mask {
                    $mk
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn load_masked($m: Self::Mask, $p: *const f32) -> Self {
                    // SAFETY: the caller keeps the masked lanes inside one allocation; the
                    // masked-off lanes are not read.
                    unsafe { $mload }
                }
                #[inline]
                #[target_feature(enable = $feat)]
                unsafe fn store_masked(m: Self::Mask, p: *mut f32, v: Self) {
                    // SAFETY: as for load_masked.
                    unsafe { $mstore(p, m, v) }
                }
            }
        };
    }

    lanes!(__m512, 16, __mmask16, "avx512f",
        zero _mm512_setzero_ps, splat _mm512_set1_ps, load _mm512_loadu_ps,
        store _mm512_storeu_ps, add _mm512_add_ps, mul _mm512_mul_ps, fmadd _mm512_fmadd_ps,
        mask_store _mm512_mask_storeu_ps,
        mask |len| ((1u32 << len.min(16)) - 1) as u16,
        mask_load |m, p| _mm512_maskz_loadu_ps(m, p));

    // An AVX2 lane is live when all its bits are set, as maskload and maskstore want.
    lanes!(__m256, 8, __m256i, "avx2,fma",
        zero _mm256_setzero_ps, splat _mm256_set1_ps, load _mm256_loadu_ps,
        store _mm256_storeu_ps, add _mm256_add_ps, mul _mm256_mul_ps, fmadd _mm256_fmadd_ps,
        mask_store _mm256_maskstore_ps,
        mask |len| _mm256_cmpgt_epi32(
            _mm256_set1_epi32(len.min(8) as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        ),
        mask_load |m, p| _mm256_maskload_ps(p, m));

    /// One query of one head, over the row's gathered keys (W-lane layouts of
    /// [`super::attention_row`]: `kb[(jb·dh + e)·W + t]`, `ke[c·npad + j]`,
    /// `onehot[c·npad + j]`) and its values in place.
    pub(super) struct Query<'a> {
        /// The query (`[dh]`, unscaled), read from its projection row.
        pub q: &'a [f32],
        /// 1/√dh, applied as the query is read.
        pub scale: f32,
        /// The query's relation projections q·E_q[c] (`[R]`).
        pub qe: &'a [f32],
        /// The row's keys in W-key blocks.
        pub kb: &'a [f32],
        /// The keys' relation projections k·E_k[c], class-major.
        pub ke: &'a [f32],
        /// This query's one-hot relation rows, class-major.
        pub onehot: &'a [f32],
        /// The padded key count of `ke` and `onehot` rows (a multiple of 16).
        pub npad: usize,
        /// Key j's value is `v[j·stride ..][..dh]` (the projection rows from this head's v).
        pub v: &'a [f32],
        /// Floats from one projection row to the next.
        pub stride: usize,
        /// Keys (nodes) in the row.
        pub n: usize,
    }

    impl Query<'_> {
        /// [`Query::run`] in 16-lane AVX-512 vectors (`kb` in 16-key blocks).
        ///
        /// # Safety
        /// The CPU must support AVX-512F, AVX2 and FMA.
        #[target_feature(enable = "avx512f,avx2,fma")]
        pub(super) unsafe fn run_avx512(&self, logits: &mut [f32], dst: &mut [f32]) {
            // SAFETY: the features are enabled here.
            unsafe { self.run::<__m512, 2, 4>(logits, dst) }
        }

        /// [`Query::run`] in 8-lane AVX2 vectors (`kb` in 8-key blocks).
        ///
        /// # Safety
        /// The CPU must support AVX2 and FMA.
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn run_avx2(&self, logits: &mut [f32], dst: &mut [f32]) {
            // SAFETY: the features are enabled here.
            unsafe { self.run::<__m256, 4, 2>(logits, dst) }
        }

        /// Softmax-weighted values of this query into `dst` (`[dh]`), with `logits`
        /// (`[nb·W]`) as scratch. Inlined into an entry point that enables V's features.
        /// The values are summed VG blocks at a time with VK accumulators each: VG·VK = 8
        /// chains, as in the scores, and for a 32-wide head one pass over the keys in
        /// either width (2 × 16 or 4 × 8 lanes).
        #[inline(always)]
        unsafe fn run<V: Lanes, const VG: usize, const VK: usize>(
            &self,
            logits: &mut [f32],
            dst: &mut [f32],
        ) {
            let (dh, r, n, w) = (self.q.len(), self.qe.len(), self.n, V::W);
            let nb = n.div_ceil(w);
            let db = dh.div_ceil(w);
            // Every pointer read below stays inside these bounds.
            assert!(
                self.kb.len() >= nb * dh * w
                    && self.npad >= nb * w
                    && self.ke.len() >= r * self.npad
                    && self.onehot.len() >= r * self.npad
                    && self.v.len() >= n.saturating_sub(1) * self.stride + dh
                    && logits.len() >= nb * w
                    && dst.len() == dh,
                "attention buffers do not match {n} keys × {dh} dims × {r} classes"
            );
            let mut jb = 0;
            while jb + 4 <= nb {
                // SAFETY: blocks jb..jb+4 are < nb (bounds asserted above).
                unsafe { self.scores::<V, 4>(jb, logits) };
                jb += 4;
            }
            while jb < nb {
                // SAFETY: as above.
                unsafe { self.scores::<V, 1>(jb, logits) };
                jb += 1;
            }
            let max = super::lanes_max::<16>(&logits[..n]);
            for l in logits.iter_mut() {
                *l = super::fast_exp::<true>(*l - max);
            }
            let inv = 1.0 / super::lanes_sum::<16>(&logits[..n]);
            let weights = &logits[..n];
            let ptr = dst.as_mut_ptr();
            let put = |cb: usize, a: V| {
                let lo = cb * w;
                // SAFETY: lanes lo..min(lo + W, dh) are inside dst. A masked store is only
                // for a partial last block: it is slow on some CPUs (AMD Zen).
                unsafe {
                    let a = V::mul(a, V::splat(inv));
                    if lo + w <= dh {
                        V::store(ptr.add(lo), a)
                    } else {
                        V::store_masked(V::mask(dh - lo), ptr.add(lo), a)
                    }
                }
            };
            let mut cb = 0;
            while cb < db {
                if (cb + VG) * w <= dh {
                    // SAFETY: blocks cb..cb+VG are whole and inside dh (checked just above).
                    let acc = unsafe { self.values::<V, VG, VK, false>(cb, weights) };
                    acc.into_iter()
                        .enumerate()
                        .for_each(|(u, a)| put(cb + u, a));
                    cb += VG;
                } else {
                    // SAFETY: block cb is < db; lanes past dh are masked off.
                    let [a] = unsafe { self.values::<V, 1, 4, true>(cb, weights) };
                    put(cb, a);
                    cb += 1;
                }
            }
        }

        /// Logits of key blocks `jb0..jb0+G` into `logits`: q·k plus the relation bias
        /// Σ_c (q·E_q[c] + k·E_k[c])·onehot[c, j], even terms and odd terms in separate
        /// accumulators.
        #[inline(always)]
        unsafe fn scores<V: Lanes, const G: usize>(&self, jb0: usize, logits: &mut [f32]) {
            let (dh, w, npad) = (self.q.len(), V::W, self.npad);
            let (kb, ke, oh) = (self.kb.as_ptr(), self.ke.as_ptr(), self.onehot.as_ptr());
            // SAFETY (all loads): offsets are below nb·dh·W and r·npad, asserted in run.
            unsafe {
                let mut a = [V::zero(); G];
                let mut b = [V::zero(); G];
                let mut e = 0;
                while e + 1 < dh {
                    let (s0, s1) = (
                        V::splat(self.q[e] * self.scale),
                        V::splat(self.q[e + 1] * self.scale),
                    );
                    for u in 0..G {
                        let at = ((jb0 + u) * dh + e) * w;
                        a[u] = V::fmadd(s0, V::load(kb.add(at)), a[u]);
                        b[u] = V::fmadd(s1, V::load(kb.add(at + w)), b[u]);
                    }
                    e += 2;
                }
                if e < dh {
                    let s0 = V::splat(self.q[e] * self.scale);
                    for (u, a) in a.iter_mut().enumerate() {
                        let at = ((jb0 + u) * dh + e) * w;
                        *a = V::fmadd(s0, V::load(kb.add(at)), *a);
                    }
                }
                for (c, &qc) in self.qe.iter().enumerate() {
                    let t = V::splat(qc);
                    for u in 0..G {
                        let at = c * npad + (jb0 + u) * w;
                        let x = V::add(t, V::load(ke.add(at)));
                        let m = V::load(oh.add(at));
                        if c % 2 == 0 {
                            a[u] = V::fmadd(x, m, a[u]);
                        } else {
                            b[u] = V::fmadd(x, m, b[u]);
                        }
                    }
                }
                for u in 0..G {
                    V::store(logits.as_mut_ptr().add((jb0 + u) * w), V::add(a[u], b[u]));
                }
            }
        }

        /// `Σ_j w[j]·v_j` for the G value blocks from `cb0`, K accumulators per block over
        /// j mod K. With `MASKED`, lanes past the head width are masked off (the block may
        /// be partial); without, every block must lie whole inside it, and plain loads are
        /// used (masked loads cost several times more on some CPUs: AMD Zen).
        #[inline(always)]
        unsafe fn values<V: Lanes, const G: usize, const K: usize, const MASKED: bool>(
            &self,
            cb0: usize,
            w: &[f32],
        ) -> [V; G] {
            let (n, dh) = (self.n, self.q.len());
            let v = self.v.as_ptr();
            // SAFETY (all loads): every read is below (n − 1)·stride + dh, asserted in run:
            // the blocks are whole inside dh, or masked at it.
            unsafe {
                let masks: [V::Mask; G] =
                    std::array::from_fn(|u| V::mask(dh.saturating_sub((cb0 + u) * V::W)));
                let row = |cb: usize, j: usize| {
                    let at = v.add(j * self.stride + (cb0 + cb) * V::W);
                    if MASKED {
                        V::load_masked(masks[cb], at)
                    } else {
                        V::load(at)
                    }
                };
                let mut acc = [[V::zero(); K]; G];
                let mut j = 0;
                while j + K <= n {
                    for u in 0..K {
                        let s = V::splat(w[j + u]);
                        for (cb, a) in acc.iter_mut().enumerate() {
                            a[u] = V::fmadd(s, row(cb, j + u), a[u]);
                        }
                    }
                    j += K;
                }
                while j < n {
                    let s = V::splat(w[j]);
                    for (cb, a) in acc.iter_mut().enumerate() {
                        a[0] = V::fmadd(s, row(cb, j), a[0]);
                    }
                    j += 1;
                }
                acc.map(|a| {
                    a.into_iter()
                        .reduce(|x, y| V::add(x, y))
                        .unwrap_or(V::zero())
                })
            }
        }
    }
}

/// The first W values of `v` as an array (callers index within padded tables).
#[inline(always)]
fn block_of<const W: usize>(v: &[f32]) -> &[f32; W] {
    v[..W]
        .try_into()
        .expect("a padded table holds whole blocks")
}

/// `acc += (qc + k)·m` over W lanes: one class's share of the relation bias.
#[inline(always)]
fn relation_fma<const F: bool, const W: usize>(
    acc: &mut [f32; W],
    qc: f32,
    k: &[f32; W],
    m: &[f32; W],
) {
    for t in 0..W {
        acc[t] = fmadd::<F>(qc + k[t], m[t], acc[t]);
    }
}

/// `Σ_u s[u]·blocks[u]` over W lanes, with four independent accumulators so consecutive
/// multiply-adds do not wait on each other.
#[inline(always)]
fn weighted_blocks<const F: bool, const W: usize>(s: &[f32], blocks: &[[f32; W]]) -> [f32; W] {
    let mut a = [[0f32; W]; 4];
    let (s4, b4) = (s.chunks_exact(4), blocks.chunks_exact(4));
    let (sr, br) = (s4.remainder(), b4.remainder());
    for (sv, bv) in s4.zip(b4) {
        for u in 0..4 {
            axpy::<F, W>(&mut a[u], sv[u], &bv[u]);
        }
    }
    for (&sv, bv) in sr.iter().zip(br) {
        axpy::<F, W>(&mut a[0], sv, bv);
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

    /// Deterministic values in [−1, 1).
    fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x >> 8) as f32 / (1u32 << 23) as f32 - 1.0
            })
            .collect()
    }

    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn attention_lane_widths_and_isas_agree() {
        // (nodes, heads, head width, classes). 13 nodes and width 24 are multiples of
        // neither 8 nor 16, so every remainder path runs; 70 nodes make five 16-key blocks
        // (a group of four and one more) and width 40 three value blocks (a pair and one);
        // width 17 and 3 classes are odd, for the unpaired last term of each sum; width 32
        // (the shipped heads) is one whole pass of value blocks in either vector width.
        for (n, heads, dh, r) in [
            (13, 2, 24, 4),
            (70, 2, 40, 5),
            (50, 3, 17, 3),
            (50, 4, 32, 12),
        ] {
            let dims = AttnDims {
                joints: n,
                heads,
                head_dim: dh,
                relations: r,
            };
            let width = 3 * heads * dh + 2 * heads * r;
            let p = values(n * width, 7);
            let classes: Vec<u8> = (0..n * n)
                .flat_map(|i| [(i % r) as u8, ((i / 3) % r) as u8])
                .collect();
            let rel = RelIndex::new(n, r, &classes, 2).unwrap();
            let run = |f: fn(AttnDims, &RelIndex, &[f32], &mut [f32])| {
                let mut out = vec![0f32; n * heads * dh];
                f(dims, &rel, &p, &mut out);
                out
            };
            let reference = run(attention_row::<false, 8>);
            assert!(
                reference.iter().any(|v| v.abs() > 1e-3),
                "{n} nodes: output is all zeros"
            );
            for (name, out) in [
                ("portable, 16 lanes", run(attention_row::<false, 16>)),
                (
                    "fma, 8 lanes (AVX2 intrinsics where the CPU has them)",
                    run(attention_row::<true, 8>),
                ),
                (
                    "fma, 16 lanes (AVX-512 intrinsics where the CPU has them)",
                    run(attention_row::<true, 16>),
                ),
                ("this CPU's build", run(attention_row_isa)),
            ] {
                let diff = max_abs_diff(&reference, &out);
                assert!(diff < 1e-5, "{n} nodes, {name}: max abs diff {diff}");
            }
        }
    }

    #[test]
    fn layer_norm_and_gelu_lane_widths_agree() {
        let (rows, n) = (5, 40);
        let x = values(rows * n, 3);
        let (w, b) = (values(n, 4), values(n, 5));
        let mut narrow = vec![0f32; x.len()];
        let mut wide = vec![0f32; x.len()];
        let mut chosen = vec![0f32; x.len()];
        layer_norm_rows::<false, 8>(&x, &mut narrow, &w, &b, 1e-5);
        layer_norm_rows::<true, 16>(&x, &mut wide, &w, &b, 1e-5);
        layer_norm_block(&x, &mut chosen, &w, &b, 1e-5);
        // Row 0 by hand.
        let mean = x[..n].iter().sum::<f32>() / n as f32;
        let var = x[..n].iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n as f32;
        let hand: Vec<f32> = (0..n)
            .map(|i| (x[i] - mean) / (var + 1e-5).sqrt() * w[i] + b[i])
            .collect();
        assert!(max_abs_diff(&hand, &narrow[..n]) < 1e-5);
        assert!(max_abs_diff(&narrow, &wide) < 1e-5);
        assert!(max_abs_diff(&narrow, &chosen) < 1e-5);

        let mut g8 = x.clone();
        let mut g16 = x.clone();
        bias_gelu_rows::<false, 8>(&mut g8, &b);
        bias_gelu(&mut g16, &b);
        assert!(max_abs_diff(&g8, &g16) < 1e-5);
        let exact = |v: f32| 0.5 * v * (1.0 + (0.797_884_6 * v * (1.0 + 0.044_715 * v * v)).tanh());
        assert!((g8[1] - exact(x[1] + b[1])).abs() < 1e-5);
    }

    #[test]
    fn differentiable_gelu_matches_candle_forward_and_backward() {
        use candle_core::{Device, Var};
        let x = values(3000, 11)
            .iter()
            .map(|v| v * 6.0)
            .collect::<Vec<f32>>();
        let var = Var::from_vec(x.clone(), (30, 100), &Device::Cpu).unwrap();
        let w = Tensor::from_vec(values(3000, 12), (30, 100), &Device::Cpu).unwrap();
        let grad_of = |y: Tensor| -> (Vec<f32>, Vec<f32>) {
            let loss = (&y * &w).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            let gx = g.get(var.as_tensor()).expect("x gets a gradient");
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (flat(&y), flat(gx))
        };
        let (ours, ours_g) = grad_of(gelu_differentiable(var.as_tensor()).unwrap());
        let (theirs, theirs_g) = grad_of(var.as_tensor().gelu().unwrap());
        assert!(
            ours_g.iter().any(|g| g.abs() > 0.1),
            "gradient is all zeros"
        );
        let (df, dg) = (
            max_abs_diff(&ours, &theirs),
            max_abs_diff(&ours_g, &theirs_g),
        );
        assert!(df < 1e-5, "forward differs by {df}");
        assert!(dg < 1e-4, "gradient differs by {dg}");
        // And against a central difference of our own forward.
        for &x0 in &[-3.0f32, -0.7, 0.0, 0.4, 2.5] {
            let h = 1e-2;
            let fd = (gelu::<false>(x0 + h) - gelu::<false>(x0 - h)) / (2.0 * h);
            let g = gelu_grad::<false>(x0);
            assert!(
                (fd - g).abs() < 1e-3,
                "GELU'({x0}) = {g}, central difference {fd}"
            );
        }
    }

    #[test]
    fn serial_scopes_nest_and_restore() {
        let outside = threads();
        let inside = serial(|| (threads(), serial(threads), threads()));
        assert_eq!(inside, (1, 1, 1));
        assert_eq!(threads(), outside);
    }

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
