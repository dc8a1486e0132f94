//! The rig types every crate shares. `Rig` is defined here and nowhere else.
//!
//! Conventions (DESIGN.md §2): every position and matrix here is in the glTF scene's world
//! frame, in the file's units, +Y up. The model's normalised frame lives in
//! [`crate::rig::normalize`] and never leaks into these types.

use glam::{Mat4, Quat, Vec3};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// A glTF local transform: translation, rotation, scale (applied as T·R·S).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trs {
    /// Translation.
    pub translation: Vec3,
    /// Rotation (unit quaternion).
    pub rotation: Quat,
    /// Scale.
    pub scale: Vec3,
}

impl Trs {
    /// The identity transform.
    pub const IDENTITY: Trs = Trs {
        translation: Vec3::ZERO,
        rotation: Quat::IDENTITY,
        scale: Vec3::ONE,
    };

    /// The matrix T·R·S.
    pub fn matrix(&self) -> Mat4 {
        Mat4::from_scale_rotation_translation(self.scale, self.rotation, self.translation)
    }

    /// Decomposes an affine matrix (shear, if any, is lost).
    pub fn from_matrix(m: &Mat4) -> Trs {
        let (scale, rotation, translation) = m.to_scale_rotation_translation();
        Trs {
            translation,
            rotation: rotation.normalize(),
            scale,
        }
    }
}

/// One skin joint. Every skin joint is kept, weighted or not, so outputs can name all of them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Joint {
    /// The joint's glTF node index in the source file (for procedural or structured rigs, the
    /// node index it gets on export).
    pub node: usize,
    /// The node's name (may be empty in the file; the importer then names it `node_<index>`).
    pub name: String,
    /// Parent joint as an index into [`Rig::joints`]: the nearest glTF ancestor that is a skin
    /// joint. Always smaller than this joint's own index (joints are topologically sorted).
    pub parent: Option<usize>,
    /// The static transform from the parent joint's world frame (or from the scene root, for a
    /// root joint) to the frame of this joint's glTF parent node: the product of the default
    /// local transforms of the non-joint nodes in between. Identity when there are none.
    pub pre: Mat4,
    /// The joint's local TRS in the rest (bind) pose, relative to its glTF parent node.
    pub rest_local: Trs,
    /// The joint's rest (bind) world matrix in the scene frame.
    pub rest_world: Mat4,
    /// Whether this joint is a model node: it carries skin weight or a rigid mesh, or the file
    /// is skeleton-only (DESIGN.md §2).
    pub is_node: bool,
}

impl Joint {
    /// The joint's rest position in the scene frame.
    pub fn rest_position(&self) -> Vec3 {
        self.rest_world.w_axis.truncate()
    }
}

/// Per-vertex skin influences in compressed-row form: vertex `v` has the influences
/// `offsets[v]..offsets[v + 1]` of `joints`/`weights`. Weights of a vertex sum to 1.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Influences {
    /// Row starts, one per vertex plus a final end.
    pub offsets: Vec<u32>,
    /// Joint of each influence, as an index into [`Rig::joints`].
    pub joints: Vec<u16>,
    /// Weight of each influence.
    pub weights: Vec<f32>,
}

impl Influences {
    /// The influences of vertex `v` as (joint index, weight) pairs.
    pub fn of(&self, v: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        let (a, b) = (self.offsets[v] as usize, self.offsets[v + 1] as usize);
        self.joints[a..b]
            .iter()
            .zip(&self.weights[a..b])
            .map(|(&j, &w)| (j as usize, w))
    }

    /// Number of vertices covered.
    pub fn vertex_count(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }
}

/// The skinned geometry bound to the skeleton, merged over all primitives, at rest, in the scene
/// frame. Rigid meshes parented under a joint are merged in with weight 1 on that joint.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Mesh {
    /// Vertex positions at rest.
    pub positions: Vec<Vec3>,
    /// Unit vertex normals at rest (computed from the triangles when the file has none).
    pub normals: Vec<Vec3>,
    /// Triangles as vertex index triples.
    pub triangles: Vec<[u32; 3]>,
    /// Skin influences per vertex.
    pub influences: Influences,
}

/// One animation clip, sampled at a fixed rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Clip {
    /// The clip's name (or `clip_<index>`).
    pub name: String,
    /// Sampling rate in frames per second.
    pub fps: f32,
    /// World positions of every skin joint per frame: `frames[f][j]` for [`Rig::joints`]`[j]`.
    pub frames: Vec<Vec<Vec3>>,
}

/// A problem the importer repaired or ignored; callers can show these to users.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Warning {
    /// A stable machine-readable code, such as `nan_weights` or `rest_ne_bind`.
    pub code: String,
    /// What happened and where (node or accessor index).
    pub message: String,
}

/// A rigged character: the skeleton, its skinned mesh (if any) and its animation clips.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// A display name (file stem or scene name).
    pub name: String,
    /// Every skin joint, topologically sorted (a parent precedes its children).
    pub joints: Vec<Joint>,
    /// The model's node set: indices into `joints` of the joints with `is_node`, ascending.
    pub nodes: Vec<usize>,
    /// Parent of each model node as an index into `nodes`: its nearest node ancestor.
    pub node_parents: Vec<Option<usize>>,
    /// The skinned mesh; `None` for a skeleton-only file.
    pub mesh: Option<Mesh>,
    /// Animation clips (possibly none).
    pub clips: Vec<Clip>,
    /// What the importer repaired or ignored.
    pub warnings: Vec<Warning>,
    /// The source GLB bytes, when the rig was imported from GLB; export appends to them so the
    /// character keeps its materials and textures.
    #[serde(skip)]
    pub source_glb: Option<std::sync::Arc<[u8]>>,
}

impl Rig {
    /// Rest positions of the model nodes, in node order.
    pub fn node_rest_positions(&self) -> Vec<Vec3> {
        self.nodes
            .iter()
            .map(|&j| self.joints[j].rest_position())
            .collect()
    }

    /// The joint name of each model node, in node order.
    pub fn node_names(&self) -> Vec<String> {
        self.nodes
            .iter()
            .map(|&j| self.joints[j].name.clone())
            .collect()
    }

    /// Rest positions of every skin joint, in joint order.
    pub fn joint_rest_positions(&self) -> Vec<Vec3> {
        self.joints.iter().map(Joint::rest_position).collect()
    }

    /// Recomputes `nodes` and `node_parents` from the joints' `is_node` flags and parents.
    pub fn rebuild_node_set(&mut self) {
        let mut node_of_joint = vec![None; self.joints.len()];
        self.nodes.clear();
        self.node_parents.clear();
        for (j, joint) in self.joints.iter().enumerate() {
            if !joint.is_node {
                continue;
            }
            let mut p = joint.parent;
            while let Some(pj) = p {
                if node_of_joint[pj].is_some() {
                    break;
                }
                p = self.joints[pj].parent;
            }
            node_of_joint[j] = Some(self.nodes.len());
            self.node_parents.push(p.and_then(|pj| node_of_joint[pj]));
            self.nodes.push(j);
        }
    }

    /// Content address of the rig: SHA-256 over its canonical skeleton and mesh (names, parents,
    /// rest matrices, node set, geometry and weights; not clips, warnings or source bytes).
    /// Two uploads of the same character get the same id.
    pub fn content_id(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"vips-rig-v1");
        h.update((self.joints.len() as u64).to_le_bytes());
        for j in &self.joints {
            h.update((j.node as u64).to_le_bytes());
            h.update((j.name.len() as u64).to_le_bytes());
            h.update(j.name.as_bytes());
            h.update(j.parent.map_or(u64::MAX, |p| p as u64).to_le_bytes());
            h.update([j.is_node as u8]);
            for m in [j.pre, j.rest_world] {
                for v in m.to_cols_array() {
                    h.update(v.to_le_bytes());
                }
            }
        }
        if let Some(mesh) = &self.mesh {
            h.update((mesh.positions.len() as u64).to_le_bytes());
            for p in &mesh.positions {
                for v in p.to_array() {
                    h.update(v.to_le_bytes());
                }
            }
            for t in &mesh.triangles {
                for v in t {
                    h.update(v.to_le_bytes());
                }
            }
            for o in &mesh.influences.offsets {
                h.update(o.to_le_bytes());
            }
            for j in &mesh.influences.joints {
                h.update(j.to_le_bytes());
            }
            for w in &mesh.influences.weights {
                h.update(w.to_le_bytes());
            }
        }
        hex::encode(h.finalize())
    }
}

/// A rotation that maps unit vector `from` onto unit vector `to` along the shortest arc.
pub fn swing(from: Vec3, to: Vec3) -> Quat {
    Quat::from_rotation_arc(from.normalize_or_zero(), to.normalize_or_zero())
}
