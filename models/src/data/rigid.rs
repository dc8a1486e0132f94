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

/// The rotation `R` that maximises `tr(Rᵀ m)` for a cross-covariance `m = Σ y xᵀ` of centred
/// point pairs (x ↦ y), so the least-squares rotation of the x onto the y. Horn's closed form
/// (1987): the unit quaternion of the largest eigenvalue of a symmetric 4×4 matrix built from
/// `m`, found by Jacobi rotations in f64. Unlike the polar factor it is defined for every `m`:
/// a coplanar set of nodes (a fish's vertical skeleton, a snake lying flat) still fits its
/// turn. Where the best rotation is not unique (a collinear set can spin about its line; `m`
/// = 0 fits every rotation) it returns the smallest of the best ones, so such a set at rest
/// fits as unturned.
pub fn best_rotation(m: Mat3) -> Mat3 {
    // s[a][b] = Σ x_a y_b.
    let s = |a: usize, b: usize| f64::from(m.col(a)[b]);
    let (sxx, sxy, sxz) = (s(0, 0), s(0, 1), s(0, 2));
    let (syx, syy, syz) = (s(1, 0), s(1, 1), s(1, 2));
    let (szx, szy, szz) = (s(2, 0), s(2, 1), s(2, 2));
    let n = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (values, vectors) = jacobi(n);
    let top = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let scale = values.iter().map(|v| v.abs()).fold(0.0, f64::max);
    // The eigenvectors whose eigenvalue ties the largest span every best fit; the identity's
    // projection onto that span is the best fit nearest to no turn. TIE only absorbs
    // rounding: near-lines are made exact lines before this (`fit_rigid`).
    const TIE: f64 = 1e-6;
    let tied: Vec<usize> = (0..4).filter(|&k| top - values[k] <= TIE * scale).collect();
    let mut q = [0.0f64; 4];
    for &k in &tied {
        let w = vectors[0][k];
        for (i, qi) in q.iter_mut().enumerate() {
            *qi += w * vectors[i][k];
        }
    }
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm < 1e-6 {
        // No best fit is near the identity (a half turn): any one of them will do.
        let k = tied[0];
        q = [vectors[0][k], vectors[1][k], vectors[2][k], vectors[3][k]];
    }
    let quat = Quat::from_xyzw(q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32).normalize();
    Mat3::from_quat(quat)
}

/// Eigenvalues and eigenvectors (as columns) of a small symmetric matrix, by cyclic Jacobi
/// rotations; 3×3 and 4×4 converge to f64 precision in a handful of sweeps.
fn jacobi<const N: usize>(mut a: [[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut v = [[0.0; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _ in 0..50 {
        let off: f64 = (0..N)
            .flat_map(|i| (0..N).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        let diag: f64 = (0..N).map(|i| a[i][i] * a[i][i]).sum();
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // A ← Jᵀ A J, V ← V J for the rotation J in the (p, q) plane.
                for row in a.iter_mut().chain(v.iter_mut()) {
                    let (xp, xq) = (row[p], row[q]);
                    row[p] = c * xp - s * xq;
                    row[q] = s * xp + c * xq;
                }
                let (rp, rq) = (a[p], a[q]);
                a[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
                a[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
            }
        }
    }
    (std::array::from_fn(|i| a[i][i]), v)
}

/// The mean of `p` (the origin for an empty set).
pub fn centroid(p: &[Vec3]) -> Vec3 {
    p.iter().copied().sum::<Vec3>() / p.len().max(1) as f32
}

/// Largest ratio of a rest set's second principal variance to its first at which
/// [`fit_rigid`] takes the set as a line (its nodes within about 3 % of the line's length of
/// it). Why: the spin of a nearly straight chain about itself is fixed only by how its nodes
/// leave the line, and a fish's spine leaves it by 0.2 %: fitted as it is, a bend of the
/// tail read as a spin, and 98 % of a swimming fish's frames counted as turned.
pub const LINE_RATIO: f64 = 1e-3;

/// The rigid motion that best maps `rest` onto `pose` (least squares): the rotation about the
/// rest centroid ([`best_rotation`]), and the centroid's shift. A rest set within
/// [`LINE_RATIO`] of a line is fitted as that line, so its unobservable spin about itself is
/// the smallest one (none).
pub fn fit_rigid(rest: &[Vec3], pose: &[Vec3]) -> (Mat3, Vec3) {
    let (rc, pc) = (centroid(rest), centroid(pose));
    let line = principal_line(rest, rc);
    let mut h = Mat3::ZERO;
    for (a, b) in rest.iter().zip(pose) {
        let mut x = *a - rc;
        if let Some(u) = line {
            x = u * x.dot(u);
        }
        let y = *b - pc;
        h += Mat3::from_cols(y * x.x, y * x.y, y * x.z);
    }
    (best_rotation(h), pc - rc)
}

/// The direction of the set `p` (centred on `c`) when it is within [`LINE_RATIO`] of a line.
fn principal_line(p: &[Vec3], c: Vec3) -> Option<Vec3> {
    let mut cov = [[0.0f64; 3]; 3];
    for q in p {
        let x = (*q - c).to_array().map(f64::from);
        for (i, row) in cov.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += x[i] * x[j];
            }
        }
    }
    let (values, vectors) = jacobi(cov);
    let mut order = [0, 1, 2];
    order.sort_by(|&i, &j| values[j].total_cmp(&values[i]));
    let (top, second) = (values[order[0]], values[order[1]]);
    (top > 0.0 && second <= LINE_RATIO * top).then(|| {
        let k = order[0];
        Vec3::new(
            vectors[0][k] as f32,
            vectors[1][k] as f32,
            vectors[2][k] as f32,
        )
        .normalize()
    })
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
        assert!(best_rotation(Mat3::ZERO).abs_diff_eq(Mat3::IDENTITY, 1e-6));
        assert!(fit_rigid(&flat, &flat).0.abs_diff_eq(Mat3::IDENTITY, 1e-6));
        assert!(fit_rigid(&[], &[]).0.abs_diff_eq(Mat3::IDENTITY, 1e-6));
    }

    #[test]
    fn coplanar_and_collinear_sets_fit_their_turn() {
        // A flat skeleton (every node at y = 0, like a snake lying down) turned by 1.1 rad
        // about X: the polar factor of its rank-2 covariance was undefined before Horn's form.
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
        // spin of 1.56 rad.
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
