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
    Ok((mean_term + trace(&s1) + trace(&s2) - 2.0 * cross).max(0.0))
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
