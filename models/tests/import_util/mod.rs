//! Test helpers: build tiny glTF documents (JSON with a data: URI, or GLB) from code, and a
//! small reference rig that the import tests tweak.
#![allow(dead_code)]

pub mod draco;

use base64::Engine as _;
use glam::{Mat4, Quat, Vec3};
use serde_json::{Value, json};

/// Accumulates a binary buffer, buffer views and accessors, plus free-form JSON for the rest.
#[derive(Clone, Default)]
pub struct Gltf {
    pub bin: Vec<u8>,
    pub views: Vec<Value>,
    pub accessors: Vec<Value>,
    pub nodes: Vec<Value>,
    pub meshes: Vec<Value>,
    pub skins: Vec<Value>,
    pub animations: Vec<Value>,
    /// Extra top-level members (extensionsRequired, images, …).
    pub extra: serde_json::Map<String, Value>,
}

impl Gltf {
    /// Appends raw bytes as a new buffer view plus accessor; returns the accessor index.
    pub fn push_raw(
        &mut self,
        bytes: &[u8],
        component_type: u32,
        count: usize,
        kind: &str,
        normalized: bool,
    ) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        self.views
            .push(json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()}));
        self.bin.extend_from_slice(bytes);
        let mut a = json!({"bufferView": self.views.len() - 1, "componentType": component_type, "count": count, "type": kind});
        if normalized {
            a["normalized"] = json!(true);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    /// A float accessor of `kind` (SCALAR, VEC3, VEC4, MAT4).
    pub fn push_f32(&mut self, data: &[f32], kind: &str) -> usize {
        let n = components(kind);
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.push_raw(&bytes, 5126, data.len() / n, kind, false)
    }

    /// An unsigned-byte accessor.
    pub fn push_u8(&mut self, data: &[u8], kind: &str, normalized: bool) -> usize {
        let n = components(kind);
        self.push_raw(data, 5121, data.len() / n, kind, normalized)
    }

    /// An unsigned-short accessor.
    pub fn push_u16(&mut self, data: &[u16], kind: &str, normalized: bool) -> usize {
        let n = components(kind);
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.push_raw(&bytes, 5123, data.len() / n, kind, normalized)
    }

    fn root(&self, uri: Option<String>) -> Value {
        let mut buffer = json!({"byteLength": self.bin.len()});
        if let Some(u) = uri {
            buffer["uri"] = json!(u);
        }
        let mut root = json!({
            "asset": {"version": "2.0"},
            "scene": 0,
            "scenes": [{"nodes": []}],
            "nodes": self.nodes,
            "meshes": self.meshes,
            "skins": self.skins,
            "animations": self.animations,
            "accessors": self.accessors,
            "bufferViews": self.views,
            "buffers": [buffer],
        });
        for (k, v) in &self.extra {
            root[k] = v.clone();
        }
        root
    }

    /// The document as .gltf JSON with the buffer as a base64 data: URI.
    pub fn to_json(&self) -> Vec<u8> {
        let b64 = base64::engine::general_purpose::STANDARD.encode(&self.bin);
        serde_json::to_vec(&self.root(Some(format!("data:application/octet-stream;base64,{b64}"))))
            .unwrap()
    }

    /// The document as GLB with a BIN chunk.
    pub fn to_glb(&self) -> Vec<u8> {
        glb(&serde_json::to_vec(&self.root(None)).unwrap(), &self.bin)
    }
}

/// Packs JSON and BIN chunks into a GLB container.
pub fn glb(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let mut j = json.to_vec();
    while !j.len().is_multiple_of(4) {
        j.push(b' ');
    }
    let mut b = bin.to_vec();
    while !b.len().is_multiple_of(4) {
        b.push(0);
    }
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&((12 + 8 + j.len() + 8 + b.len()) as u32).to_le_bytes());
    out.extend_from_slice(&(j.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&j);
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&b);
    out
}

fn components(kind: &str) -> usize {
    match kind {
        "SCALAR" => 1,
        "VEC2" => 2,
        "VEC3" => 3,
        "VEC4" => 4,
        "MAT4" => 16,
        other => panic!("unknown kind {other}"),
    }
}

/// The armature node's transform in the reference rig: −90° about X and ×2, like the Quaternius
/// exporters' armature objects.
pub fn armature() -> Mat4 {
    Mat4::from_scale_rotation_translation(
        Vec3::splat(2.0),
        Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2),
        Vec3::new(0.5, 0.0, 0.0),
    )
}

/// Node indices of the reference rig.
pub const ARMATURE: usize = 0;
pub const HIPS: usize = 1;
pub const SPINE: usize = 2;
pub const HEAD: usize = 3;
pub const BODY: usize = 4;
pub const CTRL: usize = 5;

/// Bind positions (armature space) of Hips, Spine, Head, Ctrl.
pub const BIND: [[f32; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 2.0, 0.0],
    [1.0, 0.0, 0.0],
];

/// A reference rig: Armature(−90°X, ×2) → Hips → Spine → Head, plus an unweighted control bone
/// Ctrl under Hips, and a skinned mesh node Body under the armature. The mesh is a ladder of 10
/// vertices from y = 0 to 2 weighted to the nearest of Hips/Spine/Head; one clip "Bend" turns
/// Spine by 90° about Z over 1 s (LINEAR). Node defaults equal the bind pose.
pub fn reference_rig() -> Gltf {
    let mut g = Gltf::default();
    let mut positions = Vec::new();
    let mut joints = Vec::new();
    let mut weights = Vec::new();
    for k in 0..5 {
        let y = k as f32 * 0.5;
        for x in [-0.2f32, 0.2] {
            positions.extend([x, y, 0.0]);
            let j = (y + 0.25).floor().min(2.0) as u8; // 0 → Hips, 1 → Spine, 2 → Head
            joints.extend([j, 0, 0, 0]);
            weights.extend([1.0f32, 0.0, 0.0, 0.0]);
        }
    }
    let mut indices = Vec::new();
    for k in 0..4u16 {
        let (a, b, c, d) = (2 * k, 2 * k + 1, 2 * k + 2, 2 * k + 3);
        indices.extend([a, b, c, c, b, d]);
    }
    let pos = g.push_f32(&positions, "VEC3");
    let jnt = g.push_u8(&joints, "VEC4", false);
    let wgt = g.push_f32(&weights, "VEC4");
    let idx = g.push_u16(&indices, "SCALAR", false);
    let ibm: Vec<f32> = BIND
        .iter()
        .flat_map(|p| Mat4::from_translation(-Vec3::from_array(*p)).to_cols_array())
        .collect();
    let ibm = g.push_f32(&ibm, "MAT4");
    let (s, r, t) = armature().to_scale_rotation_translation();
    g.nodes = vec![
        json!({"name": "Armature", "children": [HIPS, BODY], "scale": s.to_array(), "rotation": r.to_array(), "translation": t.to_array()}),
        json!({"name": "Hips", "children": [SPINE, CTRL]}),
        json!({"name": "Spine", "children": [HEAD], "translation": [0.0, 1.0, 0.0]}),
        json!({"name": "Head", "translation": [0.0, 1.0, 0.0]}),
        json!({"name": "Body", "mesh": 0, "skin": 0}),
        json!({"name": "Ctrl", "translation": [1.0, 0.0, 0.0]}),
    ];
    g.extra
        .insert("scenes".into(), json!([{"nodes": [ARMATURE]}]));
    g.meshes = vec![
        json!({"primitives": [{"attributes": {"POSITION": pos, "JOINTS_0": jnt, "WEIGHTS_0": wgt}, "indices": idx}]}),
    ];
    g.skins = vec![json!({"joints": [HIPS, SPINE, HEAD, CTRL], "inverseBindMatrices": ibm})];
    let times = g.push_f32(&[0.0, 1.0], "SCALAR");
    let q1 = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
    let rots = g.push_f32(&[0.0, 0.0, 0.0, 1.0, q1.x, q1.y, q1.z, q1.w], "VEC4");
    g.animations = vec![
        json!({"name": "Bend", "samplers": [{"input": times, "output": rots}], "channels": [{"sampler": 0, "target": {"node": SPINE, "path": "rotation"}}]}),
    ];
    g
}

/// The positions of the reference mesh's vertices in armature (bind) space.
pub fn reference_vertices() -> Vec<Vec3> {
    (0..5)
        .flat_map(|k| [-0.2f32, 0.2].map(|x| Vec3::new(x, k as f32 * 0.5, 0.0)))
        .collect()
}
