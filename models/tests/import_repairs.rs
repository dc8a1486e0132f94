//! Each repair the importer makes, with the warning it reports.

mod import_util;

use import_util::*;
use models::rig::Rig;
use models::rig::import::{ImportOptions, import_rig};
use serde_json::json;

fn import(g: &Gltf) -> Rig {
    import_rig(&g.to_json(), "test", &ImportOptions::default()).expect("import")
}

fn warning<'r>(rig: &'r Rig, code: &str) -> &'r str {
    &rig.warnings
        .iter()
        .find(|w| w.code == code)
        .unwrap_or_else(|| panic!("no {code} warning in {:?}", rig.warnings))
        .message
}

/// Replaces the reference mesh's JOINTS_0/WEIGHTS_0 with the given per-vertex sets.
fn set_weights(g: &mut Gltf, joints: &[[u8; 4]], weights: &[[f32; 4]]) {
    let j: Vec<u8> = joints.iter().flatten().copied().collect();
    let w: Vec<f32> = weights.iter().flatten().copied().collect();
    let ja = g.push_u8(&j, "VEC4", false);
    let wa = g.push_f32(&w, "VEC4");
    let attrs = &mut g.meshes[0]["primitives"][0]["attributes"];
    attrs["JOINTS_0"] = json!(ja);
    attrs["WEIGHTS_0"] = json!(wa);
}

fn ten<T: Copy>(v: T) -> Vec<T> {
    vec![v; 10]
}

#[test]
fn nan_negative_and_infinite_weights_become_zero() {
    let mut g = reference_rig();
    let mut w = ten([1.0f32, 0.0, 0.0, 0.0]);
    w[0] = [f32::NAN, 1.0, 0.0, 0.0];
    w[1] = [-0.5, 0.5, 0.5, 0.0];
    w[2] = [f32::INFINITY, 0.0, 0.0, 3.0];
    let mut j = ten([0u8, 0, 0, 0]);
    j[0] = [0, 1, 0, 0];
    j[1] = [0, 1, 2, 0];
    j[2] = [0, 0, 0, 2];
    set_weights(&mut g, &j, &w);
    let rig = import(&g);
    assert!(
        warning(&rig, "nan_weights").starts_with("3 vertices"),
        "{}",
        warning(&rig, "nan_weights")
    );
    let inf = &rig.mesh.as_ref().unwrap().influences;
    let spine = rig.joints.iter().position(|j| j.node == SPINE).unwrap();
    let head = rig.joints.iter().position(|j| j.node == HEAD).unwrap();
    assert_eq!(inf.of(0).collect::<Vec<_>>(), vec![(spine, 1.0)]);
    assert_eq!(
        inf.of(1).collect::<Vec<_>>(),
        vec![(spine, 0.5), (head, 0.5)]
    );
    assert_eq!(inf.of(2).collect::<Vec<_>>(), vec![(head, 1.0)]);
}

#[test]
fn duplicate_joint_indices_are_merged() {
    let mut g = reference_rig();
    let mut j = ten([0u8, 0, 0, 0]);
    let mut w = ten([1.0f32, 0.0, 0.0, 0.0]);
    j[4] = [1, 1, 2, 0];
    w[4] = [0.25, 0.25, 0.5, 0.0];
    set_weights(&mut g, &j, &w);
    let rig = import(&g);
    assert!(warning(&rig, "duplicate_joint_indices").starts_with("1 vertices"));
    let inf = &rig.mesh.as_ref().unwrap().influences;
    let got: Vec<(usize, f32)> = inf.of(4).collect();
    assert_eq!(got.len(), 2);
    assert!((got[0].1 - 0.5).abs() < 1e-6 && (got[1].1 - 0.5).abs() < 1e-6);
}

#[test]
fn weights_are_renormalised() {
    let mut g = reference_rig();
    set_weights(&mut g, &ten([0, 1, 0, 0]), &ten([0.2, 0.6, 0.0, 0.0]));
    let rig = import(&g);
    let inf = &rig.mesh.as_ref().unwrap().influences;
    let w: Vec<f32> = inf.of(3).map(|(_, w)| w).collect();
    assert!(
        (w[0] - 0.25).abs() < 1e-6 && (w[1] - 0.75).abs() < 1e-6,
        "{w:?}"
    );
}

#[test]
fn unweighted_vertices_bind_to_the_nearest_weighted_joint() {
    let mut g = reference_rig();
    // Vertices 0–7 on Hips, 8 and 9 (at y = 2, on Head's bind position) without weight.
    let mut w = ten([1.0f32, 0.0, 0.0, 0.0]);
    w[8] = [0.0; 4];
    w[9] = [0.0; 4];
    let mut j = ten([0u8, 0, 0, 0]);
    j[6] = [2, 0, 0, 0]; // Head carries vertex 6, so it is a weighted joint
    set_weights(&mut g, &j, &w);
    let rig = import(&g);
    assert!(warning(&rig, "unweighted_vertices").starts_with("2 vertices"));
    let head = rig.joints.iter().position(|j| j.node == HEAD).unwrap();
    let inf = &rig.mesh.as_ref().unwrap().influences;
    assert_eq!(inf.of(9).collect::<Vec<_>>(), vec![(head, 1.0)]);
    // Spine carries nothing and stays off the node set even though it is near.
    assert!(!rig.joints.iter().find(|j| j.node == SPINE).unwrap().is_node);
}

#[test]
fn u16_joints_normalised_u8_weights_and_a_second_set() {
    let mut g = reference_rig();
    let j0: Vec<u16> = (0..10).flat_map(|_| [0u16, 1, 0, 0]).collect();
    let w0: Vec<u8> = (0..10).flat_map(|_| [51u8, 51, 0, 0]).collect(); // 0.2, 0.2
    let j1: Vec<u16> = (0..10).flat_map(|_| [2u16, 0, 0, 0]).collect();
    let w1: Vec<u16> = (0..10).flat_map(|_| [39321u16, 0, 0, 0]).collect(); // 0.6
    let (ja, wa) = (g.push_u16(&j0, "VEC4", false), g.push_u8(&w0, "VEC4", true));
    let (jb, wb) = (
        g.push_u16(&j1, "VEC4", false),
        g.push_u16(&w1, "VEC4", true),
    );
    let attrs = &mut g.meshes[0]["primitives"][0]["attributes"];
    attrs["JOINTS_0"] = json!(ja);
    attrs["WEIGHTS_0"] = json!(wa);
    attrs["JOINTS_1"] = json!(jb);
    attrs["WEIGHTS_1"] = json!(wb);
    let rig = import(&g);
    let inf = &rig.mesh.as_ref().unwrap().influences;
    let w: Vec<(usize, f32)> = inf.of(5).collect();
    assert_eq!(w.len(), 3);
    assert!(
        (w[0].1 - 0.2).abs() < 1e-5 && (w[2].1 - 0.6).abs() < 1e-5,
        "{w:?}"
    );
    assert!(rig.warnings.is_empty(), "{:?}", rig.warnings);
}

#[test]
fn morph_targets_are_ignored_with_a_warning() {
    let mut g = reference_rig();
    let d = g.push_f32(&[0.0; 30], "VEC3");
    g.meshes[0]["primitives"][0]["targets"] = json!([{"POSITION": d}]);
    let times = g.push_f32(&[0.0, 1.0], "SCALAR");
    let wts = g.push_f32(&[0.0, 1.0], "SCALAR");
    let anim = &mut g.animations[0];
    anim["samplers"]
        .as_array_mut()
        .unwrap()
        .push(json!({"input": times, "output": wts}));
    anim["channels"]
        .as_array_mut()
        .unwrap()
        .push(json!({"sampler": 1, "target": {"node": BODY, "path": "weights"}}));
    let rig = import(&g);
    assert!(warning(&rig, "morph_targets_ignored").contains("mesh(es) [0]"));
    assert!(warning(&rig, "morph_channels_skipped").starts_with("1 animation"));
    assert_eq!(rig.clips[0].frames.len(), 11);
}

#[test]
fn non_triangle_primitives_are_skipped() {
    let mut g = reference_rig();
    let pos = g.push_f32(&[0.0, 0.0, 0.0, 0.0, 1.0, 0.0], "VEC3");
    let jn = g.push_u8(&[0; 8], "VEC4", false);
    let wt = g.push_f32(&[1., 0., 0., 0., 1., 0., 0., 0.], "VEC4");
    g.meshes[0]["primitives"]
        .as_array_mut()
        .unwrap()
        .push(json!({"attributes": {"POSITION": pos, "JOINTS_0": jn, "WEIGHTS_0": wt}, "mode": 1}));
    let rig = import(&g);
    assert!(warning(&rig, "primitive_mode_skipped").contains("mesh 0 primitive 1 (mode 1)"));
    assert_eq!(rig.mesh.as_ref().unwrap().positions.len(), 10);
}

#[test]
fn triangle_strips_are_converted() {
    let mut g = reference_rig();
    // The ladder as one strip: 0 1 2 3 … 9 gives 8 triangles.
    let strip: Vec<u16> = (0..10).collect();
    let idx = g.push_u16(&strip, "SCALAR", false);
    g.meshes[0]["primitives"][0]["indices"] = json!(idx);
    g.meshes[0]["primitives"][0]["mode"] = json!(5);
    let rig = import(&g);
    let m = rig.mesh.as_ref().unwrap();
    assert_eq!(m.triangles.len(), 8);
    let flat = import(&reference_rig());
    // Same orientation as the indexed triangle list, so the same normals.
    for (a, b) in m.normals.iter().zip(&flat.mesh.as_ref().unwrap().normals) {
        assert!(a.dot(*b) > 0.999);
    }
}

#[test]
fn given_normals_are_transformed_and_missing_ones_computed() {
    let mut g = reference_rig();
    let n: Vec<f32> = (0..10).flat_map(|_| [0.0f32, 0.0, 1.0]).collect();
    let na = g.push_f32(&n, "VEC3");
    g.meshes[0]["primitives"][0]["attributes"]["NORMAL"] = json!(na);
    let given = import(&g);
    let computed = import(&reference_rig());
    let want = armature().transform_vector3(glam::Vec3::Z).normalize();
    for (a, b) in given
        .mesh
        .unwrap()
        .normals
        .iter()
        .zip(&computed.mesh.unwrap().normals)
    {
        assert!(a.dot(want) > 0.9999, "{a:?}");
        assert!(a.dot(*b).abs() > 0.9999);
    }
}

#[test]
fn static_meshes_are_left_out_with_a_warning() {
    let mut g = reference_rig();
    let pos = g.push_f32(&[0.0; 9], "VEC3");
    g.meshes
        .push(json!({"primitives": [{"attributes": {"POSITION": pos}}]}));
    g.nodes.push(json!({"name": "Ground", "mesh": 1}));
    let rig = import(&g);
    assert!(warning(&rig, "static_mesh_ignored").contains("node 6"));
    assert_eq!(rig.mesh.as_ref().unwrap().positions.len(), 10);
}

#[test]
fn long_clips_are_cut_and_the_total_is_bounded() {
    let g = reference_rig();
    let opts = ImportOptions {
        fps: 100.0,
        max_frames_per_clip: 20,
        ..ImportOptions::default()
    };
    let rig = import_rig(&g.to_json(), "t", &opts).unwrap();
    assert_eq!(rig.clips[0].frames.len(), 20);
    assert!(warning(&rig, "clip_truncated").contains("101 → 20"));
    let opts = ImportOptions {
        max_total_frames: 5,
        ..ImportOptions::default()
    };
    let rig = import_rig(&g.to_json(), "t", &opts).unwrap();
    assert!(rig.clips.is_empty());
    assert!(warning(&rig, "clips_dropped").contains("Bend"));
}

#[test]
fn empty_names_become_node_indices() {
    let mut g = reference_rig();
    g.nodes[SPINE]["name"] = json!("");
    g.nodes[HEAD].as_object_mut().unwrap().remove("name");
    let rig = import(&g);
    let names: Vec<&str> = rig.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["Hips", "node_2", "node_3", "Ctrl"]);
}

#[test]
fn missing_inverse_bind_matrices_mean_identity() {
    let mut g = reference_rig();
    g.skins[0]
        .as_object_mut()
        .unwrap()
        .remove("inverseBindMatrices");
    let rig = import(&g);
    // Every joint's rest world is then the mesh node's world matrix (the armature).
    for j in &rig.joints {
        assert!(j.rest_world.abs_diff_eq(armature(), 1e-5), "{}", j.name);
    }
    assert!(rig.warnings.iter().any(|w| w.code == "rest_ne_bind"));
}

#[test]
fn draco_files_can_import_as_skeleton_only() {
    let mut g = reference_rig();
    g.meshes[0]["primitives"][0]["extensions"] =
        json!({"KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}});
    g.extra.insert(
        "extensionsRequired".into(),
        json!(["KHR_draco_mesh_compression"]),
    );
    let opts = ImportOptions {
        skeleton_only_if_mesh_undecodable: true,
        ..ImportOptions::default()
    };
    let rig = import_rig(&g.to_json(), "t", &opts).unwrap();
    assert!(rig.mesh.is_none());
    assert_eq!(rig.nodes.len(), 4);
    assert!(warning(&rig, "mesh_undecodable").contains("KHR_draco_mesh_compression"));
    assert_eq!(rig.clips[0].frames.len(), 11);
}

#[test]
fn huge_keyframe_times_are_capped_not_overflowed() {
    let mut g = reference_rig();
    let times = g.push_f32(&[0.0, 3.0e38], "SCALAR");
    g.animations[0]["samplers"][0]["input"] = json!(times);
    let rig = import(&g);
    assert_eq!(
        rig.clips[0].frames.len(),
        ImportOptions::default().max_frames_per_clip
    );
    assert!(warning(&rig, "clip_truncated").contains("Bend"));
}
