//! glTF export: a rig plus N poses → a GLB with one animation clip, one keyframe per pose.
//!
//! - **Imported rigs** ([`Rig::source_glb`] is set): the original document is kept whole
//!   (materials, textures, other animations, extensions) and the new clip's data is appended to
//!   its BIN chunk, so a DCC tool opens the original character with one more animation.
//! - **Structured rigs** (procedural or built in code): the whole character is written from the
//!   [`Rig`]: the joint node hierarchy (with a node for every non-identity [`Joint::pre`]), the
//!   skinned mesh with up to 4 influences per vertex, the skin, and the clip.
//!
//! Keyframes are glTF-local TRS per joint node, LINEAR interpolation (slerp for rotations), at
//! `k / fps` seconds for pose `k`. Output passes the Khronos glTF validator with zero errors
//! (`.ci/validate-gltf.sh`).

use std::collections::BTreeMap;

use glam::{Mat4, Quat, Vec3};
use serde_json::{Map, Value, json};
use thiserror::Error;

use super::glb::{
    self, ARRAY_BUFFER, AccessorSpec, BinWriter, ELEMENT_ARRAY_BUFFER, FLOAT, GlbError,
    UNSIGNED_INT, UNSIGNED_SHORT, array_mut,
};
use super::types::{Mesh, Rig, Trs};

/// Most poses one export takes (10k keyframes of a 256-joint rig is about 100 MB).
pub const MAX_POSES: usize = 10_000;

/// Highest keyframe rate accepted (keeps key times distinct and meaningful in f32).
pub const MAX_FPS: f32 = 1000.0;

/// Influences per vertex written to `JOINTS_0`/`WEIGHTS_0`: the strongest ones, renormalised.
pub const MAX_INFLUENCES: usize = 4;

/// How far a [`Joint::pre`] may be from identity and still be left out of the hierarchy.
const IDENTITY_TOLERANCE: f32 = 1e-6;

/// Options of an export.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportOptions {
    /// Keyframe rate: pose `k` is keyed at `k / fps` seconds. Must be in (0, [`MAX_FPS`]].
    pub fps: f32,
    /// Name of the animation clip.
    pub clip_name: String,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            fps: 30.0,
            clip_name: "vips_poses".into(),
        }
    }
}

/// Why an export was refused.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ExportError {
    /// `fps` is not finite, positive and at most [`MAX_FPS`].
    #[error("fps must be in (0, {MAX_FPS}], got {0}")]
    BadFps(f32),
    /// Too many poses for one export.
    #[error("{got} poses, at most {MAX_POSES} per export")]
    TooManyPoses {
        /// Number of poses given.
        got: usize,
    },
    /// A pose does not hold one transform per joint.
    #[error("pose {pose}: {got} joint transforms, expected {expected}")]
    PoseLength {
        /// Index of the pose.
        pose: usize,
        /// Number of joints in the rig.
        expected: usize,
        /// Number of transforms in the pose.
        got: usize,
    },
    /// A pose transform is not finite, or its rotation is zero.
    #[error("pose {pose}, joint {joint}: transform is not finite or has a zero rotation")]
    BadTransform {
        /// Index of the pose.
        pose: usize,
        /// Index of the joint.
        joint: usize,
    },
    /// The rig breaks an invariant the export relies on.
    #[error("invalid rig: {0}")]
    InvalidRig(String),
    /// The rig's source GLB cannot be extended.
    #[error("source GLB: {0}")]
    Source(String),
    /// The GLB container could not be read or written.
    #[error(transparent)]
    Glb(#[from] GlbError),
}

/// Writes a GLB of `rig` with one animation clip holding one keyframe per pose.
///
/// `poses[k][j]` is the glTF-local TRS of joint `j` ([`Rig::joints`] order) in pose `k`, as
/// [`super::kinematics::solve_pose`] returns it. With no poses, the character is written without
/// a new clip. See the module docs for the two ways the character itself is written.
pub fn export_glb(
    rig: &Rig,
    poses: &[Vec<Trs>],
    opts: &ExportOptions,
) -> Result<Vec<u8>, ExportError> {
    let keys = check_poses(rig, poses, opts)?;
    match &rig.source_glb {
        Some(src) => append_to_source(rig, src, &keys, opts),
        None => write_structured(rig, &keys, opts),
    }
}

/// Validated keyframes: per pose, per joint, with rotations normalised and sign-aligned so that
/// LINEAR interpolation takes the short way.
fn check_poses(
    rig: &Rig,
    poses: &[Vec<Trs>],
    opts: &ExportOptions,
) -> Result<Vec<Vec<Trs>>, ExportError> {
    if !(opts.fps.is_finite() && opts.fps > 0.0 && opts.fps <= MAX_FPS) {
        return Err(ExportError::BadFps(opts.fps));
    }
    if poses.len() > MAX_POSES {
        return Err(ExportError::TooManyPoses { got: poses.len() });
    }
    let n = rig.joints.len();
    let mut out: Vec<Vec<Trs>> = Vec::with_capacity(poses.len());
    for (k, pose) in poses.iter().enumerate() {
        if pose.len() != n {
            return Err(ExportError::PoseLength {
                pose: k,
                expected: n,
                got: pose.len(),
            });
        }
        let mut keyed = Vec::with_capacity(n);
        for (j, t) in pose.iter().enumerate() {
            let bad = ExportError::BadTransform { pose: k, joint: j };
            if !(t.translation.is_finite() && t.rotation.is_finite() && t.scale.is_finite()) {
                return Err(bad);
            }
            let len = t.rotation.length();
            if len < 1e-12 {
                return Err(bad);
            }
            let mut r = t.rotation / len;
            if let Some(prev) = out.last().and_then(|p| p.get(j))
                && prev.rotation.dot(r) < 0.0
            {
                r = -r;
            }
            keyed.push(Trs {
                translation: t.translation,
                rotation: r,
                scale: t.scale,
            });
        }
        out.push(keyed);
    }
    Ok(out)
}

/// Refuses two joints that name the same glTF node (their channels would collide).
fn check_distinct(nodes: &[usize]) -> Result<(), ExportError> {
    let mut seen = BTreeMap::new();
    for (j, &node) in nodes.iter().enumerate() {
        if let Some(first) = seen.insert(node, j) {
            return Err(ExportError::InvalidRig(format!(
                "joints {first} and {j} both name glTF node {node}"
            )));
        }
    }
    Ok(())
}

/// Appends the clip (when there are keys) through `w`: one shared time accessor and T/R/S
/// outputs per joint, LINEAR. `targets[j]` is the glTF node of joint `j`.
fn append_animation(
    w: &mut BinWriter<'_>,
    targets: &[usize],
    keys: &[Vec<Trs>],
    opts: &ExportOptions,
) {
    if keys.is_empty() {
        return;
    }
    let count = keys.len();
    let times: Vec<f32> = (0..count).map(|k| k as f32 / opts.fps).collect();
    let time_bounds = glb::bounds(&times, 1);
    let input = w.floats(
        &times,
        AccessorSpec {
            kind: "SCALAR",
            component: FLOAT,
            count,
            bounds: Some(time_bounds),
        },
        None,
    );
    // All outputs share one view: translation, rotation, scale blocks per joint.
    let mut data: Vec<f32> = Vec::with_capacity(targets.len() * count * 10);
    let mut blocks = Vec::with_capacity(targets.len() * 3);
    for j in 0..targets.len() {
        for path in ["translation", "rotation", "scale"] {
            let offset = data.len() * 4;
            for pose in keys {
                let t = &pose[j];
                match path {
                    "translation" => data.extend_from_slice(&t.translation.to_array()),
                    "rotation" => data.extend_from_slice(&t.rotation.to_array()),
                    _ => data.extend_from_slice(&t.scale.to_array()),
                }
            }
            blocks.push((j, path, offset));
        }
    }
    let view = w.view(&glb::f32_bytes(&data), None);
    let mut samplers = Vec::with_capacity(blocks.len());
    let mut channels = Vec::with_capacity(blocks.len());
    for (j, path, offset) in blocks {
        let kind = if path == "rotation" { "VEC4" } else { "VEC3" };
        let output = w.accessor(
            view,
            offset,
            AccessorSpec {
                kind,
                component: FLOAT,
                count,
                bounds: None,
            },
        );
        channels.push(json!({
            "sampler": samplers.len(),
            "target": {"node": targets[j], "path": path},
        }));
        samplers.push(json!({"input": input, "output": output, "interpolation": "LINEAR"}));
    }
    array_mut(w.doc(), "animations").push(json!({
        "name": opts.clip_name,
        "channels": channels,
        "samplers": samplers,
    }));
}

// ---------------------------------------------------------------------------------------------
// Imported rigs: extend the source document.

fn source_err(msg: impl Into<String>) -> ExportError {
    ExportError::Source(msg.into())
}

/// Splits the source into its document and the data of buffer 0, the buffer the output's BIN
/// chunk backs. A source without a BIN chunk (a .gltf, or a GLB with only URI buffers) gets a
/// new buffer 0: every `data:` URI buffer is decoded into it, and the other buffers move up.
fn open_source(src: &[u8]) -> Result<(Map<String, Value>, Vec<u8>), ExportError> {
    let (json, bin) = if glb::is_glb(src) {
        let parts = glb::read_glb(src)?;
        (parts.json, parts.bin)
    } else {
        let v: Value =
            serde_json::from_slice(src).map_err(|e| source_err(format!("not GLB or JSON: {e}")))?;
        (v, None)
    };
    let Value::Object(mut doc) = json else {
        return Err(source_err("top level is not an object"));
    };
    let bin = match bin {
        Some(mut bin) => {
            let buffers = array_mut(&mut doc, "buffers");
            let first = buffers
                .first_mut()
                .and_then(Value::as_object_mut)
                .ok_or_else(|| source_err("BIN chunk present but no buffers[0]"))?;
            if first.contains_key("uri") {
                return Err(source_err(
                    "buffers[0] has a uri although the GLB has a BIN chunk",
                ));
            }
            let declared = declared_length(first, 0)?;
            if declared > bin.len() {
                return Err(source_err("buffers[0].byteLength exceeds the BIN chunk"));
            }
            bin.truncate(declared);
            bin
        }
        None => merge_data_uri_buffers(&mut doc)?,
    };
    Ok((doc, bin))
}

fn declared_length(buffer: &Map<String, Value>, index: usize) -> Result<usize, ExportError> {
    buffer
        .get("byteLength")
        .and_then(Value::as_u64)
        .and_then(|d| usize::try_from(d).ok())
        .ok_or_else(|| source_err(format!("buffers[{index}].byteLength missing")))
}

/// The bytes of a base64 `data:` URI, or `None` for any other URI.
fn decode_data_uri(uri: &str) -> Option<Result<Vec<u8>, String>> {
    use base64::Engine;
    let rest = uri.strip_prefix("data:")?;
    let (header, data) = rest.split_once(',')?;
    if !header.ends_with(";base64") {
        return Some(Err("data URI is not base64".into()));
    }
    Some(
        base64::engine::general_purpose::STANDARD
            .decode(data)
            .map_err(|e| e.to_string()),
    )
}

/// Builds a new buffer 0 from every `data:` URI buffer (each 4-byte aligned) and renumbers
/// the buffer views (and buffer indices in their extensions, such as EXT_meshopt_compression)
/// to match. Buffers with other URIs are kept after it. Returns the new buffer 0's data.
fn merge_data_uri_buffers(doc: &mut Map<String, Value>) -> Result<Vec<u8>, ExportError> {
    let old = std::mem::take(array_mut(doc, "buffers"));
    let mut bin = Vec::new();
    let mut kept = vec![json!({"byteLength": 0})];
    // Old buffer index → (new index, byte offset inside it).
    let mut moved = Vec::with_capacity(old.len());
    for (i, buffer) in old.into_iter().enumerate() {
        let uri = buffer.get("uri").and_then(Value::as_str);
        match uri.and_then(decode_data_uri) {
            Some(decoded) => {
                let mut data = decoded.map_err(|e| source_err(format!("buffers[{i}]: {e}")))?;
                let declared = buffer
                    .as_object()
                    .map_or(Ok(data.len()), |b| declared_length(b, i))?;
                if declared > data.len() {
                    return Err(source_err(format!(
                        "buffers[{i}].byteLength {declared} exceeds its {} bytes",
                        data.len()
                    )));
                }
                data.truncate(declared);
                while !bin.len().is_multiple_of(4) {
                    bin.push(0);
                }
                moved.push((0u64, bin.len() as u64));
                bin.extend_from_slice(&data);
            }
            None => {
                moved.push((kept.len() as u64, 0));
                kept.push(buffer);
            }
        }
    }
    *array_mut(doc, "buffers") = kept;
    let relocate = |block: &mut Map<String, Value>, what: &str| -> Result<(), ExportError> {
        let Some(old) = block.get("buffer").and_then(Value::as_u64) else {
            return Ok(());
        };
        let &(index, offset) = usize::try_from(old)
            .ok()
            .and_then(|o| moved.get(o))
            .ok_or_else(|| source_err(format!("{what}: buffer {old} out of range")))?;
        block.insert("buffer".into(), json!(index));
        if offset > 0 {
            let at = block.get("byteOffset").and_then(Value::as_u64).unwrap_or(0);
            block.insert("byteOffset".into(), json!(at + offset));
        }
        Ok(())
    };
    if let Some(Value::Array(views)) = doc.get_mut("bufferViews") {
        for (k, view) in views.iter_mut().enumerate() {
            let Some(view) = view.as_object_mut() else {
                continue;
            };
            let what = format!("bufferViews[{k}]");
            relocate(view, &what)?;
            if let Some(Value::Object(exts)) = view.get_mut("extensions") {
                for ext in exts.values_mut().filter_map(Value::as_object_mut) {
                    relocate(ext, &what)?;
                }
            }
        }
    }
    Ok(bin)
}

/// Removes `skin.skeleton` where it is not a common root of the skin's joints. The property is
/// optional and the importer ignores it, but a wrong one is a validator error (many exporters
/// write it), and DCC tools may pick the wrong armature root from it.
fn drop_invalid_skeletons(doc: &mut Map<String, Value>) {
    let nodes = doc.get("nodes").and_then(Value::as_array);
    let count = nodes.map_or(0, Vec::len);
    let mut parent = vec![None; count];
    for (i, node) in nodes.into_iter().flatten().enumerate() {
        let children = node.get("children").and_then(Value::as_array);
        for c in children.into_iter().flatten().filter_map(Value::as_u64) {
            if let Some(slot) = usize::try_from(c).ok().and_then(|c| parent.get_mut(c)) {
                *slot = Some(i);
            }
        }
    }
    // Whether `root` is `node` or one of its ancestors (bounded walk: cycles end it).
    let under = |node: usize, root: usize| {
        let mut at = Some(node);
        for _ in 0..=count {
            match at {
                Some(n) if n == root => return true,
                Some(n) => at = parent.get(n).copied().flatten(),
                None => return false,
            }
        }
        false
    };
    let Some(Value::Array(skins)) = doc.get_mut("skins") else {
        return;
    };
    for skin in skins.iter_mut().filter_map(Value::as_object_mut) {
        let Some(root) = skin.get("skeleton").and_then(Value::as_u64) else {
            continue;
        };
        let joints = skin.get("joints").and_then(Value::as_array);
        let valid = usize::try_from(root).is_ok_and(|root| {
            root < count
                && joints
                    .into_iter()
                    .flatten()
                    .filter_map(Value::as_u64)
                    .all(|j| usize::try_from(j).is_ok_and(|j| under(j, root)))
        });
        if !valid {
            skin.remove("skeleton");
        }
    }
}

/// An animated node may not carry a `matrix`: replace it by the equivalent TRS.
fn node_matrix_to_trs(node: &mut Map<String, Value>, index: usize) -> Result<(), ExportError> {
    let Some(m) = node.remove("matrix") else {
        return Ok(());
    };
    let cols: Vec<f32> = m
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(Value::as_f64)
                .map(|v| v as f32)
                .collect()
        })
        .unwrap_or_default();
    let arr: [f32; 16] = cols
        .try_into()
        .map_err(|_| source_err(format!("node {index}: matrix is not 16 numbers")))?;
    let mat = Mat4::from_cols_array(&arr);
    if !mat.is_finite() || mat.determinant().abs() < 1e-30 {
        return Err(source_err(format!("node {index}: matrix is singular")));
    }
    let trs = Trs::from_matrix(&mat);
    let back = trs.matrix();
    let err = (back - mat)
        .to_cols_array()
        .iter()
        .fold(0f32, |a, v| a.max(v.abs()));
    let size = mat.to_cols_array().iter().fold(0f32, |a, v| a.max(v.abs()));
    if err > 1e-4 * size.max(1.0) {
        return Err(source_err(format!(
            "node {index}: matrix has shear, so it cannot be animated as TRS"
        )));
    }
    node.insert("translation".into(), json!(trs.translation.to_array()));
    node.insert("rotation".into(), json!(trs.rotation.to_array()));
    node.insert("scale".into(), json!(trs.scale.to_array()));
    Ok(())
}

fn append_to_source(
    rig: &Rig,
    src: &[u8],
    keys: &[Vec<Trs>],
    opts: &ExportOptions,
) -> Result<Vec<u8>, ExportError> {
    let targets: Vec<usize> = rig.joints.iter().map(|j| j.node).collect();
    check_distinct(&targets)?;
    if keys.is_empty() {
        // Nothing to add: the character as it came, as GLB.
        if glb::is_glb(src) {
            glb::read_glb(src)?;
            return Ok(src.to_vec());
        }
        let v: Value =
            serde_json::from_slice(src).map_err(|e| source_err(format!("not GLB or JSON: {e}")))?;
        return Ok(glb::write_glb(&v, &[])?);
    }
    let (mut doc, mut bin) = open_source(src)?;
    let nodes = array_mut(&mut doc, "nodes");
    let count = nodes.len();
    for &t in &targets {
        let node = nodes
            .get_mut(t)
            .and_then(Value::as_object_mut)
            .ok_or_else(|| source_err(format!("joint node {t} not in nodes ({count})")))?;
        node_matrix_to_trs(node, t)?;
    }
    drop_invalid_skeletons(&mut doc);
    {
        let mut w = BinWriter::new(&mut doc, &mut bin, 0);
        append_animation(&mut w, &targets, keys, opts);
    }
    if let Some(first) = array_mut(&mut doc, "buffers")
        .first_mut()
        .and_then(Value::as_object_mut)
    {
        first.insert("byteLength".into(), json!(bin.len()));
    }
    Ok(glb::write_glb(&Value::Object(doc), &bin)?)
}

// ---------------------------------------------------------------------------------------------
// Structured rigs: write the whole character.

/// glTF node index of each joint: the joints' own indices when they are exactly 0..n, else
/// their rank by (node, joint index), which keeps the file order deterministic.
fn joint_node_indices(rig: &Rig) -> Vec<usize> {
    let n = rig.joints.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&j| (rig.joints[j].node, j));
    let contiguous = order
        .iter()
        .enumerate()
        .all(|(r, &j)| rig.joints[j].node == r);
    if contiguous {
        return rig.joints.iter().map(|j| j.node).collect();
    }
    let mut out = vec![0; n];
    for (rank, &j) in order.iter().enumerate() {
        out[j] = rank;
    }
    out
}

fn is_identity(m: &Mat4) -> bool {
    m.abs_diff_eq(Mat4::IDENTITY, IDENTITY_TOLERANCE)
}

/// A TRS node description (defaults left out).
fn trs_node(name: &str, t: &Trs) -> Map<String, Value> {
    let mut node = Map::new();
    node.insert("name".into(), json!(name));
    if t.translation != Vec3::ZERO {
        node.insert("translation".into(), json!(t.translation.to_array()));
    }
    if t.rotation != Quat::IDENTITY {
        node.insert("rotation".into(), json!(t.rotation.normalize().to_array()));
    }
    if t.scale != Vec3::ONE {
        node.insert("scale".into(), json!(t.scale.to_array()));
    }
    node
}

fn checked_pre(rig: &Rig, j: usize) -> Result<Trs, ExportError> {
    let pre = rig.joints[j].pre;
    if !pre.is_finite() || pre.determinant().abs() < 1e-30 {
        return Err(ExportError::InvalidRig(format!(
            "joint {j}: pre transform is singular or not finite"
        )));
    }
    let trs = Trs::from_matrix(&pre);
    let err = (trs.matrix() - pre)
        .to_cols_array()
        .iter()
        .fold(0f32, |a, v| a.max(v.abs()));
    if err
        > 1e-4
            * pre
                .abs()
                .to_cols_array()
                .iter()
                .fold(1f32, |a, v| a.max(*v))
    {
        return Err(ExportError::InvalidRig(format!(
            "joint {j}: pre transform has shear and cannot be a glTF node"
        )));
    }
    Ok(trs)
}

/// Builds the node list: joints, then a node per non-identity `pre`, then an identity common
/// root when the skeleton has several roots (the validator needs one common root). Returns the
/// nodes and the scene's root node indices.
fn build_nodes(rig: &Rig, joint_nodes: &[usize]) -> Result<(Vec<Value>, Vec<usize>), ExportError> {
    let n = rig.joints.len();
    let mut nodes: Vec<Map<String, Value>> = vec![Map::new(); n];
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut extra: Vec<(Map<String, Value>, usize)> = Vec::new(); // (node, child)
    let mut roots = Vec::new();
    for (j, joint) in rig.joints.iter().enumerate() {
        if let Some(p) = joint.parent
            && p >= j
        {
            return Err(ExportError::InvalidRig(format!(
                "joint {j} has parent {p}, which does not precede it"
            )));
        }
        let t = &joint.rest_local;
        if !(t.translation.is_finite() && t.rotation.is_finite() && t.scale.is_finite()) {
            return Err(ExportError::InvalidRig(format!(
                "joint {j}: rest_local not finite"
            )));
        }
        nodes[joint_nodes[j]] = trs_node(&joint.name, t);
        // The node that hangs under the parent (or the scene): the joint, or its `pre` node.
        let hanging = if is_identity(&joint.pre) {
            joint_nodes[j]
        } else {
            let pre = checked_pre(rig, j)?;
            let idx = n + extra.len();
            extra.push((
                trs_node(&format!("{}_parent", joint.name), &pre),
                joint_nodes[j],
            ));
            idx
        };
        match joint.parent {
            Some(p) => children[joint_nodes[p]].push(hanging),
            None => roots.push(hanging),
        }
    }
    let mut all: Vec<Value> = Vec::with_capacity(n + extra.len() + 1);
    for (i, mut node) in nodes.into_iter().enumerate() {
        if !children[i].is_empty() {
            node.insert("children".into(), json!(children[i]));
        }
        all.push(Value::Object(node));
    }
    for (mut node, child) in extra {
        node.insert("children".into(), json!([child]));
        all.push(Value::Object(node));
    }
    if roots.len() > 1 {
        all.push(json!({"name": "Skeleton", "children": roots}));
        roots = vec![all.len() - 1];
    }
    Ok((all, roots))
}

/// Top-[`MAX_INFLUENCES`] influences per vertex, renormalised so each row sums to 1 in f32,
/// as (joints, weights) flattened VEC4 rows. Unused slots get joint 0 and weight 0.
fn vec4_influences(mesh: &Mesh, joints: usize) -> Result<(Vec<u16>, Vec<f32>), ExportError> {
    let inf = &mesh.influences;
    let nv = mesh.positions.len();
    if inf.offsets.len() != nv + 1 || inf.joints.len() != inf.weights.len() {
        return Err(ExportError::InvalidRig(format!(
            "influences: {} offsets, {} joints, {} weights for {nv} vertices",
            inf.offsets.len(),
            inf.joints.len(),
            inf.weights.len()
        )));
    }
    let mut out_j = Vec::with_capacity(nv * 4);
    let mut out_w = Vec::with_capacity(nv * 4);
    for v in 0..nv {
        let (a, b) = (inf.offsets[v] as usize, inf.offsets[v + 1] as usize);
        if a > b || b > inf.joints.len() {
            return Err(ExportError::InvalidRig(format!(
                "vertex {v}: influence row {a}..{b} out of range"
            )));
        }
        // Merge duplicates, drop non-positive weights, keep the strongest.
        let mut row: BTreeMap<u16, f32> = BTreeMap::new();
        for (&j, &w) in inf.joints[a..b].iter().zip(&inf.weights[a..b]) {
            if usize::from(j) >= joints {
                return Err(ExportError::InvalidRig(format!(
                    "vertex {v}: joint {j} out of range ({joints} joints)"
                )));
            }
            if w.is_finite() && w > 0.0 {
                *row.entry(j).or_insert(0.0) += w;
            }
        }
        let mut row: Vec<(u16, f32)> = row.into_iter().collect();
        row.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
        row.truncate(MAX_INFLUENCES);
        let sum: f32 = row.iter().map(|r| r.1).sum();
        if row.is_empty() || sum <= 0.0 {
            return Err(ExportError::InvalidRig(format!(
                "vertex {v} has no skin weight"
            )));
        }
        let mut ws: Vec<f32> = row.iter().map(|r| r.1 / sum).collect();
        // Give the rounding residue to the strongest weight so the row sums to 1 in f32.
        let rest: f32 = ws[1..].iter().sum();
        ws[0] = 1.0 - rest;
        for k in 0..MAX_INFLUENCES {
            out_j.push(row.get(k).map_or(0, |r| r.0));
            out_w.push(ws.get(k).copied().unwrap_or(0.0));
        }
    }
    Ok((out_j, out_w))
}

/// Appends the mesh's accessors and returns the glTF mesh object, or `None` for no geometry.
fn write_mesh(
    w: &mut BinWriter<'_>,
    mesh: &Mesh,
    joints: usize,
) -> Result<Option<Value>, ExportError> {
    let nv = mesh.positions.len();
    if nv == 0 || mesh.triangles.is_empty() {
        return Ok(None);
    }
    if mesh.normals.len() != nv {
        return Err(ExportError::InvalidRig(format!(
            "{} normals for {nv} vertices",
            mesh.normals.len()
        )));
    }
    if let Some(v) = mesh.positions.iter().position(|p| !p.is_finite()) {
        return Err(ExportError::InvalidRig(format!(
            "vertex {v}: position not finite"
        )));
    }
    for (t, tri) in mesh.triangles.iter().enumerate() {
        if tri.iter().any(|&i| i as usize >= nv) {
            return Err(ExportError::InvalidRig(format!(
                "triangle {t}: index out of range ({nv} vertices)"
            )));
        }
    }
    let positions: Vec<f32> = mesh.positions.iter().flat_map(|p| p.to_array()).collect();
    // The validator wants unit normals: renormalise, and point degenerate ones up.
    let normals: Vec<f32> = mesh
        .normals
        .iter()
        .flat_map(|n| n.try_normalize().unwrap_or(Vec3::Y).to_array())
        .collect();
    let (jw_j, jw_w) = vec4_influences(mesh, joints)?;

    let pos = w.floats(
        &positions,
        AccessorSpec {
            kind: "VEC3",
            component: FLOAT,
            count: nv,
            bounds: Some(glb::bounds(&positions, 3)),
        },
        Some(ARRAY_BUFFER),
    );
    let nrm = w.floats(
        &normals,
        AccessorSpec {
            kind: "VEC3",
            component: FLOAT,
            count: nv,
            bounds: None,
        },
        Some(ARRAY_BUFFER),
    );
    let jbytes: Vec<u8> = jw_j.iter().flat_map(|v| v.to_le_bytes()).collect();
    let jview = w.view(&jbytes, Some(ARRAY_BUFFER));
    let jnt = w.accessor(
        jview,
        0,
        AccessorSpec {
            kind: "VEC4",
            component: UNSIGNED_SHORT,
            count: nv,
            bounds: None,
        },
    );
    let wgt = w.floats(
        &jw_w,
        AccessorSpec {
            kind: "VEC4",
            component: FLOAT,
            count: nv,
            bounds: None,
        },
        Some(ARRAY_BUFFER),
    );
    let flat: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    let (ibytes, component): (Vec<u8>, u32) = if nv <= usize::from(u16::MAX) {
        (
            flat.iter()
                .flat_map(|&i| (i as u16).to_le_bytes())
                .collect(),
            UNSIGNED_SHORT,
        )
    } else {
        (
            flat.iter().flat_map(|i| i.to_le_bytes()).collect(),
            UNSIGNED_INT,
        )
    };
    let iview = w.view(&ibytes, Some(ELEMENT_ARRAY_BUFFER));
    let idx = w.accessor(
        iview,
        0,
        AccessorSpec {
            kind: "SCALAR",
            component,
            count: flat.len(),
            bounds: None,
        },
    );
    Ok(Some(json!({
        "name": "body",
        "primitives": [{
            "attributes": {"POSITION": pos, "NORMAL": nrm, "JOINTS_0": jnt, "WEIGHTS_0": wgt},
            "indices": idx,
            "material": 0,
            "mode": 4,
        }],
    })))
}

fn write_structured(
    rig: &Rig,
    keys: &[Vec<Trs>],
    opts: &ExportOptions,
) -> Result<Vec<u8>, ExportError> {
    if rig.joints.is_empty() {
        return Err(ExportError::InvalidRig("no joints".into()));
    }
    if rig.joints.len() > usize::from(u16::MAX) {
        return Err(ExportError::InvalidRig(format!(
            "{} joints do not fit 16-bit joint indices",
            rig.joints.len()
        )));
    }
    let joint_nodes = joint_node_indices(rig);
    let (nodes, mut scene_roots) = build_nodes(rig, &joint_nodes)?;
    let mut doc = Map::new();
    doc.insert(
        "asset".into(),
        json!({"version": "2.0", "generator": "vips export"}),
    );
    doc.insert("nodes".into(), Value::Array(nodes));
    let mut bin = Vec::new();
    {
        let mut w = BinWriter::new(&mut doc, &mut bin, 0);
        let mesh = match &rig.mesh {
            Some(m) => write_mesh(&mut w, m, rig.joints.len())?,
            None => None,
        };
        let mut ibm = Vec::with_capacity(rig.joints.len() * 16);
        for (j, joint) in rig.joints.iter().enumerate() {
            let det = joint.rest_world.determinant();
            if !joint.rest_world.is_finite() || !det.is_finite() || det.abs() < 1e-30 {
                return Err(ExportError::InvalidRig(format!(
                    "joint {j}: rest_world is singular or not finite"
                )));
            }
            // The validator wants an exact affine last row; inversion rounding leaves 1 ± ulp.
            let mut inv = joint.rest_world.inverse();
            inv.x_axis.w = 0.0;
            inv.y_axis.w = 0.0;
            inv.z_axis.w = 0.0;
            inv.w_axis.w = 1.0;
            ibm.extend_from_slice(&inv.to_cols_array());
        }
        let ibm_acc = w.floats(
            &ibm,
            AccessorSpec {
                kind: "MAT4",
                component: FLOAT,
                count: rig.joints.len(),
                bounds: None,
            },
            None,
        );
        let mut skin = json!({
            "name": format!("{}_skin", rig.name),
            "joints": joint_nodes,
            "inverseBindMatrices": ibm_acc,
        });
        if let ([root], Value::Object(s)) = (scene_roots.as_slice(), &mut skin) {
            s.insert("skeleton".into(), json!(root));
        }
        let doc = w.doc();
        doc.insert("skins".into(), json!([skin]));
        if let Some(mesh) = mesh {
            doc.insert("meshes".into(), json!([mesh]));
            doc.insert(
                "materials".into(),
                json!([{
                    "name": "skin",
                    "pbrMetallicRoughness": {
                        "baseColorFactor": [0.8, 0.62, 0.45, 1.0],
                        "metallicFactor": 0.0,
                        "roughnessFactor": 0.8,
                    },
                }]),
            );
            let nodes = array_mut(doc, "nodes");
            nodes.push(json!({"name": rig.name, "mesh": 0, "skin": 0}));
            scene_roots.push(nodes.len() - 1);
        }
        append_animation(&mut w, &joint_nodes, keys, opts);
    }
    doc.insert(
        "scenes".into(),
        json!([{"name": rig.name, "nodes": scene_roots}]),
    );
    doc.insert("scene".into(), json!(0));
    if !bin.is_empty() {
        doc.insert("buffers".into(), json!([{"byteLength": bin.len()}]));
    }
    Ok(glb::write_glb(&Value::Object(doc), &bin)?)
}
