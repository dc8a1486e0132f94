//! Whole-body rigid motion of a pose against its rest pose: the best-fit rotation and shift,
//! and how often a rig's frames turn the whole body.
//!
//! Why: most of a creature's pose variance is the whole body moving (deaths, knock-downs,
//! jumps), and rigs differ in how often they do it: the shared dinosaurs turn by more than
//! [`TURN_THRESHOLD`] in 9–18 % of their frames, the Crab and the snakes in 2 %. The trainer
//! reads that share per rig ([`turned_share`]) to give each rig as many augmented falls as its
//! own clips suggest (`AugmentOptions::fall_floor`).

use glam::{Mat3, Quat, Vec3};

use crate::rig::kinematics::{kabsch, top_eigenvector};

/// The whole-body turn, in radians, beyond which a frame counts as turned (a fall, a roll, a
/// rear-up), as `examples/rigid_motion` has always counted it.
pub const TURN_THRESHOLD: f32 = 0.5;

/// The mean of `p` (the origin for an empty set).
pub fn centroid(p: &[Vec3]) -> Vec3 {
    p.iter().copied().sum::<Vec3>() / p.len().max(1) as f32
}

/// Largest ratio of a rest set's second covariance invariant to its trace squared (about its
/// second principal variance over its first, for a set close to a line) at which
/// [`fit_rigid`] takes the set as a line: nodes within about 3 % of the line's length of it.
/// Why: the spin of a nearly straight chain about itself is fixed only by how its nodes leave
/// the line, and a fish's spine leaves it by 0.2 %: fitted as it is, a bend of the tail read
/// as a spin, and 98 % of a swimming fish's frames counted as turned.
pub const LINE_RATIO: f64 = 1e-3;

/// The rigid motion that best maps `rest` onto `pose` (least squares): the rotation about the
/// rest centroid and the centroid's shift. The rotation is Horn's closed form (the
/// kinematics solver's [`kabsch`]), so it is defined for every set: a coplanar one (a snake
/// lying flat) still fits its turn, and a frame whose best orthogonal fit would be a
/// reflection still gets the best rotation. Where the best rotation is not unique it is the
/// smallest one: a set at a single point fits the identity, and a rest set within
/// [`LINE_RATIO`] of a line is fitted as that line, whose spin about itself is none.
///
/// To fit many poses of one rest set, build its [`RigidRest`] once.
pub fn fit_rigid(rest: &[Vec3], pose: &[Vec3]) -> (Mat3, Vec3) {
    RigidRest::new(rest).fit(pose)
}

/// A rest set prepared for repeated [`fit_rigid`] fits: its centroid, every node's arm about
/// it, and its principal line when it is within [`LINE_RATIO`] of one.
///
/// Why: these depend on the rest set only, and the denoiser's rigid-fit input fits every
/// row of every forward against the same rig (the line test alone is a covariance and an
/// eigenvector); the rig is prepared once per request instead.
#[derive(Debug, Clone)]
pub struct RigidRest {
    centroid: Vec3,
    arms: Vec<Vec3>,
    line: Option<Vec3>,
}

impl RigidRest {
    /// Prepares `rest` for fitting.
    pub fn new(rest: &[Vec3]) -> Self {
        let c = centroid(rest);
        RigidRest {
            centroid: c,
            arms: rest.iter().map(|p| *p - c).collect(),
            line: principal_line(rest, c),
        }
    }

    /// The rest centroid.
    pub fn centroid(&self) -> Vec3 {
        self.centroid
    }

    /// Every rest node's place about the rest centroid.
    pub fn arms(&self) -> &[Vec3] {
        &self.arms
    }

    /// The rigid motion that best maps the rest set onto `pose` (see [`fit_rigid`]): the
    /// rotation about the rest centroid and the centroid's shift. Nodes past the shorter of
    /// the two sets are left out of the rotation.
    pub fn fit(&self, pose: &[Vec3]) -> (Mat3, Vec3) {
        let pc = centroid(pose);
        let pairs: Vec<(Vec3, Vec3, f32)> = self
            .arms
            .iter()
            .zip(pose)
            .map(|(x, b)| {
                let x = self.line.map_or(*x, |u| u * x.dot(u));
                (x, *b - pc, 1.0)
            })
            .collect();
        (Mat3::from_quat(kabsch(&pairs)), pc - self.centroid)
    }

    /// The angle, in radians (0 to π), of the whole-body rotation that best maps the rest set
    /// onto `pose`.
    pub fn turn_angle(&self, pose: &[Vec3]) -> f32 {
        let angle = Quat::from_mat3(&self.fit(pose).0).to_axis_angle().1;
        // `to_axis_angle` may report the long way round (2π − θ) for the same rotation.
        if angle > std::f32::consts::PI {
            std::f32::consts::TAU - angle
        } else {
            angle
        }
    }
}

/// The direction of the set `p` (centred on `c`) when it is within [`LINE_RATIO`] of a line.
fn principal_line(p: &[Vec3], c: Vec3) -> Option<Vec3> {
    let mut cov = [[0.0f64; 4]; 4];
    for q in p {
        let x = (*q - c).to_array().map(f64::from);
        for i in 0..3 {
            for j in 0..3 {
                cov[i][j] += x[i] * x[j];
            }
        }
    }
    let trace = cov[0][0] + cov[1][1] + cov[2][2];
    let minor = |i: usize, j: usize| cov[i][i] * cov[j][j] - cov[i][j] * cov[j][i];
    let second = minor(0, 1) + minor(0, 2) + minor(1, 2);
    if trace <= 0.0 || second > LINE_RATIO * trace * trace {
        return None;
    }
    // The padded fourth row and column are zero, below every variance of the other three.
    let v = top_eigenvector(cov);
    let u = Vec3::new(v[0] as f32, v[1] as f32, v[2] as f32);
    (u.length_squared() > 0.0).then(|| u.normalize())
}

/// The angle, in radians, of the whole-body rotation that best maps `rest` onto `pose`.
pub fn turn_angle(rest: &[Vec3], pose: &[Vec3]) -> f32 {
    RigidRest::new(rest).turn_angle(pose)
}

/// Whether the pose `rest + offsets` (offsets in the rest pose's units, one per rest node)
/// turns the whole body by more than [`TURN_THRESHOLD`].
pub fn is_turned(rest: &[Vec3], offsets: impl IntoIterator<Item = Vec3>) -> bool {
    let pose: Vec<Vec3> = rest.iter().zip(offsets).map(|(r, o)| *r + o).collect();
    turn_angle(rest, &pose) > TURN_THRESHOLD
}

/// The share of a rig's frames (offsets from `rest`, in the rig's normalised frame) whose
/// whole body turns by more than [`TURN_THRESHOLD`]; 0 for a rig without frames.
pub fn turned_share(rest: &[[f32; 3]], frames: &[Vec<[f32; 3]>]) -> f32 {
    if frames.is_empty() {
        return 0.0;
    }
    let rest: Vec<Vec3> = rest.iter().map(|p| Vec3::from_array(*p)).collect();
    let fit = RigidRest::new(&rest);
    let turned = frames
        .iter()
        .filter(|offsets| {
            let pose: Vec<Vec3> = rest
                .iter()
                .zip(offsets.iter())
                .map(|(r, o)| *r + Vec3::from_array(*o))
                .collect();
            fit.turn_angle(&pose) > TURN_THRESHOLD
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
        assert!(fit_rigid(&flat, &flat).0.abs_diff_eq(Mat3::IDENTITY, 1e-6));
        assert!(fit_rigid(&[], &[]).0.abs_diff_eq(Mat3::IDENTITY, 1e-6));
    }

    #[test]
    fn one_prepared_rest_set_fits_many_poses_and_keeps_its_arms() {
        let rest = rest();
        let fit = RigidRest::new(&rest);
        let c = centroid(&rest);
        assert!(fit.centroid().abs_diff_eq(c, 1e-7));
        for (a, p) in fit.arms().iter().zip(&rest) {
            assert!(a.abs_diff_eq(*p - c, 1e-7));
        }
        // Reused over poses of different turns, it fits each as a fresh fit does.
        for angle in [0.0f32, 0.4, 1.3, 2.9] {
            let q = Quat::from_rotation_y(angle) * Quat::from_rotation_x(0.3);
            let pose: Vec<Vec3> = rest.iter().map(|p| q * (*p - c) + c + Vec3::X).collect();
            let (r, t) = fit.fit(&pose);
            assert_eq!((r, t), fit_rigid(&rest, &pose));
            assert!(r.abs_diff_eq(Mat3::from_quat(q), 1e-4), "{angle}: {r:?}");
            assert!(t.abs_diff_eq(Vec3::X, 1e-5), "{angle}: {t:?}");
            let expect = Quat::from_mat3(&Mat3::from_quat(q)).angle_between(Quat::IDENTITY);
            assert!((fit.turn_angle(&pose) - expect).abs() < 1e-3, "{angle}");
        }
    }

    #[test]
    fn coplanar_and_collinear_sets_fit_their_turn() {
        // A flat skeleton (every node at y = 0, like a snake lying down) turned by 1.1 rad
        // about X: the Newton polar factor used before session 30 returned the identity for
        // its rank-2 covariance.
        let flat = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.3, 0.0, 0.1),
            Vec3::new(-0.2, 0.0, 0.4),
            Vec3::new(0.1, 0.0, -0.3),
        ];
        let q = Quat::from_rotation_x(1.1);
        let c = centroid(&flat);
        let turned: Vec<Vec3> = flat.iter().map(|p| q * (*p - c) + c).collect();
        let (r, _) = fit_rigid(&flat, &turned);
        assert!(r.abs_diff_eq(Mat3::from_quat(q), 1e-4), "{r:?}");
        assert!((turn_angle(&flat, &turned) - 1.1).abs() < 1e-3);
        assert!(turn_angle(&flat, &flat) < 1e-3);

        // A straight chain can spin about its own line at no cost: at rest it fits as
        // unturned, and tipped over (about Z, across the line) it fits the tip's angle.
        let line: Vec<Vec3> = (0..4)
            .map(|i| Vec3::new(i as f32 * 0.2, 0.0, 0.0))
            .collect();
        assert!(turn_angle(&line, &line) < 1e-3);
        let tip = Quat::from_rotation_z(0.8);
        let c = centroid(&line);
        let tipped: Vec<Vec3> = line.iter().map(|p| tip * (*p - c) + c).collect();
        assert!((turn_angle(&line, &tipped) - 0.8).abs() < 1e-3);

        // A nearly straight spine (a fish's: nodes off the line by 0.1 % of its length) that
        // bends sideways, head and tail together (no tip of the line as a whole). Its spin
        // about its own line is noise, not a turn: fitted as it is, this bend reads as a
        // spin of about 1.5 rad.
        let spine: Vec<Vec3> = (0..6)
            .map(|i| {
                Vec3::new(
                    0.0,
                    if i % 5 == 0 { 0.0005 } else { -0.0005 },
                    i as f32 * 0.1,
                )
            })
            .collect();
        let wag: Vec<Vec3> = spine
            .iter()
            .enumerate()
            .map(|(i, p)| *p + Vec3::new(0.02 * ((i as f32 - 2.5).powi(2) - 2.9), 0.0, 0.0))
            .collect();
        let angle = turn_angle(&spine, &wag);
        assert!(angle < 0.2, "a wagging spine fits a turn of {angle} rad");
    }

    #[test]
    fn the_fit_is_a_proper_rotation_even_for_a_mirror_image() {
        // A reflected pose has no rotation onto it; the fit must still be a rotation
        // (determinant +1), never a reflection.
        let rest = rest();
        let mirrored: Vec<Vec3> = rest.iter().map(|p| Vec3::new(-p.x, p.y, p.z)).collect();
        let (r, _) = fit_rigid(&rest, &mirrored);
        assert!((r.determinant() - 1.0).abs() < 1e-4, "{}", r.determinant());
        let rt_r = r.transpose() * r;
        assert!(rt_r.abs_diff_eq(Mat3::IDENTITY, 1e-4), "{rt_r:?}");
    }
}
