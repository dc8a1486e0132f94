//! Whole-body rigid motion of a pose against its rest pose: the best-fit rotation and shift,
//! and how often a rig's frames turn the whole body.
//!
//! Why: most of a creature's pose variance is the whole body moving (deaths, knock-downs,
//! jumps), and rigs differ in how often they do it: the shared dinosaurs turn by more than
//! [`TURN_THRESHOLD`] in 9–18 % of their frames, the Crab and the snakes in 2 %. The trainer
//! reads that share per rig ([`turned_share`]) to give each rig as many augmented falls as its
//! own clips suggest (`AugmentOptions::fall_floor`).

use glam::{Mat3, Quat, Vec3};

/// The whole-body turn, in radians, beyond which a frame counts as turned (a fall, a roll, a
/// rear-up), as `examples/rigid_motion` has always counted it.
pub const TURN_THRESHOLD: f32 = 0.5;

/// The rotation nearest to `m` (its polar factor), by Newton's iteration; the identity when
/// `m` is singular or a reflection. So a coplanar or collinear set of nodes (a chest's lid, a
/// flat two-joint prop) fits as unturned.
pub fn polar(m: Mat3) -> Mat3 {
    let mut r = m;
    for _ in 0..40 {
        if r.determinant().abs() < 1e-12 {
            return Mat3::IDENTITY;
        }
        r = (r + r.inverse().transpose()) * 0.5;
    }
    if r.determinant() < 0.0 {
        Mat3::IDENTITY
    } else {
        r
    }
}

/// The mean of `p` (the origin for an empty set).
pub fn centroid(p: &[Vec3]) -> Vec3 {
    p.iter().copied().sum::<Vec3>() / p.len().max(1) as f32
}

/// The rigid motion that best maps `rest` onto `pose` (least squares): the rotation about the
/// rest centroid, and the centroid's shift.
pub fn fit_rigid(rest: &[Vec3], pose: &[Vec3]) -> (Mat3, Vec3) {
    let (rc, pc) = (centroid(rest), centroid(pose));
    let mut h = Mat3::ZERO;
    for (a, b) in rest.iter().zip(pose) {
        let (x, y) = (*a - rc, *b - pc);
        h += Mat3::from_cols(y * x.x, y * x.y, y * x.z);
    }
    (polar(h), pc - rc)
}

/// The angle, in radians, of the whole-body rotation that best maps `rest` onto `pose`.
pub fn turn_angle(rest: &[Vec3], pose: &[Vec3]) -> f32 {
    let angle = Quat::from_mat3(&fit_rigid(rest, pose).0).to_axis_angle().1;
    // `to_axis_angle` may report the long way round (2π − θ) for the same rotation.
    if angle > std::f32::consts::PI {
        std::f32::consts::TAU - angle
    } else {
        angle
    }
}

/// The share of a rig's frames (offsets from `rest`, in the rig's normalised frame) whose
/// whole body turns by more than [`TURN_THRESHOLD`]; 0 for a rig without frames.
pub fn turned_share(rest: &[[f32; 3]], frames: &[Vec<[f32; 3]>]) -> f32 {
    if frames.is_empty() {
        return 0.0;
    }
    let rest: Vec<Vec3> = rest.iter().map(|p| Vec3::from_array(*p)).collect();
    let turned = frames
        .iter()
        .filter(|offsets| {
            let pose: Vec<Vec3> = rest
                .iter()
                .zip(offsets.iter())
                .map(|(r, o)| *r + Vec3::from_array(*o))
                .collect();
            turn_angle(&rest, &pose) > TURN_THRESHOLD
        })
        .count();
    turned as f32 / frames.len() as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rest() -> Vec<Vec3> {
        vec![
            Vec3::new(0.0, 0.5, 0.0),
            Vec3::new(0.0, 0.5, 0.4),
            Vec3::new(0.1, 0.0, 0.0),
            Vec3::new(-0.1, 0.0, 0.4),
            Vec3::new(0.0, 0.8, 0.5),
        ]
    }

    #[test]
    fn a_rotated_and_shifted_pose_fits_back_exactly() {
        let rest = rest();
        let q = Quat::from_rotation_z(1.2);
        let shift = Vec3::new(0.3, -0.1, 0.2);
        let c = centroid(&rest);
        let pose: Vec<Vec3> = rest.iter().map(|p| q * (*p - c) + c + shift).collect();
        let (r, t) = fit_rigid(&rest, &pose);
        assert!(r.abs_diff_eq(Mat3::from_quat(q), 1e-4), "{r:?}");
        assert!(t.abs_diff_eq(shift, 1e-5), "{t:?}");
        assert!((turn_angle(&rest, &pose) - 1.2).abs() < 1e-3);
    }

    #[test]
    fn the_share_counts_only_frames_turned_past_the_threshold() {
        let rest = rest();
        let c = centroid(&rest);
        let frame = |angle: f32| -> Vec<[f32; 3]> {
            let q = Quat::from_rotation_x(angle);
            rest.iter()
                .map(|p| (q * (*p - c) + c - *p).to_array())
                .collect()
        };
        let arrays: Vec<[f32; 3]> = rest.iter().map(|p| p.to_array()).collect();
        let frames = vec![frame(0.0), frame(0.3), frame(0.6), frame(-1.5)];
        assert_eq!(turned_share(&arrays, &frames), 0.5);
        assert_eq!(turned_share(&arrays, &[]), 0.0);
        // The rest pose itself does not turn.
        assert!(turn_angle(&rest, &rest).abs() < 1e-4);
    }

    #[test]
    fn a_degenerate_fit_is_the_identity() {
        let flat = vec![Vec3::ZERO; 4];
        assert_eq!(polar(Mat3::ZERO), Mat3::IDENTITY);
        assert_eq!(fit_rigid(&flat, &flat).0, Mat3::IDENTITY);
    }
}
