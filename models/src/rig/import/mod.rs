//! glTF import: bytes (GLB, or .gltf JSON with `data:` URIs) → [`Rig`].
//!
//! The importer never touches the filesystem or the network: buffers come from the GLB BIN
//! chunk or from base64 `data:` URIs, and any other URI is refused.
//!
//! What it builds (DESIGN.md §2 is the contract):
//! - **Skeleton** from one skin (the one covering the most vertices, or
//!   [`ImportOptions::skin`]): joints keep their glTF node index and name, parents are the
//!   nearest joint ancestors, and the non-joint nodes in between become [`crate::rig::Joint::pre`].
//!   `skin.skeleton` is not used (13 shared files set it wrongly).
//! - **Rest pose** from the inverse bind matrices, in the scene frame:
//!   rest_world = C · IBM⁻¹ with C = world(skinned mesh node) (DESIGN.md §2), unless that frame
//!   fits at most half of the joints' default transforms and a joint's own bind frame fits more
//!   than half (KayKit's scene-relative IBMs; `bind_frame_from_joints` warning; see
//!   `skeleton::choose_bind_frame`). A `rest_ne_bind` warning reports how far the nodes'
//!   default transforms are from the rest pose.
//! - **Mesh**: every primitive of every mesh node bound to the chosen skin or to another skin
//!   whose joints are all joints of it (modular characters bind each part with its own skin
//!   over one joint set), plus rigid mesh nodes under a joint, weight 1 on that joint.
//! - **Node set**: joints with skin weight or a rigid mesh; every joint when there is no mesh.
//! - **Clips**: each animation sampled at [`ImportOptions::fps`] by FK over the whole node
//!   hierarchy.
//!
//! Repairs (NaN weights, duplicate joint indices, unweighted vertices, …) are reported in
//! [`Rig::warnings`]; input with no clear meaning is refused with an [`ImportError`] that names
//! the object. No input makes the importer panic (see `tests/fuzz_import.rs`).
//!
//! **KHR_draco_mesh_compression** primitives are decoded ([`draco`]: the pure-Rust, `unsafe`-free
//! `draco-core` decoder under the importer's vertex and index limits, behind `catch_unwind`).
//! A stream that does not decode is refused with [`ImportError::Draco`], which names the
//! extension, the mesh, the primitive and the reason. With
//! [`ImportOptions::skeleton_only_if_mesh_undecodable`] such a file imports instead as a
//! skeleton-only rig (skins, inverse bind matrices and animations are never compressed), with a
//! `mesh_undecodable` warning. [`ImportOptions::decode_draco`] switches decoding off, which
//! reproduces the data of training runs made before the decoder (every Draco file
//! skeleton-only).

mod accessor;
mod animation;
mod container;
mod draco;
mod error;
mod json;
mod mesh;
mod scene;
mod skeleton;
mod warn;

use std::sync::Arc;

use glam::Mat4;

pub use error::ImportError;
pub use mesh::face_normals;

use crate::rig::types::Rig;
use container::Document;
use scene::Scene;
use warn::Warnings;

/// How to import, and the limits that bound the work.
#[derive(Clone, Debug, PartialEq)]
pub struct ImportOptions {
    /// Clip sampling rate in frames per second (default 10).
    pub fps: f32,
    /// The skin to import; `None` picks the skin covering the most vertices.
    pub skin: Option<usize>,
    /// Whether to sample animation clips (default true).
    pub load_clips: bool,
    /// Most nodes a file may have (default 256).
    pub max_nodes: usize,
    /// Most vertices the rig's meshes may have in total (default 200 000).
    pub max_vertices: usize,
    /// Frames per clip beyond which a clip is cut, with a warning (default 10 000).
    pub max_frames_per_clip: usize,
    /// Frames over all clips beyond which further clips are dropped, with a warning (default
    /// 100 000). Bounds memory: frames × joints positions are kept.
    pub max_total_frames: usize,
    /// Import a file whose rig geometry cannot be decoded (Draco) as a skeleton-only rig, with
    /// a warning, instead of refusing it (default false). For dataset building.
    pub skeleton_only_if_mesh_undecodable: bool,
    /// Decode `KHR_draco_mesh_compression` primitives (default true). Off, a Draco primitive
    /// is undecodable: refused, or skeleton-only with the option above.
    pub decode_draco: bool,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            fps: 10.0,
            skin: None,
            load_clips: true,
            max_nodes: 256,
            max_vertices: 200_000,
            max_frames_per_clip: 10_000,
            max_total_frames: 100_000,
            skeleton_only_if_mesh_undecodable: false,
            decode_draco: true,
        }
    }
}

/// Triangle corners allowed per allowed vertex: real meshes have about 6 (2 triangles per
/// vertex); this leaves room for unshared vertices and degenerate strips.
const INDICES_PER_VERTEX: usize = 12;

/// Imports a rig from GLB or glTF JSON bytes. `name` becomes [`Rig::name`].
pub fn import_rig(bytes: &[u8], name: &str, opts: &ImportOptions) -> Result<Rig, ImportError> {
    check_options(opts)?;
    let doc = container::parse(bytes)?;
    let scene = Scene::build(&doc.root.nodes, opts.max_nodes)?;
    if doc.root.skins.is_empty() {
        return Err(ImportError::NoSkin);
    }
    if doc.root.skins.len() > opts.max_nodes {
        return Err(ImportError::TooManySkins {
            count: doc.root.skins.len(),
            max: opts.max_nodes,
        });
    }
    let skin = choose_skin(&doc, &scene, opts.skin)?;
    let (bind_frame, frame_warning) =
        skeleton::choose_bind_frame(&doc, &scene, skin, bind_frame(&doc, &scene, skin)?)?;
    let skel = skeleton::build(&doc, &scene, skin, bind_frame)?;
    let mut warnings = Warnings::default();
    warnings.0.extend(frame_warning);
    let limits = mesh::Limits {
        max_vertices: opts.max_vertices,
        max_indices: opts.max_vertices.saturating_mul(INDICES_PER_VERTEX),
        decode_draco: opts.decode_draco,
    };
    let before = warnings.0.len();
    let geometry = match mesh::build(
        &doc,
        &scene,
        &skel.joints,
        &skel.joint_of_node,
        skin,
        bind_frame,
        &limits,
        &mut warnings,
    ) {
        Ok(g) => g,
        Err(ImportError::Draco {
            mesh,
            primitive,
            reason,
        }) if opts.skeleton_only_if_mesh_undecodable => {
            warnings.0.truncate(before);
            warnings.push(
                "mesh_undecodable",
                format!(
                    "mesh {mesh} primitive {primitive} (KHR_draco_mesh_compression) was not decoded: {reason}; imported as a skeleton-only rig (every joint is a node)"
                ),
            );
            mesh::Geometry {
                mesh: None,
                rigid: vec![false; skel.joints.len()],
            }
        }
        Err(e) => return Err(e),
    };
    let mut joints = skel.joints;
    match &geometry.mesh {
        None => joints.iter_mut().for_each(|j| j.is_node = true),
        Some(m) => {
            let mut weighted = geometry.rigid.clone();
            for (&j, &w) in m.influences.joints.iter().zip(&m.influences.weights) {
                if w > 0.0 {
                    weighted[j as usize] = true;
                }
            }
            for (j, w) in joints.iter_mut().zip(weighted) {
                j.is_node = w;
            }
        }
    }
    if let Some(w) = skeleton::rest_vs_defaults(&joints, &scene) {
        warnings.0.push(w);
    }
    let clips = if opts.load_clips {
        let sampling = animation::Sampling {
            fps: opts.fps,
            max_frames_per_clip: opts.max_frames_per_clip,
            max_total_frames: opts.max_total_frames,
        };
        animation::sample_clips(&doc, &scene, &joints, &sampling, &mut warnings)?
    } else {
        Vec::new()
    };
    let mut rig = Rig {
        name: name.to_string(),
        joints,
        nodes: Vec::new(),
        node_parents: Vec::new(),
        mesh: geometry.mesh,
        clips,
        warnings: warnings.0,
        source_glb: doc.is_glb.then(|| Arc::from(bytes)),
    };
    rig.rebuild_node_set();
    Ok(rig)
}

fn check_options(o: &ImportOptions) -> Result<(), ImportError> {
    let bad = |m: &str| Err(ImportError::BadOptions(m.to_string()));
    if !(o.fps.is_finite() && o.fps > 0.0 && o.fps <= 1000.0) {
        return bad("fps must be in (0, 1000]");
    }
    if o.max_frames_per_clip == 0 {
        return bad("max_frames_per_clip must be at least 1");
    }
    if o.max_nodes > u16::MAX as usize {
        return bad("max_nodes must fit joint indices in 16 bits (≤ 65535)");
    }
    Ok(())
}

/// Joint node sets of every skin as bitsets over the nodes.
fn joint_bitsets(doc: &Document, n_nodes: usize) -> Result<Vec<Vec<u64>>, ImportError> {
    (0..doc.root.skins.len())
        .map(|s| {
            let mut bits = vec![0u64; n_nodes.div_ceil(64)];
            for &j in skeleton::skin_joints(doc, s, n_nodes)? {
                bits[j / 64] |= 1 << (j % 64);
            }
            Ok(bits)
        })
        .collect()
}

fn subset(a: &[u64], b: &[u64]) -> bool {
    a.iter().zip(b).all(|(x, y)| x & !y == 0)
}

/// Vertices of the skinned primitives (those with JOINTS_0) of each mesh node, by node.
fn skinned_vertices(doc: &Document) -> Result<Vec<(usize, usize, usize)>, ImportError> {
    let mut out = Vec::new();
    for (node, n) in doc.root.nodes.iter().enumerate() {
        let (Some(mesh), Some(skin)) = (n.mesh, n.skin) else {
            continue;
        };
        error::lookup(&doc.root.skins, skin, "skin", || {
            format!("node {node} skin")
        })?;
        let m = error::lookup(&doc.root.meshes, mesh, "mesh", || {
            format!("node {node} mesh")
        })?;
        let mut verts = 0usize;
        for (p, prim) in m.primitives.iter().enumerate() {
            if let (Some(&pos), true) = (
                prim.attributes.get("POSITION"),
                prim.attributes.contains_key("JOINTS_0"),
            ) {
                let what = format!("mesh {mesh} primitive {p} POSITION");
                verts = verts.saturating_add(accessor::count(doc, pos, &what)?);
            }
        }
        out.push((node, skin, verts));
    }
    Ok(out)
}

/// The skin to import: the requested one, or the one whose compatible skins (joint sets that
/// are subsets of its own) cover the most vertices; ties go to more joints, then lower index.
fn choose_skin(
    doc: &Document,
    scene: &Scene,
    requested: Option<usize>,
) -> Result<usize, ImportError> {
    let n_skins = doc.root.skins.len();
    let bits = joint_bitsets(doc, scene.parent.len())?;
    let covered = skinned_vertices(doc)?;
    if let Some(s) = requested {
        return if s < n_skins {
            Ok(s)
        } else {
            Err(ImportError::SkinOutOfRange {
                requested: s,
                available: n_skins,
            })
        };
    }
    let score = |c: usize| {
        let verts: usize = covered
            .iter()
            .filter(|(_, s, _)| subset(&bits[*s], &bits[c]))
            .map(|(_, _, v)| *v)
            .sum();
        (verts, doc.root.skins[c].joints.len())
    };
    let mut best = 0;
    let mut best_score = score(0);
    for c in 1..n_skins {
        let sc = score(c);
        if sc > best_score {
            best = c;
            best_score = sc;
        }
    }
    Ok(best)
}

/// DESIGN.md §2's frame for the skin's inverse bind matrices: the world matrix of the skin's
/// largest skinned mesh node; for a skin without a mesh node, the world matrix of its first
/// root joint's parent (the armature). [`skeleton::choose_bind_frame`] checks it.
fn bind_frame(doc: &Document, scene: &Scene, skin: usize) -> Result<Mat4, ImportError> {
    let mesh_node = skinned_vertices(doc)?
        .into_iter()
        .filter(|(_, s, _)| *s == skin)
        .max_by_key(|(node, _, v)| (*v, std::cmp::Reverse(*node)))
        .map(|(node, _, _)| node);
    if let Some(node) = mesh_node {
        return Ok(scene.world[node]);
    }
    let joints = skeleton::skin_joints(doc, skin, scene.parent.len())?;
    let mut is_joint = vec![false; scene.parent.len()];
    for &j in joints {
        is_joint[j] = true;
    }
    let root = joints
        .iter()
        .copied()
        .find(|&j| scene.nearest_ancestor(j, |a| is_joint[a]).is_none());
    Ok(root
        .and_then(|r| scene.parent[r])
        .map_or(Mat4::IDENTITY, |p| scene.world[p]))
}
