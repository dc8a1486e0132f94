//! Import correctness on tiny hand-built rigs: skeleton, rest pose in the scene frame, mesh
//! placement, node set, multiple skins and roots, rigid parts, and clip sampling.

mod import_util;

use glam::{Mat4, Quat, Vec3};
use import_util::*;
use models::rig::Rig;
use models::rig::import::{ImportOptions, import_rig};
use serde_json::json;

fn import(g: &Gltf) -> Rig {
    import_rig(&g.to_json(), "test", &ImportOptions::default()).expect("import")
}

fn close(a: Vec3, b: Vec3) -> bool {
    (a - b).length() < 1e-4
}

fn joint(rig: &Rig, node: usize) -> &models::rig::Joint {
    rig.joints.iter().find(|j| j.node == node).expect("joint")
}

#[test]
fn reference_rig_skeleton_rest_pose_and_nodes() {
    let rig = import(&reference_rig());
    assert_eq!(rig.joints.len(), 4);
    let names: Vec<&str> = rig.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["Hips", "Spine", "Head", "Ctrl"]);
    for (i, j) in rig.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            assert!(p < i, "topological order");
        }
    }
    assert_eq!(joint(&rig, SPINE).parent, Some(0));
    assert_eq!(joint(&rig, CTRL).parent, Some(0));
    // Rest positions are armature · bind position (the scene frame), not the raw inverse IBMs.
    for (k, node) in [HIPS, SPINE, HEAD, CTRL].into_iter().enumerate() {
        let want = armature().transform_point3(Vec3::from_array(BIND[k]));
        assert!(
            close(joint(&rig, node).rest_position(), want),
            "node {node}"
        );
    }
    // The root's pre is the armature chain; rest_local composes back to rest_world.
    let hips = joint(&rig, HIPS);
    assert!(hips.pre.abs_diff_eq(armature(), 1e-5));
    for j in &rig.joints {
        let parent = j
            .parent
            .map_or(Mat4::IDENTITY, |p| rig.joints[p].rest_world);
        let m = parent * j.pre * j.rest_local.matrix();
        assert!(m.abs_diff_eq(j.rest_world, 1e-4), "{}", j.name);
    }
    // Ctrl carries no weight: kept as a joint, dropped as a model node.
    assert!(!joint(&rig, CTRL).is_node);
    assert_eq!(rig.nodes.len(), 3);
    assert_eq!(rig.node_parents, vec![None, Some(0), Some(1)]);
    assert!(rig.warnings.is_empty(), "{:?}", rig.warnings);
}

#[test]
fn mesh_is_in_the_scene_frame_with_unit_weights_and_normals() {
    let rig = import(&reference_rig());
    let mesh = rig.mesh.as_ref().expect("mesh");
    assert_eq!(mesh.positions.len(), 10);
    assert_eq!(mesh.triangles.len(), 8);
    for (p, v) in mesh.positions.iter().zip(reference_vertices()) {
        assert!(close(*p, armature().transform_point3(v)));
    }
    for v in 0..10 {
        let sum: f32 = mesh.influences.of(v).map(|(_, w)| w).sum();
        assert!((sum - 1.0).abs() < 1e-6);
    }
    // The ladder lies in the armature's z = 0 plane; its normals are ±(armature · Z).
    let n_axis = (Mat4::from_quat(Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2)))
        .transform_vector3(Vec3::Z);
    for n in &mesh.normals {
        assert!((n.length() - 1.0).abs() < 1e-5);
        assert!(n.dot(n_axis).abs() > 0.999, "{n:?}");
    }
}

#[test]
fn glb_and_json_import_alike_and_glb_keeps_source_bytes() {
    let g = reference_rig();
    let a = import_rig(&g.to_json(), "t", &ImportOptions::default()).unwrap();
    let glb = g.to_glb();
    let b = import_rig(&glb, "t", &ImportOptions::default()).unwrap();
    assert!(a.source_glb.is_none());
    assert_eq!(b.source_glb.as_deref(), Some(&glb[..]));
    assert_eq!(a.joints, b.joints);
    assert_eq!(a.mesh, b.mesh);
    assert_eq!(a.clips, b.clips);
}

#[test]
fn clip_is_sampled_by_fk_in_the_scene_frame() {
    let rig = import(&reference_rig());
    assert_eq!(rig.clips.len(), 1);
    let clip = &rig.clips[0];
    assert_eq!(clip.name, "Bend");
    assert_eq!(clip.frames.len(), 11); // 0.0, 0.1, …, 1.0 s at 10 fps
    let head = rig.joints.iter().position(|j| j.node == HEAD).unwrap();
    for (f, frame) in clip.frames.iter().enumerate() {
        let angle = std::f32::consts::FRAC_PI_2 * f as f32 / 10.0;
        let head_arm = Vec3::Y + Quat::from_rotation_z(angle) * Vec3::Y;
        assert!(
            close(frame[head], armature().transform_point3(head_arm)),
            "frame {f}"
        );
    }
    let opts = ImportOptions {
        fps: 30.0,
        ..ImportOptions::default()
    };
    let rig30 = import_rig(&reference_rig().to_json(), "t", &opts).unwrap();
    assert_eq!(rig30.clips[0].frames.len(), 31);
    let no_clips = ImportOptions {
        load_clips: false,
        ..ImportOptions::default()
    };
    assert!(
        import_rig(&reference_rig().to_json(), "t", &no_clips)
            .unwrap()
            .clips
            .is_empty()
    );
}

#[test]
fn step_and_cubic_spline_interpolation() {
    let mut g = reference_rig();
    let times = g.push_f32(&[0.0, 1.0], "SCALAR");
    // STEP on Hips translation: 0 until t = 1, then x = 1 (armature space).
    let steps = g.push_f32(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], "VEC3");
    // CUBICSPLINE on Head translation: from (0,1,0) to (0,2,0) with zero tangents (smoothstep).
    let cubic = g.push_f32(
        &[
            0., 0., 0., 0., 1., 0., 0., 0., 0., 0., 0., 0., 0., 2., 0., 0., 0., 0.,
        ],
        "VEC3",
    );
    g.animations = vec![json!({
        "samplers": [
            {"input": times, "output": steps, "interpolation": "STEP"},
            {"input": times, "output": cubic, "interpolation": "CUBICSPLINE"}
        ],
        "channels": [
            {"sampler": 0, "target": {"node": HIPS, "path": "translation"}},
            {"sampler": 1, "target": {"node": HEAD, "path": "translation"}}
        ]
    })];
    let rig = import(&g);
    let clip = &rig.clips[0];
    assert_eq!(clip.name, "clip_0");
    let hips = rig.joints.iter().position(|j| j.node == HIPS).unwrap();
    let head = rig.joints.iter().position(|j| j.node == HEAD).unwrap();
    let a = armature();
    assert!(close(clip.frames[9][hips], a.transform_point3(Vec3::ZERO)));
    assert!(close(clip.frames[10][hips], a.transform_point3(Vec3::X)));
    for f in 0..=10 {
        let u = f as f32 / 10.0;
        let s = 3.0 * u * u - 2.0 * u * u * u;
        let want = Vec3::new(if f == 10 { 1.0 } else { 0.0 }, 2.0 + s, 0.0);
        assert!(
            close(clip.frames[f][head], a.transform_point3(want)),
            "frame {f}"
        );
    }
}

#[test]
fn animated_non_joint_ancestor_moves_the_skeleton() {
    let mut g = reference_rig();
    let times = g.push_f32(&[0.0, 1.0], "SCALAR");
    let tr = g.push_f32(&[0.5, 0.0, 0.0, 0.5, 3.0, 0.0], "VEC3");
    g.animations = vec![
        json!({"samplers": [{"input": times, "output": tr}], "channels": [{"sampler": 0, "target": {"node": ARMATURE, "path": "translation"}}]}),
    ];
    let rig = import(&g);
    let last = rig.clips[0].frames.last().unwrap();
    for (j, p) in rig.joints.iter().zip(last) {
        assert!(
            close(*p, j.rest_position() + Vec3::new(0.0, 3.0, 0.0)),
            "{}",
            j.name
        );
    }
}

#[test]
fn non_joint_node_between_joints_becomes_pre() {
    let mut g = reference_rig();
    // Spine → Helper (translation 0, 0.5, 0) → Head (translation 0, 0.5, 0).
    g.nodes[SPINE]["children"] = json!([6]);
    g.nodes[HEAD]["translation"] = json!([0.0, 0.5, 0.0]);
    g.nodes
        .push(json!({"name": "Helper", "children": [HEAD], "translation": [0.0, 0.5, 0.0]}));
    let rig = import(&g);
    let head = joint(&rig, HEAD);
    assert_eq!(rig.joints[head.parent.unwrap()].node, SPINE);
    assert!(
        head.pre
            .abs_diff_eq(Mat4::from_translation(Vec3::new(0.0, 0.5, 0.0)), 1e-6)
    );
    assert!(close(head.rest_local.translation, Vec3::new(0.0, 0.5, 0.0)));
    assert!(rig.warnings.is_empty(), "{:?}", rig.warnings);
}

#[test]
fn skin_order_that_is_not_topological_is_sorted() {
    let mut g = reference_rig();
    // List Head before its ancestors; IBMs must follow the joint order.
    g.skins[0]["joints"] = json!([HEAD, CTRL, SPINE, HIPS]);
    let order = [2usize, 3, 1, 0];
    let ibm: Vec<f32> = order
        .iter()
        .flat_map(|&k| Mat4::from_translation(-Vec3::from_array(BIND[k])).to_cols_array())
        .collect();
    let ibm = g.push_f32(&ibm, "MAT4");
    g.skins[0]["inverseBindMatrices"] = json!(ibm);
    // Joint indices in the mesh refer to the new skin order: Hips = 3, Spine = 2, Head = 0.
    let mut jn = Vec::new();
    for k in 0..5 {
        let y = k as f32 * 0.5;
        let j = [3u8, 2, 0][(y + 0.25).floor().min(2.0) as usize];
        jn.extend([j, 0, 0, 0, j, 0, 0, 0]);
    }
    let jacc = g.push_u8(&jn, "VEC4", false);
    g.meshes[0]["primitives"][0]["attributes"]["JOINTS_0"] = json!(jacc);
    let rig = import(&g);
    for (i, j) in rig.joints.iter().enumerate() {
        assert!(j.parent.is_none_or(|p| p < i));
    }
    assert_eq!(rig.joints[0].node, HIPS);
    let reference = import(&reference_rig());
    for j in &reference.joints {
        assert!(close(
            joint(&rig, j.node).rest_position(),
            j.rest_position()
        ));
    }
    // Vertex 9 (top) is weighted to Head in both.
    let head_of =
        |r: &Rig| r.joints[r.mesh.as_ref().unwrap().influences.of(9).next().unwrap().0].node;
    assert_eq!(head_of(&rig), HEAD);
    assert_eq!(head_of(&reference), HEAD);
}

#[test]
fn rest_differing_from_defaults_is_reported_with_its_size() {
    let mut g = reference_rig();
    let q = Quat::from_rotation_z(30f32.to_radians());
    g.nodes[SPINE]["rotation"] = json!(q.to_array());
    let rig = import(&g);
    let w = rig
        .warnings
        .iter()
        .find(|w| w.code == "rest_ne_bind")
        .expect("rest_ne_bind");
    assert!(w.message.contains("30.0°"), "{}", w.message);
    assert!(
        w.message.contains("Spine") || w.message.contains("Head"),
        "{}",
        w.message
    );
    // The rest pose follows the bind pose, not the node defaults.
    let want = armature().transform_point3(Vec3::new(0.0, 2.0, 0.0));
    assert!(close(joint(&rig, HEAD).rest_position(), want));
}

#[test]
fn skeleton_only_file_makes_every_joint_a_node() {
    let mut g = reference_rig();
    g.nodes[BODY] = json!({"name": "Body"});
    g.nodes[ARMATURE]["children"] = json!([HIPS]);
    let rig = import(&g);
    assert!(rig.mesh.is_none());
    assert_eq!(rig.nodes.len(), 4);
    // Without a mesh node the bind frame is the armature (the root joint's parent).
    assert!(close(
        joint(&rig, HEAD).rest_position(),
        armature().transform_point3(Vec3::new(0.0, 2.0, 0.0))
    ));
    assert!(rig.warnings.is_empty(), "{:?}", rig.warnings);
}

#[test]
fn rigid_mesh_under_a_joint_moves_with_it_and_makes_it_a_node() {
    let mut g = reference_rig();
    let pos = g.push_f32(&[0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1, 0.0], "VEC3");
    g.meshes
        .push(json!({"primitives": [{"attributes": {"POSITION": pos}}]}));
    g.nodes[CTRL]["children"] = json!([6]);
    g.nodes
        .push(json!({"name": "Gun", "mesh": 1, "translation": [0.0, 0.0, 0.5]}));
    let rig = import(&g);
    let mesh = rig.mesh.as_ref().unwrap();
    assert_eq!(mesh.positions.len(), 13);
    let ctrl = rig.joints.iter().position(|j| j.node == CTRL).unwrap();
    assert!(rig.joints[ctrl].is_node);
    assert_eq!(rig.nodes.len(), 4);
    for v in 10..13 {
        assert_eq!(mesh.influences.of(v).collect::<Vec<_>>(), vec![(ctrl, 1.0)]);
    }
    let want = armature().transform_point3(Vec3::new(1.1, 0.0, 0.5));
    assert!(close(mesh.positions[11], want), "{:?}", mesh.positions[11]);
    assert_eq!(mesh.triangles.len(), 9);
}

#[test]
fn several_skins_over_one_joint_set_merge_and_the_largest_is_chosen() {
    let mut g = reference_rig();
    // A second mesh bound to skin 1 over Hips and Head only, with 3 vertices on Head.
    let pos = g.push_f32(&[0.0, 2.0, 0.0, 0.1, 2.0, 0.0, 0.0, 2.1, 0.0], "VEC3");
    let jn = g.push_u8(&[1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0], "VEC4", false);
    let wt = g.push_f32(&[1., 0., 0., 0., 1., 0., 0., 0., 1., 0., 0., 0.], "VEC4");
    let ibm: Vec<f32> = [BIND[0], BIND[2]]
        .iter()
        .flat_map(|p| Mat4::from_translation(-Vec3::from_array(*p)).to_cols_array())
        .collect();
    let ibm = g.push_f32(&ibm, "MAT4");
    g.skins
        .push(json!({"joints": [HIPS, HEAD], "inverseBindMatrices": ibm}));
    g.meshes.push(
        json!({"primitives": [{"attributes": {"POSITION": pos, "JOINTS_0": jn, "WEIGHTS_0": wt}}]}),
    );
    g.nodes[ARMATURE]["children"] = json!([HIPS, BODY, 6]);
    g.nodes.push(json!({"name": "Hat", "mesh": 1, "skin": 1}));
    let rig = import(&g);
    assert_eq!(rig.joints.len(), 4, "skin 0 covers both meshes");
    let mesh = rig.mesh.as_ref().unwrap();
    assert_eq!(mesh.positions.len(), 13);
    let head = rig.joints.iter().position(|j| j.node == HEAD).unwrap();
    assert_eq!(
        mesh.influences.of(12).collect::<Vec<_>>(),
        vec![(head, 1.0)]
    );
    assert!(close(
        mesh.positions[12],
        armature().transform_point3(Vec3::new(0.0, 2.1, 0.0))
    ));
    // Asking for skin 1 gives its two joints; skin 0's mesh is not over its joint set.
    let one = import_rig(
        &g.to_json(),
        "t",
        &ImportOptions {
            skin: Some(1),
            ..ImportOptions::default()
        },
    )
    .unwrap();
    assert_eq!(one.joints.len(), 2);
    assert_eq!(one.joints[1].parent, Some(0));
    assert_eq!(one.mesh.as_ref().unwrap().positions.len(), 3);
    assert!(one.warnings.iter().any(|w| w.code == "other_skin_ignored"));
}

#[test]
fn several_roots_are_kept() {
    let mut g = reference_rig();
    // Ctrl becomes a second root, directly under the armature.
    g.nodes[HIPS]["children"] = json!([SPINE]);
    g.nodes[ARMATURE]["children"] = json!([HIPS, BODY, CTRL]);
    let rig = import(&g);
    let roots: Vec<usize> = rig
        .joints
        .iter()
        .filter(|j| j.parent.is_none())
        .map(|j| j.node)
        .collect();
    assert_eq!(roots, vec![HIPS, CTRL]);
    assert!(close(
        joint(&rig, CTRL).rest_position(),
        armature().transform_point3(Vec3::X)
    ));
}

#[test]
fn unweighted_joint_between_weighted_ones_is_skipped_in_node_parents() {
    let mut g = reference_rig();
    // Reweight: nothing on Spine, so Head's node parent is Hips.
    let jn: Vec<u8> = (0..10)
        .flat_map(|v| [if v < 6 { 0 } else { 2 }, 0, 0, 0])
        .collect();
    let jacc = g.push_u8(&jn, "VEC4", false);
    g.meshes[0]["primitives"][0]["attributes"]["JOINTS_0"] = json!(jacc);
    let rig = import(&g);
    let node_joints: Vec<usize> = rig.nodes.iter().map(|&j| rig.joints[j].node).collect();
    assert_eq!(node_joints, vec![HIPS, HEAD]);
    assert_eq!(rig.node_parents, vec![None, Some(0)]);
}

#[test]
fn the_skin_covering_most_vertices_is_chosen() {
    let mut g = reference_rig();
    // Skin 1 over a separate two-joint chain with 12 vertices beats skin 0's 10.
    g.nodes[ARMATURE]["children"] = json!([HIPS, BODY, 6, 8]);
    g.nodes.push(json!({"name": "TailBase", "children": [7]}));
    g.nodes
        .push(json!({"name": "TailTip", "translation": [0.0, 1.0, 0.0]}));
    let pos: Vec<f32> = (0..12).flat_map(|k| [k as f32 * 0.1, 0.0, 0.0]).collect();
    let pos = g.push_f32(&pos, "VEC3");
    let jn = g.push_u8(&[0u8, 0, 0, 0].repeat(12), "VEC4", false);
    let wt = g.push_f32(&[1.0f32, 0.0, 0.0, 0.0].repeat(12), "VEC4");
    g.meshes.push(
        json!({"primitives": [{"attributes": {"POSITION": pos, "JOINTS_0": jn, "WEIGHTS_0": wt}}]}),
    );
    g.nodes.push(json!({"name": "Tail", "mesh": 1, "skin": 1}));
    g.skins.push(json!({"joints": [6, 7]}));
    let rig = import(&g);
    let nodes: Vec<usize> = rig.joints.iter().map(|j| j.node).collect();
    assert_eq!(nodes, vec![6, 7]);
    assert_eq!(rig.mesh.as_ref().unwrap().positions.len(), 12);
    assert!(rig.warnings.iter().any(|w| w.code == "other_skin_ignored"));
    // Skin 0 is still available on request.
    let opts = ImportOptions {
        skin: Some(0),
        ..ImportOptions::default()
    };
    assert_eq!(
        import_rig(&g.to_json(), "t", &opts).unwrap().joints.len(),
        4
    );
}

#[test]
fn an_invalid_skin_skeleton_field_is_ignored() {
    // SKIN_SKELETON_INVALID: `skeleton` names a node that is not a common root of the joints.
    let mut g = reference_rig();
    g.skins[0]["skeleton"] = json!(BODY);
    let rig = import(&g);
    assert_eq!(rig.joints, import(&reference_rig()).joints);
    assert!(rig.warnings.is_empty(), "{:?}", rig.warnings);
}
