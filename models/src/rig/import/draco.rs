//! `KHR_draco_mesh_compression`: primitives whose geometry is a Draco stream.
//!
//! The extension object names the buffer view that holds the stream and maps glTF attribute
//! names (`POSITION`, `NORMAL`, `JOINTS_0`, …) to the stream's attribute unique ids. The
//! primitive's indices are the stream's faces. An attribute the map does not list is still read
//! from its accessor, as the extension allows.
//!
//! The decoder is `draco-core`: pure Rust without `unsafe`, so a hostile stream cannot corrupt
//! memory. Because uploads reach it, three more guards sit around it:
//! - ceilings ([`Ceilings`]): at most the POSITION accessor's declared vertex count (already
//!   inside the importer's vertex limit), a face count inside the index limit, and a bound on
//!   the decoded bytes, all checked by the decoder before it allocates;
//! - `catch_unwind`: should the decoder panic on some stream, the import fails with
//!   [`ImportError::Draco`] instead of taking the process down;
//! - every attribute read back is checked for its component count and its values.

use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};

use draco_core::{
    DataType, DecodeLimits, DecoderBuffer, Mesh as DracoMesh, MeshDecoder, PointAttribute,
};
use serde_json::Value;

use super::accessor;
use super::container::Document;
use super::error::ImportError;

/// Decoded bytes allowed per allowed vertex: position, normal, two joint and weight sets,
/// texture coordinates, tangents and colours come to about 120 bytes.
const BYTES_PER_POINT: u64 = 256;

/// The parsed extension object of one primitive.
pub(crate) struct Extension {
    /// The buffer view that holds the Draco stream.
    pub buffer_view: usize,
    /// glTF attribute name → Draco attribute unique id.
    pub attributes: BTreeMap<String, u32>,
}

impl Extension {
    /// Parses the `KHR_draco_mesh_compression` object of mesh `mesh` primitive `primitive`,
    /// naming the field that is wrong.
    pub(crate) fn parse(value: &Value, mesh: usize, primitive: usize) -> Result<Self, ImportError> {
        let fail = |reason: String| ImportError::Draco {
            mesh,
            primitive,
            reason,
        };
        let obj = value
            .as_object()
            .ok_or_else(|| fail("the extension is not a JSON object".into()))?;
        let buffer_view = obj
            .get("bufferView")
            .and_then(Value::as_u64)
            .and_then(|v| usize::try_from(v).ok())
            .ok_or_else(|| fail("bufferView is missing or not a buffer view index".into()))?;
        let map = obj
            .get("attributes")
            .and_then(Value::as_object)
            .ok_or_else(|| fail("attributes is missing or not an object".into()))?;
        let mut attributes = BTreeMap::new();
        for (name, id) in map {
            let id = id
                .as_u64()
                .and_then(|v| u32::try_from(v).ok())
                .ok_or_else(|| {
                    fail(format!(
                        "attributes.{name} is not a Draco attribute id (an unsigned integer)"
                    ))
                })?;
            attributes.insert(name.clone(), id);
        }
        Ok(Extension {
            buffer_view,
            attributes,
        })
    }

    /// Whether the stream carries glTF attribute `name`.
    pub(crate) fn has(&self, name: &str) -> bool {
        self.attributes.contains_key(name)
    }
}

/// How large a decode may be.
pub(crate) struct Ceilings {
    /// Most decoded points (the POSITION accessor's declared count).
    pub max_points: usize,
    /// Most decoded triangles.
    pub max_faces: usize,
}

/// A decoded stream, read back attribute by attribute.
pub(crate) struct Decoded<'e> {
    mesh: DracoMesh,
    ext: &'e Extension,
    at: (usize, usize),
}

/// Decodes the stream of mesh `mesh` primitive `primitive`.
pub(crate) fn decode<'e>(
    doc: &Document,
    mesh: usize,
    primitive: usize,
    ext: &'e Extension,
    ceilings: &Ceilings,
) -> Result<Decoded<'e>, ImportError> {
    let fail = |reason: String| ImportError::Draco {
        mesh,
        primitive,
        reason,
    };
    let (bytes, _) = accessor::view_bytes(
        doc,
        ext.buffer_view,
        &format!("mesh {mesh} primitive {primitive} KHR_draco_mesh_compression bufferView"),
    )?;
    let limits = DecodeLimits::default()
        .with_max_points(ceilings.max_points as u64)
        .with_max_faces(ceilings.max_faces as u64)
        .with_max_decoded_bytes((ceilings.max_points as u64).saturating_mul(BYTES_PER_POINT));
    let run = catch_unwind(AssertUnwindSafe(|| {
        let mut buffer = DecoderBuffer::new(bytes).with_limits(limits);
        let mut out = DracoMesh::new();
        MeshDecoder::new()
            .decode(&mut buffer, &mut out)
            .map(|()| out)
    }));
    let decoded = match run {
        Ok(Ok(m)) => m,
        Ok(Err(e)) => return Err(fail(format!("the stream does not decode: {e}"))),
        Err(_) => {
            return Err(fail(
                "the Draco decoder failed on this stream (an internal error)".into(),
            ));
        }
    };
    if decoded.num_points() > ceilings.max_points {
        return Err(fail(format!(
            "the stream decodes to {} vertices but the POSITION accessor declares {}",
            decoded.num_points(),
            ceilings.max_points
        )));
    }
    Ok(Decoded {
        mesh: decoded,
        ext,
        at: (mesh, primitive),
    })
}

impl Decoded<'_> {
    fn fail(&self, reason: String) -> ImportError {
        ImportError::Draco {
            mesh: self.at.0,
            primitive: self.at.1,
            reason,
        }
    }

    /// The stream's attribute for glTF attribute `name`, checked to have `width` components
    /// and values; `None` when the stream does not carry it.
    fn attribute(&self, name: &str, width: usize) -> Result<Option<&PointAttribute>, ImportError> {
        let Some(&id) = self.ext.attributes.get(name) else {
            return Ok(None);
        };
        let att = self.mesh.attribute_by_unique_id(id).ok_or_else(|| {
            self.fail(format!(
                "attributes.{name} names Draco attribute {id}, which the stream does not have"
            ))
        })?;
        if usize::from(att.num_components()) != width {
            return Err(self.fail(format!(
                "attributes.{name}: the stream's attribute has {} components, {width} expected",
                att.num_components()
            )));
        }
        if self.mesh.num_points() > 0 && att.size() == 0 {
            return Err(self.fail(format!("attributes.{name}: the attribute has no values")));
        }
        Ok(Some(att))
    }

    /// Attribute `name` as `width` floats per vertex; `None` when the stream does not carry
    /// it. Integers are scaled to [0, 1] (or [−1, 1]) when the stream's attribute or the
    /// glTF accessor (`accessor_normalized`) says they are normalised.
    pub(crate) fn f32s(
        &self,
        name: &str,
        width: usize,
        accessor_normalized: bool,
    ) -> Result<Option<Vec<f32>>, ImportError> {
        let Some(att) = self.attribute(name, width)? else {
            return Ok(None);
        };
        let scale = if att.normalized() || accessor_normalized {
            match att.data_type() {
                DataType::Uint8 => Some((255.0, 0.0)),
                DataType::Int8 => Some((127.0, -1.0)),
                DataType::Uint16 => Some((65535.0, 0.0)),
                DataType::Int16 => Some((32767.0, -1.0)),
                _ => None,
            }
        } else {
            None
        };
        let mut v = att.read_f32s(self.mesh.num_points(), width);
        if let Some((max, floor)) = scale {
            v.iter_mut().for_each(|x| *x = (*x / max).max(floor));
        }
        if let Some(k) = v.iter().position(|x| !x.is_finite()) {
            return Err(ImportError::NonFinite(format!(
                "mesh {} primitive {} {name} (Draco) of vertex {}",
                self.at.0,
                self.at.1,
                k / width
            )));
        }
        Ok(Some(v))
    }

    /// Attribute `name` as `width` unsigned integers per vertex (joint indices, never
    /// normalised); `None` when the stream does not carry it.
    pub(crate) fn u32s(&self, name: &str, width: usize) -> Result<Option<Vec<u32>>, ImportError> {
        let Some(att) = self.attribute(name, width)? else {
            return Ok(None);
        };
        att.read_f32s(self.mesh.num_points(), width)
            .into_iter()
            .map(|x| {
                // Joint indices are stored as integers, so the widened float is exact.
                (x >= 0.0 && x.fract() == 0.0 && x <= u16::MAX as f32)
                    .then_some(x as u32)
                    .ok_or_else(|| {
                        self.fail(format!("attributes.{name}: {x} is not a joint index"))
                    })
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Some)
    }

    /// The triangle corners, three per face.
    pub(crate) fn indices(&self) -> Vec<u32> {
        self.mesh
            .faces()
            .iter()
            .flat_map(|f| f.map(|p| p.0))
            .collect()
    }
}
