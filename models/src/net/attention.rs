//! One pre-norm transformer layer with AnyTop/GRPE skeletal attention.
//!
//! For every head, the logit of query node i and key node j is
//!
//! ```text
//! logit_ij = (q_i·k_j + q_i·Eq[r_ij] + k_j·Ek[r_ij]) / √d_head
//! ```
//!
//! summed over both relations of the pair: its clipped hop distance and its edge type
//! ([`super::relations::EdgeType`]). Eq and Ek are learned per layer and per head.
//!
//! Computing the relation terms without gathers: project every query onto all R relation
//! embeddings (`Qe = q·Eqᵀ`, `[.., R]`), then contract with the pair's two-hot relation
//! vector. That contraction is a batched matrix product over i (`Qe_i [B·H, R] × T_i [R, n]`)
//! with the per-rig one-hot table T cached in [`super::PreparedRig`]; the key term is the
//! same over j. Both are differentiable and cost `O(B·H·n²·R)`.

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use std::sync::{Arc, OnceLock};

use super::NetError;
use super::fast::{self, AttnDims, RelIndex};
use super::layers::{LayerNorm, Linear, Ops, built_once, softmax};

/// The relation one-hot tables of a batch, in the layout the bias products need.
pub(crate) enum RelTables {
    /// Every row has the same rig: `[J, R, J]` each, shared across the batch.
    Shared { query: Tensor, key: Tensor },
    /// Rows differ: `[B, J, R, J]` each, one padded table per row.
    Stacked { query: Tensor, key: Tensor },
}

/// Shapes of the activations one layer works on.
#[derive(Clone, Copy)]
pub(crate) struct Dims {
    pub batch: usize,
    pub joints: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub relations: usize,
}

/// One transformer layer: `h += Attn(LN(h))`, `h += FFN(LN(h))`.
#[derive(Clone, Debug)]
pub(crate) struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    /// `[R, d]`: per relation class, one query-side embedding per head (columns h·d_head..).
    rel_q: Tensor,
    /// `[R, d]`: the key-side embeddings.
    rel_k: Tensor,
    out: Linear,
    ln2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    /// The fused projection ([`Block::fused_projection`]) of constant weights, built once.
    fused: OnceLock<(Tensor, Tensor)>,
}

impl Block {
    pub(crate) fn new(
        vb: VarBuilder,
        d: usize,
        ffn: usize,
        relations: usize,
        eps: f32,
    ) -> Result<Self, NetError> {
        let rel_init = Init::Randn {
            mean: 0.0,
            stdev: 0.1,
        };
        Ok(Self {
            ln1: LayerNorm::new(vb.pp("ln1"), d, eps)?,
            qkv: Linear::new(vb.pp("qkv"), d, 3 * d)?,
            rel_q: vb.get_with_hints((relations, d), "rel_q", rel_init)?,
            rel_k: vb.get_with_hints((relations, d), "rel_k", rel_init)?,
            out: Linear::new(vb.pp("out"), d, d)?,
            ln2: LayerNorm::new(vb.pp("ln2"), d, eps)?,
            ff1: Linear::new(vb.pp("ff1"), d, ffn)?,
            ff2: Linear::new(vb.pp("ff2"), ffn, d)?,
            fused: OnceLock::new(),
        })
    }

    /// `h`: `[B·J, d]`. `key_mask`: `[B, 1, 1, J]` additive (0 or a large negative), present
    /// only when some row is padded. `eye`: `[H, 1, H, 1]` identity used to build the
    /// block-diagonal relation projections. `drop`: training only, the `[B·J, d]` masks that
    /// scale the attention and FFN branches before they join the residual stream
    /// ([`super::BranchDropout`]).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        h: &Tensor,
        dims: Dims,
        tables: &RelTables,
        key_mask: Option<&Tensor>,
        eye: &Tensor,
        ops: Ops,
        drop: Option<[&Tensor; 2]>,
    ) -> Result<Tensor, NetError> {
        let Dims {
            batch: b,
            joints: j,
            heads: nh,
            head_dim: dh,
            relations: r,
        } = dims;
        let d = nh * dh;
        let scale = 1.0 / (dh as f64).sqrt();

        let a = self.ln1.forward(h, ops)?;
        let qkv = self.qkv.forward(&a)?; // [B·J, 3d]
        let qkv5 = qkv.reshape((b, j, 3, nh, dh))?;
        // [B, H, J, dh]; the scale is folded into the copy that makes q contiguous.
        let q = qkv5
            .narrow(2, 0, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .affine(scale, 0.0)?;
        let k = qkv5
            .narrow(2, 1, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()?;
        let v = qkv5
            .narrow(2, 2, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()?;

        // Relation projections of every node onto every class, all heads in one product:
        // [B·J, d] × block-diag [d, H·R] → [B, J, H, R], already scaled by 1/√dh.
        let eq = block_diag(&self.rel_q, eye, nh, dh, r)?.affine(scale, 0.0)?;
        let ek = block_diag(&self.rel_k, eye, nh, dh, r)?.affine(scale, 0.0)?;
        let qe = qkv.narrow(1, 0, d)?.matmul(&eq)?.reshape((b, j, nh, r))?;
        let ke = qkv.narrow(1, d, d)?.matmul(&ek)?.reshape((b, j, nh, r))?;
        let (bq, bk) = relation_bias(&qe, &ke, tables, dims)?;

        let mut logits = q.matmul(&k.t()?)?.add(&bq)?.add(&bk)?;
        if let Some(m) = key_mask {
            logits = logits.broadcast_add(m)?;
        }
        let p = softmax(&logits, ops)?;
        let o = p.matmul(&v)?.transpose(1, 2)?.reshape((b * j, d))?;
        let branch = |x: Tensor, k: usize| match drop {
            Some(masks) => x.mul(masks[k]),
            None => Ok(x),
        };
        let h = (h + branch(self.out.forward(&o)?, 0)?)?;

        let a2 = self.ln2.forward(&h, ops)?;
        let f = self
            .ff2
            .forward(&fast::gelu_differentiable(&self.ff1.forward(&a2)?)?)?;
        Ok((h + branch(f, 1)?)?)
    }
}

impl Block {
    /// The inference form of [`Block::forward`] on the fused kernels of [`super::fast`]:
    /// LN, one projection GEMM producing `[q | k | v | q·Eq | k·Ek]`, fused skeletal
    /// attention, output GEMM + residual, LN, FFN GEMM + GELU, GEMM + residual.
    pub(crate) fn forward_fused(
        &self,
        h: &Tensor,
        dims: Dims,
        rels: &[Arc<RelIndex>],
        eye: &Tensor,
    ) -> Result<Tensor, NetError> {
        let Dims {
            joints,
            heads,
            head_dim,
            relations,
            ..
        } = dims;
        let trained = [self.qkv.weight(), self.qkv.bias(), &self.rel_q, &self.rel_k];
        let variable = trained.iter().any(|t| t.is_variable());
        let (w, b) = built_once(&self.fused, variable, || self.fused_projection(eye, dims))?;
        let a = self.ln1.forward(h, Ops::Fused)?;
        let proj = fast::linear(&a, &w, &b, None, false)?;
        let attn = AttnDims {
            joints,
            heads,
            head_dim,
            relations,
        };
        let o = fast::attention(&proj, rels.to_vec(), attn)?;
        let h = self.out.forward_fused(&o, Some(h), false)?;
        let a2 = self.ln2.forward(&h, Ops::Fused)?;
        let f = self.ff1.forward_fused(&a2, None, true)?;
        self.ff2.forward_fused(&f, Some(&h), false)
    }

    /// The QKV weight extended with the relation projections folded in:
    /// `Qe = (a·Wqᵀ + bq)·Eq_blk = a·(Eq_blkᵀ·Wq)ᵀ + bq·Eq_blk` (same for keys), pre-scaled
    /// by 1/√dh. The caller caches it for constant weights ([`built_once`]). The weight comes
    /// back transposed,
    /// `[d_in, 3d + 2·H·R]` contiguous, as [`fast::linear`] takes it.
    fn fused_projection(&self, eye: &Tensor, dims: Dims) -> Result<(Tensor, Tensor), NetError> {
        let (nh, dh) = (dims.heads, dims.head_dim);
        let d = nh * dh;
        let scale = 1.0 / (dh as f64).sqrt();
        let (w, b) = (self.qkv.weight(), self.qkv.bias());
        let mut ws = vec![w.clone()];
        let mut bs = vec![b.clone()];
        for (k, rel) in [&self.rel_q, &self.rel_k].into_iter().enumerate() {
            let blk = block_diag(rel, eye, nh, dh, dims.relations)?.affine(scale, 0.0)?; // [d, H·R]
            let wk = w.narrow(0, k * d, d)?; // [d, d_in]
            let bk = b.narrow(0, k * d, d)?;
            ws.push(blk.t()?.matmul(&wk)?);
            bs.push(bk.unsqueeze(0)?.matmul(&blk)?.squeeze(0)?);
        }
        Ok((
            Tensor::cat(&ws, 0)?.t()?.contiguous()?,
            Tensor::cat(&bs, 0)?,
        ))
    }
}

/// `[R, H·dh]` per-class embeddings → block-diagonal `[H·dh, H·R]` so that one product
/// projects each head's slice of a token onto that head's embeddings only.
fn block_diag(
    rel: &Tensor,
    eye: &Tensor,
    nh: usize,
    dh: usize,
    r: usize,
) -> Result<Tensor, NetError> {
    Ok(rel
        .t()?
        .reshape((nh, dh, 1, r))?
        .broadcast_mul(eye)?
        .reshape((nh * dh, nh * r))?)
}

/// The query-side and key-side relation terms, each `[B, H, J(i), J(j)]` (strided views).
fn relation_bias(
    qe: &Tensor,
    ke: &Tensor,
    tables: &RelTables,
    dims: Dims,
) -> Result<(Tensor, Tensor), NetError> {
    let Dims {
        batch: b,
        joints: j,
        heads: nh,
        relations: r,
        ..
    } = dims;
    match tables {
        RelTables::Shared { query, key } => {
            // Batch over the node index: [J, B·H, R] × [J, R, J] → [J, B·H, J].
            let per_node = |x: &Tensor, t: &Tensor| -> Result<Tensor, NetError> {
                let x = x.transpose(0, 1)?.contiguous()?.reshape((j, b * nh, r))?;
                Ok(x.matmul(t)?.reshape((j, b, nh, j))?)
            };
            let bq = per_node(qe, query)?.permute((1, 2, 0, 3))?;
            let bk = per_node(ke, key)?.permute((1, 2, 3, 0))?;
            Ok((bq, bk))
        }
        RelTables::Stacked { query, key } => {
            // Batch over (row, node): [B, J, H, R] × [B, J, R, J] → [B, J, H, J].
            let bq = qe.matmul(query)?.permute((0, 2, 1, 3))?;
            let bk = ke.matmul(key)?.permute((0, 2, 3, 1))?;
            Ok((bq, bk))
        }
    }
}
