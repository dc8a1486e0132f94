//! Small building blocks: linear maps, layer norm and softmax, each in a fast fused form for
//! inference and a differentiable composition for training.
//!
//! candle 0.11's fused `softmax_last_dim` and `layer_norm` have no backward pass: gradients
//! silently stop at them. [`Ops::Differentiable`] builds the same functions from primitive ops
//! that do have one; [`Ops::Fused`] uses the fused kernels. Tests check that both agree.

use std::sync::OnceLock;

use candle_core::{D, Tensor};
use candle_nn::{Init, VarBuilder};

use super::NetError;

/// Which implementation of softmax and layer norm a forward pass uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Ops {
    /// Primitive compositions with a backward pass. Required for training and for guided
    /// sampling (gradients through the network).
    #[default]
    Differentiable,
    /// The fused inference kernels of `net::fast` (and candle's fused softmax): faster, but
    /// gradients do not pass through them.
    Fused,
}

/// A linear map `y = x·Wᵀ + b` applied to a 2-D `[rows, in]` input as one matrix product.
///
/// candle_nn's `Linear` broadcasts the weight over a 3-D input's batch and runs one small
/// product per batch entry; keeping activations 2-D makes every layer a single large GEMM.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    /// `Wᵀ [in, out]` contiguous for the fused kernels, built once for constant weights:
    /// the GEMM then packs its right-hand side with unit-stride copies instead of a scalar
    /// gather per element (11% of a forward's time at FFN 1024, measured).
    weight_t: OnceLock<Tensor>,
}

impl Linear {
    /// Loads (or, from a `VarMap`, creates with candle_nn's default init) `weight [out, in]`
    /// and `bias [out]` under `vb`.
    pub fn new(vb: VarBuilder, inp: usize, out: usize) -> Result<Self, NetError> {
        let l = candle_nn::linear(inp, out, vb)?;
        let bias = l.bias().cloned().ok_or_else(|| NetError::Config {
            field: "linear",
            msg: "missing bias".into(),
        })?;
        Ok(Self {
            weight: l.weight().clone(),
            bias,
            weight_t: OnceLock::new(),
        })
    }

    /// Like [`Linear::new`], but a freshly created weight is drawn from `init` (the bias
    /// starts at zero); loaded weights ignore it.
    pub fn with_init(vb: VarBuilder, inp: usize, out: usize, init: Init) -> Result<Self, NetError> {
        Ok(Self {
            weight: vb.get_with_hints((out, inp), "weight", init)?,
            bias: vb.get_with_hints(out, "bias", Init::Const(0.0))?,
            weight_t: OnceLock::new(),
        })
    }

    /// `[rows, in] → [rows, out]` on the fused kernel, plus `residual` (`[rows, out]`) if
    /// given, then GELU if `gelu`. No backward pass (see [`Ops`]).
    pub(crate) fn forward_fused(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        gelu: bool,
    ) -> Result<Tensor, NetError> {
        let wt = built_once(&self.weight_t, self.weight.is_variable(), || {
            Ok(self.weight.t()?.contiguous()?)
        })?;
        super::fast::linear(x, &wt, &self.bias, residual, gelu)
    }

    /// `[rows, in] → [rows, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, NetError> {
        Ok(x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?)
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }
}

/// A value derived from weights, cached in `cache` when the weights are constants (loaded
/// models) and rebuilt on every call when they are training variables, which may change
/// between calls, so the cache can never go stale.
pub(crate) fn built_once<T: Clone>(
    cache: &OnceLock<T>,
    variable: bool,
    build: impl FnOnce() -> Result<T, NetError>,
) -> Result<T, NetError> {
    if variable {
        return build();
    }
    if let Some(v) = cache.get() {
        return Ok(v.clone());
    }
    let v = build()?;
    Ok(cache.get_or_init(|| v).clone())
}

/// Layer norm over the last dimension with learned scale and shift.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    /// Loads or creates `weight [d]` (init 1) and `bias [d]` (init 0).
    pub fn new(vb: VarBuilder, d: usize, eps: f32) -> Result<Self, NetError> {
        let weight = vb.get_with_hints(d, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(d, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }

    /// Normalises `x` (any rank, contiguous) over its last dimension.
    pub fn forward(&self, x: &Tensor, ops: Ops) -> Result<Tensor, NetError> {
        match ops {
            Ops::Fused => super::fast::layer_norm(x, &self.weight, &self.bias, self.eps),
            Ops::Differentiable => {
                let mean = x.mean_keepdim(D::Minus1)?;
                let xc = x.broadcast_sub(&mean)?;
                let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
                let inv = (var + f64::from(self.eps))?.sqrt()?.recip()?;
                Ok(xc
                    .broadcast_mul(&inv)?
                    .broadcast_mul(&self.weight)?
                    .broadcast_add(&self.bias)?)
            }
        }
    }
}

/// Softmax over the last dimension.
///
/// The differentiable form subtracts the detached row maximum before `exp` (the softmax and
/// its gradient do not depend on that shift, so detaching it is exact and keeps `exp` finite).
pub fn softmax(x: &Tensor, ops: Ops) -> Result<Tensor, NetError> {
    match ops {
        Ops::Fused => Ok(candle_nn::ops::softmax_last_dim(&x.contiguous()?)?),
        Ops::Differentiable => {
            let max = x.max_keepdim(D::Minus1)?.detach();
            let e = x.broadcast_sub(&max)?.exp()?;
            let s = e.sum_keepdim(D::Minus1)?;
            Ok(e.broadcast_div(&s)?)
        }
    }
}
