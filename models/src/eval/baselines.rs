//! The baselines every evaluation prints beside the model (DESIGN.md §7). Each is seeded
//! (ChaCha8) and deterministic: the same inputs and seed give bit-identical samples.

use glam::{DQuat, DVec3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::EvalError;
use super::check::{self, dist3};

/// Largest `n · nodes` a baseline may generate (120 MB of positions).
pub const MAX_BASELINE_POINTS: usize = 10_000_000;

/// Standard deviation (radians) of the per-node rotation angle in [`Baseline::RandomRotations`]
/// before the offset field is rescaled to the ground truth's mean offset. It sets the *shape*
/// of the field (how much outer joints swing relative to inner ones), not its size.
pub const RANDOM_ROTATION_SIGMA: f64 = 0.5;

/// A baseline pose source.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Baseline {
    /// The rest pose copied `n` times.
    Rest,
    /// Rest plus i.i.d. isotropic Gaussian noise on every node coordinate, with per-coordinate
    /// σ = RMS_gt / √3, where RMS_gt = √(mean over ground-truth poses and nodes of ‖p − rest‖²):
    /// the samples' RMS offset length matches the ground truth's.
    Gaussian,
    /// Random local rotations through FK on the node skeleton. Per pose, each node i draws a
    /// rotation rᵢ with a uniform random axis and angle ~ N(0, [`RANDOM_ROTATION_SIGMA`]).
    /// World rotations compose down the chain, Wᵢ = W_parent · rᵢ (a root's Wᵢ = rᵢ), and
    /// positions follow the rest offsets: pᵢ = p_parent + W_parent (restᵢ − rest_parent), with
    /// every root fixed at its rest position (the root rotation still swings the whole body).
    /// Finally the offset field `p − rest` of the whole sample set is multiplied by one scalar
    /// so that its mean per-node offset length (over all poses and nodes) equals the ground
    /// truth's. Roots stay at rest.
    RandomRotations,
    /// Half of the ground truth against the other half: the noise floor. The frames are
    /// shuffled by the seed; the first ⌊len/2⌋ are the "generated" set, the rest the reference.
    GtSplit,
}

impl Baseline {
    /// Every baseline, in table order.
    pub const ALL: [Baseline; 4] = [
        Baseline::Rest,
        Baseline::Gaussian,
        Baseline::RandomRotations,
        Baseline::GtSplit,
    ];

    /// The method name used in tables (DESIGN.md §7): `rest`, `gaussian`, `random-rotations`,
    /// `gt-split`.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Rest => "rest",
            Baseline::Gaussian => "gaussian",
            Baseline::RandomRotations => "random-rotations",
            Baseline::GtSplit => "gt-split",
        }
    }
}

/// A generated pose set and the ground-truth reference it is to be scored against.
pub type SamplesAndReference = (Vec<Vec<[f32; 3]>>, Vec<Vec<[f32; 3]>>);

/// Generates `n` poses of baseline `kind` for the rig (`rest`, `parents`) and returns them with
/// the reference they must be scored against: `gt` itself, or for [`Baseline::GtSplit`] the
/// other half of `gt` (GtSplit ignores `n`; its generated half has ⌊len/2⌋ poses).
///
/// Poses and `gt` are in the normalised frame. Deterministic per `seed`.
///
/// Errors if the skeleton is invalid, `gt` is empty or holds a pose of the wrong node count or
/// a non-finite value, `n` is 0 (except for GtSplit) or `n · nodes` exceeds
/// [`MAX_BASELINE_POINTS`], or GtSplit gets fewer than 2 ground-truth poses.
pub fn baseline_samples(
    kind: Baseline,
    rest: &[[f32; 3]],
    parents: &[Option<usize>],
    gt: &[Vec<[f32; 3]>],
    n: usize,
    seed: u64,
) -> Result<SamplesAndReference, EvalError> {
    check::skeleton(rest, parents)?;
    check::poses("gt", gt, rest.len())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if kind != Baseline::GtSplit {
        check_count(n, rest.len())?;
    }
    let generated = match kind {
        Baseline::GtSplit => return gt_split(gt, &mut rng),
        Baseline::Rest => vec![rest.to_vec(); n],
        Baseline::Gaussian => gaussian(rest, gt, n, &mut rng),
        Baseline::RandomRotations => random_rotations(rest, parents, gt, n, &mut rng),
    };
    Ok((generated, gt.to_vec()))
}

/// Checks the requested sample count `n` for a rig of `nodes` nodes.
fn check_count(n: usize, nodes: usize) -> Result<(), EvalError> {
    if n == 0 {
        return Err(EvalError::BadParameter {
            what: "n",
            problem: "must be at least 1".into(),
        });
    }
    if n.saturating_mul(nodes) > MAX_BASELINE_POINTS {
        return Err(EvalError::BadParameter {
            what: "n",
            problem: format!("{n} poses × {nodes} nodes exceeds {MAX_BASELINE_POINTS} points"),
        });
    }
    Ok(())
}

/// See [`Baseline::GtSplit`].
fn gt_split(gt: &[Vec<[f32; 3]>], rng: &mut ChaCha8Rng) -> Result<SamplesAndReference, EvalError> {
    if gt.len() < 2 {
        return Err(EvalError::TooFew {
            what: "gt",
            need: 2,
            got: gt.len(),
        });
    }
    let mut order: Vec<usize> = (0..gt.len()).collect();
    order.shuffle(rng);
    let (first, second) = order.split_at(gt.len() / 2);
    let pick = |idx: &[usize]| idx.iter().map(|&i| gt[i].clone()).collect();
    Ok((pick(first), pick(second)))
}

/// Offset lengths ‖p − rest‖ of every node of every pose.
fn offset_lengths<'a>(
    poses: &'a [Vec<[f32; 3]>],
    rest: &'a [[f32; 3]],
) -> impl Iterator<Item = f64> + 'a {
    poses
        .iter()
        .flat_map(move |p| p.iter().zip(rest).map(|(a, r)| dist3(a, r)))
}

/// Mean of an iterator (0 when empty).
fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (sum, count) = xs.fold((0.0, 0usize), |(s, c), x| (s + x, c + 1));
    if count == 0 { 0.0 } else { sum / count as f64 }
}

/// See [`Baseline::Gaussian`].
fn gaussian(
    rest: &[[f32; 3]],
    gt: &[Vec<[f32; 3]>],
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<[f32; 3]>> {
    let rms = mean(offset_lengths(gt, rest).map(|l| l * l)).sqrt();
    let sigma = rms / 3f64.sqrt();
    (0..n)
        .map(|_| {
            rest.iter()
                .map(|r| {
                    r.map(|x| {
                        let z: f64 = rng.sample(StandardNormal);
                        (f64::from(x) + sigma * z) as f32
                    })
                })
                .collect()
        })
        .collect()
}

/// A rotation with a uniformly random axis and angle ~ N(0, σ).
fn random_rotation(rng: &mut ChaCha8Rng, sigma: f64) -> DQuat {
    loop {
        let axis = DVec3::new(
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
        );
        // Redraw the (probability-zero) near-zero axis rather than divide by it.
        if axis.length_squared() > 1e-12 {
            let angle: f64 = rng.sample::<f64, _>(StandardNormal) * sigma;
            return DQuat::from_axis_angle(axis.normalize(), angle);
        }
    }
}

/// See [`Baseline::RandomRotations`].
fn random_rotations(
    rest: &[[f32; 3]],
    parents: &[Option<usize>],
    gt: &[Vec<[f32; 3]>],
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<[f32; 3]>> {
    let rest_d: Vec<DVec3> = rest.iter().map(|r| DVec3::from(r.map(f64::from))).collect();
    // Offset fields (p − rest) from FK, in f64, before the set-wide rescale.
    let mut fields: Vec<Vec<DVec3>> = Vec::with_capacity(n);
    let mut world = vec![DQuat::IDENTITY; rest.len()];
    let mut pos = vec![DVec3::ZERO; rest.len()];
    for _ in 0..n {
        for (i, parent) in parents.iter().enumerate() {
            let local = random_rotation(rng, RANDOM_ROTATION_SIGMA);
            match *parent {
                // Parents precede children, so world[p] and pos[p] are final here.
                Some(p) => {
                    pos[i] = pos[p] + world[p] * (rest_d[i] - rest_d[p]);
                    world[i] = world[p] * local;
                }
                None => {
                    pos[i] = rest_d[i];
                    world[i] = local;
                }
            }
        }
        fields.push(pos.iter().zip(&rest_d).map(|(p, r)| *p - *r).collect());
    }
    let gen_mean = mean(fields.iter().flatten().map(|o| o.length()));
    let gt_mean = mean(offset_lengths(gt, rest));
    // A rig whose FK cannot move (a lone root) keeps the rest pose.
    let scale = if gen_mean > 0.0 {
        gt_mean / gen_mean
    } else {
        0.0
    };
    fields
        .iter()
        .map(|field| {
            field
                .iter()
                .zip(&rest_d)
                .map(|(o, r)| (*r + *o * scale).as_vec3().to_array())
                .collect()
        })
        .collect()
}
