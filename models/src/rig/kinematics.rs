//! Forward kinematics and positions → glTF-local rotations (DESIGN.md §2).
//!
//! Every joint's world matrix is `world_parent · pre · local` (for a root joint, `pre · local`),
//! where `pre` is [`Joint::pre`] and `local` the joint's glTF-local TRS. All positions are in
//! the glTF scene frame, in the file's units.
//!
//! [`solve_pose`] turns positions of the model nodes into local rotations:
//! - a node with one node child gets the swing rotation that maps its rest bone onto the posed
//!   bone, expressed in its glTF parent node's frame, so its twist follows the parent;
//! - a node with several node children gets a weighted Kabsch fit over its child offsets
//!   (weights: rest bone lengths, see [`solve_pose`]);
//! - a leaf node keeps its rest local rotation, so it inherits its parent's rotation;
//! - every root node's translation is set so that it lands on its given position;
//! - non-node joints (control, IK and helper bones) keep their rest local transform.
//!
//! FK over those locals keeps every rest bone length, so the solved pose is bone-length exact.

use glam::{DMat3, DQuat, DVec3, Mat4, Quat, Vec3};
use thiserror::Error;

use super::types::{Rig, Trs, swing};

/// Why a kinematics call refused its input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum KinematicsError {
    /// A per-joint or per-node slice has the wrong length.
    #[error("{what}: expected {expected} entries, got {got}")]
    WrongLength {
        /// Which argument.
        what: &'static str,
        /// The length the rig asks for.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// An input value is NaN or infinite.
    #[error("{what}[{index}] is not finite")]
    NonFinite {
        /// Which argument.
        what: &'static str,
        /// Index of the offending entry.
        index: usize,
    },
    /// The rig breaks one of its own invariants (see [`Rig`]).
    #[error("invalid rig: {0}")]
    InvalidRig(String),
}

/// Bone lengths below this fraction of the rig's rest extent count as zero length: such a bone
/// has no direction to aim (and is skipped by [`bone_length_error`]).
pub const ZERO_BONE_FRACTION: f32 = 1e-6;

/// Relative weight of the pull towards the rest orientation in the Kabsch fit. It only decides
/// between rotations that fit the children equally well (all children on one line), where it
/// picks the smallest rotation from rest; elsewhere it moves the fit by about 1e-6 rad.
const KABSCH_REST_BIAS: f64 = 1e-6;

/// The rest local transform of every joint, in joint order.
pub fn rest_locals(rig: &Rig) -> Vec<Trs> {
    rig.joints.iter().map(|j| j.rest_local).collect()
}

/// Checks the structural invariants the kinematics code relies on: parents precede children,
/// node indices are in range and ascending, and node parents precede their children.
pub fn validate_rig(rig: &Rig) -> Result<(), KinematicsError> {
    for (j, joint) in rig.joints.iter().enumerate() {
        if let Some(p) = joint.parent
            && p >= j
        {
            return Err(KinematicsError::InvalidRig(format!(
                "joint {j} ({}) has parent {p}, which does not precede it",
                joint.name
            )));
        }
    }
    if rig.node_parents.len() != rig.nodes.len() {
        return Err(KinematicsError::InvalidRig(format!(
            "{} nodes but {} node parents",
            rig.nodes.len(),
            rig.node_parents.len()
        )));
    }
    for (i, &j) in rig.nodes.iter().enumerate() {
        if j >= rig.joints.len() {
            return Err(KinematicsError::InvalidRig(format!(
                "node {i} names joint {j}, but the rig has {} joints",
                rig.joints.len()
            )));
        }
        if i > 0 && rig.nodes[i - 1] >= j {
            return Err(KinematicsError::InvalidRig(format!(
                "nodes are not ascending at node {i}"
            )));
        }
        if let Some(p) = rig.node_parents[i]
            && p >= i
        {
            return Err(KinematicsError::InvalidRig(format!(
                "node {i} has node parent {p}, which does not precede it"
            )));
        }
    }
    Ok(())
}

/// The matrix that maps joint `j`'s local TRS into the scene frame: `world_parent · pre`.
fn parent_frame(rig: &Rig, world: &[Mat4], j: usize) -> Mat4 {
    let joint = &rig.joints[j];
    match joint.parent.and_then(|p| world.get(p)) {
        Some(wp) => *wp * joint.pre,
        None => joint.pre,
    }
}

fn check_trs(what: &'static str, index: usize, t: &Trs) -> Result<(), KinematicsError> {
    let finite = t.translation.is_finite() && t.rotation.is_finite() && t.scale.is_finite();
    if finite {
        Ok(())
    } else {
        Err(KinematicsError::NonFinite { what, index })
    }
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), KinematicsError> {
    if expected == got {
        Ok(())
    } else {
        Err(KinematicsError::WrongLength {
            what,
            expected,
            got,
        })
    }
}

fn check_points(what: &'static str, points: &[Vec3]) -> Result<(), KinematicsError> {
    match points.iter().position(|p| !p.is_finite()) {
        Some(index) => Err(KinematicsError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Forward kinematics: the scene-frame world matrix of every joint, given one glTF-local TRS per
/// joint in [`Rig::joints`] order.
pub fn fk(rig: &Rig, locals: &[Trs]) -> Result<Vec<Mat4>, KinematicsError> {
    validate_rig(rig)?;
    check_len("locals", rig.joints.len(), locals.len())?;
    for (j, local) in locals.iter().enumerate() {
        check_trs("locals", j, local)?;
    }
    Ok(fk_unchecked(rig, locals))
}

/// FK without the input checks, for rigs and locals this crate built itself. A missing local
/// counts as the joint's rest local; a parent that does not precede its child counts as none.
pub(crate) fn fk_unchecked(rig: &Rig, locals: &[Trs]) -> Vec<Mat4> {
    let mut world = Vec::with_capacity(rig.joints.len());
    for (j, joint) in rig.joints.iter().enumerate() {
        let local = locals.get(j).unwrap_or(&joint.rest_local);
        let m = parent_frame(rig, &world, j) * local.matrix();
        world.push(m);
    }
    world
}

/// A pose solved from node positions: local transforms, world matrices and positions of every
/// joint, bone-length exact.
#[derive(Clone, Debug, PartialEq)]
pub struct SolvedPose {
    /// glTF-local TRS per joint, in [`Rig::joints`] order (what a DCC tool keys).
    pub locals: Vec<Trs>,
    /// Scene-frame world matrix per joint (FK of `locals`).
    pub world: Vec<Mat4>,
    /// Scene-frame world position per joint.
    pub positions: Vec<Vec3>,
}

/// The scene extent of the rest skeleton (bounding-box diagonal of the rest joint positions,
/// at least 1e-12 so ratios stay finite).
fn rest_extent(rig: &Rig) -> f32 {
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    for j in &rig.joints {
        let p = j.rest_position();
        lo = lo.min(p);
        hi = hi.max(p);
    }
    if rig.joints.is_empty() {
        return 1.0;
    }
    (hi - lo).length().max(1e-12)
}

/// For every joint, its node index if it is a model node.
fn node_index_of_joint(rig: &Rig) -> Vec<Option<usize>> {
    let mut out = vec![None; rig.joints.len()];
    for (i, &j) in rig.nodes.iter().enumerate() {
        if let Some(slot) = out.get_mut(j) {
            *slot = Some(i);
        }
    }
    out
}

/// Solves glTF-local transforms from model-node positions (DESIGN.md §2), then runs FK with the
/// rest bone lengths.
///
/// `node_positions` holds one scene-frame position per model node, in [`Rig::nodes`] order.
///
/// - **One node child:** the node's local rotation becomes `swing(a, b) · rest_rotation`, where
///   `a` is the rest offset to the child and `b` the posed offset, both in the node's glTF
///   parent frame. The twist about the bone therefore follows the parent.
/// - **Several node children:** the rotation is the weighted Kabsch (Horn) fit that maps the
///   rest child directions onto the posed ones, each child weighted by its rest bone length, so
///   long bones (spine, neck) dominate short ones (a toe stub). Children that sit on the node
///   (zero rest or posed offset) have no direction and are left out.
/// - **Leaf nodes** (and nodes whose children all sit on them) keep their rest local rotation,
///   so they inherit their parent's rotation.
/// - **Root nodes** (no node parent; several in a multi-root rig) get the local translation that
///   puts them at their given position. Every other node keeps its rest translation, so bone
///   lengths stay at rest.
/// - **Non-node joints** keep their rest local transform and ride along with their parent. A
///   non-node joint between a node and its node child stays rigid, and the rotation that aims
///   the child goes on the node itself, the nearest joint that is one.
/// - Scales stay at rest.
pub fn solve_pose(rig: &Rig, node_positions: &[Vec3]) -> Result<SolvedPose, KinematicsError> {
    validate_rig(rig)?;
    check_len("node_positions", rig.nodes.len(), node_positions.len())?;
    check_points("node_positions", node_positions)?;

    let node_of = node_index_of_joint(rig);
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); rig.nodes.len()];
    for (i, p) in rig.node_parents.iter().enumerate() {
        if let Some(p) = *p {
            children[p].push(i);
        }
    }
    let min_len = rest_extent(rig) * ZERO_BONE_FRACTION;

    let mut locals = Vec::with_capacity(rig.joints.len());
    let mut world: Vec<Mat4> = Vec::with_capacity(rig.joints.len());
    for (j, joint) in rig.joints.iter().enumerate() {
        let frame = parent_frame(rig, &world, j);
        let mut local = joint.rest_local;
        if let Some(n) = node_of[j] {
            let inv_frame = invert(&frame, j)?;
            if rig.node_parents[n].is_none() {
                local.translation = inv_frame.transform_point3(node_positions[n]);
            }
            // The node's own frame at rest, to read each child's fixed offset in it.
            let inv_rest = invert(&joint.rest_world, j)?;
            let mut pairs = Vec::with_capacity(children[n].len());
            for &c in &children[n] {
                let child_rest = rig.joints[rig.nodes[c]].rest_position();
                let bone_rest = (child_rest - joint.rest_position()).length();
                // Child offset in the joint's local frame, then in the parent frame at rest
                // rotation: R0 · S · q.
                let q = inv_rest.transform_point3(child_rest);
                let a = local.rotation * (local.scale * q);
                let b = inv_frame.transform_point3(node_positions[c]) - local.translation;
                let posed = node_positions[c] - frame.transform_point3(local.translation);
                if bone_rest <= min_len || posed.length() <= min_len {
                    continue;
                }
                if a.length_squared() > 0.0 && b.length_squared() > 0.0 {
                    pairs.push((a.normalize(), b.normalize(), bone_rest));
                }
            }
            let delta = match pairs.as_slice() {
                [] => Quat::IDENTITY,
                [(a, b, _)] => swing(*a, *b),
                many => kabsch(many),
            };
            local.rotation = (delta * local.rotation).normalize();
        }
        world.push(frame * local.matrix());
        locals.push(local);
    }
    let positions = world.iter().map(|m| m.w_axis.truncate()).collect();
    Ok(SolvedPose {
        locals,
        world,
        positions,
    })
}

fn invert(m: &Mat4, joint: usize) -> Result<Mat4, KinematicsError> {
    let det = m.determinant();
    if !det.is_finite() || det.abs() < 1e-30 {
        return Err(KinematicsError::InvalidRig(format!(
            "joint {joint}: singular transform (determinant {det})"
        )));
    }
    Ok(m.inverse())
}

/// Weighted Kabsch fit by Horn's quaternion method: the rotation `q` maximising
/// `Σ w · b · (q a)` over vector pairs `(a, b, w)` (unit directions in the pose solver, centred
/// node positions in `data::rigid`), with a tiny pull towards identity ([`KABSCH_REST_BIAS`])
/// that only breaks ties.
pub(crate) fn kabsch(pairs: &[(Vec3, Vec3, f32)]) -> Quat {
    let mut s = DMat3::ZERO;
    let mut total = 0.0f64;
    for (a, b, w) in pairs {
        let (a, b, w) = (a.as_dvec3(), b.as_dvec3(), f64::from(*w));
        s += DMat3::from_cols(a * (w * b.x), a * (w * b.y), a * (w * b.z));
        total += w;
    }
    s += DMat3::from_diagonal(DVec3::splat(KABSCH_REST_BIAS * total.max(1e-300)));
    // s.col(k)[l] = Σ w a_l b_k  ⇒  S_lk in Horn's notation (S_xy = Σ a_x b_y).
    let e = |l: usize, k: usize| s.col(k)[l];
    let (sxx, sxy, sxz) = (e(0, 0), e(0, 1), e(0, 2));
    let (syx, syy, syz) = (e(1, 0), e(1, 1), e(1, 2));
    let (szx, szy, szz) = (e(2, 0), e(2, 1), e(2, 2));
    let n = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let v = top_eigenvector(n);
    let q = DQuat::from_xyzw(v[1], v[2], v[3], v[0]);
    if !q.is_finite() || q.length_squared() < 1e-24 {
        return Quat::IDENTITY;
    }
    let q = q.normalize();
    Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32).normalize()
}

/// Right-multiplies `m` by the plane rotation (c, s) in columns (p, q).
fn rotate_columns(m: &mut [[f64; 4]; 4], p: usize, q: usize, c: f64, s: f64) {
    for row in m.iter_mut() {
        let (x, y) = (row[p], row[q]);
        row[p] = c * x - s * y;
        row[q] = s * x + c * y;
    }
}

/// The eigenvector of the largest eigenvalue of a symmetric 4×4 matrix (cyclic Jacobi).
pub(crate) fn top_eigenvector(mut a: [[f64; 4]; 4]) -> [f64; 4] {
    let mut v = [[0.0f64; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..50 {
        let off: f64 = (0..4)
            .flat_map(|p| ((p + 1)..4).map(move |q| (p, q)))
            .map(|(p, q)| a[p][q] * a[p][q])
            .sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..4 {
            for q in (p + 1)..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                // signum(0.0) is 1.0, which gives the 45° rotation a tie needs.
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // a ← Jᵀ a J and v ← v J for the plane rotation J in (p, q).
                rotate_columns(&mut a, p, q, c, s);
                let (rp, rq) = (a[p], a[q]);
                for (k, (x, y)) in rp.iter().zip(&rq).enumerate() {
                    a[p][k] = c * x - s * y;
                    a[q][k] = s * x + c * y;
                }
                rotate_columns(&mut v, p, q, c, s);
            }
        }
    }
    let best = (0..4)
        .max_by(|&x, &y| a[x][x].total_cmp(&a[y][y]))
        .unwrap_or(0);
    [v[0][best], v[1][best], v[2][best], v[3][best]]
}

/// The raw network pose for every joint: model nodes exactly where `node_positions` puts them
/// (in [`Rig::nodes`] order), and each non-node joint carried rigidly by its nearest node
/// ancestor, with that ancestor's rotation from [`solve_pose`], translated so the ancestor sits
/// at its raw position. Non-node joints with no node ancestor stay at rest.
pub fn joint_positions_from_nodes(
    rig: &Rig,
    node_positions: &[Vec3],
) -> Result<Vec<Vec3>, KinematicsError> {
    let solved = solve_pose(rig, node_positions)?;
    let node_of = node_index_of_joint(rig);
    // The nearest node ancestor-or-self of every joint (parents precede children).
    let mut anchor: Vec<Option<usize>> = Vec::with_capacity(rig.joints.len());
    for (j, joint) in rig.joints.iter().enumerate() {
        let a = match node_of[j] {
            Some(n) => Some(n),
            None => joint.parent.and_then(|p| anchor.get(p).copied().flatten()),
        };
        anchor.push(a);
    }
    let out = rig
        .joints
        .iter()
        .enumerate()
        .map(|(j, joint)| match anchor[j] {
            Some(n) if node_of[j] == Some(n) => node_positions[n],
            // Between a node and this joint every joint keeps its rest local transform, so the
            // solved pose carries it rigidly; shift it by the node's raw-versus-solved offset.
            Some(n) => solved.positions[j] + (node_positions[n] - solved.positions[rig.nodes[n]]),
            None => joint.rest_position(),
        })
        .collect();
    Ok(out)
}

/// Mean relative bone-length error `|len − len_rest| / len_rest` over the model's node bones
/// (each node and its node parent), for node positions in [`Rig::nodes`] order. Bones whose rest
/// length is below [`ZERO_BONE_FRACTION`] of the rig's extent are skipped; a rig with no bones
/// scores 0.
pub fn bone_length_error(rig: &Rig, node_positions: &[Vec3]) -> Result<f32, KinematicsError> {
    validate_rig(rig)?;
    check_len("node_positions", rig.nodes.len(), node_positions.len())?;
    check_points("node_positions", node_positions)?;
    let rest = rig.node_rest_positions();
    let min_len = rest_extent(rig) * ZERO_BONE_FRACTION;
    let mut sum = 0.0f64;
    let mut count = 0usize;
    for (i, p) in rig.node_parents.iter().enumerate() {
        let Some(p) = *p else { continue };
        let rest_len = (rest[i] - rest[p]).length();
        if rest_len <= min_len {
            continue;
        }
        let len = (node_positions[i] - node_positions[p]).length();
        sum += f64::from((len - rest_len).abs() / rest_len);
        count += 1;
    }
    Ok(if count == 0 {
        0.0
    } else {
        (sum / count as f64) as f32
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kabsch_recovers_a_known_rotation() {
        let q = Quat::from_euler(glam::EulerRot::XYZ, 0.4, -1.1, 2.0);
        let dirs = [Vec3::X, Vec3::Y, Vec3::new(1.0, 1.0, 1.0).normalize()];
        let pairs: Vec<_> = dirs.iter().map(|&a| (a, q * a, 1.0)).collect();
        let got = kabsch(&pairs);
        assert!(got.dot(q).abs() > 1.0 - 1e-6, "{got:?} vs {q:?}");
    }

    #[test]
    fn kabsch_on_collinear_children_is_the_swing() {
        let a = Vec3::new(0.0, 1.0, 0.0);
        let b = Vec3::new(1.0, 1.0, 0.0).normalize();
        let got = kabsch(&[(a, b, 1.0), (a, b, 2.0)]);
        assert!(got.dot(swing(a, b)).abs() > 1.0 - 1e-5);
    }
}
