//! Linear blend skinning, the normalised frame, root-motion removal and the static-clip filter.

use glam::{Mat4, Quat, Vec3};
use models::rig::kinematics::{fk, rest_locals};
use models::rig::normalize::{
    NormalizeError, Normalizer, STATIC_RMS_THRESHOLD, is_static_clip,
    remove_root_horizontal_motion, rms_displacement,
};
use models::rig::procedural::{self, Creature};
use models::rig::skinning::{SkinningError, skin_vertices, skin_vertices_and_normals};

fn max_err(a: &[Vec3], b: &[Vec3]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .fold(0.0, f32::max)
}

#[test]
fn lbs_at_rest_reproduces_the_mesh() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 4).rig;
        let world = fk(&rig, &rest_locals(&rig)).unwrap();
        let mesh = rig.mesh.as_ref().unwrap();
        let (skinned, normals) = skin_vertices_and_normals(&rig, &world).unwrap();
        let d = 1.0 / Normalizer::from_rig(&rig).scale;
        assert!(max_err(&skinned, &mesh.positions) / d < 1e-5, "{kind:?}");
        assert!(max_err(&normals, &mesh.normals) < 1e-4, "{kind:?}");
        assert_eq!(skin_vertices(&rig, &world).unwrap(), skinned);
    }
}

#[test]
fn lbs_follows_a_rigid_motion_of_the_whole_skeleton() {
    let built = procedural::build(Creature::Centipede, 0);
    let rig = &built.rig;
    let g = Mat4::from_rotation_translation(
        Quat::from_euler(glam::EulerRot::YXZ, 0.7, -0.3, 0.2),
        Vec3::new(1.0, 0.5, -2.0),
    );
    let world: Vec<Mat4> = rig.joints.iter().map(|j| g * j.rest_world).collect();
    let (skinned, normals) = skin_vertices_and_normals(rig, &world).unwrap();
    let mesh = rig.mesh.as_ref().unwrap();
    let expect: Vec<Vec3> = mesh
        .positions
        .iter()
        .map(|&p| g.transform_point3(p))
        .collect();
    let expect_n: Vec<Vec3> = mesh
        .normals
        .iter()
        .map(|&n| g.transform_vector3(n))
        .collect();
    assert!(max_err(&skinned, &expect) < 1e-4);
    assert!(max_err(&normals, &expect_n) < 1e-4);
}

#[test]
fn lbs_moves_vertices_with_their_joints() {
    // Posing the clip frame moves the mesh, and every vertex stays near its bones.
    let built = procedural::build(Creature::Quadruped, 0);
    let rig = &built.rig;
    let world = fk(rig, &built.keyframes[10]).unwrap();
    let skinned = skin_vertices(rig, &world).unwrap();
    let mesh = rig.mesh.as_ref().unwrap();
    assert!(max_err(&skinned, &mesh.positions) > 0.05);
    let joints: Vec<Vec3> = world.iter().map(|m| m.w_axis.truncate()).collect();
    for (v, p) in skinned.iter().enumerate() {
        let near = mesh
            .influences
            .of(v)
            .map(|(j, _)| (joints[j] - *p).length())
            .fold(f32::INFINITY, f32::min);
        assert!(near < 0.8, "vertex {v} drifted {near} from its joints");
    }
}

#[test]
fn skinning_refuses_bad_input() {
    let rig = procedural::build(Creature::Snake, 0).rig;
    let mut world = fk(&rig, &rest_locals(&rig)).unwrap();
    assert_eq!(
        skin_vertices(&rig, &world[1..]).unwrap_err(),
        SkinningError::WrongLength {
            expected: world.len(),
            got: world.len() - 1
        }
    );
    world[4].x_axis.x = f32::NAN;
    assert_eq!(
        skin_vertices(&rig, &world).unwrap_err(),
        SkinningError::NonFinite(4)
    );
    let mut broken = rig.clone();
    broken.mesh.as_mut().unwrap().influences.joints[0] = 999;
    let world = fk(&broken, &rest_locals(&broken)).unwrap();
    assert!(matches!(
        skin_vertices(&broken, &world),
        Err(SkinningError::InvalidInfluences(_))
    ));
}

#[test]
fn normaliser_matches_the_design_frame_and_round_trips() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 6).rig;
        let n = Normalizer::from_rig(&rig);
        let mesh = rig.mesh.as_ref().unwrap();
        let model = n.to_model_slice(&mesh.positions);
        let (lo, hi) = model
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(*p), hi.max(*p))
            });
        assert!(
            ((hi - lo).length() - 1.0).abs() < 1e-5,
            "{kind:?}: diagonal"
        );
        assert!(lo.y.abs() < 1e-6, "{kind:?}: floor at y = 0");
        let root = rig.nodes[0];
        let r = n.to_model(rig.joints[root].rest_position());
        assert!(
            r.x.abs() < 1e-6 && r.z.abs() < 1e-6,
            "{kind:?}: root over the origin"
        );
        let back = n.from_model_slice(&model);
        assert!(max_err(&back, &mesh.positions) < 1e-5);
    }
}

#[test]
fn skeleton_only_rigs_normalise_by_their_joints() {
    let mut rig = procedural::build(Creature::Biped, 0).rig;
    rig.mesh = None;
    let n = Normalizer::from_rig(&rig);
    let pts = n.to_model_slice(&rig.joint_rest_positions());
    let lo = pts.iter().fold(Vec3::INFINITY, |a, p| a.min(*p));
    let hi = pts.iter().fold(Vec3::NEG_INFINITY, |a, p| a.max(*p));
    assert!(((hi - lo).length() - 1.0).abs() < 1e-5);
    assert!(lo.y.abs() < 1e-6);
}

#[test]
fn root_horizontal_motion_is_removed_and_vertical_kept() {
    let built = procedural::build(Creature::Quadruped, 0);
    let rig = &built.rig;
    let root = rig.nodes[0];
    let rest_root = rig.joints[root].rest_position();
    let mut frames = rig.clips[0].frames.clone();
    let travelled = frames.last().unwrap()[root] - frames[0][root];
    assert!(travelled.z > 0.5, "the walk travels forward");
    let before = frames.clone();
    remove_root_horizontal_motion(&mut frames, root, rest_root).unwrap();
    for (f, (frame, orig)) in frames.iter().zip(&before).enumerate() {
        let r = frame[root];
        assert!(
            (r.x - rest_root.x).abs() < 1e-5 && (r.z - rest_root.z).abs() < 1e-5,
            "{f}"
        );
        assert_eq!(r.y, orig[root].y, "vertical motion is kept");
        // The whole frame moved by one horizontal offset.
        let shift = orig[0] - frame[0];
        assert!(shift.y == 0.0);
        assert!(max_err(&frame.iter().map(|p| *p + shift).collect::<Vec<_>>(), orig) < 1e-5);
    }
    assert_eq!(
        remove_root_horizontal_motion(&mut frames, 999, rest_root).unwrap_err(),
        NormalizeError::RootOutOfRange {
            frame: 0,
            root: 999,
            joints: rig.joints.len()
        }
    );
}

#[test]
fn static_clip_filter_follows_the_paper() {
    let base: Vec<Vec3> = (0..10)
        .map(|i| Vec3::new(i as f32 * 0.1, 0.0, 0.0))
        .collect();
    let constant = vec![base.clone(); 20];
    assert!(is_static_clip(&constant).unwrap());
    assert!(is_static_clip(&[]).unwrap());

    let moved = |d: f32| -> Vec<Vec3> { base.iter().map(|p| *p + Vec3::Y * d).collect() };
    assert!((rms_displacement(&moved(0.01), &base).unwrap() - 0.01).abs() < 1e-6);
    // 9 of 10 frames below the threshold: static; 8 of 10: moving.
    let mut clip = vec![base.clone(); 9];
    clip.push(moved(0.1));
    assert!(is_static_clip(&clip).unwrap());
    let mut clip = vec![base.clone(); 8];
    clip.extend([moved(0.1), moved(0.1)]);
    assert!(!is_static_clip(&clip).unwrap());
    // Jitter just under the threshold stays static; just over, it moves.
    let jitter = |d: f32| {
        (0..10)
            .map(|k| moved(if k == 0 { 0.0 } else { d }))
            .collect::<Vec<_>>()
    };
    assert!(is_static_clip(&jitter(STATIC_RMS_THRESHOLD * 0.9)).unwrap());
    assert!(!is_static_clip(&jitter(STATIC_RMS_THRESHOLD * 1.1)).unwrap());

    let mut ragged = vec![base.clone(); 3];
    ragged[2].pop();
    assert_eq!(
        is_static_clip(&ragged).unwrap_err(),
        NormalizeError::FrameLength {
            frame: 2,
            expected: 10,
            got: 9
        }
    );
}

#[test]
fn procedural_clips_are_not_static_but_a_held_pose_is() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 0).rig;
        let n = Normalizer::from_rig(&rig);
        let root = rig.nodes[0];
        let mut frames: Vec<Vec<Vec3>> = rig.clips[0]
            .frames
            .iter()
            .map(|f| n.to_model_slice(f))
            .collect();
        let rest_root = n.to_model(rig.joints[root].rest_position());
        remove_root_horizontal_motion(&mut frames, root, rest_root).unwrap();
        assert!(
            !is_static_clip(&frames).unwrap(),
            "{kind:?} clip should move"
        );
        let held = vec![frames[3].clone(); frames.len()];
        assert!(is_static_clip(&held).unwrap());
    }
}
