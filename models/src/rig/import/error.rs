//! The importer's error type: every refusal says what is wrong and where.

/// Why a file could not be imported. Each message names the glTF object (node, skin, mesh,
/// primitive, accessor, animation, channel) by index.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum ImportError {
    /// The options themselves are unusable (for example a non-positive fps).
    #[error("invalid import options: {0}")]
    BadOptions(String),

    /// The bytes are neither a GLB container nor a JSON document.
    #[error("not a glTF file: no GLB magic and the bytes do not start a JSON object")]
    NotGltf,

    /// The GLB container is malformed: bad header, version, or chunk layout.
    #[error("malformed GLB: {0}")]
    Glb(String),

    /// The JSON does not parse as a glTF document.
    #[error("invalid glTF JSON: {0}")]
    Json(String),

    /// A buffer or image names a URI other than a `data:` URI.
    #[error(
        "{what} {index} refers to the external URI {uri:?}; only GLB-embedded data and data: URIs are accepted (the importer never reads files or the network)"
    )]
    ExternalUri {
        /// `"buffer"` or `"image"`.
        what: &'static str,
        /// The buffer or image index.
        index: usize,
        /// The URI, shortened to 80 characters.
        uri: String,
    },

    /// A `data:` URI could not be decoded.
    #[error("buffer {buffer}: bad data: URI: {reason}")]
    BadDataUri {
        /// The buffer index.
        buffer: usize,
        /// What is wrong with it.
        reason: String,
    },

    /// A buffer's bytes are missing or shorter than its `byteLength`.
    #[error("buffer {buffer}: {reason}")]
    Buffer {
        /// The buffer index.
        buffer: usize,
        /// What is wrong with it.
        reason: String,
    },

    /// The file requires an extension this importer does not implement.
    #[error("unsupported required extension {0:?} (listed in extensionsRequired)")]
    UnsupportedExtension(String),

    /// An index in the document points past the end of its array.
    #[error("{what}: {kind} index {index} out of range ({len} {kind}s in the file)")]
    BadReference {
        /// The referring object, e.g. `"node 3 mesh"`.
        what: String,
        /// The kind of object referred to, e.g. `"mesh"`.
        kind: &'static str,
        /// The index found.
        index: usize,
        /// The length of the array.
        len: usize,
    },

    /// The file has no skin, so there is no skeleton to import.
    #[error("the file has no skin: a rig needs a skeleton")]
    NoSkin,

    /// `ImportOptions::skin` names a skin the file does not have.
    #[error("skin {requested} requested, but the file has {available} skin(s)")]
    SkinOutOfRange {
        /// The skin asked for.
        requested: usize,
        /// How many skins the file has.
        available: usize,
    },

    /// The chosen skin has no joints.
    #[error("skin {0} has no joints")]
    EmptySkin(usize),

    /// A skin lists the same node twice.
    #[error("skin {skin} lists node {node} twice (joints {first} and {second})")]
    DuplicateJoint {
        /// The skin index.
        skin: usize,
        /// The node listed twice.
        node: usize,
        /// The first skin-joint slot.
        first: usize,
        /// The second skin-joint slot.
        second: usize,
    },

    /// More skins than the limit (`ImportOptions::max_nodes`: a skin needs at least one node).
    #[error("the file has {count} skins; the limit is {max}")]
    TooManySkins {
        /// Skins in the file.
        count: usize,
        /// The limit.
        max: usize,
    },

    /// More nodes than the limit.
    #[error("the file has {count} nodes; the limit is {max}")]
    TooManyNodes {
        /// Nodes in the file.
        count: usize,
        /// `ImportOptions::max_nodes`.
        max: usize,
    },

    /// More vertices than the limit.
    #[error(
        "the rig's meshes have at least {count} vertices (reached at {at}); the limit is {max}"
    )]
    TooManyVertices {
        /// Vertices counted so far.
        count: usize,
        /// `ImportOptions::max_vertices`.
        max: usize,
        /// Where the limit was crossed, e.g. `"mesh 2 primitive 0"`.
        at: String,
    },

    /// More triangle corners (vertex indices) than the limit.
    #[error(
        "the rig's meshes have at least {count} vertex indices (reached at {at}); the limit is {max}"
    )]
    TooManyIndices {
        /// Indices counted so far.
        count: usize,
        /// The limit (a multiple of `ImportOptions::max_vertices`).
        max: usize,
        /// Where the limit was crossed.
        at: String,
    },

    /// A node is listed as a child of two parents (the node graph must be a forest).
    #[error("node {node} has two parents: nodes {first} and {second}")]
    TwoParents {
        /// The child node.
        node: usize,
        /// One parent.
        first: usize,
        /// The other parent.
        second: usize,
    },

    /// The node hierarchy has a cycle (a node is its own ancestor).
    #[error("the node hierarchy has a cycle through node {node}")]
    Cycle {
        /// A node on the cycle.
        node: usize,
    },

    /// A number that must be finite is NaN or infinite.
    #[error("{0} is not finite (NaN or infinity)")]
    NonFinite(String),

    /// A transform that must be invertible is singular, or decomposes to nonsense.
    #[error("{0}")]
    Degenerate(String),

    /// An accessor is malformed or reaches outside its buffer.
    #[error("accessor {accessor}: {reason}")]
    Accessor {
        /// The accessor index.
        accessor: usize,
        /// What is wrong with it.
        reason: String,
    },

    /// A buffer view is malformed or reaches outside its buffer.
    #[error("bufferView {view}: {reason}")]
    BufferView {
        /// The buffer view index.
        view: usize,
        /// What is wrong with it.
        reason: String,
    },

    /// A primitive's data is inconsistent (vertex index out of range, mismatched counts).
    #[error("mesh {mesh} primitive {primitive}: {reason}")]
    Primitive {
        /// The mesh index.
        mesh: usize,
        /// The primitive index within the mesh.
        primitive: usize,
        /// What is wrong with it.
        reason: String,
    },

    /// A vertex gives weight to a joint index beyond the skin's joint list.
    #[error(
        "mesh {mesh} primitive {primitive} vertex {vertex}: joint index {joint} has weight {weight} but skin {skin} has only {joints} joints"
    )]
    JointIndex {
        /// The mesh index.
        mesh: usize,
        /// The primitive index within the mesh.
        primitive: usize,
        /// The vertex within the primitive.
        vertex: usize,
        /// The joint index found.
        joint: u32,
        /// The weight it carries.
        weight: f32,
        /// The skin the mesh node is bound to.
        skin: usize,
        /// Joints in that skin.
        joints: usize,
    },

    /// A Draco-compressed primitive could not be decoded.
    #[error("mesh {mesh} primitive {primitive}: KHR_draco_mesh_compression: {reason}")]
    Draco {
        /// The mesh index.
        mesh: usize,
        /// The primitive index within the mesh.
        primitive: usize,
        /// What went wrong.
        reason: String,
    },

    /// An animation channel or sampler is malformed.
    #[error("animation {animation} channel {channel}: {reason}")]
    Animation {
        /// The animation index.
        animation: usize,
        /// The channel index within the animation.
        channel: usize,
        /// What is wrong with it.
        reason: String,
    },
}

/// `items[index]`, or [`ImportError::BadReference`] naming the referrer (`what`, built only on
/// failure) and the kind of object referred to.
pub(crate) fn lookup<'a, T>(
    items: &'a [T],
    index: usize,
    kind: &'static str,
    what: impl FnOnce() -> String,
) -> Result<&'a T, ImportError> {
    items.get(index).ok_or_else(|| ImportError::BadReference {
        what: what(),
        kind,
        index,
        len: items.len(),
    })
}
