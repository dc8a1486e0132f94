//! Per-node features that stand in for the paper's Diff3f features (DESIGN.md §1).
//!
//! Each node gets a fixed-length vector of [`FEATURE_DIM`] numbers in two parts:
//! - [`mesh`]: per-vertex descriptors of the rest mesh, averaged per node with the paper's
//!   skin-weight mean `F_i = Σ_v W_iv F_v / Σ_v W_iv`;
//! - [`skeleton`]: descriptors of the node's place in the skeleton.
//!
//! All of it is computed in the model's normalised frame (bbox diagonal 1, origin at the rest
//! root's x/z and the floor), so it does not depend on the file's units or on translation. The
//! vector-valued slots ([`VECTOR_SLOTS`]) turn with the character under a yaw rotation, the
//! others are yaw-invariant, which lets training rotate features instead of recomputing them.

pub mod mesh;
pub mod names;
pub mod skeleton;

use glam::{Quat, Vec3};

pub use mesh::{MESH_DIM, mesh_features};
pub use names::{NAME_DIM, name_features};
pub use skeleton::{SKELETON_DIM, skeleton_features};

/// Length of a node's feature vector: the mesh part followed by the skeleton part.
pub const FEATURE_DIM: usize = MESH_DIM + SKELETON_DIM;

/// Start offsets of the 3-vectors inside a feature vector that rotate with the character
/// (mean position, mean normal, rest bone direction).
pub const VECTOR_SLOTS: [usize; 3] = [
    mesh::MEAN_POSITION,
    mesh::MEAN_NORMAL,
    MESH_DIM + skeleton::BONE_DIRECTION,
];

/// The complete feature matrix of a rig's model nodes: `nodes × FEATURE_DIM`.
///
/// `rest` holds the normalised rest positions of the nodes, `parents` their parents (index into
/// the node list), and `mesh` the mesh part from [`mesh_features`] (or `None` for a
/// skeleton-only rig, which gets zeros and a cleared has-mesh flag).
pub fn node_features(
    rest: &[Vec3],
    parents: &[Option<usize>],
    mesh: Option<&[[f32; MESH_DIM]]>,
) -> Vec<Vec<f32>> {
    let skel = skeleton_features(rest, parents);
    (0..rest.len())
        .map(|i| {
            let mut f = Vec::with_capacity(FEATURE_DIM);
            match mesh.and_then(|m| m.get(i)) {
                Some(m) => f.extend_from_slice(m),
                None => f.extend_from_slice(&[0.0; MESH_DIM]),
            }
            f.extend_from_slice(&skel[i]);
            f
        })
        .collect()
}

/// The feature matrix a model takes: [`node_features`], followed, when `with_names` is set
/// (a model trained with name features, [`crate::net::ModelMeta::name_features`]), by each
/// node's [`name_features`] from `names` (zeros for every node when `names` is `None`).
pub fn model_features(
    rest: &[Vec3],
    parents: &[Option<usize>],
    mesh: Option<&[[f32; MESH_DIM]]>,
    names: Option<&[[f32; NAME_DIM]]>,
    with_names: bool,
) -> Vec<Vec<f32>> {
    let mut out = node_features(rest, parents, mesh);
    if with_names {
        for (i, f) in out.iter_mut().enumerate() {
            match names.and_then(|n| n.get(i)) {
                Some(n) => f.extend_from_slice(n),
                None => f.extend_from_slice(&[0.0; NAME_DIM]),
            }
        }
    }
    out
}

/// The feature width of a model with or without name features.
pub fn model_feature_dim(with_names: bool) -> usize {
    FEATURE_DIM + if with_names { NAME_DIM } else { 0 }
}

/// Rotates the vector slots of feature vectors in place by `yaw` radians about +Y, matching a
/// rotation of the whole character (used by training augmentation).
pub fn rotate_yaw(features: &mut [Vec<f32>], yaw: f32) {
    let q = Quat::from_rotation_y(yaw);
    for f in features.iter_mut() {
        for &s in &VECTOR_SLOTS {
            if f.len() >= s + 3 {
                let v = q * Vec3::new(f[s], f[s + 1], f[s + 2]);
                f[s..s + 3].copy_from_slice(&v.to_array());
            }
        }
    }
}
