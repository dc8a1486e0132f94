//! Training augmentations on one (rig, frame) sample: a random yaw about +Y, AnyTop-style
//! topology changes (drop some end effectors; insert a mid-joint into a single-child bone),
//! and random limb proportions (every bone rescaled, rotations kept), done before features are
//! computed so the skeleton descriptors follow the new skeleton. Limb grafting, the largest
//! topology change, has its own module ([`super::graft`]).

use glam::{Quat, Vec3};
use rand::Rng;

use crate::features::{MESH_DIM, NAME_DIM};

/// One training example before features: a skeleton in the normalised frame and one frame's
/// node offsets from rest.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Normalised rest positions of the nodes.
    pub rest: Vec<Vec3>,
    /// Parent of each node (index into the nodes, smaller than the node's own index).
    pub parents: Vec<Option<usize>>,
    /// Mesh features per node, or `None` for a skeleton-only rig.
    pub mesh: Option<Vec<[f32; MESH_DIM]>>,
    /// Joint-name features per node, or `None` when the rig's names are unknown or dropped.
    pub names: Option<Vec<[f32; NAME_DIM]>>,
    /// The frame's offsets from rest, per node.
    pub offsets: Vec<Vec3>,
}

impl Sample {
    /// The frame's node positions: rest plus offsets.
    pub fn posed(&self) -> Vec<Vec3> {
        self.rest
            .iter()
            .zip(&self.offsets)
            .map(|(r, o)| *r + *o)
            .collect()
    }
}

/// Augmentation probabilities.
#[derive(Clone, Debug)]
pub struct AugmentOptions {
    /// Apply a uniform random yaw.
    pub yaw: bool,
    /// The largest yaw, in radians: the yaw is uniform in [−`yaw_range`, `yaw_range`]. At π
    /// (the default) every heading is equally likely. Smaller ranges keep the glTF convention
    /// that an asset faces +Z, so whole-body moves keep their direction relative to the
    /// creature (a quadruped's death roll about −Z stays about −Z).
    pub yaw_range: f32,
    /// Probability that a sample loses some end effectors.
    pub drop_leaves: f32,
    /// Share of the leaves dropped when it does (at least one).
    pub drop_leaf_share: f32,
    /// Probability that a sample gets a mid-joint inserted into a single-child bone.
    pub insert_mid: f32,
    /// Probability that a sample gets new limb proportions ([`rescale_bones`]). Its mesh
    /// features no longer describe the skeleton then, so the sample loses them.
    pub proportions: f32,
    /// Spread of the proportion factors: each bone's log-scale is the sum of a per-limb and a
    /// per-bone normal term with this standard deviation.
    pub proportion_sigma: f32,
    /// Probability that a sample's pose is tilted as a whole ([`tilt_pose`]): the whole-body
    /// lean, dip and fall that an unseen skeleton's poses share with every other skeleton.
    pub tilt: f32,
    /// Standard deviation of the tilt angle, in radians.
    pub tilt_sigma: f32,
    /// Probability that a sample's pose falls over onto its side ([`fall_pose`]): nearly
    /// every family's clips hold a death or knock-down, and it carries much of their pose
    /// variance, but a model trained without this rarely makes an unseen skeleton fall (the
    /// falls it learns stay with the families that have them).
    pub fall: f32,
    /// Probability that a fall goes the way nearly every fall in the shared rigs goes
    /// ([`usual_fall_sign`]: a quadruped onto its left side, a biped backwards), or `None`
    /// for either way with equal odds (the draws of runs from before the option).
    pub fall_side: Option<f32>,
    /// When set, each rig's fall probability follows its own clips ([`rig_fall`]): `fall`
    /// times `floor + (1 − floor)·share / mean share`, where `share` is the share of the
    /// rig's frames that turn the whole body ([`super::rigid::turned_share`]). `None`: every
    /// rig falls with probability `fall`. Why: one rate for all rigs is learnt as part of
    /// every rig's distribution, so rigs that never fall (crabs, snakes) sample falls as
    /// often as dinosaurs do. The caller sets `fall` per rig ([`rig_fall`]); [`augment`]
    /// reads `fall` only.
    pub fall_floor: Option<f32>,
    /// Probability that a sample's pose turns as a whole about the vertical through its root
    /// ([`turn_pose`], 30°–120° either way): attacks and spins swing whole bodies round
    /// (an unseen dinosaur's attack turns it by 100°), which the small training yaw of the
    /// rest pose cannot teach, because it turns the character and its features together.
    pub turn: f32,
    /// Probability that a sample gets a copy of one of its limbs grafted on
    /// ([`super::graft::random_graft`]): a new topology that keeps a real clip's motion. The
    /// sample loses its mesh features then, as with new proportions.
    pub graft: f32,
    /// Probability that a sample of a left–right symmetric rig gets its frame mirrored
    /// ([`super::mirror`]), unless the frame turns the whole body: the shared rigs' falls and
    /// deaths go to one side ([`usual_fall_sign`]), and a mirror would send them to the other.
    pub mirror: f32,
}

impl Default for AugmentOptions {
    fn default() -> Self {
        AugmentOptions {
            yaw: true,
            yaw_range: std::f32::consts::PI,
            drop_leaves: 0.25,
            drop_leaf_share: 0.25,
            insert_mid: 0.25,
            proportions: 0.0,
            proportion_sigma: 0.2,
            tilt: 0.0,
            tilt_sigma: 0.3,
            fall: 0.0,
            fall_side: None,
            fall_floor: None,
            turn: 0.0,
            graft: 0.0,
            mirror: 0.0,
        }
    }
}

/// Rotates the rest pose, offsets and (through the caller, via
/// [`crate::features::rotate_yaw`]) the features by `yaw` about +Y. The normalised frame's origin
/// lies on the root's vertical axis, so the rotation keeps it there.
pub fn rotate(sample: &mut Sample, yaw: f32) {
    let q = Quat::from_rotation_y(yaw);
    for p in sample.rest.iter_mut().chain(sample.offsets.iter_mut()) {
        *p = q * *p;
    }
    if let Some(mesh) = sample.mesh.as_mut() {
        for m in mesh.iter_mut() {
            for s in [
                crate::features::mesh::MEAN_POSITION,
                crate::features::mesh::MEAN_NORMAL,
            ] {
                let v = q * Vec3::new(m[s], m[s + 1], m[s + 2]);
                m[s..s + 3].copy_from_slice(&v.to_array());
            }
        }
    }
}

/// Removes the nodes with `drop[i]` set. Only leaves may be dropped, so no node loses its
/// parent; the remaining nodes keep their order.
pub fn drop_nodes(sample: &mut Sample, drop: &[bool]) {
    let mut new_index = vec![None; sample.rest.len()];
    let mut next = 0;
    for (i, d) in drop.iter().enumerate() {
        if !d {
            new_index[i] = Some(next);
            next += 1;
        }
    }
    let keep = |i: &usize| !drop.get(*i).copied().unwrap_or(false);
    let filter = |v: &[Vec3]| -> Vec<Vec3> {
        v.iter()
            .enumerate()
            .filter(|(i, _)| keep(i))
            .map(|(_, p)| *p)
            .collect()
    };
    sample.rest = filter(&sample.rest);
    sample.offsets = filter(&sample.offsets);
    sample.parents = (0..drop.len())
        .filter(keep)
        .map(|i| sample.parents[i].and_then(|p| new_index[p]))
        .collect();
    if let Some(mesh) = sample.mesh.as_mut() {
        keep_rows(mesh, &keep);
    }
    if let Some(names) = sample.names.as_mut() {
        keep_rows(names, &keep);
    }
}

/// Keeps the per-node rows whose index passes `keep`.
fn keep_rows<T: Copy>(rows: &mut Vec<T>, keep: &impl Fn(&usize) -> bool) {
    *rows = rows
        .iter()
        .enumerate()
        .filter(|(i, _)| keep(i))
        .map(|(_, m)| *m)
        .collect();
}

/// Inserts, at index `child`, the mean of the per-node rows of `parent` and `child`.
fn insert_mean_row<const K: usize>(rows: &mut Vec<[f32; K]>, parent: usize, child: usize) {
    let mut m = [0.0; K];
    for (k, v) in m.iter_mut().enumerate() {
        *v = 0.5 * (rows[parent][k] + rows[child][k]);
    }
    rows.insert(child, m);
}

/// Inserts a node halfway along the bone from `child`'s parent to `child`. The new node moves
/// rigidly with that bone (its offset is the mean of both ends) and takes the mean of their mesh
/// and name features. Does nothing for a root.
pub fn insert_mid_joint(sample: &mut Sample, child: usize) {
    let Some(parent) = sample.parents.get(child).copied().flatten() else {
        return;
    };
    let rest = (sample.rest[parent] + sample.rest[child]) * 0.5;
    let offset = (sample.offsets[parent] + sample.offsets[child]) * 0.5;
    // The new node takes index `child`; every index ≥ child shifts by one.
    let shift = |p: usize| if p >= child { p + 1 } else { p };
    let mut parents: Vec<Option<usize>> = sample.parents.iter().map(|p| p.map(shift)).collect();
    parents[child] = Some(child); // child (now at child + 1) hangs under the new node
    parents.insert(child, Some(parent));
    sample.parents = parents;
    sample.rest.insert(child, rest);
    sample.offsets.insert(child, offset);
    if let Some(mesh) = sample.mesh.as_mut() {
        insert_mean_row(mesh, parent, child);
    }
    if let Some(names) = sample.names.as_mut() {
        insert_mean_row(names, parent, child);
    }
}

/// Gives the skeleton new proportions: the bone into node `j` is scaled by `scales[j]`, in
/// the rest pose and in the frame alike, so every bone keeps its posed direction (its rotation)
/// and the frame's bone lengths change by the same factor as the rest's. Roots keep their
/// positions and offsets.
///
/// The result is put back into the normalised frame: shifted vertically so the lowest rest
/// joint keeps its height (feet stay on the floor), then scaled about the origin so the rest
/// joints' bounding-box diagonal is unchanged. `scales` must hold one positive factor per node;
/// anything else leaves the sample untouched.
pub fn rescale_bones(sample: &mut Sample, scales: &[f32]) {
    let n = sample.rest.len();
    if scales.len() != n || scales.iter().any(|s| !(s.is_finite() && *s > 0.0)) || n == 0 {
        return;
    }
    let posed = sample.posed();
    let mut rest = sample.rest.clone();
    let mut pose = posed.clone();
    // Parents come before their children, so one pass in index order sees each parent's new
    // position before its children.
    for j in 0..n {
        if let Some(p) = sample.parents[j].filter(|&p| p < j) {
            rest[j] = rest[p] + (sample.rest[j] - sample.rest[p]) * scales[j];
            pose[j] = pose[p] + (posed[j] - posed[p]) * scales[j];
        }
    }
    let before = sample.rest.clone();
    renormalise(sample, &before, rest, pose);
}

/// Puts a changed skeleton back into the normalised frame of `before` (the rest positions it
/// had): `rest` and `pose` (the new rest and posed positions, one per node) are shifted
/// vertically so the lowest rest joint keeps its height (feet stay on the floor), then scaled
/// about the origin so the rest joints' bounding-box diagonal is unchanged, and stored as the
/// sample's rest and offsets.
pub(crate) fn renormalise(sample: &mut Sample, before: &[Vec3], rest: Vec<Vec3>, pose: Vec<Vec3>) {
    let lift = Vec3::new(0.0, lowest_y(before) - lowest_y(&rest), 0.0);
    let (was, now) = (bbox_diagonal(before), bbox_diagonal(&rest));
    let k = if now > 1e-6 { was / now } else { 1.0 };
    sample.offsets = rest
        .iter()
        .zip(&pose)
        .map(|(r, p)| (*p + lift) * k - (*r + lift) * k)
        .collect();
    sample.rest = rest.into_iter().map(|r| (r + lift) * k).collect();
}

/// Rotates the posed skeleton (rest + offsets) by `angle` radians about the horizontal axis at
/// `heading` radians from +X, through the posed root, then shifts it vertically so its lowest
/// joint keeps its height. The rest pose (and so the features) stay as they are: the sample is
/// the same character, leaning. A sample without nodes is left untouched.
pub fn tilt_pose(sample: &mut Sample, heading: f32, angle: f32) {
    rotate_pose(
        sample,
        Quat::from_axis_angle(Vec3::new(heading.cos(), 0.0, heading.sin()), angle),
    );
}

/// Turns the posed skeleton by `angle` radians about the vertical through the posed root; the
/// rest pose (and so the features) stay, as in [`tilt_pose`]. A vertical turn keeps the floor
/// contact by itself.
pub fn turn_pose(sample: &mut Sample, angle: f32) {
    rotate_pose(sample, Quat::from_rotation_y(angle));
}

/// Rotates the posed skeleton by `q` about the posed root and keeps its lowest joint's height;
/// the rest pose stays. A sample without nodes is left untouched.
fn rotate_pose(sample: &mut Sample, q: Quat) {
    let Some(root) = sample.parents.iter().position(Option::is_none) else {
        return;
    };
    let posed = sample.posed();
    let pivot = posed[root];
    let tilted: Vec<Vec3> = posed.iter().map(|p| pivot + q * (*p - pivot)).collect();
    // The floor contact of the frame is kept, so a tilt reads as a lean or a fall, not a float.
    let lift = Vec3::new(0.0, lowest_y(&posed) - lowest_y(&tilted), 0.0);
    for ((o, t), r) in sample.offsets.iter_mut().zip(&tilted).zip(&sample.rest) {
        *o = *t + lift - *r;
    }
}

/// The heading (radians from +X towards +Z) of the rest pose's longest horizontal extent: the
/// principal axis of its nodes' (x, z) spread. A body lies down by rolling about it (a
/// quadruped about its spine, a biped about its shoulder line).
pub fn long_axis_heading(rest: &[Vec3]) -> f32 {
    let n = rest.len().max(1) as f32;
    let (mx, mz) = rest
        .iter()
        .fold((0.0, 0.0), |(x, z), p| (x + p.x / n, z + p.z / n));
    let (mut sxx, mut szz, mut sxz) = (0.0f32, 0.0f32, 0.0f32);
    for p in rest {
        let (dx, dz) = (p.x - mx, p.z - mz);
        sxx += dx * dx;
        szz += dz * dz;
        sxz += dx * dz;
    }
    // The principal direction of a 2 × 2 covariance is at half the angle atan2(2 sxz, sxx − szz).
    0.5 * (2.0 * sxz).atan2(sxx - szz)
}

/// Rolls the posed skeleton onto its side: [`tilt_pose`] about the rest pose's long
/// horizontal axis ([`long_axis_heading`]) by `angle` radians (the sign picks the side), with
/// the floor contact kept.
pub fn fall_pose(sample: &mut Sample, angle: f32) {
    let heading = long_axis_heading(&sample.rest);
    tilt_pose(sample, heading, angle);
}

/// The sign of the [`fall_pose`] angle that rolls `rest` the usual way of the shared rigs'
/// death clips (`examples/rigid_motion --deaths`): about the long horizontal axis turned to
/// point into the −X/−Z quarter, so the top tips towards +X for a body along Z (every
/// animals-pack quadruped, the dinosaurs, the Rat) and towards −Z for one along X (most
/// bipeds, which fall backwards).
pub fn usual_fall_sign(rest: &[Vec3]) -> f32 {
    let heading = long_axis_heading(rest);
    if heading.cos() + heading.sin() > 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// The lowest y of `points` (+∞ for none).
fn lowest_y(points: &[Vec3]) -> f32 {
    points.iter().map(|p| p.y).fold(f32::INFINITY, f32::min)
}

/// The diagonal of the axis-aligned bounding box of `points`.
fn bbox_diagonal(points: &[Vec3]) -> f32 {
    let lo = points
        .iter()
        .fold(Vec3::splat(f32::INFINITY), |a, p| a.min(*p));
    let hi = points
        .iter()
        .fold(Vec3::splat(f32::NEG_INFINITY), |a, p| a.max(*p));
    (hi - lo).length()
}

/// Random proportion factors for [`rescale_bones`]: `exp(σ·(u_limb + u_bone))` with standard
/// normal `u`, where a limb starts at every child of a root or of a branching node, so a whole
/// leg or tail tends to grow or shrink together.
pub fn proportion_scales(parents: &[Option<usize>], sigma: f32, rng: &mut impl Rng) -> Vec<f32> {
    let n = parents.len();
    let mut children = vec![0usize; n];
    for p in parents.iter().flatten() {
        if *p < n {
            children[*p] += 1;
        }
    }
    let mut normal = || {
        let x: f32 = rng.sample(rand_distr::StandardNormal);
        x
    };
    let mut limb = vec![0f32; n];
    let mut scales = vec![1f32; n];
    for j in 0..n {
        limb[j] = match parents[j].filter(|&p| p < j) {
            Some(p) if parents[p].is_some() && children[p] == 1 => limb[p],
            _ => normal(),
        };
        scales[j] = (sigma * (limb[j] + normal())).exp();
    }
    scales
}

/// The largest fall probability [`rig_fall`] gives a rig (unless `fall` itself is larger):
/// a rig that turns in most of its frames still trains mostly on its own poses.
pub const RIG_FALL_CAP: f32 = 0.5;

/// A rig's fall probability under [`AugmentOptions::fall_floor`]: `fall·(floor + (1 −
/// floor)·share / mean_share)`, within `[0, max(fall, RIG_FALL_CAP)]`. `share` is the rig's
/// share of turned frames and `mean_share` the mean the batches see (family-balanced), so the
/// mean probability over a batch stays near `fall`. With no turned frames anywhere
/// (`mean_share` 0) every rig gets `fall`.
pub fn rig_fall(fall: f32, floor: f32, share: f32, mean_share: f32) -> f32 {
    // A NaN mean (no usable frames) counts as no turned frames.
    if mean_share.is_nan() || mean_share <= 0.0 {
        return fall;
    }
    let floor = floor.clamp(0.0, 1.0);
    (fall * (floor + (1.0 - floor) * share.max(0.0) / mean_share))
        .clamp(0.0, RIG_FALL_CAP.max(fall))
}

/// Mirrors `sample`'s frame under `map` ([`super::mirror::mirror_map`] of its rest pose and
/// parents, [`super::mirror::mirror_frame`]) unless the frame turns the whole body; returns
/// whether it did.
pub fn mirror_unless_turned(sample: &mut Sample, map: &[usize]) -> bool {
    if map.len() != sample.rest.len()
        || super::rigid::is_turned(&sample.rest, sample.offsets.iter().copied())
    {
        return false;
    }
    super::mirror::mirror_frame(sample, map);
    true
}

/// Applies the random augmentations of `opts` to `sample` and returns the yaw it applied (the
/// caller rotates anything else that depends on direction).
///
/// `mirror` is the mirror map of the sample's rig ([`super::mirror::mirror_map`]), or `None`
/// when the rig has none: [`AugmentOptions::mirror`] reflects only rigs that have one. The
/// caller works the map out once per rig, since it depends only on the rest pose and parents.
pub fn augment(
    sample: &mut Sample,
    opts: &AugmentOptions,
    mirror: Option<&[usize]>,
    rng: &mut impl Rng,
) -> f32 {
    // Guarded so that runs without mirroring repeat their old random draws; drawn for every
    // row, symmetric rig or not, so the draws do not depend on which rigs have a map. First,
    // while the skeleton is still the rig's own and its mirror map holds.
    if opts.mirror > 0.0
        && rng.random::<f32>() < opts.mirror
        && let Some(map) = mirror
    {
        mirror_unless_turned(sample, map);
    }
    let n = sample.rest.len();
    let mut children = vec![0usize; n];
    for p in sample.parents.iter().flatten() {
        children[*p] += 1;
    }
    if n > 3 && rng.random::<f32>() < opts.drop_leaves {
        let leaves: Vec<usize> = (0..n)
            .filter(|&i| children[i] == 0 && sample.parents[i].is_some())
            .collect();
        // Keep at least two thirds of the nodes so the skeleton stays recognisable.
        let budget = ((leaves.len() as f32 * opts.drop_leaf_share).ceil() as usize).min(n / 3);
        let mut drop = vec![false; n];
        for _ in 0..budget {
            if let Some(&l) = leaves.get(rng.random_range(0..leaves.len().max(1))) {
                drop[l] = true;
            }
        }
        if drop.iter().any(|&d| d) {
            drop_nodes(sample, &drop);
        }
    }
    if rng.random::<f32>() < opts.insert_mid {
        let n = sample.rest.len();
        let mut children = vec![0usize; n];
        for p in sample.parents.iter().flatten() {
            children[*p] += 1;
        }
        let candidates: Vec<usize> = (0..n)
            .filter(|&i| {
                sample.parents[i].is_some_and(|p| {
                    children[p] == 1 && sample.rest[p].distance(sample.rest[i]) > 1e-4
                })
            })
            .collect();
        if !candidates.is_empty() {
            let c = candidates[rng.random_range(0..candidates.len())];
            insert_mid_joint(sample, c);
        }
    }
    // Guarded so that runs without grafts repeat their old random draws. Before the
    // proportions, so a copied limb can get proportions of its own.
    if opts.graft > 0.0 && rng.random::<f32>() < opts.graft {
        super::graft::random_graft(sample, rng);
    }
    if rng.random::<f32>() < opts.proportions {
        let scales = proportion_scales(&sample.parents, opts.proportion_sigma, rng);
        rescale_bones(sample, &scales);
        sample.mesh = None;
    }
    // Guarded so that runs without tilts draw the same random numbers as before it existed.
    if opts.tilt > 0.0 && rng.random::<f32>() < opts.tilt {
        let heading = rng.random_range(0.0..std::f32::consts::TAU);
        let angle: f32 = rng.sample::<f32, _>(rand_distr::StandardNormal) * opts.tilt_sigma;
        tilt_pose(sample, heading, angle);
    }
    // Guarded like the tilt, so runs without falls repeat their old random draws.
    if opts.fall > 0.0 && rng.random::<f32>() < opts.fall {
        // Lying down: between about 63° and 90°, to either side.
        let angle = rng.random_range(0.35 * std::f32::consts::PI..=0.5 * std::f32::consts::PI);
        let side = match opts.fall_side {
            None => {
                if rng.random::<bool>() {
                    1.0
                } else {
                    -1.0
                }
            }
            Some(p) => {
                let usual = usual_fall_sign(&sample.rest);
                if rng.random::<f32>() < p {
                    usual
                } else {
                    -usual
                }
            }
        };
        fall_pose(sample, side * angle);
    }
    // Guarded like the fall, so runs without turns repeat their old random draws.
    if opts.turn > 0.0 && rng.random::<f32>() < opts.turn {
        let angle =
            rng.random_range(std::f32::consts::FRAC_PI_6..=2.0 * std::f32::consts::FRAC_PI_3);
        let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
        turn_pose(sample, side * angle);
    }
    let yaw = if opts.yaw && opts.yaw_range >= std::f32::consts::PI {
        // The full turn draws as it did before `yaw_range` existed, so old runs repeat.
        rng.random_range(0.0..std::f32::consts::TAU)
    } else if opts.yaw && opts.yaw_range > 0.0 {
        rng.random_range(-opts.yaw_range..=opts.yaw_range)
    } else {
        0.0
    };
    if yaw != 0.0 {
        rotate(sample, yaw);
    }
    yaw
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A skeleton-only sample at rest.
    fn at_rest(rest: &[Vec3], parents: Vec<Option<usize>>) -> Sample {
        Sample {
            rest: rest.to_vec(),
            offsets: vec![Vec3::ZERO; rest.len()],
            parents,
            mesh: None,
            names: None,
        }
    }

    #[test]
    fn a_mirror_reflects_an_upright_frame_and_leaves_a_fall_alone() {
        // A root, a spine and a leg to each side; the left foot steps forward.
        let (rest, parents) = crate::data::mirror::symmetric_test_rig();
        let map = crate::data::mirror::mirror_map(&rest, &parents).unwrap();
        let mut upright = at_rest(&rest, parents);
        upright.offsets[4] = Vec3::new(0.0, 0.05, 0.1);
        let mut s = upright.clone();
        assert!(mirror_unless_turned(&mut s, &map));
        assert!(s.offsets[5].distance(Vec3::new(0.0, 0.05, 0.1)) < 1e-6);
        assert!(s.offsets[4].length() < 1e-6);
        // Through `augment` at rate 1, with every other change off: the rig's map mirrors the
        // frame, and a rig without one trains on the frame as it is.
        let only_mirror = AugmentOptions {
            yaw: false,
            drop_leaves: 0.0,
            insert_mid: 0.0,
            mirror: 1.0,
            ..AugmentOptions::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut via = upright.clone();
        augment(&mut via, &only_mirror, Some(&map), &mut rng);
        assert_eq!(via, s);
        let mut without = upright.clone();
        augment(&mut without, &only_mirror, None, &mut rng);
        assert_eq!(without, upright);
        // The same frame rolled onto its side keeps its side.
        let mut fallen = upright.clone();
        fall_pose(&mut fallen, 0.45 * std::f32::consts::PI);
        let before = fallen.clone();
        assert!(!mirror_unless_turned(&mut fallen, &map));
        assert_eq!(fallen, before);
    }

    fn chain() -> Sample {
        Sample {
            rest: vec![Vec3::ZERO, Vec3::Y, Vec3::new(0.0, 2.0, 0.0), Vec3::X],
            parents: vec![None, Some(0), Some(1), Some(0)],
            mesh: Some(vec![
                [0.0; MESH_DIM],
                [1.0; MESH_DIM],
                [3.0; MESH_DIM],
                [5.0; MESH_DIM],
            ]),
            names: Some(vec![
                [0.0; NAME_DIM],
                [1.0; NAME_DIM],
                [0.0; NAME_DIM],
                [7.0; NAME_DIM],
            ]),
            offsets: vec![Vec3::ZERO, Vec3::X, Vec3::new(2.0, 0.0, 0.0), Vec3::Z],
        }
    }

    #[test]
    fn mid_joint_splits_the_bone() {
        let mut s = chain();
        insert_mid_joint(&mut s, 2);
        assert_eq!(s.parents, vec![None, Some(0), Some(1), Some(2), Some(0)]);
        assert_eq!(s.rest[2], Vec3::new(0.0, 1.5, 0.0));
        assert_eq!(s.offsets[2], Vec3::new(1.5, 0.0, 0.0));
        assert_eq!(s.mesh.as_ref().unwrap()[2][0], 2.0);
        assert_eq!(s.names.as_ref().unwrap()[2][0], 0.5);
        assert_eq!(s.names.as_ref().unwrap().len(), 5);
        assert_eq!(s.rest[3], Vec3::new(0.0, 2.0, 0.0));
    }

    #[test]
    fn yaw_stays_within_its_range() {
        // Only the yaw is drawn: no topology, proportion or tilt changes.
        let opts = |range: f32| AugmentOptions {
            yaw_range: range,
            drop_leaves: 0.0,
            insert_mid: 0.0,
            ..AugmentOptions::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let narrow: Vec<f32> = (0..200)
            .map(|_| augment(&mut chain(), &opts(0.25), None, &mut rng))
            .collect();
        assert!(narrow.iter().all(|y| y.abs() <= 0.25), "{narrow:?}");
        // Both signs, and not all near zero: the range is used, not collapsed.
        assert!(narrow.iter().any(|&y| y > 0.15) && narrow.iter().any(|&y| y < -0.15));
        let full: Vec<f32> = (0..200)
            .map(|_| augment(&mut chain(), &opts(std::f32::consts::PI), None, &mut rng))
            .collect();
        assert!(
            full.iter().any(|&y| y > 3.0),
            "the full turn reaches past π"
        );
        // A zero range keeps the asset's facing: the sample comes back unrotated.
        let mut s = chain();
        assert_eq!(augment(&mut s, &opts(0.0), None, &mut rng), 0.0);
        assert_eq!(s, chain());
    }

    #[test]
    fn the_rig_fall_follows_the_rig_share_with_a_floor_and_a_cap() {
        // A rig at the mean share gets the global rate, whatever the floor.
        assert!((rig_fall(0.1, 0.0, 0.08, 0.08) - 0.1).abs() < 1e-6);
        assert!((rig_fall(0.1, 0.3, 0.08, 0.08) - 0.1).abs() < 1e-6);
        // A rig that never turns gets the floor's part only.
        assert_eq!(rig_fall(0.1, 0.0, 0.0, 0.08), 0.0);
        assert!((rig_fall(0.1, 0.25, 0.0, 0.08) - 0.025).abs() < 1e-6);
        // Twice the mean share, twice the rate (floor 0), and never past the cap.
        assert!((rig_fall(0.1, 0.0, 0.16, 0.08) - 0.2).abs() < 1e-6);
        assert_eq!(rig_fall(0.1, 0.0, 1.0, 0.01), RIG_FALL_CAP);
        // No turned frames anywhere, or a NaN mean: the global rate.
        assert_eq!(rig_fall(0.1, 0.0, 0.0, 0.0), 0.1);
        assert_eq!(rig_fall(0.1, 0.0, 0.0, f32::NAN), 0.1);
    }

    #[test]
    fn a_fall_rolls_about_the_long_axis_and_keeps_the_floor() {
        // A "quadruped" lying along Z: its long horizontal axis is Z (heading ±π/2).
        let rest = vec![
            Vec3::new(0.0, 1.0, -2.0),
            Vec3::new(0.0, 1.0, 2.0),
            Vec3::new(0.3, 0.0, -2.0),
            Vec3::new(0.3, 0.0, 2.0),
        ];
        let heading = long_axis_heading(&rest);
        assert!(
            (heading.abs() - std::f32::consts::FRAC_PI_2).abs() < 1e-4,
            "{heading}"
        );
        let mut s = at_rest(&rest, vec![None, Some(0), Some(0), Some(1)]);
        fall_pose(&mut s, std::f32::consts::FRAC_PI_2);
        let posed = s.posed();
        // Rolled about Z: z is kept, the body's height turns into width, the floor stays.
        for (p, r) in posed.iter().zip(&rest) {
            assert!((p.z - r.z).abs() < 1e-4, "{p} from {r}");
        }
        assert!((lowest_y(&posed) - lowest_y(&rest)).abs() < 1e-5);
        let height = posed.iter().map(|p| p.y).fold(f32::MIN, f32::max) - lowest_y(&posed);
        assert!((height - 0.3).abs() < 1e-4, "lying down, height {height}");
        assert_eq!(s.rest, rest, "the rest pose (and so the features) stay");
    }

    #[test]
    fn the_usual_fall_tips_quadrupeds_left_and_bipeds_back() {
        // Along Z (a quadruped facing +Z) the top tips towards +X; along X (a biped's
        // shoulder line) towards −Z. Both bodies are slightly skewed, so the heading's sign
        // ambiguity is exercised on both sides.
        for (skew, long_z, want) in [
            (0.05, true, Vec3::X),
            (-0.05, true, Vec3::X),
            (0.05, false, Vec3::NEG_Z),
            (-0.05, false, Vec3::NEG_Z),
        ] {
            let along = |t: f32| {
                if long_z {
                    Vec3::new(skew * t, 0.0, t)
                } else {
                    Vec3::new(t, 0.0, skew * t)
                }
            };
            let rest = vec![
                along(-2.0) + Vec3::Y,
                along(2.0) + Vec3::Y,
                along(-2.0),
                along(2.0),
            ];
            let mut s = at_rest(&rest, vec![None, Some(0), Some(0), Some(1)]);
            fall_pose(&mut s, usual_fall_sign(&rest) * std::f32::consts::FRAC_PI_2);
            let posed = s.posed();
            // The top joints (rest y 1) move along `want`, relative to the bottom ones.
            let tip = (posed[0] - posed[2]).normalize();
            assert!(
                tip.dot(want) > 0.9,
                "skew {skew} along z {long_z}: tip {tip}"
            );
        }
    }

    #[test]
    fn a_turn_spins_the_pose_about_the_root_vertical() {
        let rest = vec![
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 2.0),
            Vec3::new(0.5, 0.0, 0.0),
        ];
        let mut s = at_rest(&rest, vec![None, Some(0), Some(0)]);
        turn_pose(&mut s, std::f32::consts::FRAC_PI_2);
        let posed = s.posed();
        // A quarter turn about +Y through the root at (0, 1, 0): +Z goes to +X.
        assert!(posed[0].distance(rest[0]) < 1e-5, "the root stays");
        assert!(
            posed[1].distance(Vec3::new(2.0, 1.0, 0.0)) < 1e-4,
            "{}",
            posed[1]
        );
        assert!(
            posed[2].distance(Vec3::new(0.0, 0.0, -0.5)) < 1e-4,
            "{}",
            posed[2]
        );
        assert!(
            (lowest_y(&posed) - lowest_y(&rest)).abs() < 1e-5,
            "the floor stays"
        );
        assert_eq!(s.rest, rest, "the rest pose (and so the features) stay");
    }

    #[test]
    fn dropping_a_leaf_reindexes_parents() {
        let mut s = chain();
        drop_nodes(&mut s, &[false, false, true, false]);
        assert_eq!(s.parents, vec![None, Some(0), Some(0)]);
        assert_eq!(s.rest[2], Vec3::X);
        assert_eq!(s.mesh.as_ref().unwrap().len(), 3);
        assert_eq!(s.names.as_ref().unwrap()[2][0], 7.0);
    }

    #[test]
    fn rescaled_bones_keep_rotations_and_the_normalised_frame() {
        let mut s = chain();
        let before = s.clone();
        rescale_bones(&mut s, &[1.0, 2.0, 0.5, 3.0]);
        let k = s.rest[2].distance(s.rest[1]) / (0.5 * before.rest[2].distance(before.rest[1]));
        let posed = |x: &Sample, i: usize| x.rest[i] + x.offsets[i];
        for (j, f) in [(1usize, 2.0f32), (2, 0.5), (3, 3.0)] {
            let p = before.parents[j].unwrap();
            let old = posed(&before, j) - posed(&before, p);
            let new = posed(&s, j) - posed(&s, p);
            assert!(
                (new.length() - old.length() * f * k).abs() < 1e-5,
                "bone {j}"
            );
            assert!(
                new.normalize().dot(old.normalize()) > 0.9999,
                "bone {j} turned"
            );
        }
        assert!((bbox_diagonal(&s.rest) - bbox_diagonal(&before.rest)).abs() < 1e-5);
        assert!((lowest_y(&s.rest) - lowest_y(&before.rest)).abs() < 1e-6);
        // Bad factors leave the sample alone.
        let mut t = chain();
        rescale_bones(&mut t, &[1.0, -1.0, 1.0, 1.0]);
        assert_eq!(t, chain());
    }

    #[test]
    fn proportion_scales_share_a_limb_factor() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // 0 → 1 → 2 is one limb; 0 → 3 another.
        let parents = [None, Some(0), Some(1), Some(0)];
        let mut same_limb = 0f32;
        let mut other_limb = 0f32;
        for _ in 0..2000 {
            let s = proportion_scales(&parents, 0.2, &mut rng);
            assert!(s.iter().all(|x| *x > 0.0 && x.is_finite()));
            same_limb += s[1].ln() * s[2].ln();
            other_limb += s[1].ln() * s[3].ln();
        }
        assert!(same_limb / 2000.0 > 0.02, "bones of one limb co-vary");
        assert!((other_limb / 2000.0).abs() < 0.01, "limbs are independent");
    }

    #[test]
    fn yaw_keeps_lengths_and_parent_order() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let mut s = chain();
            augment(&mut s, &AugmentOptions::default(), None, &mut rng);
            for (i, p) in s.parents.iter().enumerate() {
                assert!(p.is_none_or(|p| p < i));
            }
            assert_eq!(s.rest.len(), s.offsets.len());
            assert_eq!(s.rest[0].length(), 0.0, "root stays on the yaw axis");
        }
    }

    #[test]
    fn tilt_turns_the_pose_about_the_root_and_keeps_the_floor() {
        let mut s = chain();
        let before = s.clone();

        // Heading 0 is the +X axis: a quarter turn lays the +Y chain along +Z.
        tilt_pose(&mut s, 0.0, std::f32::consts::FRAC_PI_2);
        assert_eq!(
            s.rest, before.rest,
            "the rest pose is the character, untouched"
        );
        let (p0, p1) = (before.posed(), s.posed());
        for i in 0..p0.len() {
            for j in 0..i {
                let d = (p0[i].distance(p0[j]) - p1[i].distance(p1[j])).abs();
                assert!(
                    d < 1e-5,
                    "a rigid turn keeps every distance ({i}, {j}: {d})"
                );
            }
        }
        let low = |p: &[Vec3]| p.iter().map(|q| q.y).fold(f32::INFINITY, f32::min);
        assert!(
            (low(&p0) - low(&p1)).abs() < 1e-6,
            "the lowest joint keeps its height"
        );
        let bone = p1[2] - p1[1];
        assert!(
            bone.y.abs() < 1e-5 && bone.z > 0.9,
            "the chain that rose along +Y now runs along +Z: {bone}"
        );
    }
}
