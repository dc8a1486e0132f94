//! Linear blend skinning of the rig's mesh.
//!
//! A joint's skin matrix is `joint_world · inverse(rest_world)`, both in the scene frame, so the
//! rest pose maps every vertex onto itself. A vertex moves with the weighted sum of its joints'
//! skin matrices ([`Mesh::influences`](super::types::Mesh)).

use glam::{Mat3, Mat4, Vec3};
use thiserror::Error;

use super::types::Rig;

/// Why skinning refused its input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SkinningError {
    /// `joint_world` does not hold one matrix per joint.
    #[error("joint_world: expected {expected} matrices, got {got}")]
    WrongLength {
        /// Number of joints in the rig.
        expected: usize,
        /// Number of matrices given.
        got: usize,
    },
    /// A joint's world matrix is not finite.
    #[error("joint_world[{0}] is not finite")]
    NonFinite(usize),
    /// A joint's rest world matrix cannot be inverted.
    #[error("joint {0}: rest world matrix is singular")]
    SingularRest(usize),
    /// The mesh's influences do not fit its vertices or the rig's joints.
    #[error("invalid influences: {0}")]
    InvalidInfluences(String),
}

/// The skin matrix of every joint: `joint_world[j] · inverse(rest_world[j])`.
pub fn skin_matrices(rig: &Rig, joint_world: &[Mat4]) -> Result<Vec<Mat4>, SkinningError> {
    if joint_world.len() != rig.joints.len() {
        return Err(SkinningError::WrongLength {
            expected: rig.joints.len(),
            got: joint_world.len(),
        });
    }
    joint_world
        .iter()
        .zip(&rig.joints)
        .enumerate()
        .map(|(j, (w, joint))| {
            if !w.is_finite() {
                return Err(SkinningError::NonFinite(j));
            }
            let det = joint.rest_world.determinant();
            if !det.is_finite() || det.abs() < 1e-30 {
                return Err(SkinningError::SingularRest(j));
            }
            Ok(*w * joint.rest_world.inverse())
        })
        .collect()
}

/// The blended skin matrix of each vertex, checking the influences against the rig.
fn blended(rig: &Rig, joint_world: &[Mat4]) -> Result<Vec<Mat4>, SkinningError> {
    let Some(mesh) = &rig.mesh else {
        return Ok(Vec::new());
    };
    let skin = skin_matrices(rig, joint_world)?;
    let inf = &mesh.influences;
    let n = mesh.positions.len();
    if inf.offsets.len() != n + 1 {
        return Err(SkinningError::InvalidInfluences(format!(
            "{} row offsets for {n} vertices (expected {})",
            inf.offsets.len(),
            n + 1
        )));
    }
    if inf.joints.len() != inf.weights.len() {
        return Err(SkinningError::InvalidInfluences(format!(
            "{} joint entries but {} weights",
            inf.joints.len(),
            inf.weights.len()
        )));
    }
    let mut out = Vec::with_capacity(n);
    for v in 0..n {
        let (a, b) = (inf.offsets[v] as usize, inf.offsets[v + 1] as usize);
        if a > b || b > inf.joints.len() {
            return Err(SkinningError::InvalidInfluences(format!(
                "vertex {v}: row {a}..{b} out of range"
            )));
        }
        let mut m = Mat4::ZERO;
        for (&j, &w) in inf.joints[a..b].iter().zip(&inf.weights[a..b]) {
            let s = skin.get(j as usize).ok_or_else(|| {
                SkinningError::InvalidInfluences(format!(
                    "vertex {v}: joint {j} out of range ({} joints)",
                    skin.len()
                ))
            })?;
            m += *s * w;
        }
        out.push(m);
    }
    Ok(out)
}

/// Linear blend skinning: the mesh's vertex positions (scene frame) for the given joint world
/// matrices, one per joint in [`Rig::joints`] order. A rig without a mesh gives no vertices.
pub fn skin_vertices(rig: &Rig, joint_world: &[Mat4]) -> Result<Vec<Vec3>, SkinningError> {
    let Some(mesh) = &rig.mesh else {
        return Ok(Vec::new());
    };
    let mats = blended(rig, joint_world)?;
    Ok(mats
        .iter()
        .zip(&mesh.positions)
        .map(|(m, p)| m.transform_point3(*p))
        .collect())
}

/// Linear blend skinning of positions and unit normals together. Normals go through the inverse
/// transpose of each vertex's blended matrix, so non-uniform scale keeps them perpendicular; a
/// normal that collapses to zero keeps its rest direction.
pub fn skin_vertices_and_normals(
    rig: &Rig,
    joint_world: &[Mat4],
) -> Result<(Vec<Vec3>, Vec<Vec3>), SkinningError> {
    let Some(mesh) = &rig.mesh else {
        return Ok((Vec::new(), Vec::new()));
    };
    let mats = blended(rig, joint_world)?;
    let mut positions = Vec::with_capacity(mats.len());
    let mut normals = Vec::with_capacity(mats.len());
    for (v, m) in mats.iter().enumerate() {
        positions.push(m.transform_point3(mesh.positions[v]));
        let rest_n = mesh.normals.get(v).copied().unwrap_or(Vec3::Y);
        let lin = Mat3::from_mat4(*m);
        // The cofactor matrix (det · inverse transpose) keeps normals right even when the
        // blended matrix is singular-ish; only the direction matters.
        let cof = Mat3::from_cols(
            lin.y_axis.cross(lin.z_axis),
            lin.z_axis.cross(lin.x_axis),
            lin.x_axis.cross(lin.y_axis),
        );
        let n = (cof * rest_n).try_normalize().unwrap_or(rest_n);
        normals.push(n);
    }
    Ok((positions, normals))
}
