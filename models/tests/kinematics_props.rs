//! Property tests of FK, positions → rotations and the raw/exact pose helpers, over the
//! procedural creatures with seeded random poses.

use glam::{Quat, Vec3};
use models::rig::kinematics::{
    KinematicsError, bone_length_error, fk, joint_positions_from_nodes, rest_locals, solve_pose,
};
use models::rig::normalize::Normalizer;
use models::rig::procedural::{self, Creature};
use models::rig::{Rig, Trs};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SEEDS: u64 = 3;

fn diag(rig: &Rig) -> f32 {
    1.0 / Normalizer::from_rig(rig).scale
}

fn random_unit(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if let Some(u) = v.try_normalize()
            && v.length() <= 1.0
        {
            return u;
        }
    }
}

/// A plausible bone-length-preserving pose: every node joint turned by a random rotation of up
/// to `max_angle`, non-node joints at rest, the roots moved a little.
fn random_locals(rig: &Rig, rng: &mut ChaCha8Rng, max_angle: f32) -> Vec<Trs> {
    let d = diag(rig);
    rig.joints
        .iter()
        .map(|j| {
            let mut t = j.rest_local;
            if j.is_node {
                let axis = random_unit(rng);
                let q = Quat::from_axis_angle(axis, rng.random_range(0.0..max_angle));
                t.rotation = (t.rotation * q).normalize();
                if j.parent.is_none() {
                    t.translation += random_unit(rng) * 0.2 * d * t.scale.x.recip();
                }
            }
            t
        })
        .collect()
}

fn node_positions(rig: &Rig, positions: &[Vec3]) -> Vec<Vec3> {
    rig.nodes.iter().map(|&j| positions[j]).collect()
}

fn max_err(a: &[Vec3], b: &[Vec3]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .fold(0.0, f32::max)
}

#[test]
fn fk_of_rest_locals_reproduces_rest_world() {
    for kind in Creature::ALL {
        for seed in 0..SEEDS {
            let rig = procedural::build(kind, seed).rig;
            let world = fk(&rig, &rest_locals(&rig)).unwrap();
            let d = diag(&rig);
            for (j, (w, joint)) in world.iter().zip(&rig.joints).enumerate() {
                // Translation error relative to the rig, rotation/scale relative to the scale.
                let scale = joint.rest_world.x_axis.length();
                let t_err = (w.w_axis - joint.rest_world.w_axis).length();
                let lin = glam::Mat3::from_mat4(*w) - glam::Mat3::from_mat4(joint.rest_world);
                let l_err = lin.to_cols_array().iter().fold(0f32, |a, v| a.max(v.abs()));
                assert!(
                    t_err < 1e-5 * d && l_err < 1e-5 * scale,
                    "{kind:?} seed {seed} joint {j}: FK differs from rest_world ({t_err}, {l_err})"
                );
            }
        }
    }
}

#[test]
fn solve_pose_round_trips_bone_length_preserving_poses() {
    let mut worst = 0f32;
    for kind in Creature::ALL {
        for seed in 0..SEEDS {
            let rig = procedural::build(kind, seed).rig;
            let d = diag(&rig);
            let mut rng = ChaCha8Rng::seed_from_u64(seed * 31 + 7);
            for trial in 0..8 {
                let locals = random_locals(&rig, &mut rng, 1.2);
                let world = fk(&rig, &locals).unwrap();
                let truth: Vec<Vec3> = world.iter().map(|m| m.w_axis.truncate()).collect();
                let nodes = node_positions(&rig, &truth);
                let solved = solve_pose(&rig, &nodes).unwrap();
                let err = max_err(&node_positions(&rig, &solved.positions), &nodes) / d;
                worst = worst.max(err);
                assert!(
                    err < 1e-3,
                    "{kind:?} seed {seed} trial {trial}: node error {err} of the bbox diagonal"
                );
                // The locals FK back to the positions it reports.
                let again = fk(&rig, &solved.locals).unwrap();
                let again: Vec<Vec3> = again.iter().map(|m| m.w_axis.truncate()).collect();
                assert!(max_err(&again, &solved.positions) / d < 1e-5);
            }
        }
    }
    eprintln!("worst round-trip node error: {worst:e} of the bbox diagonal");
}

#[test]
fn solve_pose_at_rest_gives_rest_locals() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 1).rig;
        let solved = solve_pose(&rig, &rig.node_rest_positions()).unwrap();
        for (j, (got, joint)) in solved.locals.iter().zip(&rig.joints).enumerate() {
            assert!(
                got.rotation.dot(joint.rest_local.rotation).abs() > 1.0 - 1e-5,
                "{kind:?} joint {j} ({}): rotation moved at rest",
                joint.name
            );
        }
        let d = diag(&rig);
        assert!(max_err(&solved.positions, &rig.joint_rest_positions()) / d < 1e-4);
    }
}

#[test]
fn solved_pose_is_bone_length_exact_on_noisy_input() {
    for kind in Creature::ALL {
        let built = procedural::build(kind, 2);
        let rig = &built.rig;
        let d = diag(rig);
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let frame = &rig.clips[0].frames[7];
        let noisy: Vec<Vec3> = rig
            .nodes
            .iter()
            .map(|&j| frame[j] + random_unit(&mut rng) * 0.03 * d)
            .collect();
        let raw_err = bone_length_error(rig, &noisy).unwrap();
        let solved = solve_pose(rig, &noisy).unwrap();
        let exact_err = bone_length_error(rig, &node_positions(rig, &solved.positions)).unwrap();
        assert!(
            raw_err > 0.01,
            "{kind:?}: noise should stretch bones ({raw_err})"
        );
        assert!(
            exact_err < 1e-4,
            "{kind:?}: solved pose stretches bones by {exact_err}"
        );
        // Roots land where they were asked to.
        for (i, p) in rig.node_parents.iter().enumerate() {
            if p.is_none() {
                assert!((solved.positions[rig.nodes[i]] - noisy[i]).length() < 1e-4 * d);
            }
        }
    }
}

#[test]
fn solve_pose_recovers_the_clip_frames() {
    // The procedural clips are FK of local rotations, so they are bone-length exact too.
    for kind in Creature::ALL {
        let built = procedural::build(kind, 0);
        let rig = &built.rig;
        let d = diag(rig);
        for frame in rig.clips[0].frames.iter().step_by(5) {
            let nodes = node_positions(rig, frame);
            let solved = solve_pose(rig, &nodes).unwrap();
            let err = max_err(&node_positions(rig, &solved.positions), &nodes) / d;
            assert!(err < 1e-3, "{kind:?}: clip frame error {err}");
        }
    }
}

#[test]
fn raw_pose_keeps_nodes_and_carries_control_bones_rigidly() {
    let rig = procedural::build(Creature::Quadruped, 0).rig;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let d = diag(&rig);
    let locals = random_locals(&rig, &mut rng, 0.8);
    let truth: Vec<Vec3> = fk(&rig, &locals)
        .unwrap()
        .iter()
        .map(|m| m.w_axis.truncate())
        .collect();
    let mut nodes = node_positions(&rig, &truth);
    for p in nodes.iter_mut() {
        *p += random_unit(&mut rng) * 0.01 * d;
    }
    let raw = joint_positions_from_nodes(&rig, &nodes).unwrap();
    assert_eq!(raw.len(), rig.joints.len());
    for (i, &j) in rig.nodes.iter().enumerate() {
        assert_eq!(raw[j], nodes[i], "node {i} must be passed through");
    }
    let ik = rig
        .joints
        .iter()
        .position(|j| j.name == "IK_paw_L")
        .expect("quadruped has an IK control bone");
    assert!(!rig.joints[ik].is_node);
    let hips = rig.joints[ik].parent.unwrap();
    let rest_dist = (rig.joints[ik].rest_position() - rig.joints[hips].rest_position()).length();
    let dist = (raw[ik] - raw[hips]).length();
    assert!((dist - rest_dist).abs() < 1e-4 * d, "{dist} vs {rest_dist}");
}

#[test]
fn bone_length_error_measures_stretch() {
    let rig = procedural::build(Creature::Biped, 0).rig;
    let rest = rig.node_rest_positions();
    assert!(bone_length_error(&rig, &rest).unwrap() < 1e-6);
    let c = rest[0];
    let stretched: Vec<Vec3> = rest.iter().map(|&p| c + (p - c) * 1.1).collect();
    let e = bone_length_error(&rig, &stretched).unwrap();
    assert!(
        (e - 0.1).abs() < 1e-4,
        "uniform 10% stretch measured as {e}"
    );
}

#[test]
fn bad_input_gets_clear_errors() {
    let rig = procedural::build(Creature::Snake, 0).rig;
    let n = rig.nodes.len();
    let short = vec![Vec3::ZERO; n - 1];
    assert_eq!(
        solve_pose(&rig, &short).unwrap_err(),
        KinematicsError::WrongLength {
            what: "node_positions",
            expected: n,
            got: n - 1
        }
    );
    let mut nan = rig.node_rest_positions();
    nan[3].y = f32::NAN;
    assert_eq!(
        solve_pose(&rig, &nan).unwrap_err(),
        KinematicsError::NonFinite {
            what: "node_positions",
            index: 3
        }
    );
    assert!(joint_positions_from_nodes(&rig, &nan).is_err());
    assert!(bone_length_error(&rig, &short).is_err());
    let mut locals = rest_locals(&rig);
    locals[2].rotation = Quat::from_xyzw(f32::INFINITY, 0.0, 0.0, 1.0);
    assert!(matches!(
        fk(&rig, &locals),
        Err(KinematicsError::NonFinite { index: 2, .. })
    ));
    assert!(fk(&rig, &locals[1..]).is_err());
    let mut broken = rig.clone();
    broken.joints[1].parent = Some(5);
    assert!(matches!(
        fk(&broken, &rest_locals(&broken)),
        Err(KinematicsError::InvalidRig(_))
    ));
}
