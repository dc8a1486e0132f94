//! Draco test files: a GLB's primitives re-encoded as `KHR_draco_mesh_compression` streams with
//! `draco-core`'s encoder, as gltf-transform or Blender's exporter would write them.

use draco_core::{
    DataType, EncoderBuffer, EncoderOptions, FaceIndex, GeometryAttributeType, Mesh, MeshEncoder,
    PointAttribute, PointIndex,
};
use models::rig::glb::{BinWriter, read_glb, write_glb};
use serde_json::{Value, json};

/// A tightly packed accessor's components as f64 (the exporter writes no strides).
fn accessor(doc: &Value, bin: &[u8], index: usize) -> (Vec<f64>, usize) {
    let a = &doc["accessors"][index];
    let view = &doc["bufferViews"][a["bufferView"].as_u64().unwrap() as usize];
    assert!(view.get("byteStride").is_none(), "test reader: no strides");
    let start = view["byteOffset"].as_u64().unwrap_or(0) + a["byteOffset"].as_u64().unwrap_or(0);
    let width = match a["type"].as_str().unwrap() {
        "SCALAR" => 1,
        "VEC3" => 3,
        "VEC4" => 4,
        t => panic!("test reader: type {t}"),
    };
    let n = a["count"].as_u64().unwrap() as usize * width;
    let bytes = &bin[start as usize..];
    let v = match a["componentType"].as_u64().unwrap() {
        5126 => (0..n)
            .map(|i| f32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().unwrap()) as f64)
            .collect(),
        5123 => (0..n)
            .map(|i| u16::from_le_bytes(bytes[2 * i..2 * i + 2].try_into().unwrap()) as f64)
            .collect(),
        5125 => (0..n)
            .map(|i| u32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().unwrap()) as f64)
            .collect(),
        c => panic!("test reader: componentType {c}"),
    };
    (v, width)
}

/// One attribute for the Draco mesh: its data, per-vertex width and storage.
fn attribute(
    kind: GeometryAttributeType,
    data: &[f64],
    width: usize,
    as_u16: bool,
) -> PointAttribute {
    let n = data.len() / width;
    let mut att = PointAttribute::new();
    let dt = if as_u16 {
        DataType::Uint16
    } else {
        DataType::Float32
    };
    att.init(kind, width as u8, dt, false, n);
    let bytes: Vec<u8> = if as_u16 {
        data.iter()
            .flat_map(|&x| (x as u16).to_le_bytes())
            .collect()
    } else {
        data.iter()
            .flat_map(|&x| (x as f32).to_le_bytes())
            .collect()
    };
    att.buffer_mut().write(0, &bytes);
    att
}

/// `glb` with every primitive's geometry moved into a Draco stream (positions quantised to
/// `bits` when given). The old accessors lose their buffer views, as the extension requires,
/// so an importer that ignored the stream would read zeros.
pub fn dracoify(glb: &[u8], bits: Option<i32>) -> Vec<u8> {
    let parts = read_glb(glb).unwrap();
    let mut doc = parts.json;
    let mut bin = parts.bin.unwrap();
    let meshes = doc["meshes"].as_array().unwrap().len();
    for m in 0..meshes {
        let prims = doc["meshes"][m]["primitives"].as_array().unwrap().len();
        for p in 0..prims {
            let prim = doc["meshes"][m]["primitives"][p].clone();
            let attrs = prim["attributes"].as_object().unwrap().clone();
            let mut mesh = Mesh::new();
            let mut ids = serde_json::Map::new();
            for (name, acc) in &attrs {
                let (data, width) = accessor(&doc, &bin, acc.as_u64().unwrap() as usize);
                let (kind, as_u16) = match name.as_str() {
                    "POSITION" => (GeometryAttributeType::Position, false),
                    "NORMAL" => (GeometryAttributeType::Normal, false),
                    "JOINTS_0" => (GeometryAttributeType::Generic, true),
                    _ => (GeometryAttributeType::Generic, false),
                };
                let id = mesh.add_attribute(attribute(kind, &data, width, as_u16));
                if name == "POSITION"
                    && let Some(b) = bits
                {
                    // Set below on the options, keyed by the attribute id.
                    ids.insert("__bits".into(), json!([id, b]));
                }
                ids.insert(name.clone(), json!(mesh.attribute(id).unique_id()));
            }
            let (idx, _) = accessor(&doc, &bin, prim["indices"].as_u64().unwrap() as usize);
            mesh.set_num_faces(idx.len() / 3);
            for (f, t) in idx.chunks_exact(3).enumerate() {
                mesh.set_face(
                    FaceIndex(f as u32),
                    [t[0], t[1], t[2]].map(|i| PointIndex(i as u32)),
                );
            }
            let mut options = EncoderOptions::new();
            if let Some(pair) = ids.remove("__bits") {
                let id = pair[0].as_i64().unwrap() as i32;
                options.set_attribute_quantization(id, pair[1].as_i64().unwrap() as i32);
            }
            let mut encoder = MeshEncoder::new();
            encoder.set_mesh(mesh);
            let mut out = EncoderBuffer::new();
            encoder.encode(&options, &mut out).expect("draco encode");
            let view = {
                let obj = doc.as_object_mut().unwrap();
                BinWriter::new(obj, &mut bin, 0).view(out.data(), None)
            };
            for acc in attrs.values().chain(std::iter::once(&prim["indices"])) {
                let a = doc["accessors"][acc.as_u64().unwrap() as usize]
                    .as_object_mut()
                    .unwrap();
                a.remove("bufferView");
                a.remove("byteOffset");
            }
            doc["meshes"][m]["primitives"][p]["extensions"] = json!({
                "KHR_draco_mesh_compression": {"bufferView": view, "attributes": ids}
            });
        }
    }
    doc["extensionsUsed"] = json!(["KHR_draco_mesh_compression"]);
    doc["extensionsRequired"] = json!(["KHR_draco_mesh_compression"]);
    doc["buffers"][0]["byteLength"] = json!(bin.len());
    write_glb(&doc, &bin).unwrap()
}
