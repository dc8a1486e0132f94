//! Each refusal: input with no clear meaning ends in a typed error that says what and where.

mod import_util;

use import_util::*;
use models::rig::import::{ImportError, ImportOptions, import_rig};
use serde_json::json;

fn refuse(bytes: &[u8]) -> ImportError {
    refuse_with(bytes, &ImportOptions::default())
}

fn refuse_with(bytes: &[u8], opts: &ImportOptions) -> ImportError {
    match import_rig(bytes, "t", opts) {
        Ok(_) => panic!("import should have failed"),
        Err(e) => e,
    }
}

#[test]
fn no_skin() {
    let mut g = reference_rig();
    g.skins.clear();
    g.nodes[BODY] = json!({"name": "Body", "mesh": 0});
    assert_eq!(refuse(&g.to_json()), ImportError::NoSkin);
}

#[test]
fn too_many_nodes_and_vertices() {
    let g = reference_rig();
    let opts = ImportOptions {
        max_nodes: 5,
        ..ImportOptions::default()
    };
    assert_eq!(
        refuse_with(&g.to_json(), &opts),
        ImportError::TooManyNodes { count: 6, max: 5 }
    );
    let opts = ImportOptions {
        max_vertices: 9,
        ..ImportOptions::default()
    };
    let e = refuse_with(&g.to_json(), &opts);
    assert!(
        matches!(
            e,
            ImportError::TooManyVertices {
                count: 10,
                max: 9,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("mesh 0 primitive 0"), "{e}");
}

#[test]
fn cycles_and_two_parents() {
    let mut g = reference_rig();
    g.nodes[HEAD]["children"] = json!([HIPS]);
    let e = refuse(&g.to_json());
    assert!(
        matches!(e, ImportError::TwoParents { node: HIPS, .. }),
        "{e}"
    );
    let mut g = reference_rig();
    g.nodes[ARMATURE]["children"] = json!([BODY]);
    g.nodes[HEAD]["children"] = json!([HIPS]);
    let e = refuse(&g.to_json());
    assert!(matches!(e, ImportError::Cycle { .. }), "{e}");
    let mut g = reference_rig();
    g.nodes[BODY]["children"] = json!([SPINE]);
    let e = refuse(&g.to_json());
    assert!(
        matches!(
            e,
            ImportError::TwoParents {
                node: SPINE,
                first: HIPS,
                second: BODY
            }
        ),
        "{e}"
    );
}

#[test]
fn non_finite_transforms_and_inverse_binds() {
    // serde_json cannot write NaN, so a huge literal (→ f32 infinity) stands in.
    let g = reference_rig();
    let text = String::from_utf8(g.to_json()).unwrap();
    let bad = text.replacen(
        "\"translation\":[0.0,1.0,0.0]",
        "\"translation\":[0.0,1e39,0.0]",
        1,
    );
    assert_ne!(bad, text);
    let e = refuse(bad.as_bytes());
    assert_eq!(
        e,
        ImportError::NonFinite(format!("node {SPINE} translation"))
    );
    assert!(e.to_string().contains("not finite"));

    let mut g = reference_rig();
    let mut ibm: Vec<f32> = (0..4)
        .flat_map(|_| glam::Mat4::IDENTITY.to_cols_array())
        .collect();
    ibm[16 + 13] = f32::NAN;
    let acc = g.push_f32(&ibm, "MAT4");
    g.skins[0]["inverseBindMatrices"] = json!(acc);
    assert_eq!(
        refuse(&g.to_json()),
        ImportError::NonFinite("skin 0 inverse bind matrix 1".into())
    );

    let mut g = reference_rig();
    let ibm: Vec<f32> = vec![0.0; 64];
    let acc = g.push_f32(&ibm, "MAT4");
    g.skins[0]["inverseBindMatrices"] = json!(acc);
    let e = refuse(&g.to_json());
    assert!(
        matches!(e, ImportError::Degenerate(ref m) if m.contains("singular")),
        "{e}"
    );
}

#[test]
fn joint_index_out_of_range() {
    let mut g = reference_rig();
    let j: Vec<u8> = (0..10)
        .flat_map(|v| [if v == 7 { 9 } else { 0 }, 0, 0, 0])
        .collect();
    let ja = g.push_u8(&j, "VEC4", false);
    g.meshes[0]["primitives"][0]["attributes"]["JOINTS_0"] = json!(ja);
    let e = refuse(&g.to_json());
    assert!(
        matches!(
            e,
            ImportError::JointIndex {
                mesh: 0,
                primitive: 0,
                vertex: 7,
                joint: 9,
                joints: 4,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn vertex_index_out_of_range() {
    let mut g = reference_rig();
    let idx = g.push_u16(&[0, 1, 10], "SCALAR", false);
    g.meshes[0]["primitives"][0]["indices"] = json!(idx);
    let e = refuse(&g.to_json());
    assert!(
        matches!(e, ImportError::Primitive { mesh: 0, primitive: 0, ref reason } if reason.contains("index 10")),
        "{e}"
    );
}

#[test]
fn truncated_glb_and_bad_magic() {
    let glb = reference_rig().to_glb();
    for cut in [3, 11, 19, 40, glb.len() / 2, glb.len() - 1] {
        let e = refuse(&glb[..cut]);
        assert!(
            matches!(e, ImportError::Glb(_) | ImportError::NotGltf),
            "cut {cut}: {e}"
        );
    }
    let mut bad = glb.clone();
    bad[0] = b'X';
    assert_eq!(refuse(&bad), ImportError::NotGltf);
    assert_eq!(refuse(b""), ImportError::NotGltf);
}

#[test]
fn accessor_overrun_and_bad_stride() {
    let mut g = reference_rig();
    g.accessors[0]["count"] = json!(1000);
    let e = refuse(&g.to_json());
    assert!(
        matches!(
            e,
            ImportError::TooManyVertices { .. } | ImportError::Accessor { accessor: 0, .. }
        ),
        "{e}"
    );
    let opts = ImportOptions {
        max_vertices: 100_000,
        ..ImportOptions::default()
    };
    let e = refuse_with(&g.to_json(), &opts);
    assert!(
        matches!(e, ImportError::Accessor { accessor: 0, ref reason } if reason.contains("overrun")),
        "{e}"
    );

    let mut g = reference_rig();
    g.views[0]["byteStride"] = json!(8);
    let e = refuse(&g.to_json());
    assert!(
        matches!(e, ImportError::BufferView { view: 0, ref reason } if reason.contains("byteStride 8")),
        "{e}"
    );

    let mut g = reference_rig();
    g.views[1]["byteOffset"] = json!(1_000_000);
    let e = refuse(&g.to_json());
    assert!(matches!(e, ImportError::BufferView { view: 1, .. }), "{e}");

    let mut g = reference_rig();
    g.meshes[0]["primitives"][0]["attributes"]["POSITION"] = json!(99);
    let e = refuse(&g.to_json());
    assert!(
        matches!(
            e,
            ImportError::BadReference {
                kind: "accessor",
                index: 99,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn unsupported_required_extension_and_external_uris() {
    let mut g = reference_rig();
    g.extra.insert(
        "extensionsRequired".into(),
        json!(["EXT_meshopt_compression"]),
    );
    let e = refuse(&g.to_json());
    assert_eq!(
        e,
        ImportError::UnsupportedExtension("EXT_meshopt_compression".into())
    );
    let g = reference_rig();
    let text = String::from_utf8(g.to_json()).unwrap();
    let start = text.find("data:application").unwrap();
    let end = start + text[start..].find('"').unwrap();
    for uri in ["rig.bin", "https://example.com/rig.bin", "/etc/hostname"] {
        let bad = format!("{}{uri}{}", &text[..start], &text[end..]);
        let e = refuse(bad.as_bytes());
        assert!(
            matches!(
                e,
                ImportError::ExternalUri {
                    what: "buffer",
                    index: 0,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("never reads files"), "{e}");
    }
}

#[test]
fn draco_is_refused_by_name() {
    let mut g = reference_rig();
    g.meshes[0]["primitives"][0]["extensions"] =
        json!({"KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}});
    g.extra.insert(
        "extensionsRequired".into(),
        json!(["KHR_draco_mesh_compression"]),
    );
    let e = refuse(&g.to_json());
    assert!(
        matches!(
            e,
            ImportError::Draco {
                mesh: 0,
                primitive: 0,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("KHR_draco_mesh_compression"), "{e}");
}

#[test]
fn malformed_animations() {
    let mut g = reference_rig();
    let times = g.push_f32(&[1.0, 0.5], "SCALAR");
    g.animations[0]["samplers"][0]["input"] = json!(times);
    let e = refuse(&g.to_json());
    assert!(
        matches!(e, ImportError::Animation { animation: 0, channel: 0, ref reason } if reason.contains("decrease")),
        "{e}"
    );

    let mut g = reference_rig();
    let times = g.push_f32(&[0.0, 0.5, 1.0], "SCALAR");
    g.animations[0]["samplers"][0]["input"] = json!(times);
    let e = refuse(&g.to_json());
    assert!(
        matches!(e, ImportError::Animation { animation: 0, channel: 0, ref reason } if reason.contains("3 keyframes")),
        "{e}"
    );

    let mut g = reference_rig();
    g.animations[0]["samplers"][0]["interpolation"] = json!("BEZIER");
    let e = refuse(&g.to_json());
    assert!(e.to_string().contains("BEZIER"), "{e}");

    let mut g = reference_rig();
    g.animations[0]["channels"][0]["target"]["node"] = json!(40);
    let e = refuse(&g.to_json());
    assert!(
        matches!(
            e,
            ImportError::BadReference {
                kind: "node",
                index: 40,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn skin_requests_and_bad_options() {
    let g = reference_rig();
    let opts = ImportOptions {
        skin: Some(3),
        ..ImportOptions::default()
    };
    assert_eq!(
        refuse_with(&g.to_json(), &opts),
        ImportError::SkinOutOfRange {
            requested: 3,
            available: 1
        }
    );
    let opts = ImportOptions {
        fps: 0.0,
        ..ImportOptions::default()
    };
    assert!(matches!(
        refuse_with(&g.to_json(), &opts),
        ImportError::BadOptions(_)
    ));
    let mut g = reference_rig();
    g.skins[0]["joints"] = json!([HIPS, SPINE, HIPS, CTRL]);
    let e = refuse(&g.to_json());
    assert_eq!(
        e,
        ImportError::DuplicateJoint {
            skin: 0,
            node: HIPS,
            first: 0,
            second: 2
        }
    );
}

#[test]
fn bad_json_says_where() {
    let e = refuse(br#"{"nodes": [{"children": "x"}]}"#);
    assert!(
        matches!(e, ImportError::Json(ref m) if m.contains("column")),
        "{e}"
    );
}
