//! The container layer: GLB chunks or plain JSON, and the buffers' bytes.
//!
//! Buffers come only from the GLB BIN chunk or from base64 `data:` URIs. Any other URI is
//! refused: the importer serves uploads and must never read a path or URL an asset names.

use std::borrow::Cow;

use base64::Engine as _;

use super::error::ImportError;
use super::json::Root;

use crate::rig::glb::{self, GlbError};

/// The parsed document with every buffer resolved to bytes.
pub(crate) struct Document<'a> {
    pub root: Root,
    /// Buffer `i`'s bytes, exactly `byteLength` long.
    pub buffers: Vec<Cow<'a, [u8]>>,
    /// Whether the input was a GLB container.
    pub is_glb: bool,
    /// Accessor components that may still be decoded (see [`super::accessor::TOTAL_COMPONENTS`]).
    pub decode_budget: std::cell::Cell<u64>,
}

/// Parses GLB or glTF JSON bytes and resolves the buffers.
pub(crate) fn parse(bytes: &[u8]) -> Result<Document<'_>, ImportError> {
    let (json, bin, is_glb) = if glb::is_glb(bytes) {
        let chunks = glb::split_glb(bytes).map_err(|e| match e {
            GlbError::Malformed(m) | GlbError::Json(m) => ImportError::Glb(m),
            other => ImportError::Glb(other.to_string()),
        })?;
        (chunks.json, chunks.bin, true)
    } else if starts_json_object(bytes) {
        (bytes, None, false)
    } else {
        return Err(ImportError::NotGltf);
    };
    let root: Root = serde_json::from_slice(json).map_err(|e| ImportError::Json(e.to_string()))?;
    for ext in &root.extensions_required {
        if !SUPPORTED_REQUIRED.contains(&ext.as_str()) {
            return Err(ImportError::UnsupportedExtension(ext.clone()));
        }
    }
    for (index, image) in root.images.iter().enumerate() {
        if let Some(uri) = &image.uri
            && !uri.starts_with("data:")
        {
            return Err(ImportError::ExternalUri {
                what: "image",
                index,
                uri: shorten(uri),
            });
        }
    }
    let buffers = root
        .buffers
        .iter()
        .enumerate()
        .map(|(i, b)| resolve_buffer(i, b, bin))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Document {
        root,
        buffers,
        is_glb,
        decode_budget: std::cell::Cell::new(super::accessor::TOTAL_COMPONENTS),
    })
}

/// Required extensions the importer handles. Draco is decoded in [`super::draco`].
const SUPPORTED_REQUIRED: &[&str] = &["KHR_draco_mesh_compression"];

fn starts_json_object(bytes: &[u8]) -> bool {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    bytes
        .iter()
        .find(|b| !b.is_ascii_whitespace())
        .is_some_and(|&b| b == b'{')
}

fn shorten(uri: &str) -> String {
    match uri.char_indices().nth(80) {
        Some((i, _)) => format!("{}…", &uri[..i]),
        None => uri.to_string(),
    }
}

/// The bytes of buffer `index`: the BIN chunk when it has no URI, or its decoded data: URI.
fn resolve_buffer<'a>(
    index: usize,
    buffer: &super::json::Buffer,
    bin: Option<&'a [u8]>,
) -> Result<Cow<'a, [u8]>, ImportError> {
    let want = usize::try_from(buffer.byte_length).unwrap_or(usize::MAX);
    let data: Cow<'a, [u8]> = match &buffer.uri {
        None => match (index, bin) {
            (0, Some(bin)) => Cow::Borrowed(bin),
            (0, None) => {
                return Err(ImportError::Buffer {
                    buffer: index,
                    reason: "has no URI and the file has no GLB BIN chunk".into(),
                });
            }
            _ => {
                return Err(ImportError::Buffer {
                    buffer: index,
                    reason: "has no URI; only buffer 0 may use the GLB BIN chunk".into(),
                });
            }
        },
        Some(uri) => Cow::Owned(decode_data_uri(index, uri)?),
    };
    if data.len() < want {
        return Err(ImportError::Buffer {
            buffer: index,
            reason: format!(
                "byteLength is {want} but only {} bytes are present",
                data.len()
            ),
        });
    }
    // The BIN chunk may carry up to 3 bytes of padding past byteLength.
    Ok(match data {
        Cow::Borrowed(b) => Cow::Borrowed(&b[..want]),
        Cow::Owned(mut v) => {
            v.truncate(want);
            Cow::Owned(v)
        }
    })
}

/// Decodes `data:[<mediatype>];base64,<payload>`; refuses every other URI.
fn decode_data_uri(buffer: usize, uri: &str) -> Result<Vec<u8>, ImportError> {
    let Some(rest) = uri.strip_prefix("data:") else {
        return Err(ImportError::ExternalUri {
            what: "buffer",
            index: buffer,
            uri: shorten(uri),
        });
    };
    let bad = |reason: &str| ImportError::BadDataUri {
        buffer,
        reason: reason.to_string(),
    };
    let (header, payload) = rest
        .split_once(',')
        .ok_or_else(|| bad("no ',' separator"))?;
    if !header.ends_with(";base64") {
        return Err(bad("only base64 data: URIs are supported"));
    }
    let engine = base64::engine::GeneralPurpose::new(
        &base64::alphabet::STANDARD,
        base64::engine::GeneralPurposeConfig::new()
            .with_decode_padding_mode(base64::engine::DecodePaddingMode::Indifferent),
    );
    engine
        .decode(payload.trim_end())
        .map_err(|e| bad(&format!("invalid base64: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    const CHUNK_JSON: u32 = 0x4E4F_534A;
    const CHUNK_BIN: u32 = 0x004E_4942;

    fn glb(json: &[u8], bin: Option<&[u8]>) -> Vec<u8> {
        let mut j = json.to_vec();
        while !j.len().is_multiple_of(4) {
            j.push(b' ');
        }
        let mut out = Vec::new();
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(&(j.len() as u32).to_le_bytes());
        out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
        out.extend_from_slice(&j);
        if let Some(b) = bin {
            out.extend_from_slice(&(b.len() as u32).to_le_bytes());
            out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
            out.extend_from_slice(b);
        }
        let n = out.len() as u32;
        out[8..12].copy_from_slice(&n.to_le_bytes());
        out
    }

    #[test]
    fn glb_with_bin_chunk_resolves_buffer_zero() {
        let bytes = glb(br#"{"buffers":[{"byteLength":4}]}"#, Some(&[1, 2, 3, 4]));
        let doc = parse(&bytes).unwrap();
        assert!(doc.is_glb);
        assert_eq!(&*doc.buffers[0], &[1, 2, 3, 4]);
    }

    #[test]
    fn truncated_glb_is_refused() {
        let bytes = glb(br#"{"buffers":[{"byteLength":4}]}"#, Some(&[1, 2, 3, 4]));
        let err = parse(&bytes[..bytes.len() - 2]).err().unwrap();
        assert!(
            matches!(err, ImportError::Glb(ref m) if m.contains("truncated")),
            "{err}"
        );
    }

    #[test]
    fn chunk_overrun_is_refused() {
        let mut bytes = glb(br#"{"buffers":[{"byteLength":4}]}"#, Some(&[1, 2, 3, 4]));
        let bin_len_at = bytes.len() - 12;
        bytes[bin_len_at..bin_len_at + 4].copy_from_slice(&100u32.to_le_bytes());
        let err = parse(&bytes).err().unwrap();
        assert!(
            matches!(err, ImportError::Glb(ref m) if m.contains("chunk 1")),
            "{err}"
        );
    }

    #[test]
    fn bad_magic_and_short_header_are_refused() {
        assert_eq!(parse(b"GLTF....").err(), Some(ImportError::NotGltf));
        assert!(matches!(parse(b"glTF\x02\0\0\0"), Err(ImportError::Glb(_))));
        let mut v1 = glb(b"{}", None);
        v1[4] = 1;
        assert!(matches!(parse(&v1), Err(ImportError::Glb(m)) if m.contains("version 1")));
    }

    #[test]
    fn data_uri_is_decoded_and_external_uris_refused() {
        let doc = parse(
            br#"{"buffers":[{"byteLength":3,"uri":"data:application/octet-stream;base64,AQID"}]}"#,
        )
        .unwrap();
        assert_eq!(&*doc.buffers[0], &[1, 2, 3]);
        for uri in [
            "model.bin",
            "http://example.com/a.bin",
            "file:///etc/passwd",
            "../x.bin",
        ] {
            let json = format!(r#"{{"buffers":[{{"byteLength":3,"uri":"{uri}"}}]}}"#);
            let err = parse(json.as_bytes()).err().unwrap();
            assert!(
                matches!(
                    err,
                    ImportError::ExternalUri {
                        what: "buffer",
                        index: 0,
                        ..
                    }
                ),
                "{err}"
            );
        }
        let err = parse(br#"{"images":[{"uri":"tex.png"}]}"#).err().unwrap();
        assert!(
            matches!(err, ImportError::ExternalUri { what: "image", .. }),
            "{err}"
        );
    }

    #[test]
    fn short_buffer_and_bad_base64_are_refused() {
        let err = parse(br#"{"buffers":[{"byteLength":9,"uri":"data:;base64,AQID"}]}"#)
            .err()
            .unwrap();
        assert!(
            matches!(err, ImportError::Buffer { buffer: 0, .. }),
            "{err}"
        );
        let err = parse(br#"{"buffers":[{"byteLength":1,"uri":"data:;base64,@@@"}]}"#)
            .err()
            .unwrap();
        assert!(
            matches!(err, ImportError::BadDataUri { buffer: 0, .. }),
            "{err}"
        );
    }

    #[test]
    fn unsupported_required_extension_is_named() {
        let err = parse(br#"{"extensionsRequired":["EXT_meshopt_compression"]}"#)
            .err()
            .unwrap();
        assert_eq!(
            err,
            ImportError::UnsupportedExtension("EXT_meshopt_compression".into())
        );
        assert!(err.to_string().contains("EXT_meshopt_compression"));
    }
}
