//! Per-pose error measures: bone-length error, MPJPE and the edit error of unconstrained joints.

use super::check::{self, dist3};
use super::{EvalError, MAX_NODES};

/// Rest bones shorter than this (normalised units) are skipped by [`bone_length_error`]: their
/// relative error is undefined.
pub const MIN_BONE: f64 = 1e-6;

/// Mean relative bone-length error `|len − len_rest| / len_rest` over every bone (node with a
/// parent, rest length ≥ [`MIN_BONE`]) and every pose. A fraction: 0.03 is 3 %.
///
/// Errors if `rest`/`parents` are not a skeleton (equal lengths in 1..=[`MAX_NODES`], finite
/// rest points, every parent index below its child's), `poses` is empty, a pose has the wrong
/// node count or a non-finite value, or the rig has no bone of usable length.
pub fn bone_length_error(
    poses: &[Vec<[f32; 3]>],
    rest: &[[f32; 3]],
    parents: &[Option<usize>],
) -> Result<f64, EvalError> {
    check::skeleton(rest, parents)?;
    check::poses("poses", poses, rest.len())?;
    // (child, parent, rest length) of every usable bone.
    let bones: Vec<(usize, usize, f64)> = parents
        .iter()
        .enumerate()
        .filter_map(|(c, p)| p.map(|p| (c, p, dist3(&rest[c], &rest[p]))))
        .filter(|&(_, _, len)| len >= MIN_BONE)
        .collect();
    if bones.is_empty() {
        return Err(EvalError::Degenerate(format!(
            "bone_length_error: no bone of rest length ≥ {MIN_BONE} among {} nodes",
            rest.len()
        )));
    }
    let total: f64 = poses
        .iter()
        .map(|pose| {
            bones
                .iter()
                .map(|&(c, p, rest_len)| (dist3(&pose[c], &pose[p]) - rest_len).abs() / rest_len)
                .sum::<f64>()
        })
        .sum();
    Ok(total / (bones.len() * poses.len()) as f64)
}

/// Checks two pose sets pose-for-pose: equal counts, non-empty, and every pose with the node
/// count of `a[0]` (1..=[`MAX_NODES`]), finite.
fn paired_sets(a: &[Vec<[f32; 3]>], b: &[Vec<[f32; 3]>]) -> Result<usize, EvalError> {
    let nodes = a.first().ok_or(EvalError::Empty { what: "a" })?.len();
    if nodes == 0 || nodes > MAX_NODES {
        return Err(EvalError::BadParameter {
            what: "a",
            problem: format!("node count {nodes} is outside 1..={MAX_NODES}"),
        });
    }
    check::length("b", 0, a.len(), b.len())?;
    check::poses("a", a, nodes)?;
    check::poses("b", b, nodes)?;
    Ok(nodes)
}

/// Mean per-joint position error: the mean over poses and nodes of `‖a − b‖` (Euclidean, in
/// the poses' units, normalised here). `a[i]` is compared with `b[i]`.
///
/// Errors if the sets are empty or differ in pose count, or a pose has a different node count
/// from `a[0]` or a non-finite value.
pub fn mpjpe(a: &[Vec<[f32; 3]>], b: &[Vec<[f32; 3]>]) -> Result<f64, EvalError> {
    let nodes = paired_sets(a, b)?;
    let total: f64 = a
        .iter()
        .zip(b)
        .flat_map(|(pa, pb)| pa.iter().zip(pb).map(|(x, y)| dist3(x, y)))
        .sum();
    Ok(total / (a.len() * nodes) as f64)
}

/// Edit quality: the mean position error `‖pred − gt‖` over the joints that are *not* in
/// `constrained` (the joints that had targets). This measures how plausibly an edit moves the
/// rest of the body, which the targets do not dictate.
///
/// Errors if `pred` and `gt` differ in length, are empty or too large, hold a non-finite value,
/// if a constrained index is out of range or repeated, or if every joint is constrained.
pub fn edit_error(
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    constrained: &[usize],
) -> Result<f64, EvalError> {
    let nodes = gt.len();
    if nodes == 0 {
        return Err(EvalError::Empty { what: "gt" });
    }
    if nodes > MAX_NODES {
        return Err(EvalError::TooMany {
            what: "gt",
            max: MAX_NODES,
            got: nodes,
        });
    }
    check::pose("gt", 0, gt, nodes)?;
    check::pose("pred", 0, pred, nodes)?;
    let mut is_constrained = vec![false; nodes];
    for (index, &joint) in constrained.iter().enumerate() {
        let slot = is_constrained.get_mut(joint).ok_or(EvalError::OutOfRange {
            what: "constrained",
            index,
            value: joint,
            len: nodes,
        })?;
        if *slot {
            return Err(EvalError::Duplicate {
                what: "constrained",
                index,
                joint,
            });
        }
        *slot = true;
    }
    let free: Vec<f64> = pred
        .iter()
        .zip(gt)
        .zip(&is_constrained)
        .filter(|&(_, &c)| !c)
        .map(|((p, g), _)| dist3(p, g))
        .collect();
    if free.is_empty() {
        return Err(EvalError::Degenerate(
            "edit_error: every joint is constrained; nothing to measure".into(),
        ));
    }
    Ok(free.iter().sum::<f64>() / free.len() as f64)
}
