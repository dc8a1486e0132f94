//! Tests of the rig-level evaluation pieces: FABRIK, the baselines and `score`, on a small
//! hand-built humanoid node skeleton with synthetic FK "ground truth".

use glam::{DQuat, DVec3};
use models::eval::{
    Baseline, EvalError, MAX_SCORE_SAMPLES, SAME_REST_TOLERANCE, baseline_samples,
    bone_length_error, edit_error, edit_targets, fabrik, same_rest, score, score_baselines,
    subsample,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const ROOT: usize = 0;
const HEAD: usize = 2;
const L_ARM: usize = 3;
const L_HAND: usize = 4;
const R_HAND: usize = 6;
const L_FOOT: usize = 8;
const L_FINGER: usize = 11;

/// A 12-node humanoid: hips (root), spine, head, two arms with hands, two legs with feet, and
/// a finger on the left hand.
fn humanoid() -> (Vec<[f32; 3]>, Vec<Option<usize>>) {
    let rest = vec![
        [0.0, 1.0, 0.0],  // 0 hips
        [0.0, 1.5, 0.0],  // 1 spine
        [0.0, 2.0, 0.0],  // 2 head
        [0.5, 1.5, 0.0],  // 3 l_arm
        [1.0, 1.5, 0.0],  // 4 l_hand
        [-0.5, 1.5, 0.0], // 5 r_arm
        [-1.0, 1.5, 0.0], // 6 r_hand
        [0.2, 0.5, 0.0],  // 7 l_leg
        [0.2, 0.0, 0.0],  // 8 l_foot
        [-0.2, 0.5, 0.0], // 9 r_leg
        [-0.2, 0.0, 0.0], // 10 r_foot
        [1.2, 1.5, 0.0],  // 11 l_finger
    ];
    let parents = vec![
        None,
        Some(0),
        Some(1),
        Some(1),
        Some(3),
        Some(1),
        Some(5),
        Some(0),
        Some(7),
        Some(0),
        Some(9),
        Some(4),
    ];
    (rest, parents)
}

fn v(p: [f32; 3]) -> DVec3 {
    DVec3::from(p.map(f64::from))
}

/// FK: node i turns by `local[i]`; positions follow the rest offsets, roots stay put.
fn fk(rest: &[[f32; 3]], parents: &[Option<usize>], local: &[DQuat]) -> Vec<[f32; 3]> {
    let mut world = vec![DQuat::IDENTITY; rest.len()];
    let mut pos = vec![DVec3::ZERO; rest.len()];
    for i in 0..rest.len() {
        match parents[i] {
            Some(p) => {
                pos[i] = pos[p] + world[p] * (v(rest[i]) - v(rest[p]));
                world[i] = world[p] * local[i];
            }
            None => {
                pos[i] = v(rest[i]);
                world[i] = local[i];
            }
        }
    }
    pos.iter().map(|p| p.as_vec3().to_array()).collect()
}

/// Synthetic "animation" frames: each joint bends about Z and X by angles drawn around
/// per-joint means, a structured distribution unlike isotropic noise.
fn gt_frames(n: usize, seed: u64) -> Vec<Vec<[f32; 3]>> {
    let (rest, parents) = humanoid();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let phase: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let local: Vec<DQuat> = (0..rest.len())
                .map(|j| {
                    let z = 0.4 * (phase + j as f64).sin()
                        + 0.05 * rng.sample::<f64, _>(StandardNormal);
                    let x = 0.2 * (phase * 2.0 + j as f64).cos();
                    DQuat::from_rotation_z(z) * DQuat::from_rotation_x(x)
                })
                .collect();
            fk(&rest, &parents, &local)
        })
        .collect()
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f64 {
    v(a).distance(v(b))
}

#[test]
fn fabrik_reaches_a_reachable_target_and_keeps_bone_lengths() {
    let (rest, parents) = humanoid();
    let target = [0.6, 1.9, 0.3];
    let pose = fabrik(&rest, &parents, &[(L_HAND, target)], 200).unwrap();
    assert!(dist(pose[L_HAND], target) < 1e-4, "{:?}", pose[L_HAND]);
    assert!(bone_length_error(std::slice::from_ref(&pose), &rest, &parents).unwrap() < 1e-5);
    assert_eq!(pose[ROOT], rest[ROOT], "root is fixed");
    // The legs hang off the fixed root and stay at rest.
    assert!(dist(pose[L_FOOT], rest[L_FOOT]) < 1e-6);
    // The finger follows the hand rigidly: still 0.2 away and not left at rest.
    assert!((dist(pose[L_FINGER], pose[L_HAND]) - 0.2).abs() < 1e-5);
    assert!(dist(pose[L_FINGER], rest[L_FINGER]) > 0.1);
}

#[test]
fn fabrik_reaches_two_targets_from_a_real_pose() {
    let (rest, parents) = humanoid();
    let local: Vec<DQuat> = (0..rest.len())
        .map(|j| match j {
            1 => DQuat::from_rotation_z(0.3),
            3 => DQuat::from_rotation_z(0.5) * DQuat::from_rotation_y(0.4),
            5 => DQuat::from_rotation_z(-0.6),
            _ => DQuat::IDENTITY,
        })
        .collect();
    let gt = fk(&rest, &parents, &local);
    let targets = [(L_HAND, gt[L_HAND]), (R_HAND, gt[R_HAND])];
    let pose = fabrik(&rest, &parents, &targets, 500).unwrap();
    for (j, t) in targets {
        assert!(dist(pose[j], t) < 1e-3, "joint {j}: {}", dist(pose[j], t));
    }
    assert!(bone_length_error(std::slice::from_ref(&pose), &rest, &parents).unwrap() < 1e-5);
    // Plain IK must do better on the free joints than not moving at all.
    let constrained = [L_HAND, R_HAND];
    let ik_err = edit_error(&pose, &gt, &constrained).unwrap();
    let rest_err = edit_error(&rest, &gt, &constrained).unwrap();
    assert!(ik_err < rest_err, "ik {ik_err} vs rest {rest_err}");
}

#[test]
fn fabrik_stretches_towards_an_unreachable_target() {
    let (rest, parents) = humanoid();
    let target = [10.0, 1.0, 0.0];
    let pose = fabrik(&rest, &parents, &[(L_HAND, target)], 100).unwrap();
    // The chain hips → spine → l_arm → l_hand (length 1.5) points straight at the target.
    let miss = dist(pose[L_HAND], target);
    let expected = dist(rest[ROOT], target) - 1.5;
    assert!(
        (miss - expected).abs() < 1e-3,
        "miss {miss}, expected {expected}"
    );
    assert!(bone_length_error(&[pose], &rest, &parents).unwrap() < 1e-5);
}

#[test]
fn fabrik_edge_cases_and_errors() {
    let (rest, parents) = humanoid();
    // No targets, or no iterations: the rest pose.
    assert_eq!(fabrik(&rest, &parents, &[], 10).unwrap(), rest);
    assert_eq!(
        fabrik(&rest, &parents, &[(L_HAND, [0.0, 3.0, 0.0])], 0).unwrap(),
        rest
    );
    // A target on the fixed root is not met, and nothing else moves.
    let pose = fabrik(&rest, &parents, &[(ROOT, [1.0, 1.0, 1.0])], 10).unwrap();
    assert_eq!(pose, rest);
    // A target on a mid-chain joint moves its subtree rigidly.
    let pose = fabrik(&rest, &parents, &[(L_ARM, [0.3, 1.9, 0.0])], 100).unwrap();
    assert!(dist(pose[L_ARM], [0.3, 1.9, 0.0]) < 1e-4);
    assert!((dist(pose[L_HAND], pose[L_ARM]) - 0.5).abs() < 1e-5);
    assert!(
        dist(pose[HEAD], rest[HEAD]) > 1e-3,
        "head turns with the spine"
    );
    assert!(matches!(
        fabrik(&rest, &parents, &[(12, [0.0; 3])], 10),
        Err(EvalError::OutOfRange { value: 12, .. })
    ));
    assert!(matches!(
        fabrik(&rest, &parents, &[(4, [0.0; 3]), (4, [1.0; 3])], 10),
        Err(EvalError::Duplicate { index: 1, .. })
    ));
    assert!(matches!(
        fabrik(&rest, &parents, &[(4, [f32::NAN, 0.0, 0.0])], 10),
        Err(EvalError::NonFinite { .. })
    ));
    assert!(matches!(
        fabrik(&rest, &parents, &[], 1_000_000),
        Err(EvalError::BadParameter { what: "iters", .. })
    ));
    assert!(matches!(
        fabrik(&rest, &parents[..5], &[], 10),
        Err(EvalError::Length {
            what: "parents",
            ..
        })
    ));
}

/// Mean and RMS offset length of a pose set from rest, over all poses and nodes.
fn offset_stats(poses: &[Vec<[f32; 3]>], rest: &[[f32; 3]]) -> (f64, f64) {
    let lens: Vec<f64> = poses
        .iter()
        .flat_map(|p| p.iter().zip(rest).map(|(a, r)| dist(*a, *r)))
        .collect();
    let n = lens.len() as f64;
    (
        lens.iter().sum::<f64>() / n,
        (lens.iter().map(|l| l * l).sum::<f64>() / n).sqrt(),
    )
}

#[test]
fn baselines_are_deterministic_per_seed() {
    let (rest, parents) = humanoid();
    let gt = gt_frames(50, 1);
    for kind in Baseline::ALL {
        let a = baseline_samples(kind, &rest, &parents, &gt, 20, 7).unwrap();
        let b = baseline_samples(kind, &rest, &parents, &gt, 20, 7).unwrap();
        assert_eq!(a, b, "{kind:?}");
        if kind != Baseline::Rest {
            let c = baseline_samples(kind, &rest, &parents, &gt, 20, 8).unwrap();
            assert_ne!(a.0, c.0, "{kind:?}: another seed must change the samples");
        }
    }
}

/// A pose set.
type Poses = Vec<Vec<[f32; 3]>>;

/// Draws `n` poses of baseline `kind` against fresh ground truth; checks the count and that
/// the reference is the ground truth itself. Returns (poses, gt, rest).
fn sample_against_gt(
    kind: Baseline,
    n: usize,
    gt_seed: u64,
    seed: u64,
) -> (Poses, Poses, Vec<[f32; 3]>) {
    let (rest, parents) = humanoid();
    let gt = gt_frames(300, gt_seed);
    let (poses, reference) = baseline_samples(kind, &rest, &parents, &gt, n, seed).unwrap();
    assert_eq!(poses.len(), n, "{kind:?}");
    assert_eq!(reference, gt, "{kind:?}");
    (poses, gt, rest)
}

#[test]
fn rest_and_gaussian_baselines() {
    let (copies, _, rest) = sample_against_gt(Baseline::Rest, 5, 2, 0);
    assert_eq!(copies, vec![rest.clone(); 5]);

    let (noisy, gt, rest) = sample_against_gt(Baseline::Gaussian, 2000, 2, 3);
    let (_, gt_rms) = offset_stats(&gt, &rest);
    let (_, noise_rms) = offset_stats(&noisy, &rest);
    assert!(
        (noise_rms / gt_rms - 1.0).abs() < 0.02,
        "rms {noise_rms} vs gt {gt_rms}"
    );
}

#[test]
fn random_rotations_match_the_mean_offset_and_keep_roots() {
    let (poses, gt, rest) = sample_against_gt(Baseline::RandomRotations, 500, 4, 5);
    let (gt_mean, _) = offset_stats(&gt, &rest);
    let (mean, _) = offset_stats(&poses, &rest);
    assert!((mean / gt_mean - 1.0).abs() < 1e-4, "{mean} vs {gt_mean}");
    assert!(poses.iter().all(|p| p[ROOT] == rest[ROOT]));
    // Varied: two poses differ, and the head moves in most of them.
    assert_ne!(poses[0], poses[1]);
    let moved = poses
        .iter()
        .filter(|p| dist(p[HEAD], rest[HEAD]) > 1e-3)
        .count();
    assert!(moved > 450, "{moved}");
}

#[test]
fn gt_split_partitions_the_frames() {
    let (rest, parents) = humanoid();
    let gt = gt_frames(41, 6);
    let (first, second) =
        baseline_samples(Baseline::GtSplit, &rest, &parents, &gt, 999, 9).unwrap();
    assert_eq!((first.len(), second.len()), (20, 21));
    // Every frame lands in exactly one half.
    for frame in &gt {
        let count = first.iter().chain(&second).filter(|f| *f == frame).count();
        assert_eq!(count, 1);
    }
    assert!(matches!(
        baseline_samples(Baseline::GtSplit, &rest, &parents, &gt[..1], 1, 0),
        Err(EvalError::TooFew { .. })
    ));
    assert!(matches!(
        baseline_samples(Baseline::Gaussian, &rest, &parents, &gt, 0, 0),
        Err(EvalError::BadParameter { what: "n", .. })
    ));
    let mut bad = gt.clone();
    bad[3].pop();
    assert!(matches!(
        baseline_samples(Baseline::Rest, &rest, &parents, &bad, 1, 0),
        Err(EvalError::Length {
            what: "gt",
            index: 3,
            ..
        })
    ));
}

#[test]
fn subsample_caps_orders_and_is_seeded() {
    let items: Vec<usize> = (0..1000).collect();
    let a = subsample(&items, MAX_SCORE_SAMPLES, 1);
    assert_eq!(a.len(), MAX_SCORE_SAMPLES);
    assert!(a.windows(2).all(|w| w[0] < w[1]), "ordered, no repeats");
    assert_eq!(a, subsample(&items, MAX_SCORE_SAMPLES, 1));
    assert_ne!(a, subsample(&items, MAX_SCORE_SAMPLES, 2));
    assert_eq!(subsample(&items[..50], MAX_SCORE_SAMPLES, 1), items[..50]);
}

#[test]
fn score_ranks_the_split_floor_above_the_baselines() {
    let (rest, parents) = humanoid();
    let gt = gt_frames(600, 10);
    let run = |kind| {
        let (generated, reference) = baseline_samples(kind, &rest, &parents, &gt, 400, 11).unwrap();
        score(&generated, &reference, &rest, &parents, 12).unwrap()
    };
    let split = run(Baseline::GtSplit);
    let gaussian = run(Baseline::Gaussian);
    let rotations = run(Baseline::RandomRotations);
    let rest_scores = run(Baseline::Rest);
    // The noise floor: close distributions, both plausible and diverse, no memorisation.
    assert!(split.precision > 0.7 && split.recall > 0.7, "{split:?}");
    assert!((0.7..1.3).contains(&split.o_nn), "{split:?}");
    assert!(
        split.bone_err < 1e-5,
        "FK frames keep bone lengths: {split:?}"
    );
    for other in [&gaussian, &rotations, &rest_scores] {
        assert!(split.fsd < 0.5 * other.fsd, "{split:?} vs {other:?}");
    }
    // Isotropic noise breaks bones; the rest pose has no diversity.
    assert!(gaussian.bone_err > 0.05, "{gaussian:?}");
    assert!(rest_scores.recall < 0.05, "{rest_scores:?}");
    assert_eq!(rest_scores.bone_err, 0.0);
    // Deterministic for a seed.
    let (generated, reference) =
        baseline_samples(Baseline::Gaussian, &rest, &parents, &gt, 400, 11).unwrap();
    assert_eq!(
        score(&generated, &reference, &rest, &parents, 12).unwrap(),
        gaussian
    );
    assert!(matches!(
        score(&generated[..3], &reference, &rest, &parents, 12),
        Err(EvalError::TooFew { .. })
    ));
}

#[test]
fn edit_targets_prefer_end_effectors() {
    let (rest, parents) = humanoid();
    let pose = gt_frames(1, 20).remove(0);
    let leaves = [HEAD, R_HAND, L_FOOT, 10, L_FINGER];
    let picked = edit_targets(&pose, &parents, 3, 4).unwrap();
    assert_eq!(picked, edit_targets(&pose, &parents, 3, 4).unwrap());
    assert_eq!(picked.len(), 3);
    for (i, &(j, p)) in picked.iter().enumerate() {
        assert!(leaves.contains(&j), "joint {j} is not an end effector");
        assert_eq!(p, pose[j]);
        assert!(
            picked[..i].iter().all(|&(o, _)| o != j),
            "repeated joint {j}"
        );
    }
    // More handles than end effectors: every leaf, then inner non-root joints.
    let picked = edit_targets(&pose, &parents, 7, 4).unwrap();
    assert!(leaves.iter().all(|l| picked.iter().any(|&(j, _)| j == *l)));
    assert!(picked.iter().all(|&(j, _)| j != ROOT));
    assert!(matches!(
        edit_targets(&pose, &parents, 12, 0),
        Err(EvalError::BadParameter { what: "k", .. })
    ));
    assert!(matches!(
        edit_targets(&pose, &parents, 0, 0),
        Err(EvalError::BadParameter { what: "k", .. })
    ));
    assert!(matches!(
        edit_targets(&rest[..3], &parents, 1, 0),
        Err(EvalError::Length { .. })
    ));
}

#[test]
fn score_baselines_scores_all_four_in_order() {
    let (rest, parents) = humanoid();
    let gt = gt_frames(120, 21);
    let all = score_baselines(&rest, &parents, &gt, 3).unwrap();
    let kinds: Vec<Baseline> = all.iter().map(|(k, _)| *k).collect();
    assert_eq!(kinds, Baseline::ALL);
    let (generated, reference) =
        baseline_samples(Baseline::GtSplit, &rest, &parents, &gt, 0, 3).unwrap();
    assert_eq!(
        all[3].1,
        score(&generated, &reference, &rest, &parents, 3).unwrap()
    );
}

#[test]
fn same_rest_refuses_other_node_counts_shifted_frames_and_nan() {
    let (rest, _) = humanoid();
    assert_eq!(same_rest(&rest, &rest), Ok(()));
    let mut near = rest.clone();
    near[4][1] += SAME_REST_TOLERANCE * 0.5;
    assert_eq!(same_rest(&near, &rest), Ok(()), "float noise is one frame");
    let e = same_rest(&rest[..11], &rest).unwrap_err().to_string();
    assert!(e.contains("11 nodes") && e.contains("12"), "{e}");
    // A rescaled frame (another bounding box) is refused at its first moved node.
    let scaled: Vec<[f32; 3]> = rest.iter().map(|p| p.map(|v| v * 0.9)).collect();
    let e = same_rest(&scaled, &rest).unwrap_err().to_string();
    assert!(e.contains("model_rest") && e.contains("node 0"), "{e}");
    let mut nan = rest.clone();
    nan[7][2] = f32::NAN;
    let e = same_rest(&nan, &rest).unwrap_err().to_string();
    assert!(e.contains("node 7"), "{e}");
}
