//! Bounds-checked accessor decoding: buffer views, strides, sparse substitution and the spec's
//! normalised-integer conversion. Nothing here indexes without a check, so malformed files end
//! in [`ImportError::Accessor`] or [`ImportError::BufferView`], never in a panic.

use super::container::Document;
use super::error::{ImportError, lookup};
use super::json::Accessor;

/// Component type codes (glTF `componentType`).
pub(crate) const I8: u32 = 5120;
/// `UNSIGNED_BYTE`.
pub(crate) const U8: u32 = 5121;
/// `SHORT`.
pub(crate) const I16: u32 = 5122;
/// `UNSIGNED_SHORT`.
pub(crate) const U16: u32 = 5123;
/// `UNSIGNED_INT`.
pub(crate) const U32: u32 = 5125;
/// `FLOAT`.
pub(crate) const F32: u32 = 5126;

/// The most components one accessor may decode to. It bounds memory for accessors without a
/// buffer view (zero-filled per spec), whose `count` the file can set freely; real rigs need
/// well under a million.
const MAX_COMPONENTS: u64 = 1 << 23;

/// The most components all accessor reads of one import may decode together. Without it a
/// small file could reference one large zero-filled accessor from thousands of channels.
pub(crate) const TOTAL_COMPONENTS: u64 = 1 << 24;

/// A decoded accessor: `count` elements of `ncomp` components, row-major, with normalised
/// integers already mapped to [0, 1] or [−1, 1].
pub(crate) struct Values {
    pub data: Vec<f64>,
    pub ncomp: usize,
    pub count: usize,
    pub component_type: u32,
    pub normalized: bool,
}

fn err(accessor: usize, reason: impl Into<String>) -> ImportError {
    ImportError::Accessor {
        accessor,
        reason: reason.into(),
    }
}

fn component_size(ct: u32) -> Option<usize> {
    match ct {
        I8 | U8 => Some(1),
        I16 | U16 => Some(2),
        U32 | F32 => Some(4),
        _ => None,
    }
}

/// Number of components of an accessor type, and the matrix row count (0 for non-matrices).
fn type_shape(kind: &str) -> Option<(usize, usize)> {
    Some(match kind {
        "SCALAR" => (1, 0),
        "VEC2" => (2, 0),
        "VEC3" => (3, 0),
        "VEC4" => (4, 0),
        "MAT2" => (4, 2),
        "MAT3" => (9, 3),
        "MAT4" => (16, 4),
        _ => return None,
    })
}

/// The accessor's JSON, checked to exist.
pub(crate) fn get<'d>(
    doc: &'d Document,
    index: usize,
    what: &str,
) -> Result<&'d Accessor, ImportError> {
    lookup(&doc.root.accessors, index, "accessor", || what.to_string())
}

/// The accessor's element count without decoding it.
pub(crate) fn count(doc: &Document, index: usize, what: &str) -> Result<usize, ImportError> {
    let a = get(doc, index, what)?;
    usize::try_from(a.count).map_err(|_| err(index, format!("count {} is too large", a.count)))
}

/// Byte offsets of each component within one element, and the element's size. Matrix columns
/// of 1- and 2-byte components are padded to 4 bytes (spec §3.6.2.4).
fn element_layout(ncomp: usize, rows: usize, csize: usize) -> (Vec<usize>, usize) {
    if rows == 0 {
        return ((0..ncomp).map(|k| k * csize).collect(), ncomp * csize);
    }
    let col = (rows * csize).div_ceil(4) * 4;
    let offsets = (0..ncomp).map(|k| (k / rows) * col + (k % rows) * csize);
    (offsets.collect(), col * rows)
}

fn decode_component(ct: u32, b: &[u8], normalized: bool) -> f64 {
    let raw = match (ct, b) {
        (I8, [x, ..]) => f64::from(*x as i8),
        (U8, [x, ..]) => f64::from(*x),
        (I16, [a, b, ..]) => f64::from(i16::from_le_bytes([*a, *b])),
        (U16, [a, b, ..]) => f64::from(u16::from_le_bytes([*a, *b])),
        (U32, [a, b, c, d, ..]) => f64::from(u32::from_le_bytes([*a, *b, *c, *d])),
        (F32, [a, b, c, d, ..]) => f64::from(f32::from_le_bytes([*a, *b, *c, *d])),
        _ => 0.0,
    };
    if !normalized {
        return raw;
    }
    // Spec §3.11 (animation) and KHR_mesh_quantization: signed types clamp at −1.
    match ct {
        I8 => (raw / 127.0).max(-1.0),
        U8 => raw / 255.0,
        I16 => (raw / 32767.0).max(-1.0),
        U16 => raw / 65535.0,
        _ => raw,
    }
}

/// The byte range `[start, start + len)` of buffer view `view`, checked against its buffer.
pub(crate) fn view_bytes<'d>(
    doc: &'d Document,
    view: usize,
    what: &str,
) -> Result<(&'d [u8], Option<u64>), ImportError> {
    let v = lookup(&doc.root.buffer_views, view, "bufferView", || {
        what.to_string()
    })?;
    let buf = lookup(&doc.buffers, v.buffer, "buffer", || {
        format!("bufferView {view}")
    })?;
    let end = v.byte_offset.checked_add(v.byte_length);
    match end {
        Some(end) if end <= buf.len() as u64 => {
            Ok((&buf[v.byte_offset as usize..end as usize], v.byte_stride))
        }
        _ => Err(ImportError::BufferView {
            view,
            reason: format!(
                "bytes {}..{} reach past the end of buffer {} ({} bytes)",
                v.byte_offset,
                v.byte_offset as u128 + v.byte_length as u128,
                v.buffer,
                buf.len()
            ),
        }),
    }
}

/// Decodes accessor `index` with every bound checked. `what` names the user for messages.
pub(crate) fn read(doc: &Document, index: usize, what: &str) -> Result<Values, ImportError> {
    let a = get(doc, index, what)?;
    let csize = component_size(a.component_type)
        .ok_or_else(|| err(index, format!("unknown componentType {}", a.component_type)))?;
    let (ncomp, rows) =
        type_shape(&a.kind).ok_or_else(|| err(index, format!("unknown type {:?}", a.kind)))?;
    if a.normalized && a.component_type == U32 {
        return Err(err(index, "normalized UNSIGNED_INT is not allowed"));
    }
    // Normalised floats mean nothing; the flag is ignored for them.
    let normalized = a.normalized && a.component_type != F32;
    if a.count.saturating_mul(ncomp as u64) > MAX_COMPONENTS {
        return Err(err(
            index,
            format!(
                "count {} × {ncomp} components exceeds the limit of {MAX_COMPONENTS}",
                a.count
            ),
        ));
    }
    let total = a.count * ncomp as u64;
    let left = doc.decode_budget.get();
    if total > left {
        return Err(err(
            index,
            format!(
                "decoding it would pass the limit of {TOTAL_COMPONENTS} values decoded per file"
            ),
        ));
    }
    doc.decode_budget.set(left - total);
    let count = a.count as usize;
    let (offsets, elem) = element_layout(ncomp, rows, csize);
    // Check every bound before allocating, so a bad count costs nothing.
    let source = match a.buffer_view {
        Some(view) => {
            let (bytes, stride) = view_bytes(doc, view, &format!("accessor {index}"))?;
            let stride = match stride {
                None => elem as u64,
                Some(s) if s >= elem as u64 && s <= 252 => s,
                Some(s) => {
                    return Err(ImportError::BufferView {
                        view,
                        reason: format!(
                            "byteStride {s} is invalid for accessor {index} (elements of {elem} bytes; stride must be {elem}..=252)"
                        ),
                    });
                }
            };
            if count > 0 {
                let need = a
                    .byte_offset
                    .checked_add(stride.saturating_mul(count as u64 - 1))
                    .and_then(|x| x.checked_add(elem as u64));
                if need.is_none_or(|n| n > bytes.len() as u64) {
                    return Err(err(
                        index,
                        format!(
                            "{count} elements of {elem} bytes at offset {} with stride {stride} overrun bufferView {view} ({} bytes)",
                            a.byte_offset,
                            bytes.len()
                        ),
                    ));
                }
            }
            Some((bytes, stride as usize))
        }
        None => None,
    };
    let mut data = vec![0.0f64; count * ncomp];
    if let Some((bytes, stride)) = source {
        let base = a.byte_offset as usize;
        for (e, out) in data.chunks_exact_mut(ncomp).enumerate() {
            let at = base + e * stride;
            for (o, &off) in out.iter_mut().zip(&offsets) {
                let b = bytes.get(at + off..at + off + csize).unwrap_or(&[]);
                *o = decode_component(a.component_type, b, normalized);
            }
        }
    }
    if let Some(sp) = &a.sparse {
        apply_sparse(
            doc, index, a, sp, &offsets, elem, csize, normalized, &mut data,
        )?;
    }
    Ok(Values {
        data,
        ncomp,
        count,
        component_type: a.component_type,
        normalized,
    })
}

#[allow(clippy::too_many_arguments)]
fn apply_sparse(
    doc: &Document,
    index: usize,
    a: &Accessor,
    sp: &super::json::Sparse,
    offsets: &[usize],
    elem: usize,
    csize: usize,
    normalized: bool,
    data: &mut [f64],
) -> Result<(), ImportError> {
    if sp.count > a.count {
        return Err(err(
            index,
            format!("sparse count {} exceeds count {}", sp.count, a.count),
        ));
    }
    let n = sp.count as usize;
    let isize = match sp.indices.component_type {
        U8 => 1,
        U16 => 2,
        U32 => 4,
        other => {
            return Err(err(
                index,
                format!("sparse indices componentType {other} is not an unsigned integer type"),
            ));
        }
    };
    let what = format!("accessor {index} sparse");
    let (ibytes, _) = view_bytes(doc, sp.indices.buffer_view, &what)?;
    let (vbytes, _) = view_bytes(doc, sp.values.buffer_view, &what)?;
    let fits = |off: u64, size: usize, len: usize| {
        off.checked_add((n as u64).saturating_mul(size as u64))
            .is_some_and(|end| end <= len as u64)
    };
    if !fits(sp.indices.byte_offset, isize, ibytes.len())
        || !fits(sp.values.byte_offset, elem, vbytes.len())
    {
        return Err(err(
            index,
            "sparse indices or values overrun their bufferView",
        ));
    }
    let ncomp = offsets.len();
    for k in 0..n {
        let at = sp.indices.byte_offset as usize + k * isize;
        let target =
            decode_component(sp.indices.component_type, &ibytes[at..at + isize], false) as u64;
        if target >= a.count {
            return Err(err(
                index,
                format!(
                    "sparse index {target} (entry {k}) is out of range (count {})",
                    a.count
                ),
            ));
        }
        let vat = sp.values.byte_offset as usize + k * elem;
        let t = target as usize * ncomp;
        for (c, &off) in offsets.iter().enumerate() {
            let b = &vbytes[vat + off..vat + off + csize];
            data[t + c] = decode_component(a.component_type, b, normalized);
        }
    }
    Ok(())
}

/// Checks an accessor's type and component types against what its use allows.
pub(crate) fn expect(
    v: &Values,
    index: usize,
    what: &str,
    ncomp: &[usize],
    component_types: &[u32],
    allow_normalized: bool,
) -> Result<(), ImportError> {
    if !ncomp.contains(&v.ncomp) {
        return Err(err(
            index,
            format!(
                "{what}: expected {} component(s), found {}",
                ncomp
                    .iter()
                    .map(|n| n.to_string())
                    .collect::<Vec<_>>()
                    .join(" or "),
                v.ncomp
            ),
        ));
    }
    if !component_types.contains(&v.component_type) || (v.normalized && !allow_normalized) {
        return Err(err(
            index,
            format!(
                "{what}: componentType {}{} is not allowed here",
                v.component_type,
                if v.normalized { " (normalized)" } else { "" }
            ),
        ));
    }
    Ok(())
}

/// Reads a float (or normalised-integer) accessor of `ncomp` components as `f32`s.
pub(crate) fn read_f32(
    doc: &Document,
    index: usize,
    what: &str,
    ncomp: usize,
) -> Result<Vec<f32>, ImportError> {
    let v = read(doc, index, what)?;
    let ok_types: &[u32] = &[F32, I8, U8, I16, U16];
    // Raw (non-normalised) integers are allowed too (KHR_mesh_quantization): their value is
    // the integer itself.
    expect(&v, index, what, &[ncomp], ok_types, true)?;
    Ok(v.data.into_iter().map(|x| x as f32).collect())
}

/// Reads an unsigned-integer accessor (indices, joint indices) exactly.
pub(crate) fn read_u32(
    doc: &Document,
    index: usize,
    what: &str,
    ncomp: usize,
) -> Result<Vec<u32>, ImportError> {
    let v = read(doc, index, what)?;
    expect(&v, index, what, &[ncomp], &[U8, U16, U32], false)?;
    Ok(v.data.into_iter().map(|x| x as u32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::import::container::parse;
    use base64::Engine as _;

    fn doc_with(accessor: &str, view: &str, bytes: &[u8]) -> Vec<u8> {
        let b64 = base64::engine::general_purpose::STANDARD.encode(bytes);
        format!(
            r#"{{"buffers":[{{"byteLength":{},"uri":"data:;base64,{b64}"}}],"bufferViews":[{view}],"accessors":[{accessor}]}}"#,
            bytes.len()
        )
        .into_bytes()
    }

    #[test]
    fn strided_u16_normalized_reads() {
        // Two VEC2 u16 elements with stride 8 (4 bytes of padding each).
        let mut bytes = Vec::new();
        for v in [[0u16, 65535], [32768, 1]] {
            bytes.extend_from_slice(&v[0].to_le_bytes());
            bytes.extend_from_slice(&v[1].to_le_bytes());
            bytes.extend_from_slice(&[9, 9, 9, 9]);
        }
        let json = doc_with(
            r#"{"bufferView":0,"componentType":5123,"normalized":true,"count":2,"type":"VEC2"}"#,
            r#"{"buffer":0,"byteLength":16,"byteStride":8}"#,
            &bytes,
        );
        let doc = parse(&json).unwrap();
        let v = read(&doc, 0, "test").unwrap();
        assert_eq!(v.count, 2);
        assert_eq!(v.data[0], 0.0);
        assert_eq!(v.data[1], 1.0);
        assert!((v.data[2] - 32768.0 / 65535.0).abs() < 1e-12);
    }

    #[test]
    fn overrun_and_bad_stride_are_refused() {
        let json = doc_with(
            r#"{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}"#,
            r#"{"buffer":0,"byteLength":24}"#,
            &[0u8; 24],
        );
        let doc = parse(&json).unwrap();
        let e = read(&doc, 0, "test").err().unwrap();
        assert!(
            matches!(e, ImportError::Accessor { accessor: 0, ref reason } if reason.contains("overrun")),
            "{e}"
        );

        let json = doc_with(
            r#"{"bufferView":0,"componentType":5126,"count":1,"type":"VEC3"}"#,
            r#"{"buffer":0,"byteLength":24,"byteStride":4}"#,
            &[0u8; 24],
        );
        let e = read(&parse(&json).unwrap(), 0, "test").err().unwrap();
        assert!(
            matches!(e, ImportError::BufferView { view: 0, ref reason } if reason.contains("byteStride")),
            "{e}"
        );

        let json = doc_with(
            r#"{"bufferView":0,"componentType":5126,"count":1,"type":"SCALAR"}"#,
            r#"{"buffer":0,"byteOffset":20,"byteLength":8}"#,
            &[0u8; 24],
        );
        let e = read(&parse(&json).unwrap(), 0, "test").err().unwrap();
        assert!(matches!(e, ImportError::BufferView { view: 0, .. }), "{e}");
    }

    #[test]
    fn huge_count_without_view_is_refused() {
        let json = doc_with(
            r#"{"componentType":5126,"count":100000000000,"type":"MAT4"}"#,
            r#"{"buffer":0,"byteLength":4}"#,
            &[0u8; 4],
        );
        let e = read(&parse(&json).unwrap(), 0, "test").err().unwrap();
        assert!(matches!(e, ImportError::Accessor { .. }), "{e}");
    }

    #[test]
    fn sparse_values_are_substituted_and_checked() {
        // Base: no bufferView (zeros), 4 scalars; sparse sets element 2 to 7.5.
        let mut bytes = vec![2u8, 0, 0, 0];
        bytes.extend_from_slice(&7.5f32.to_le_bytes());
        let json = doc_with(
            r#"{"componentType":5126,"count":4,"type":"SCALAR","sparse":{"count":1,"indices":{"bufferView":0,"componentType":5121},"values":{"bufferView":1}}}"#,
            r#"{"buffer":0,"byteLength":1},{"buffer":0,"byteOffset":4,"byteLength":4}"#,
            &bytes,
        );
        let v = read(&parse(&json).unwrap(), 0, "t").unwrap();
        assert_eq!(v.data, vec![0.0, 0.0, 7.5, 0.0]);

        bytes[0] = 9;
        let json = doc_with(
            r#"{"componentType":5126,"count":4,"type":"SCALAR","sparse":{"count":1,"indices":{"bufferView":0,"componentType":5121},"values":{"bufferView":1}}}"#,
            r#"{"buffer":0,"byteLength":1},{"buffer":0,"byteOffset":4,"byteLength":4}"#,
            &bytes,
        );
        let e = read(&parse(&json).unwrap(), 0, "t").err().unwrap();
        assert!(e.to_string().contains("sparse index 9"), "{e}");
    }

    #[test]
    fn matrix_columns_of_bytes_are_padded() {
        let (offsets, elem) = element_layout(9, 3, 1);
        assert_eq!(elem, 12);
        assert_eq!(offsets, vec![0, 1, 2, 4, 5, 6, 8, 9, 10]);
        assert_eq!(
            element_layout(16, 4, 4),
            ((0..16).map(|k| k * 4).collect(), 64)
        );
    }
}
