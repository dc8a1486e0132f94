//! glTF export: structured rigs and imported-source rigs, read back with the `gltf` crate.

use std::sync::Arc;

use glam::{Mat4, Quat, Vec3};
use gltf::Gltf;
use gltf::animation::util::ReadOutputs;
use models::rig::Trs;
use models::rig::export::{ExportError, ExportOptions, MAX_POSES, export_glb};
use models::rig::glb::{glb_to_gltf_json, read_glb};
use models::rig::kinematics::{fk, solve_pose};
use models::rig::procedural::{self, Creature, FPS, KEYFRAMES};

fn opts(name: &str) -> ExportOptions {
    ExportOptions {
        fps: 24.0,
        clip_name: name.into(),
    }
}

/// One animation channel read back: (target node, path, key times, key values as f32 rows).
type Channel = (usize, String, Vec<f32>, Vec<Vec<f32>>);

/// Reads every channel of animation `anim`.
fn channels(gltf: &Gltf, anim: usize) -> Vec<Channel> {
    let blob = gltf.blob.as_deref().unwrap();
    let a = gltf.animations().nth(anim).unwrap();
    a.channels()
        .map(|c| {
            let r = c.reader(|_| Some(blob));
            let times: Vec<f32> = r.read_inputs().unwrap().collect();
            let values: Vec<Vec<f32>> = match r.read_outputs().unwrap() {
                ReadOutputs::Translations(it) => it.map(|v| v.to_vec()).collect(),
                ReadOutputs::Scales(it) => it.map(|v| v.to_vec()).collect(),
                ReadOutputs::Rotations(rot) => rot.into_f32().map(|v| v.to_vec()).collect(),
                ReadOutputs::MorphTargetWeights(_) => panic!("no morph weights expected"),
            };
            let path = format!("{:?}", c.target().property());
            (c.target().node().index(), path, times, values)
        })
        .collect()
}

#[test]
fn procedural_glbs_parse_and_hold_the_character_and_clip() {
    for kind in Creature::ALL {
        let built = procedural::build(kind, 0);
        let rig = &built.rig;
        let bytes = built.glb().unwrap();
        assert!(bytes.len() < 300_000, "{kind:?}: {} bytes", bytes.len());
        let gltf = Gltf::from_slice(&bytes).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
        let blob = gltf.blob.as_deref().unwrap();

        // Skin: joints in rig order, inverse bind matrices = inverse(rest_world).
        let skin = gltf.skins().next().unwrap();
        let joints: Vec<usize> = skin.joints().map(|n| n.index()).collect();
        assert_eq!(
            joints,
            rig.joints.iter().map(|j| j.node).collect::<Vec<_>>()
        );
        let ibms: Vec<[[f32; 4]; 4]> = skin
            .reader(|_| Some(blob))
            .read_inverse_bind_matrices()
            .unwrap()
            .collect();
        for (ibm, j) in ibms.iter().zip(&rig.joints) {
            let prod = Mat4::from_cols_array_2d(ibm) * j.rest_world;
            assert!(
                prod.abs_diff_eq(Mat4::IDENTITY, 1e-3),
                "{kind:?} {}",
                j.name
            );
        }

        // Node defaults: FK over the glTF scene graph gives the rest pose.
        let mut world = vec![Mat4::IDENTITY; gltf.nodes().len()];
        let scene = gltf.default_scene().unwrap();
        let mut stack: Vec<(gltf::Node, Mat4)> =
            scene.nodes().map(|n| (n, Mat4::IDENTITY)).collect();
        while let Some((node, parent)) = stack.pop() {
            let m = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
            world[node.index()] = m;
            stack.extend(node.children().map(|c| (c, m)));
        }
        for j in &rig.joints {
            let err = (world[j.node].w_axis - j.rest_world.w_axis).length();
            assert!(
                err < 1e-4,
                "{kind:?} {}: node default off rest by {err}",
                j.name
            );
        }

        // Mesh: positions, ≤4 normalised influences.
        let mesh = rig.mesh.as_ref().unwrap();
        let prim = gltf.meshes().next().unwrap().primitives().next().unwrap();
        let reader = prim.reader(|_| Some(blob));
        let positions: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
        assert_eq!(positions.len(), mesh.positions.len());
        assert_eq!(positions[17], mesh.positions[17].to_array());
        let weights: Vec<[f32; 4]> = reader.read_weights(0).unwrap().into_f32().collect();
        for w in &weights {
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        let indices: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
        assert_eq!(indices.len(), mesh.triangles.len() * 3);

        // Animation: one clip, T/R/S per joint, values equal to the keyframes.
        assert_eq!(gltf.animations().count(), 1);
        let chans = channels(&gltf, 0);
        assert_eq!(chans.len(), 3 * rig.joints.len());
        for (node, path, times, values) in chans {
            assert_eq!(times.len(), KEYFRAMES);
            assert!((times[1] - 1.0 / FPS).abs() < 1e-6);
            let j = rig.joints.iter().position(|j| j.node == node).unwrap();
            for (k, v) in values.iter().enumerate() {
                let t = &built.keyframes[k][j];
                match path.as_str() {
                    "Translation" => assert_eq!(v[..], t.translation.to_array()),
                    "Scale" => assert_eq!(v[..], t.scale.to_array()),
                    _ => {
                        let q = Quat::from_slice(v);
                        assert!(q.dot(t.rotation).abs() > 1.0 - 1e-6);
                    }
                }
            }
        }
    }
}

#[test]
fn export_is_deterministic() {
    let a = procedural::glb(Creature::Centipede, 3).unwrap();
    let b = procedural::glb(Creature::Centipede, 3).unwrap();
    assert_eq!(a, b);
}

#[test]
fn solved_poses_export_onto_the_source_glb() {
    let built = procedural::build(Creature::Biped, 1);
    let source = built.glb().unwrap();
    let mut rig = built.rig.clone();
    rig.source_glb = Some(Arc::from(source.clone()));
    let poses: Vec<Vec<Trs>> = [0, 9, 18]
        .iter()
        .map(|&f| {
            let frame = &rig.clips[0].frames[f];
            let nodes: Vec<Vec3> = rig
                .nodes
                .iter()
                .map(|&j| frame[j] + Vec3::X * 0.01)
                .collect();
            solve_pose(&rig, &nodes).unwrap().locals
        })
        .collect();
    let out = export_glb(&rig, &poses, &opts("solved")).unwrap();
    let gltf = Gltf::from_slice(&out).unwrap();
    assert_eq!(
        gltf.animations().count(),
        2,
        "original clip kept, new one added"
    );
    assert_eq!(gltf.animations().nth(1).unwrap().name(), Some("solved"));
    let chans = channels(&gltf, 1);
    for (_, _, times, values) in &chans {
        assert_eq!(times, &vec![0.0, 1.0 / 24.0, 2.0 / 24.0]);
        assert_eq!(values.len(), 3);
    }

    // The source document is kept: same meshes, skins, accessors prefix, and its BIN prefix.
    let (src, dst) = (read_glb(&source).unwrap(), read_glb(&out).unwrap());
    for key in ["meshes", "skins", "materials", "scenes"] {
        assert_eq!(src.json[key], dst.json[key], "{key} changed");
    }
    let src_acc = src.json["accessors"].as_array().unwrap();
    assert_eq!(
        &dst.json["accessors"].as_array().unwrap()[..src_acc.len()],
        &src_acc[..]
    );
    let (sb, db) = (src.bin.unwrap(), dst.bin.unwrap());
    let declared = src.json["buffers"][0]["byteLength"].as_u64().unwrap() as usize;
    assert_eq!(&db[..declared], &sb[..declared]);
    let new_len = dst.json["buffers"][0]["byteLength"].as_u64().unwrap() as usize;
    assert!(new_len > declared && new_len <= db.len() && db.len() - new_len < 4);
    assert!(db.len().is_multiple_of(4) && out.len().is_multiple_of(4));

    // Keyed values FK back to the solved positions.
    let world = fk(&rig, &poses[1]).unwrap();
    let j = rig.joints.iter().position(|j| j.name == "hips").unwrap();
    let node = rig.joints[j].node;
    let t = chans
        .iter()
        .find(|(n, p, _, _)| *n == node && p == "Translation")
        .unwrap();
    assert_eq!(t.3[1][..], poses[1][j].translation.to_array());
    assert!(world[j].w_axis.is_finite());

    // No poses: the source comes back unchanged.
    assert_eq!(export_glb(&rig, &[], &opts("none")).unwrap(), source);
}

#[test]
fn gltf_json_sources_get_their_data_uris_merged_into_the_bin_chunk() {
    let built = procedural::build(Creature::Snake, 0);
    let source = glb_to_gltf_json(&built.glb().unwrap()).unwrap();
    assert_eq!(source[0], b'{');
    let mut rig = built.rig.clone();
    rig.source_glb = Some(Arc::from(source));
    let out = export_glb(&rig, &built.keyframes[..4], &opts("again")).unwrap();
    let parts = read_glb(&out).unwrap();
    let buffers = parts.json["buffers"].as_array().unwrap();
    assert_eq!(buffers.len(), 1);
    assert!(buffers[0].get("uri").is_none(), "buffer 0 is the BIN chunk");
    let gltf = Gltf::from_slice(&out).unwrap();
    assert_eq!(gltf.animations().count(), 2);
    // The relocated mesh data still reads back.
    let blob = gltf.blob.as_deref().unwrap();
    let prim = gltf.meshes().next().unwrap().primitives().next().unwrap();
    let positions: Vec<[f32; 3]> = prim
        .reader(|_| Some(blob))
        .read_positions()
        .unwrap()
        .collect();
    let mesh = rig.mesh.as_ref().unwrap();
    assert_eq!(positions.len(), mesh.positions.len());
    assert_eq!(
        positions[mesh.positions.len() - 1],
        mesh.positions.last().unwrap().to_array()
    );
    assert_eq!(channels(&gltf, 1)[5].3.len(), 4);
}

#[test]
fn matrix_joint_nodes_become_trs_when_animated() {
    let built = procedural::build(Creature::Quadruped, 0);
    let parts = read_glb(&built.glb().unwrap()).unwrap();
    let mut json = parts.json;
    let nodes = json["nodes"].as_array_mut().unwrap();
    for (i, node) in nodes.iter_mut().enumerate().take(built.rig.joints.len()) {
        let m = built.rig.joints[i].rest_local.matrix();
        let node = node.as_object_mut().unwrap();
        for k in ["translation", "rotation", "scale"] {
            node.remove(k);
        }
        node.insert("matrix".into(), serde_json::json!(m.to_cols_array()));
    }
    let source = models::rig::glb::write_glb(&json, parts.bin.as_deref().unwrap()).unwrap();
    let mut rig = built.rig.clone();
    rig.source_glb = Some(Arc::from(source));
    let out = export_glb(&rig, &built.keyframes[..2], &opts("m")).unwrap();
    let parts = read_glb(&out).unwrap();
    for (i, joint) in rig.joints.iter().enumerate() {
        let node = &parts.json["nodes"][joint.node];
        assert!(node.get("matrix").is_none(), "joint {i} still has a matrix");
        let t: Vec<f32> = node["translation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert!((Vec3::from_slice(&t) - joint.rest_local.translation).length() < 1e-5);
    }
    Gltf::from_slice(&out).unwrap();
}

#[test]
fn bad_poses_and_options_are_refused() {
    let built = procedural::build(Creature::Bird, 0);
    let rig = &built.rig;
    let n = rig.joints.len();
    let good = &built.keyframes[..2];
    let err = |poses: &[Vec<Trs>], o: &ExportOptions| export_glb(rig, poses, o).unwrap_err();
    assert_eq!(
        err(
            good,
            &ExportOptions {
                fps: 0.0,
                ..opts("x")
            }
        ),
        ExportError::BadFps(0.0)
    );
    for fps in [f32::NAN, -1.0, f32::INFINITY, 1001.0] {
        let o = ExportOptions { fps, ..opts("x") };
        assert!(matches!(err(good, &o), ExportError::BadFps(_)), "{fps}");
    }
    let mut short = good.to_vec();
    short[1].pop();
    assert_eq!(
        err(&short, &opts("x")),
        ExportError::PoseLength {
            pose: 1,
            expected: n,
            got: n - 1
        }
    );
    let mut nan = good.to_vec();
    nan[0][5].translation.x = f32::NAN;
    assert_eq!(
        err(&nan, &opts("x")),
        ExportError::BadTransform { pose: 0, joint: 5 }
    );
    let mut zero = good.to_vec();
    zero[1][2].rotation = Quat::from_xyzw(0.0, 0.0, 0.0, 0.0);
    assert_eq!(
        err(&zero, &opts("x")),
        ExportError::BadTransform { pose: 1, joint: 2 }
    );
    let many = vec![good[0].clone(); MAX_POSES + 1];
    assert_eq!(
        err(&many, &opts("x")),
        ExportError::TooManyPoses { got: MAX_POSES + 1 }
    );
    // Unnormalised rotations are normalised, not refused.
    let mut scaled = good.to_vec();
    scaled[0][3].rotation *= 2.0;
    let out = export_glb(rig, &scaled, &opts("x")).unwrap();
    Gltf::from_slice(&out).unwrap();

    let mut bad_src = rig.clone();
    bad_src.source_glb = Some(Arc::from(&b"glTF\x02\0\0\0\xff\0\0\0"[..]));
    assert!(matches!(
        export_glb(&bad_src, good, &opts("x")),
        Err(ExportError::Glb(_))
    ));
    let mut dup = rig.clone();
    dup.joints[3].node = dup.joints[2].node;
    dup.source_glb = Some(Arc::from(built.glb().unwrap()));
    assert!(matches!(
        export_glb(&dup, good, &opts("x")),
        Err(ExportError::InvalidRig(_))
    ));
}

#[test]
fn non_contiguous_node_indices_are_remapped_and_skeleton_only_rigs_export() {
    let built = procedural::build(Creature::Snake, 2);
    let mut rig = built.rig.clone();
    for j in rig.joints.iter_mut() {
        j.node = 100 + 3 * j.node;
    }
    rig.mesh = None;
    let out = export_glb(&rig, &built.keyframes[..3], &opts("bones")).unwrap();
    let gltf = Gltf::from_slice(&out).unwrap();
    assert_eq!(gltf.meshes().count(), 0);
    let skin = gltf.skins().next().unwrap();
    let joints: Vec<usize> = skin.joints().map(|n| n.index()).collect();
    assert_eq!(joints, (0..rig.joints.len()).collect::<Vec<_>>());
    let names: Vec<&str> = skin.joints().map(|n| n.name().unwrap()).collect();
    assert_eq!(names[4], rig.joints[4].name);
}

#[test]
fn multi_root_skeletons_get_a_common_root() {
    let built = procedural::build(Creature::Bird, 0);
    let two = procedural::with_detached_root(&built, "tail1").unwrap();
    let roots = two.rig.node_parents.iter().filter(|p| p.is_none()).count();
    assert_eq!(roots, 2);
    // Cutting the joint loose changes no world position, at rest or in the clip.
    for (a, b) in two.keyframes.iter().zip(&built.rig.clips[0].frames) {
        let world = fk(&two.rig, a).unwrap();
        for (m, p) in world.iter().zip(b) {
            assert!((m.w_axis.truncate() - *p).length() < 1e-5);
        }
    }
    let out = two.glb().unwrap();
    let gltf = Gltf::from_slice(&out).unwrap();
    let scene = gltf.default_scene().unwrap();
    let top: Vec<_> = scene
        .nodes()
        .filter_map(|n| n.name().map(str::to_string))
        .collect();
    assert!(top.contains(&"Skeleton".to_string()), "{top:?}");
    let skeleton = gltf.nodes().find(|n| n.name() == Some("Skeleton")).unwrap();
    assert_eq!(skeleton.children().count(), 2);
    assert!(procedural::with_detached_root(&built, "hips").is_none());
    assert!(procedural::with_detached_root(&built, "nope").is_none());
}
