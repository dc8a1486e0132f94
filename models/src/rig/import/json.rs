//! The subset of the glTF 2.0 JSON schema the importer reads.
//!
//! Why not `gltf::json::Root`: its validation pass indexes arrays with unchecked indices (a
//! primitive's POSITION accessor) and so panics on some malformed files, and without the
//! crate's `extensions` feature it drops the `KHR_draco_mesh_compression` object the importer
//! decodes. These plain serde structs are lenient (unknown fields ignored, defaults per the
//! spec), and every index in them is checked where it is used.

use std::collections::BTreeMap;

use serde::Deserialize;

/// The document root.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct Root {
    #[serde(default)]
    pub nodes: Vec<Node>,
    #[serde(default)]
    pub meshes: Vec<Mesh>,
    #[serde(default)]
    pub skins: Vec<Skin>,
    #[serde(default)]
    pub accessors: Vec<Accessor>,
    #[serde(default)]
    pub buffer_views: Vec<BufferView>,
    #[serde(default)]
    pub buffers: Vec<Buffer>,
    #[serde(default)]
    pub images: Vec<Image>,
    #[serde(default)]
    pub animations: Vec<Animation>,
    #[serde(default)]
    pub extensions_required: Vec<String>,
}

/// A scene-graph node.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Node {
    pub name: Option<String>,
    #[serde(default)]
    pub children: Vec<usize>,
    pub mesh: Option<usize>,
    pub skin: Option<usize>,
    /// Column-major 4×4 matrix; when present it replaces T, R and S.
    pub matrix: Option<[f32; 16]>,
    pub translation: Option<[f32; 3]>,
    /// Quaternion as (x, y, z, w).
    pub rotation: Option<[f32; 4]>,
    pub scale: Option<[f32; 3]>,
}

/// A mesh: a list of primitives.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Mesh {
    #[serde(default)]
    pub primitives: Vec<Primitive>,
}

/// One drawable primitive.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Primitive {
    #[serde(default)]
    pub attributes: BTreeMap<String, usize>,
    pub indices: Option<usize>,
    /// Topology; 4 (TRIANGLES) when absent.
    pub mode: Option<u32>,
    /// Morph targets: only counted (the importer ignores them).
    pub targets: Option<Vec<serde::de::IgnoredAny>>,
    pub extensions: Option<PrimitiveExtensions>,
}

/// The primitive extensions the importer looks for.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct PrimitiveExtensions {
    /// `KHR_draco_mesh_compression`, kept as JSON so that a malformed object gets an error
    /// naming its field (`rig::import::draco::Extension::parse`) rather than a serde message.
    #[serde(rename = "KHR_draco_mesh_compression")]
    pub draco: Option<serde_json::Value>,
}

/// A skin: joints and their inverse bind matrices.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct Skin {
    pub inverse_bind_matrices: Option<usize>,
    #[serde(default)]
    pub joints: Vec<usize>,
}

/// A typed view into a buffer view.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct Accessor {
    pub buffer_view: Option<usize>,
    #[serde(default)]
    pub byte_offset: u64,
    pub component_type: u32,
    #[serde(default)]
    pub normalized: bool,
    pub count: u64,
    #[serde(rename = "type")]
    pub kind: String,
    pub sparse: Option<Sparse>,
}

/// A sparse accessor's replacement values.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Sparse {
    pub count: u64,
    pub indices: SparseIndices,
    pub values: SparseValues,
}

/// Where a sparse accessor's indices live.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct SparseIndices {
    pub buffer_view: usize,
    #[serde(default)]
    pub byte_offset: u64,
    pub component_type: u32,
}

/// Where a sparse accessor's values live.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct SparseValues {
    pub buffer_view: usize,
    #[serde(default)]
    pub byte_offset: u64,
}

/// A byte range of a buffer.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct BufferView {
    pub buffer: usize,
    #[serde(default)]
    pub byte_offset: u64,
    pub byte_length: u64,
    pub byte_stride: Option<u64>,
}

/// A buffer: the GLB BIN chunk (no URI) or a data: URI.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub(crate) struct Buffer {
    pub uri: Option<String>,
    pub byte_length: u64,
}

/// An image; only its URI is looked at (external URIs are refused).
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Image {
    pub uri: Option<String>,
}

/// An animation: channels that drive node properties through samplers.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Animation {
    pub name: Option<String>,
    #[serde(default)]
    pub channels: Vec<Channel>,
    #[serde(default)]
    pub samplers: Vec<Sampler>,
}

/// One animated property.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Channel {
    pub sampler: usize,
    pub target: Target,
}

/// The node property a channel drives.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Target {
    pub node: Option<usize>,
    pub path: String,
}

/// Keyframe times, values and interpolation.
#[derive(Debug, Default, Deserialize)]
pub(crate) struct Sampler {
    pub input: usize,
    pub output: usize,
    pub interpolation: Option<String>,
}
