//! Input validation shared by the metrics, and the offset flattening that feeds them.

use super::{EvalError, MAX_DIM, MAX_NODES};

/// Checks a set of flat vectors: non-empty, at most `max_len` items, all of one dimension
/// (1..=[`MAX_DIM`]) and all finite. Returns the dimension.
pub(crate) fn vectors(
    what: &'static str,
    set: &[Vec<f32>],
    max_len: usize,
) -> Result<usize, EvalError> {
    let first = set.first().ok_or(EvalError::Empty { what })?;
    if set.len() > max_len {
        return Err(EvalError::TooMany {
            what,
            max: max_len,
            got: set.len(),
        });
    }
    let dim = first.len();
    if dim == 0 || dim > MAX_DIM {
        return Err(EvalError::BadParameter {
            what,
            problem: format!("vector dimension {dim} is outside 1..={MAX_DIM}"),
        });
    }
    for (index, v) in set.iter().enumerate() {
        length(what, index, dim, v.len())?;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(EvalError::NonFinite { what, index });
        }
    }
    Ok(dim)
}

/// Largest coordinate difference at which two normalised rest poses count as one frame in
/// [`same_rest`]: far below any bone, far above float noise.
pub const SAME_REST_TOLERANCE: f32 = 1e-4;

/// Checks that the rest pose a model was conditioned on (`model_rest`) is the ground truth's
/// (`gt_rest`): the same node count and every coordinate within [`SAME_REST_TOLERANCE`].
/// Generated and ground-truth poses are only comparable in one normalised frame; a rig that
/// was imported differently for the two (a Draco file skeleton-only for one and with its
/// mesh for the other) fails here instead of scoring as a broken model.
pub fn same_rest(model_rest: &[[f32; 3]], gt_rest: &[[f32; 3]]) -> Result<(), EvalError> {
    if model_rest.len() != gt_rest.len() {
        return Err(EvalError::BadParameter {
            what: "model_rest",
            problem: format!(
                "{} nodes where the ground truth has {}: the rig was imported differently",
                model_rest.len(),
                gt_rest.len()
            ),
        });
    }
    for (index, (a, b)) in model_rest.iter().zip(gt_rest).enumerate() {
        // Not `f32::max`, which would drop a NaN: a non-finite node is refused too.
        let d = (0..3)
            .map(|k| (a[k] - b[k]).abs())
            .fold(0.0, |m: f32, v| if v.is_nan() || v > m { v } else { m });
        if d.is_nan() || d > SAME_REST_TOLERANCE {
            return Err(EvalError::BadParameter {
                what: "model_rest",
                problem: format!(
                    "node {index} rests {d:.3e} from the ground truth's rest (tolerance \
                     {SAME_REST_TOLERANCE:e}): the two are in different normalised frames"
                ),
            });
        }
    }
    Ok(())
}

/// Checks that two vector sets share one dimension. Returns it.
pub(crate) fn vector_pair(
    a_what: &'static str,
    a: &[Vec<f32>],
    b_what: &'static str,
    b: &[Vec<f32>],
    max_len: usize,
) -> Result<usize, EvalError> {
    let da = vectors(a_what, a, max_len)?;
    let db = vectors(b_what, b, max_len)?;
    length(b_what, 0, da, db)?;
    Ok(da)
}

/// Checks rest positions: 1..=[`MAX_NODES`] finite points.
pub(crate) fn rest_points(rest: &[[f32; 3]]) -> Result<(), EvalError> {
    if rest.is_empty() {
        return Err(EvalError::Empty { what: "rest" });
    }
    if rest.len() > MAX_NODES {
        return Err(EvalError::TooMany {
            what: "rest",
            max: MAX_NODES,
            got: rest.len(),
        });
    }
    for (index, p) in rest.iter().enumerate() {
        if p.iter().any(|x| !x.is_finite()) {
            return Err(EvalError::NonFinite {
                what: "rest",
                index,
            });
        }
    }
    Ok(())
}

/// Checks a skeleton: valid [`rest_points`], `parents` of the same length, and every parent
/// index smaller than its child's.
pub(crate) fn skeleton(rest: &[[f32; 3]], parents: &[Option<usize>]) -> Result<(), EvalError> {
    rest_points(rest)?;
    length("parents", 0, rest.len(), parents.len())?;
    for (index, parent) in parents.iter().enumerate() {
        if let Some(parent) = *parent
            && parent >= index
        {
            return Err(EvalError::ParentOrder { index, parent });
        }
    }
    Ok(())
}

/// Checks one pose: `nodes` finite positions.
pub(crate) fn pose(
    what: &'static str,
    index: usize,
    pose: &[[f32; 3]],
    nodes: usize,
) -> Result<(), EvalError> {
    length(what, index, nodes, pose.len())?;
    if pose.iter().flatten().any(|x| !x.is_finite()) {
        return Err(EvalError::NonFinite { what, index });
    }
    Ok(())
}

/// Checks a pose set: non-empty, every pose `nodes` finite positions.
pub(crate) fn poses(
    what: &'static str,
    set: &[Vec<[f32; 3]>],
    nodes: usize,
) -> Result<(), EvalError> {
    if set.is_empty() {
        return Err(EvalError::Empty { what });
    }
    for (index, p) in set.iter().enumerate() {
        pose(what, index, p, nodes)?;
    }
    Ok(())
}

/// Flattens each pose's offsets from rest, `(pose − rest)`, into one `J·3` vector
/// (`[dx0, dy0, dz0, dx1, …]`), in normalised-frame units and *not* divided by σ_P (see the
/// module docs). This is the vector space of [`super::fsd()`], [`super::precision_recall`] and
/// [`super::o_nn`].
///
/// Errors if `rest` is empty, too large or not finite, or a pose has the wrong node count or a non-finite
/// value.
pub fn flatten_offsets(
    poses: &[Vec<[f32; 3]>],
    rest: &[[f32; 3]],
) -> Result<Vec<Vec<f32>>, EvalError> {
    rest_points(rest)?;
    self::poses("poses", poses, rest.len())?;
    Ok(poses
        .iter()
        .map(|p| {
            p.iter()
                .zip(rest)
                .flat_map(|(a, r)| [a[0] - r[0], a[1] - r[1], a[2] - r[2]])
                .collect()
        })
        .collect())
}

/// Euclidean distance between two points, in f64.
pub(crate) fn dist3(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let dx = f64::from(a[0]) - f64::from(b[0]);
    let dy = f64::from(a[1]) - f64::from(b[1]);
    let dz = f64::from(a[2]) - f64::from(b[2]);
    (dx * dx + dy * dy + dz * dz).sqrt()
}

/// Checks that item `index` of argument `what` has length `expected`.
pub(crate) fn length(
    what: &'static str,
    index: usize,
    expected: usize,
    got: usize,
) -> Result<(), EvalError> {
    if got == expected {
        Ok(())
    } else {
        Err(EvalError::Length {
            what,
            index,
            expected,
            got,
        })
    }
}
