//! Draco import (`KHR_draco_mesh_compression`). The project's procedural creatures are written
//! as GLB, their meshes re-encoded as Draco streams with `draco-core`'s encoder (as
//! gltf-transform or Blender's exporter would), and the result must import to the same rig as
//! the plain file. Streams that are damaged, or that disagree with their accessors, are
//! refused with an error that names the mesh, the primitive and the problem, never a panic.

mod import_util;

use glam::Vec3;
use import_util::draco::dracoify;
use models::features::mesh_features;
use models::rig::Rig;
use models::rig::glb::{read_glb, write_glb};
use models::rig::import::{ImportError, ImportOptions, import_rig};
use models::rig::procedural::{self, Creature, FPS};
use serde_json::{Value, json};

fn opts() -> ImportOptions {
    ImportOptions {
        fps: FPS,
        ..ImportOptions::default()
    }
}

fn made(kind: Creature) -> Vec<u8> {
    procedural::build(kind, 3).glb().expect("export")
}

/// Per-node mesh features of a rig, in its own frame.
fn features(rig: &Rig) -> Vec<[f32; models::features::MESH_DIM]> {
    mesh_features(rig, |v| v).expect("rig has a mesh")
}

/// Triangle centroids: the mesh's geometry independent of vertex and face order (the Draco
/// encoder reorders both).
fn centroids(rig: &Rig) -> Vec<Vec3> {
    let m = rig.mesh.as_ref().unwrap();
    m.triangles
        .iter()
        .map(|t| t.iter().map(|&i| m.positions[i as usize]).sum::<Vec3>() / 3.0)
        .collect()
}

/// Hausdorff distance between two point sets (brute force; a few thousand points).
fn hausdorff(a: &[Vec3], b: &[Vec3]) -> f32 {
    let one_way = |a: &[Vec3], b: &[Vec3]| {
        a.iter()
            .map(|p| {
                b.iter()
                    .map(|q| p.distance_squared(*q))
                    .fold(f32::MAX, f32::min)
            })
            .fold(0f32, f32::max)
            .sqrt()
    };
    one_way(a, b).max(one_way(b, a))
}

fn assert_same_rig(plain: &Rig, draco: &Rig, tol: f32, what: &str) {
    assert_eq!(plain.nodes, draco.nodes, "{what}: node set");
    assert_eq!(plain.node_parents, draco.node_parents, "{what}");
    for (a, b) in plain.joints.iter().zip(&draco.joints) {
        assert_eq!((&a.name, a.parent), (&b.name, b.parent), "{what}");
        assert!(
            a.rest_world.abs_diff_eq(b.rest_world, 1e-5),
            "{what} {}",
            a.name
        );
    }
    let (pm, dm) = (plain.mesh.as_ref().unwrap(), draco.mesh.as_ref().unwrap());
    assert_eq!(pm.triangles.len(), dm.triangles.len(), "{what}: triangles");
    let worst = hausdorff(&centroids(plain), &centroids(draco));
    assert!(worst <= tol, "{what}: triangle centroids differ by {worst}");
    for (n, (a, b)) in features(plain).iter().zip(&features(draco)).enumerate() {
        for (k, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 10.0 * tol + 1e-4,
                "{what}: node {n} mesh feature {k}: {x} vs {y}"
            );
        }
    }
    assert_eq!(plain.clips, draco.clips, "{what}: clips are not compressed");
}

#[test]
fn draco_creatures_import_like_the_plain_files() {
    for kind in Creature::ALL {
        let glb = made(kind);
        let plain = import_rig(&glb, kind.name(), &opts()).unwrap();
        let lossless = import_rig(&dracoify(&glb, None), kind.name(), &opts()).unwrap();
        assert!(
            lossless
                .warnings
                .iter()
                .all(|w| w.code != "mesh_undecodable"),
            "{}",
            kind.name()
        );
        assert_same_rig(&plain, &lossless, 1e-5, kind.name());
        // Positions quantised to 14 bits, as glTF exporters do by default: the mesh moves by
        // at most about 2⁻¹⁴ of its extent.
        let quantised = import_rig(&dracoify(&glb, Some(14)), kind.name(), &opts()).unwrap();
        let extent = {
            let m = plain.mesh.as_ref().unwrap();
            let (lo, hi) = m.positions.iter().fold(
                (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
                |(lo, hi), &p| (lo.min(p), hi.max(p)),
            );
            (hi - lo).max_element()
        };
        assert_same_rig(&plain, &quantised, extent * 2e-4, kind.name());
    }
}

/// The Draco glTF of one creature, for the refusal tests to break.
fn draco_doc() -> (Value, Vec<u8>) {
    let parts = read_glb(&dracoify(&made(Creature::Quadruped), None)).unwrap();
    (parts.json, parts.bin.unwrap())
}

fn import_doc(doc: &Value, bin: &[u8], o: &ImportOptions) -> Result<Rig, ImportError> {
    import_rig(&write_glb(doc, bin).unwrap(), "t", o)
}

fn ext(doc: &mut Value) -> &mut Value {
    &mut doc["meshes"][0]["primitives"][0]["extensions"]["KHR_draco_mesh_compression"]
}

fn draco_reason(r: Result<Rig, ImportError>) -> String {
    match r {
        Err(ImportError::Draco {
            mesh: 0,
            primitive: 0,
            reason,
        }) => reason,
        Err(e) => panic!("expected a Draco error on mesh 0 primitive 0, got {e}"),
        Ok(_) => panic!("expected a Draco error, got a rig"),
    }
}

#[test]
fn malformed_extensions_are_refused_by_field() {
    let (doc, bin) = draco_doc();
    let mut d = doc.clone();
    ext(&mut d).as_object_mut().unwrap().remove("bufferView");
    assert!(draco_reason(import_doc(&d, &bin, &opts())).contains("bufferView"));

    let mut d = doc.clone();
    ext(&mut d)["attributes"]["NORMAL"] = json!(99);
    let r = draco_reason(import_doc(&d, &bin, &opts()));
    assert!(r.contains("attributes.NORMAL") && r.contains("99"), "{r}");

    let mut d = doc.clone();
    ext(&mut d)["attributes"]["POSITION"] = json!("zero");
    assert!(draco_reason(import_doc(&d, &bin, &opts())).contains("attributes.POSITION"));

    // POSITION mapped to the 4-wide weights: the component count is checked.
    let mut d = doc.clone();
    let w = ext(&mut d)["attributes"]["WEIGHTS_0"].clone();
    ext(&mut d)["attributes"]["POSITION"] = w;
    let r = draco_reason(import_doc(&d, &bin, &opts()));
    assert!(r.contains("4 components, 3 expected"), "{r}");

    let mut d = doc.clone();
    ext(&mut d)["bufferView"] = json!(10_000);
    assert!(matches!(
        import_doc(&d, &bin, &opts()),
        Err(ImportError::BadReference { .. })
    ));
}

#[test]
fn a_stream_larger_than_its_accessor_is_refused() {
    let (mut doc, bin) = draco_doc();
    let pos = doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
        .as_u64()
        .unwrap() as usize;
    let n = doc["accessors"][pos]["count"].as_u64().unwrap();
    doc["accessors"][pos]["count"] = json!(n - 1);
    let r = draco_reason(import_doc(&doc, &bin, &opts()));
    assert!(
        r.contains("does not decode") || r.contains("declares"),
        "{r}"
    );
}

#[test]
fn damaged_streams_are_refused_never_a_panic() {
    let (doc, bin) = draco_doc();
    let view = ext(&mut doc.clone())["bufferView"].as_u64().unwrap() as usize;
    let v = &doc["bufferViews"][view];
    let (start, len) = (
        v["byteOffset"].as_u64().unwrap() as usize,
        v["byteLength"].as_u64().unwrap() as usize,
    );
    // Truncated: the stream ends early.
    for keep in [0, 4, len / 3, len / 2, len - 1] {
        let mut d = doc.clone();
        d["bufferViews"][view]["byteLength"] = json!(keep);
        draco_reason(import_doc(&d, &bin, &opts()));
    }
    // Bytes overwritten across the stream: each import either decodes to something the
    // importer's checks accept or is refused; a panic fails the test.
    let (mut refused, mut tried) = (0, 0);
    for at in (0..len).step_by((len / 97).max(1)) {
        for byte in [0x00u8, 0xFF, 0x5A] {
            let mut b = bin.clone();
            b[start + at] = byte;
            tried += 1;
            if import_doc(&doc, &b, &opts()).is_err() {
                refused += 1;
            }
        }
    }
    assert!(refused > 0, "none of {tried} damaged streams was refused");
}

#[test]
fn decoding_can_be_switched_off() {
    let (doc, bin) = draco_doc();
    let off = ImportOptions {
        decode_draco: false,
        ..opts()
    };
    assert!(draco_reason(import_doc(&doc, &bin, &off)).contains("switched off"));
    let rig = import_doc(
        &doc,
        &bin,
        &ImportOptions {
            skeleton_only_if_mesh_undecodable: true,
            ..off
        },
    )
    .unwrap();
    assert!(rig.mesh.is_none());
    assert_eq!(
        rig.nodes.len(),
        rig.joints.len(),
        "skeleton-only: every joint a node"
    );
    assert!(
        rig.warnings
            .iter()
            .any(|w| w.code == "mesh_undecodable" && w.message.contains("switched off"))
    );
}

#[test]
fn the_vertex_limit_holds_for_draco() {
    let (doc, bin) = draco_doc();
    let small = ImportOptions {
        max_vertices: 10,
        ..opts()
    };
    assert!(matches!(
        import_doc(&doc, &bin, &small),
        Err(ImportError::TooManyVertices { max: 10, .. })
    ));
}

/// Normalised rest positions of a file imported with `o`, as the dataset builder records them.
fn normalised_rest(glb: &[u8], o: &ImportOptions) -> Vec<[f32; 3]> {
    let rig = import_rig(glb, "draco", o).expect("import");
    models::data::builder::NormalisedRig::new(&rig)
        .rest
        .iter()
        .map(|p| p.to_array())
        .collect()
}

#[test]
fn the_dataset_import_options_keep_a_draco_file_in_one_frame() {
    use models::data::BuildOptions;
    use models::eval::same_rest;
    let glb = dracoify(&made(Creature::Quadruped), None);
    let skeleton_only = BuildOptions::default();
    let with_mesh = BuildOptions {
        draco_meshes: true,
        ..BuildOptions::default()
    };
    assert!(!skeleton_only.import_options().decode_draco);
    assert!(with_mesh.import_options().decode_draco);
    for b in [&skeleton_only, &with_mesh] {
        let a = normalised_rest(&glb, &b.import_options());
        let again = normalised_rest(&glb, &b.import_options());
        assert_eq!(same_rest(&a, &again), Ok(()));
    }
    // Skeleton-only, every joint is a node; with the mesh only the weighted ones are, and the
    // mesh's box sets floor and scale. A model fed one import cannot be scored against ground
    // truth from the other.
    let off = normalised_rest(&glb, &skeleton_only.import_options());
    let on = normalised_rest(&glb, &with_mesh.import_options());
    let e = same_rest(&on, &off).unwrap_err().to_string();
    assert!(
        e.contains("model_rest") && e.contains("imported differently"),
        "{e}"
    );
    let scale = |b: &BuildOptions| {
        let rig = import_rig(&glb, "draco", &b.import_options()).expect("import");
        models::data::builder::NormalisedRig::new(&rig)
            .normalizer
            .scale
    };
    let (s_off, s_on) = (scale(&skeleton_only), scale(&with_mesh));
    assert!(
        (s_off - s_on).abs() > 1e-3 * s_on.abs(),
        "the frames differ in scale too: {s_off} vs {s_on}"
    );
}
