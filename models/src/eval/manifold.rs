//! Improved precision and recall (Kynkäänniemi et al. 2019, "Improved Precision and Recall
//! Metric for Assessing Generative Models") on k-NN manifolds.

use super::nn::{in_manifold, kth_neighbour_radii};
use super::{EvalError, MAX_NN_SET, check};

/// Largest neighbourhood size accepted.
pub const MAX_K: usize = 64;

/// Improved precision and recall of `generated` against the reference `gt`, returned as
/// `(precision, recall)`, each in [0, 1].
///
/// Each set's manifold is the union of balls around its points, of radius the distance to
/// that point's `k`-th nearest neighbour within its own set (the paper uses k = 3). Then
///
/// - precision = the fraction of `generated` points inside the `gt` manifold (plausibility);
/// - recall = the fraction of `gt` points inside the `generated` manifold (diversity).
///
/// A point on a ball's boundary counts as inside, so two identical sets score (1, 1).
/// Distances are Euclidean on the flattened normalised offsets; the measure is unchanged by a
/// common scale (σ_P). Cost O((n_gen + n_gt)²·d) time, O(n) memory.
///
/// Errors if `k` is 0 or above [`MAX_K`], if either set has `k` or fewer vectors (the k-th
/// neighbour must exist) or more than [`MAX_NN_SET`], or on mismatched or non-finite vectors.
pub fn precision_recall(
    generated: &[Vec<f32>],
    gt: &[Vec<f32>],
    k: usize,
) -> Result<(f64, f64), EvalError> {
    if k == 0 || k > MAX_K {
        return Err(EvalError::BadParameter {
            what: "k",
            problem: format!("{k} is outside 1..={MAX_K}"),
        });
    }
    check::vector_pair("generated", generated, "gt", gt, MAX_NN_SET)?;
    for (what, set) in [("generated", generated), ("gt", gt)] {
        if set.len() <= k {
            return Err(EvalError::TooFew {
                what,
                need: k + 1,
                got: set.len(),
            });
        }
    }
    let gen_radii = kth_neighbour_radii(generated, k);
    let gt_radii = kth_neighbour_radii(gt, k);
    let inside_gt = generated
        .iter()
        .filter(|g| in_manifold(g, gt, &gt_radii))
        .count();
    let inside_gen = gt
        .iter()
        .filter(|r| in_manifold(r, generated, &gen_radii))
        .count();
    Ok((
        inside_gt as f64 / generated.len() as f64,
        inside_gen as f64 / gt.len() as f64,
    ))
}
