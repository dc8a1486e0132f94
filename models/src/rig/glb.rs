//! The GLB container (glTF 2.0 binary): split into JSON and BIN, write back, and append typed
//! accessors to a binary buffer. Used by [`super::export`].
//!
//! Layout: a 12-byte header (`glTF`, version 2, total length), a JSON chunk padded with spaces
//! to 4 bytes, then an optional BIN chunk padded with zeros to 4 bytes.

use serde_json::{Map, Value, json};
use thiserror::Error;

const MAGIC: u32 = 0x4654_6C67; // "glTF"
const CHUNK_JSON: u32 = 0x4E4F_534A; // "JSON"
const CHUNK_BIN: u32 = 0x004E_4942; // "BIN\0"

/// glTF component type: 32-bit float.
pub const FLOAT: u32 = 5126;
/// glTF component type: unsigned 16-bit integer.
pub const UNSIGNED_SHORT: u32 = 5123;
/// glTF component type: unsigned 32-bit integer.
pub const UNSIGNED_INT: u32 = 5125;
/// bufferView target for vertex attributes.
pub const ARRAY_BUFFER: u32 = 34962;
/// bufferView target for indices.
pub const ELEMENT_ARRAY_BUFFER: u32 = 34963;

/// Why a GLB could not be read or written.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GlbError {
    /// The bytes are not a well-formed GLB.
    #[error("malformed GLB: {0}")]
    Malformed(String),
    /// The JSON chunk is not valid JSON (or not a JSON object).
    #[error("GLB JSON chunk: {0}")]
    Json(String),
    /// The output would not fit the format's 32-bit lengths.
    #[error("GLB would be {0} bytes, over the format's 4 GiB limit")]
    TooLarge(usize),
}

/// A GLB split into its parts.
#[derive(Clone, Debug, PartialEq)]
pub struct GlbParts {
    /// The glTF JSON document.
    pub json: Value,
    /// The BIN chunk, if present (with its padding).
    pub bin: Option<Vec<u8>>,
}

fn read_u32(bytes: &[u8], at: usize) -> Result<u32, GlbError> {
    bytes
        .get(at..at + 4)
        .and_then(|s| s.try_into().ok())
        .map(u32::from_le_bytes)
        .ok_or_else(|| GlbError::Malformed(format!("truncated at byte {at}")))
}

/// Whether `bytes` start with the GLB magic.
pub fn is_glb(bytes: &[u8]) -> bool {
    read_u32(bytes, 0) == Ok(MAGIC)
}

/// The raw chunks of a GLB, borrowed from its bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GlbChunks<'a> {
    /// The JSON chunk.
    pub json: &'a [u8],
    /// The BIN chunk (the second chunk, when it is of type BIN).
    pub bin: Option<&'a [u8]>,
}

/// Splits a GLB into its JSON chunk and optional BIN chunk, checking every length; errors
/// say which chunk or header field is wrong. The one GLB reader: the importer and
/// [`read_glb`] both use it.
pub fn split_glb(bytes: &[u8]) -> Result<GlbChunks<'_>, GlbError> {
    let glb = GlbError::Malformed;
    if !is_glb(bytes) {
        return Err(glb("missing glTF magic".into()));
    }
    if bytes.len() < 12 {
        return Err(glb(format!(
            "truncated: {} bytes, the header alone needs 12",
            bytes.len()
        )));
    }
    let version = read_u32(bytes, 4).unwrap_or(0);
    if version != 2 {
        return Err(glb(format!(
            "version {version}, only version 2 is supported"
        )));
    }
    let declared = read_u32(bytes, 8).unwrap_or(0) as usize;
    if declared > bytes.len() {
        return Err(glb(format!(
            "truncated: the header declares {declared} bytes but only {} are present",
            bytes.len()
        )));
    }
    if declared < 20 {
        return Err(glb(format!(
            "the header declares a total length of {declared} bytes, too short for a JSON chunk"
        )));
    }
    let data = &bytes[..declared];
    let mut at = 12usize;
    let mut json = None;
    let mut bin = None;
    let mut chunk = 0usize;
    while at < data.len() {
        let (Ok(len), Ok(kind)) = (read_u32(data, at), read_u32(data, at + 4)) else {
            return Err(glb(format!(
                "chunk {chunk} header at byte {at} is cut off by the end of the file"
            )));
        };
        let start = at + 8;
        let end = start
            .checked_add(len as usize)
            .filter(|&e| e <= data.len())
            .ok_or_else(|| {
                glb(format!(
                    "chunk {chunk} declares {len} bytes at byte {start}, past the end of the file ({} bytes)",
                    data.len()
                ))
            })?;
        let body = &data[start..end];
        match (chunk, kind) {
            (0, CHUNK_JSON) => json = Some(body),
            (0, other) => {
                return Err(glb(format!(
                    "the first chunk must be JSON, found type 0x{other:08X}"
                )));
            }
            (1, CHUNK_BIN) => bin = Some(body),
            // Later chunks of unknown type are to be ignored (spec §4.4.3.1).
            _ => {}
        }
        // Chunks are 4-byte aligned; tolerate writers that forgot the final padding.
        at = end.saturating_add(3) & !3;
        chunk += 1;
    }
    let json = json.ok_or_else(|| glb("no JSON chunk".to_string()))?;
    Ok(GlbChunks { json, bin })
}

/// Splits a GLB into its JSON document and BIN chunk ([`split_glb`], then the JSON parsed).
pub fn read_glb(bytes: &[u8]) -> Result<GlbParts, GlbError> {
    let chunks = split_glb(bytes)?;
    let json: Value =
        serde_json::from_slice(chunks.json).map_err(|e| GlbError::Json(e.to_string()))?;
    if !json.is_object() {
        return Err(GlbError::Json("top level is not an object".into()));
    }
    Ok(GlbParts {
        json,
        bin: chunks.bin.map(<[u8]>::to_vec),
    })
}

fn pad_to_4(buf: &mut Vec<u8>, fill: u8) {
    while !buf.len().is_multiple_of(4) {
        buf.push(fill);
    }
}

/// Writes a GLB from a JSON document and a binary buffer (the BIN chunk is left out when `bin`
/// is empty). The caller keeps `buffers[0].byteLength` equal to `bin.len()`.
pub fn write_glb(json: &Value, bin: &[u8]) -> Result<Vec<u8>, GlbError> {
    let mut json_bytes = serde_json::to_vec(json).map_err(|e| GlbError::Json(e.to_string()))?;
    pad_to_4(&mut json_bytes, b' ');
    let mut bin_bytes = bin.to_vec();
    pad_to_4(&mut bin_bytes, 0);
    let total = 12
        + 8
        + json_bytes.len()
        + if bin_bytes.is_empty() {
            0
        } else {
            8 + bin_bytes.len()
        };
    let total32 = u32::try_from(total).map_err(|_| GlbError::TooLarge(total))?;
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&MAGIC.to_le_bytes());
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&total32.to_le_bytes());
    // Both chunk lengths are below `total`, which fits in u32.
    out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(&json_bytes);
    if !bin_bytes.is_empty() {
        out.extend_from_slice(&(bin_bytes.len() as u32).to_le_bytes());
        out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
        out.extend_from_slice(&bin_bytes);
    }
    Ok(out)
}

/// Turns a GLB into an equivalent .gltf JSON document whose BIN chunk becomes buffer 0 as a
/// base64 `data:` URI (used to test .gltf sources).
pub fn glb_to_gltf_json(bytes: &[u8]) -> Result<Vec<u8>, GlbError> {
    use base64::Engine;
    let parts = read_glb(bytes)?;
    let mut json = parts.json;
    if let (Some(bin), Some(buffer)) = (parts.bin, json.pointer_mut("/buffers/0")) {
        let data = base64::engine::general_purpose::STANDARD.encode(bin);
        if let Value::Object(b) = buffer {
            b.insert(
                "uri".into(),
                Value::String(format!("data:application/octet-stream;base64,{data}")),
            );
        }
    }
    serde_json::to_vec(&json).map_err(|e| GlbError::Json(e.to_string()))
}

/// The array `doc[key]`, created empty when missing (or replaced when it is not an array).
pub fn array_mut<'a>(doc: &'a mut Map<String, Value>, key: &str) -> &'a mut Vec<Value> {
    let slot = doc
        .entry(key.to_string())
        .or_insert_with(|| Value::Array(Vec::new()));
    if !slot.is_array() {
        *slot = Value::Array(Vec::new());
    }
    match slot {
        Value::Array(a) => a,
        _ => unreachable!("slot was just made an array"),
    }
}

/// Appends buffer views and accessors to a glTF document whose buffer `buffer` is `bin`.
pub struct BinWriter<'a> {
    doc: &'a mut Map<String, Value>,
    bin: &'a mut Vec<u8>,
    buffer: usize,
}

/// One accessor to append: its element type, component type, count and optional bounds.
pub struct AccessorSpec<'s> {
    /// `SCALAR`, `VEC3`, `VEC4` or `MAT4`.
    pub kind: &'s str,
    /// glTF component type ([`FLOAT`], [`UNSIGNED_SHORT`], [`UNSIGNED_INT`]).
    pub component: u32,
    /// Number of elements.
    pub count: usize,
    /// Per-component minimum and maximum, when the accessor needs them.
    pub bounds: Option<(Vec<f64>, Vec<f64>)>,
}

impl<'a> BinWriter<'a> {
    /// A writer that appends to `bin`, the data of buffer `buffer` of `doc`.
    pub fn new(doc: &'a mut Map<String, Value>, bin: &'a mut Vec<u8>, buffer: usize) -> Self {
        BinWriter { doc, bin, buffer }
    }

    /// Appends `bytes` as a new buffer view (4-byte aligned) and returns its index.
    pub fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        pad_to_4(self.bin, 0);
        let mut v = json!({
            "buffer": self.buffer,
            "byteOffset": self.bin.len(),
            "byteLength": bytes.len(),
        });
        if let (Some(t), Value::Object(m)) = (target, &mut v) {
            m.insert("target".into(), json!(t));
        }
        self.bin.extend_from_slice(bytes);
        let views = array_mut(self.doc, "bufferViews");
        views.push(v);
        views.len() - 1
    }

    /// Appends an accessor over `view` at `byte_offset` and returns its index.
    pub fn accessor(&mut self, view: usize, byte_offset: usize, spec: AccessorSpec<'_>) -> usize {
        let mut a = Map::new();
        a.insert("bufferView".into(), json!(view));
        if byte_offset != 0 {
            a.insert("byteOffset".into(), json!(byte_offset));
        }
        a.insert("componentType".into(), json!(spec.component));
        a.insert("count".into(), json!(spec.count));
        a.insert("type".into(), json!(spec.kind));
        if let Some((lo, hi)) = spec.bounds {
            a.insert("min".into(), json!(lo));
            a.insert("max".into(), json!(hi));
        }
        let accessors = array_mut(self.doc, "accessors");
        accessors.push(Value::Object(a));
        accessors.len() - 1
    }

    /// Appends f32 data as its own view plus one accessor; returns the accessor index.
    pub fn floats(&mut self, data: &[f32], spec: AccessorSpec<'_>, target: Option<u32>) -> usize {
        let view = self.view(&f32_bytes(data), target);
        self.accessor(view, 0, spec)
    }

    /// The document being extended.
    pub fn doc(&mut self) -> &mut Map<String, Value> {
        self.doc
    }

    /// Current length of the binary buffer.
    pub fn bin_len(&self) -> usize {
        self.bin.len()
    }
}

/// Little-endian bytes of f32 values.
pub fn f32_bytes(data: &[f32]) -> Vec<u8> {
    data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Per-component (min, max) of `data` taken `width` components at a time.
pub fn bounds(data: &[f32], width: usize) -> (Vec<f64>, Vec<f64>) {
    let mut lo = vec![f64::INFINITY; width];
    let mut hi = vec![f64::NEG_INFINITY; width];
    for chunk in data.chunks_exact(width) {
        for (k, &v) in chunk.iter().enumerate() {
            lo[k] = lo[k].min(f64::from(v));
            hi[k] = hi[k].max(f64::from(v));
        }
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_then_read_round_trips() {
        let doc = json!({"asset": {"version": "2.0"}, "buffers": [{"byteLength": 5}]});
        let glb = write_glb(&doc, &[1, 2, 3, 4, 5]).unwrap();
        assert_eq!(glb.len() % 4, 0);
        let parts = read_glb(&glb).unwrap();
        assert_eq!(parts.json, doc);
        assert_eq!(parts.bin.as_deref(), Some(&[1, 2, 3, 4, 5, 0, 0, 0][..]));
    }

    #[test]
    fn truncated_glb_is_refused() {
        let doc = json!({"asset": {"version": "2.0"}});
        let glb = write_glb(&doc, &[]).unwrap();
        for cut in [0, 5, 12, 19, glb.len() - 1] {
            assert!(read_glb(&glb[..cut]).is_err(), "cut at {cut}");
        }
    }
}
