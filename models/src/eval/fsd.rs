//! Fréchet distance between Gaussians fitted to two vector sets (FSD, DESIGN.md §6).

use super::linalg::{matmul, mean_cov, psd_sqrt, sym_eigenvalues};
use super::{EvalError, MAX_FSD_SET, check};

/// Fréchet (2-Wasserstein) distance between the Gaussians fitted to `generated` and `gt`:
///
/// `‖μ₁ − μ₂‖² + tr(Σ₁ + Σ₂ − 2 (Σ₁^½ Σ₂ Σ₁^½)^½)`
///
/// with sample means and unbiased covariances, computed in f64. Like FID, this is the
/// *squared* distance (units: offset²). Rank-deficient covariances (fewer samples than
/// dimensions, frozen nodes) are handled by clamping the tiny negative eigenvalues that
/// rounding produces to zero in both square roots; the result is clamped at 0 for the same
/// reason.
///
/// Inputs are the flattened normalised offsets of [`super::flatten_offsets`]. Cost: two
/// symmetric eigendecompositions and two matrix products of size d, O(d³), plus O(n·d²) for
/// the covariances.
///
/// Errors if either set has fewer than 2 vectors or more than [`MAX_FSD_SET`], if the
/// dimensions differ or exceed [`super::MAX_DIM`], or if a value is not finite.
pub fn fsd(generated: &[Vec<f32>], gt: &[Vec<f32>]) -> Result<f64, EvalError> {
    Ok(fsd_parts(generated, gt)?.total())
}

/// The terms of the Fréchet distance, which say *why* two sets differ: a mean shift
/// (`mean_term`), a spread mismatch (`trace_generated` against `trace_gt`) or misaligned
/// covariances (a small `cross` against the traces).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FsdParts {
    /// `‖μ₁ − μ₂‖²`.
    pub mean_term: f64,
    /// `tr Σ₁` of the generated set: its total variance.
    pub trace_generated: f64,
    /// `tr Σ₂` of the ground truth.
    pub trace_gt: f64,
    /// `tr (Σ₁^½ Σ₂ Σ₁^½)^½`.
    pub cross: f64,
}

impl FsdParts {
    /// The Fréchet distance these terms make, clamped at 0 against rounding.
    pub fn total(&self) -> f64 {
        (self.mean_term + self.trace_generated + self.trace_gt - 2.0 * self.cross).max(0.0)
    }

    /// `tr Σ₁ / tr Σ₂`: 1 when the generated set varies as much as the ground truth, below 1
    /// when it is under-dispersed. Infinite for a constant ground truth against a varied set,
    /// 1 when both are constant.
    pub fn spread(&self) -> f64 {
        if self.trace_gt > 0.0 {
            self.trace_generated / self.trace_gt
        } else if self.trace_generated > 0.0 {
            f64::INFINITY
        } else {
            1.0
        }
    }
}

/// The terms of [`fsd()`] (same inputs, same errors).
pub fn fsd_parts(generated: &[Vec<f32>], gt: &[Vec<f32>]) -> Result<FsdParts, EvalError> {
    let dim = check::vector_pair("generated", generated, "gt", gt, MAX_FSD_SET)?;
    for (what, set) in [("generated", generated), ("gt", gt)] {
        if set.len() < 2 {
            return Err(EvalError::TooFew {
                what,
                need: 2,
                got: set.len(),
            });
        }
    }
    let (mu1, s1) = mean_cov(generated, dim);
    let (mu2, s2) = mean_cov(gt, dim);
    let mean_term: f64 = mu1.iter().zip(&mu2).map(|(a, b)| (a - b) * (a - b)).sum();
    let trace = |m: &[f64]| (0..dim).map(|i| m[i * dim + i]).sum::<f64>();
    // tr((Σ₁^½ Σ₂ Σ₁^½)^½): the middle matrix is symmetric PSD, so its trace-sqrt is the sum of
    // the square roots of its (clamped) eigenvalues.
    let root1 = psd_sqrt(&s1, dim)?;
    let mut middle = matmul(&matmul(&root1, &s2, dim)?, &root1, dim)?;
    symmetrise(&mut middle, dim);
    let cross: f64 = sym_eigenvalues(&middle, dim)?
        .iter()
        .map(|l| l.max(0.0).sqrt())
        .sum();
    Ok(FsdParts {
        mean_term,
        trace_generated: trace(&s1),
        trace_gt: trace(&s2),
        cross,
    })
}

/// Averages `m` with its transpose, removing the rounding asymmetry of a product like S·A·S.
fn symmetrise(m: &mut [f64], n: usize) {
    for r in 0..n {
        for c in r + 1..n {
            let x = 0.5 * (m[r * n + c] + m[c * n + r]);
            m[r * n + c] = x;
            m[c * n + r] = x;
        }
    }
}
