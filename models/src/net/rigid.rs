//! The whole-body rigid-motion head: one rotation and one shift per pose, read from the pooled
//! tokens and applied to the per-node x̂0.
//!
//! Why: 77–101 % of a held-out rig's pose variance is the whole body moving rigidly (falls,
//! jumps, attack lunges; `examples/rigid_motion`), and on a skeleton it has never seen the
//! per-node head turns too little of it into coherent rigid motion and too much into
//! articulation. A rotation is one global quantity; the per-node head can only express it as
//! the product of a global latent and every node's own position. This head makes it explicit:
//! the network predicts a rotation R (6-D form, Zhou et al. 2019) and a shift t from the
//! masked mean of the final tokens, and the output pose is
//! `P' = R·(P̂ − c) + c + σ_P·t`, with `P̂ = P_rest + σ_P·x̂0` the per-node prediction and `c`
//! the rest centroid of the rig's nodes. The last layer starts near zero, so a fresh network
//! starts at R = I, t = 0 and trains like one without the head.

use candle_core::{D, Tensor};
use candle_nn::{Init, VarBuilder};

use super::NetError;
use super::denoiser::PreparedRig;
use super::layers::Linear;

/// Output values of the head: two 3-vectors of the 6-D rotation form and one shift.
const MOTION_VALUES: usize = 9;

/// Standard deviation of the last layer's initial weights: small enough that a fresh network
/// is the identity motion to within 1e-3 rad, large enough that every weight of the head
/// receives a gradient from the first step.
const INIT_STD: f64 = 1e-3;

/// The head's weights: `rigid1` (d → d, GELU) and `rigid2` (d → 9).
#[derive(Clone, Debug)]
pub struct RigidHead {
    hidden: Linear,
    out: Linear,
    /// Sampling-time multiplier of the predicted motion (1 as trained; see
    /// [`RigidHead::set_gain`]).
    gain: f32,
}

impl RigidHead {
    /// Loads (or creates) the head's weights under `vb` for tokens of width `d`.
    pub fn new(vb: VarBuilder, d: usize) -> Result<Self, NetError> {
        Ok(Self {
            hidden: Linear::new(vb.pp("rigid1"), d, d)?,
            out: Linear::with_init(
                vb.pp("rigid2"),
                d,
                MOTION_VALUES,
                Init::Randn {
                    mean: 0.0,
                    stdev: INIT_STD,
                },
            )?,
            gain: 1.0,
        })
    }

    /// Scales the predicted motion (the rotation's offset from the identity in the 6-D form,
    /// and the shift) by `gain` from now on: 0 switches the head's motion off, 1 is the
    /// trained head, above 1 exaggerates whole-body moves. A sampling-time diagnostic of how
    /// much whole-body motion the head carries; refuses a gain that is not finite or lies
    /// outside [0, 4].
    pub fn set_gain(&mut self, gain: f32) -> Result<(), NetError> {
        if !(gain.is_finite() && (0.0..=4.0).contains(&gain)) {
            return Err(NetError::Input {
                field: "rigid_gain",
                msg: format!("{gain} is not in [0, 4]"),
            });
        }
        self.gain = gain;
        Ok(())
    }

    /// Number of trainable scalars of a head over tokens of width `d`.
    pub fn parameter_count(d: usize) -> usize {
        (d * d + d) + (d * MOTION_VALUES + MOTION_VALUES)
    }

    /// Matrix-product FLOPs per pose (the pooled MLP; the per-node rotation is 18 per node
    /// and left out like the other element-wise work).
    pub fn flops_per_pose(d: usize) -> u64 {
        let d = d as u64;
        2 * d * d + 2 * d * MOTION_VALUES as u64
    }

    /// Moves the per-node prediction `x0 [B, J, 3]` (normalised offsets in units of σ_P) by
    /// each row's rigid motion, read from the final tokens `h [B·J, d]`. `valid [B, J, 1]`
    /// marks real nodes when the batch is padded. Differentiable; padded nodes stay where
    /// they were (the caller zeroes them).
    pub fn apply(
        &self,
        rows: &[&PreparedRig],
        h: &Tensor,
        x0: &Tensor,
        valid: Option<&Tensor>,
    ) -> Result<Tensor, NetError> {
        let (b, jmax, _) = x0.dims3()?;
        let d = h.dim(1)?;
        let h = h.reshape((b, jmax, d))?;
        let counts: Vec<f32> = rows.iter().map(|r| r.len().clamp(1, jmax) as f32).collect();
        let counts = Tensor::from_vec(counts, (b, 1), h.device())?;
        let summed = match valid {
            Some(v) => h.broadcast_mul(v)?.sum(1)?,
            None => h.sum(1)?,
        };
        let pooled = summed.broadcast_div(&counts)?;
        let g = super::fast::gelu_differentiable(&self.hidden.forward(&pooled)?)?;
        let mut motion = self.out.forward(&g)?;
        if self.gain != 1.0 {
            motion = (motion * f64::from(self.gain))?;
        }
        let rt = rotation_transposed(&motion.narrow(1, 0, 6)?)?;
        let shift = motion.narrow(1, 6, 3)?.unsqueeze(1)?;
        let arm = centred_rest(rows, jmax, h.device())?;
        // x' = (arm + x0)·Rᵀ − arm + t, all in units of σ_P: the rotation turns the whole
        // predicted pose about the rest centroid.
        let turned = (&arm + x0)?.matmul(&rt)?;
        Ok((turned - arm)?.broadcast_add(&shift)?)
    }
}

/// `Rᵀ [B, 3, 3]` from the 6-D form `[B, 6]`, read as offsets from the identity's first two
/// columns: Gram–Schmidt on the two columns, then their cross product.
fn rotation_transposed(six: &Tensor) -> Result<Tensor, NetError> {
    let b = six.dim(0)?;
    let eye = Tensor::from_vec(vec![1f32, 0., 0., 0., 1., 0.], (1, 6), six.device())?;
    let six = six.broadcast_add(&eye)?;
    let unit = |v: &Tensor| -> Result<Tensor, NetError> {
        let len = (v.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
        Ok(v.broadcast_div(&len)?)
    };
    let c1 = unit(&six.narrow(1, 0, 3)?)?;
    let a2 = six.narrow(1, 3, 3)?;
    let along = (&c1 * &a2)?.sum_keepdim(1)?;
    let c2 = unit(&(a2 - c1.broadcast_mul(&along)?)?)?;
    let c3 = cross(&c1, &c2)?;
    // Row k of Rᵀ is column k of R.
    Ok(Tensor::stack(&[&c1, &c2, &c3], 1)?.reshape((b, 3, 3))?)
}

/// Row-wise cross product of two `[B, 3]` tensors.
fn cross(a: &Tensor, b: &Tensor) -> Result<Tensor, NetError> {
    let c = |t: &Tensor, i: usize| t.narrow(D::Minus1, i, 1);
    let (a0, a1, a2) = (c(a, 0)?, c(a, 1)?, c(a, 2)?);
    let (b0, b1, b2) = (c(b, 0)?, c(b, 1)?, c(b, 2)?);
    let x = ((&a1 * &b2)? - (&a2 * &b1)?)?;
    let y = ((&a2 * &b0)? - (&a0 * &b2)?)?;
    let z = ((&a0 * &b1)? - (&a1 * &b0)?)?;
    Ok(Tensor::cat(&[x, y, z], 1)?)
}

/// Every node's rest position minus the rest centroid, in units of σ_P (`scale`): the lever
/// arms the head's rotation turns. A per-rig constant, computed once by
/// [`super::Denoiser::prepare`].
pub(crate) fn rest_arms(rest: &[[f32; 3]], scale: f32) -> Vec<[f32; 3]> {
    let n = rest.len();
    let inv = 1.0 / scale.max(1e-6);
    let mut c = [0f32; 3];
    for p in rest {
        for k in 0..3 {
            c[k] += p[k] / n as f32;
        }
    }
    rest.iter()
        .map(|p| std::array::from_fn(|k| (p[k] - c[k]) * inv))
        .collect()
}

/// The rows' [`rest_arms`] as one `[B, J, 3]` tensor (zeros on padding).
fn centred_rest(
    rows: &[&PreparedRig],
    jmax: usize,
    device: &candle_core::Device,
) -> Result<Tensor, NetError> {
    let mut arm = vec![0f32; rows.len() * jmax * 3];
    for (i, r) in rows.iter().enumerate() {
        let arms = r.rigid_arms().ok_or_else(|| NetError::Input {
            field: "rows",
            msg: "a rig was prepared by a model without the rigid-motion head".into(),
        })?;
        for (j, a) in arms.iter().take(jmax).enumerate() {
            arm[(i * jmax + j) * 3..][..3].copy_from_slice(a);
        }
    }
    Ok(Tensor::from_vec(arm, (rows.len(), jmax, 3), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn mat(rt: &Tensor) -> Vec<Vec<f32>> {
        rt.squeeze(0).unwrap().to_vec2().unwrap()
    }

    #[test]
    fn zero_offsets_are_the_identity() {
        let six = Tensor::zeros((1, 6), DType::F32, &Device::Cpu).unwrap();
        let m = mat(&rotation_transposed(&six).unwrap());
        for (i, row) in m.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-6, "R[{i}][{j}] = {v}");
            }
        }
    }

    #[test]
    fn any_offsets_give_a_proper_rotation() {
        let six = Tensor::from_vec(
            vec![0.3f32, -1.2, 0.5, 2.0, 0.1, -0.7],
            (1, 6),
            &Device::Cpu,
        )
        .unwrap();
        let m = mat(&rotation_transposed(&six).unwrap());
        // Orthonormal rows.
        for i in 0..3 {
            for j in 0..3 {
                let dot: f32 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-5, "rows {i},{j}: {dot}");
            }
        }
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert!((det - 1.0).abs() < 1e-5, "det {det}");
        // The first column follows the first 3-vector's direction.
        let a = [1.3f32, -1.2, 0.5];
        let len = a.iter().map(|v| v * v).sum::<f32>().sqrt();
        for k in 0..3 {
            assert!((m[0][k] - a[k] / len).abs() < 1e-5);
        }
    }
}
