//! The ViPS supplement's over-fitting measure O_NN.

use super::nn::{kth_neighbour_radii, nearest_distance};
use super::{EvalError, MAX_NN_SET, check};

/// O_NN = (mean over `gt` of the distance to the nearest *other* `gt` vector) ÷ (mean over
/// `generated` of the distance to the nearest `gt` vector).
///
/// Generated samples that sit closer to the ground truth than the ground truth sits to itself
/// give O_NN > 1: memorisation. O_NN ≤ 1 means no over-fitting; O_NN ≪ 1 means the generated
/// set lies away from the ground truth (misaligned distributions). The paper uses 200 vectors
/// per set. Euclidean distances on flattened normalised offsets; scale-invariant.
///
/// Returns `f64::INFINITY` when every generated vector coincides with a ground-truth vector
/// while the ground truth itself is spread out (exact copies).
///
/// Errors if `gt` has fewer than 2 vectors, `generated` is empty, either set exceeds
/// [`MAX_NN_SET`], vectors mismatch or are not finite, or the ratio is 0/0 (all vectors equal).
pub fn o_nn(generated: &[Vec<f32>], gt: &[Vec<f32>]) -> Result<f64, EvalError> {
    check::vector_pair("generated", generated, "gt", gt, MAX_NN_SET)?;
    if gt.len() < 2 {
        return Err(EvalError::TooFew {
            what: "gt",
            need: 2,
            got: gt.len(),
        });
    }
    let intra = mean(&kth_neighbour_radii(gt, 1));
    let nearest: Vec<f64> = generated.iter().map(|g| nearest_distance(g, gt)).collect();
    let inter = mean(&nearest);
    match (intra > 0.0, inter > 0.0) {
        (_, true) => Ok(intra / inter),
        (true, false) => Ok(f64::INFINITY),
        (false, false) => Err(EvalError::Degenerate(
            "o_nn: every ground-truth and generated vector coincides (0/0)".into(),
        )),
    }
}

/// Arithmetic mean of a non-empty slice.
fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}
