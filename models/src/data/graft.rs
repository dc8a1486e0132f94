//! Limb grafting: a topology augmentation that gives a training sample a second copy of one of
//! its limbs (a leg, an arm, a tail, a neck), attached at the limb's own parent or further up
//! towards the root, and posed the way the original is posed in that frame.
//!
//! Why: the dev split's families have topologies that no training family has (a spider's eight
//! legs, a crab's claws, forests of separate trees), and the model keeps unseen skeletons near
//! rest. The AnyTop-style changes in [`super::augment`] (drop a leaf, split a bone) barely change
//! a skeleton's shape, and the procedural creatures move like oscillators. A graft makes a new
//! topology (a quadruped with six legs, a biped with a tail) that still moves with a real clip's
//! whole-body motion, because the copy rides on the frame of the node it hangs from.

use glam::{Quat, Vec3};
use rand::Rng;

use super::augment::{Sample, renormalise};
use crate::rig::kinematics::kabsch;

/// Most nodes a grafted sample may have: the largest shared rigs have 46 model nodes, and a
/// graft must not make a row so large that it dominates a padded batch.
pub const MAX_GRAFTED_NODES: usize = 96;

/// Largest share of the skeleton a grafted limb may hold, so the copy is a limb and not a
/// second body.
const MAX_LIMB_SHARE: f32 = 0.34;

/// Sine of the smallest angle between two neighbour directions for [`local_rotation`] to take
/// them as spanning a plane.
const MIN_SPAN_SINE: f32 = 0.2;

/// Vertical step (normalised units, the rest pose's diagonal being 1) below which a copy hangs
/// straight from its attachment rather than from a new hip node.
const HIP_MIN_STEP: f32 = 1e-3;

/// The rotation that takes node `i`'s rest neighbourhood onto its posed one: the
/// bone-length-weighted Kabsch fit of the directions from `i` to the nodes within r hops
/// (nodes with `skip` set left out). r starts at 1 (the parent and children) and grows until
/// the directions span a plane, since along a chain one direction leaves the twist about it
/// free; with no usable neighbour at all it is the identity.
pub fn local_rotation(
    rest: &[Vec3],
    posed: &[Vec3],
    parents: &[Option<usize>],
    i: usize,
    skip: &[bool],
) -> Quat {
    let n = parents.len();
    let mut adjacent: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (j, p) in parents.iter().enumerate() {
        if let Some(p) = p.filter(|&p| p < n) {
            adjacent[p].push(j);
            adjacent[j].push(p);
        }
    }
    let mut seen = vec![false; n];
    seen[i] = true;
    let mut ring = vec![i];
    let mut pairs: Vec<(Vec3, Vec3, f32)> = Vec::new();
    while !ring.is_empty() {
        let mut next = Vec::new();
        for &u in &ring {
            for &j in &adjacent[u] {
                if seen[j] || skip.get(j).copied().unwrap_or(false) {
                    continue;
                }
                seen[j] = true;
                next.push(j);
                let (a, b) = (rest[j] - rest[i], posed[j] - posed[i]);
                let len = a.length();
                if len > 1e-6 && b.length() > 1e-6 {
                    pairs.push((a / len, b.normalize(), len));
                }
            }
        }
        let spans = pairs.iter().enumerate().any(|(k, (a, _, _))| {
            pairs[k + 1..]
                .iter()
                .any(|(c, _, _)| a.cross(*c).length() > MIN_SPAN_SINE)
        });
        if spans {
            break;
        }
        ring = next;
    }
    kabsch(&pairs)
}

/// Which nodes lie in the subtree rooted at `root` (itself included). Parents come before
/// their children, so one pass in index order finds them all.
fn subtree(parents: &[Option<usize>], root: usize) -> Vec<bool> {
    let mut inside = vec![false; parents.len()];
    for i in 0..parents.len() {
        inside[i] = i == root || parents[i].is_some_and(|p| p < i && inside[p]);
    }
    inside
}

/// Appends a copy of the limb rooted at `limb` (the node and everything below it), hung from
/// `attach` and turned by `angle` radians about the vertical.
///
/// - **Rest:** copy node k sits at `rest[attach] + s + R·(rest[k] − rest[p])`, where p is the
///   limb's parent, R the turn and s the vertical step from `attach`'s height to p's. So the
///   copy has the limb's shape and bone lengths and reaches as low as the limb does (a copied
///   leg stands on the floor). When s is not zero, a new node at `rest[attach] + s` (a hip)
///   carries the copy, so every new bone keeps its length in the pose too.
/// - **Pose:** copy node k sits at `posed[attach] + Q_a·s + Q_a·R·Q_p⁻¹·(posed[k] − posed[p])`,
///   where Q_p and Q_a are the [`local_rotation`]s of p and `attach` (without the limb). The
///   copy moves as the limb does relative to its parent's frame, carried by the frame it now
///   hangs from, and keeps the limb's posed bone lengths.
///
/// The copy takes the limb's name features (the hip takes `attach`'s); the mesh features no
/// longer describe the skeleton, so the sample loses them. The result is put back into the
/// normalised frame as in [`super::augment::rescale_bones`]. Returns whether it grafted: a
/// root limb, an `attach` inside the limb, an index out of range or a result over
/// [`MAX_GRAFTED_NODES`] leaves the sample untouched.
pub fn graft_limb(sample: &mut Sample, limb: usize, attach: usize, angle: f32) -> bool {
    let n = sample.rest.len();
    let Some(p) = sample.parents.get(limb).copied().flatten() else {
        return false;
    };
    let inside = subtree(&sample.parents, limb);
    let members: Vec<usize> = (0..n).filter(|&k| inside[k]).collect();
    if attach >= n || inside[attach] || n + members.len() + 1 > MAX_GRAFTED_NODES {
        return false;
    }
    let rest_before = sample.rest.clone();
    let posed = sample.posed();
    // The limb is left out of its parent's frame, or a bent limb would turn the frame it is
    // measured in and its copy would not bend as it does.
    let q_p = local_rotation(&sample.rest, &posed, &sample.parents, p, &inside);
    let q_a = local_rotation(&sample.rest, &posed, &sample.parents, attach, &inside);
    let turn = Quat::from_rotation_y(angle);
    let carry = q_a * turn * q_p.inverse();
    let step = Vec3::new(0.0, rest_before[p].y - rest_before[attach].y, 0.0);
    let mut rest = sample.rest.clone();
    let mut pose = posed;
    let (base_rest, base_pose) = (rest_before[attach] + step, pose[attach] + q_a * step);
    let mut hang = attach;
    if step.length() > HIP_MIN_STEP {
        hang = rest.len();
        rest.push(base_rest);
        pose.push(base_pose);
        sample.parents.push(Some(attach));
    }
    let mut copy_of = vec![usize::MAX; n];
    for &k in &members {
        copy_of[k] = rest.len();
        rest.push(base_rest + turn * (rest_before[k] - rest_before[p]));
        pose.push(base_pose + carry * (pose[k] - pose[p]));
        let parent = if k == limb {
            hang
        } else {
            // Inside the subtree, so its copy was pushed already.
            copy_of[sample.parents[k].expect("a subtree node below the limb has a parent")]
        };
        sample.parents.push(Some(parent));
    }
    if let Some(names) = sample.names.as_mut() {
        if hang != attach {
            names.push(names[attach]);
        }
        for &k in &members {
            names.push(names[k]);
        }
    }
    sample.mesh = None;
    renormalise(sample, &rest_before, rest, pose);
    true
}

/// Grafts a random limb ([`graft_limb`]): a subtree of at least 2 and at most a third of the
/// nodes (drawn in proportion to its size), hung half the time from its own parent, turned
/// 25°–60° to either side so it stands apart from the original, and otherwise from an
/// ancestor of that parent (a middle pair of legs, a tail on the hips), turned by up to 60°.
/// Returns whether it grafted.
pub fn random_graft(sample: &mut Sample, rng: &mut impl Rng) -> bool {
    let n = sample.rest.len();
    let mut size = vec![1usize; n];
    for i in (0..n).rev() {
        if let Some(p) = sample.parents[i].filter(|&p| p < i) {
            size[p] += size[i];
        }
    }
    let most = ((n as f32 * MAX_LIMB_SHARE) as usize).min(MAX_GRAFTED_NODES.saturating_sub(n));
    let limbs: Vec<usize> = (0..n)
        .filter(|&i| sample.parents[i].is_some() && (2..=most).contains(&size[i]))
        .collect();
    if limbs.is_empty() {
        return false;
    }
    // Drawn in proportion to its size, so whole legs and tails are picked more often than
    // the short chains inside them (a knee and foot, a finger).
    let total: usize = limbs.iter().map(|&l| size[l]).sum();
    let mut pick = rng.random_range(0..total);
    let mut limb = limbs[0];
    for &l in &limbs {
        if pick < size[l] {
            limb = l;
            break;
        }
        pick -= size[l];
    }
    let parent = sample.parents[limb].expect("limbs have parents");
    let mut ancestors = Vec::new();
    let mut at = sample.parents[parent];
    while let Some(a) = at.filter(|&a| a < n && ancestors.len() < n) {
        ancestors.push(a);
        at = sample.parents[a];
    }
    let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
    let (attach, angle) = if ancestors.is_empty() || rng.random::<bool>() {
        let angle = rng.random_range(25f32.to_radians()..=60f32.to_radians());
        (parent, side * angle)
    } else {
        let a = ancestors[rng.random_range(0..ancestors.len())];
        (a, side * rng.random_range(0.0..=60f32.to_radians()))
    };
    graft_limb(sample, limb, attach, angle)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::NAME_DIM;
    use rand::SeedableRng;

    /// A small quadruped: an arched spine 0–1–2 along Z, a leg of 2 bones under each end, and
    /// a tail.
    fn quadruped() -> Sample {
        let rest = vec![
            Vec3::new(0.0, 1.0, 0.0),  // 0 hips (root)
            Vec3::new(0.0, 1.2, 0.5),  // 1 spine (arched)
            Vec3::new(0.0, 1.0, 1.0),  // 2 chest
            Vec3::new(0.2, 0.5, 1.0),  // 3 front knee
            Vec3::new(0.2, 0.0, 1.0),  // 4 front foot
            Vec3::new(0.2, 0.5, 0.0),  // 5 hind knee
            Vec3::new(0.2, 0.0, 0.0),  // 6 hind foot
            Vec3::new(0.0, 1.1, -0.5), // 7 tail
            Vec3::new(0.0, 1.2, -1.0), // 8 tail tip
        ];
        let parents = vec![
            None,
            Some(0),
            Some(1),
            Some(2),
            Some(3),
            Some(0),
            Some(5),
            Some(0),
            Some(7),
        ];
        Sample {
            offsets: vec![Vec3::ZERO; rest.len()],
            names: Some((0..rest.len()).map(|i| [i as f32; NAME_DIM]).collect()),
            mesh: Some(vec![[1.0; crate::features::MESH_DIM]; rest.len()]),
            rest,
            parents,
        }
    }

    /// The quadruped with its front leg bent and the whole body then turned about the vertical
    /// through the hips by `yaw` (a rigid motion, so every local frame turns with it).
    fn posed(yaw: f32) -> Sample {
        let mut s = quadruped();
        let posed: Vec<Vec3> = s
            .rest
            .iter()
            .enumerate()
            .map(|(i, r)| match i {
                3 => *r + Vec3::new(0.0, 0.1, 0.3),
                4 => Vec3::new(0.2, 0.3, 1.7), // the foot bone keeps its length 0.5
                _ => *r,
            })
            .collect();
        let turn = Quat::from_rotation_y(yaw);
        let pivot = posed[0];
        for ((o, p), r) in s.offsets.iter_mut().zip(&posed).zip(&s.rest) {
            *o = pivot + turn * (*p - pivot) - *r;
        }
        s
    }

    fn bone_lengths(points: &[Vec3], parents: &[Option<usize>]) -> Vec<f32> {
        parents
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|p| points[i].distance(points[p])))
            .collect()
    }

    #[test]
    fn a_graft_at_rest_copies_the_limb_and_stays_at_rest() {
        // On its own parent: the copy hangs straight from the chest, turned.
        let mut s = quadruped();
        assert!(graft_limb(&mut s, 3, 2, 0.6));
        assert_eq!(s.rest.len(), 11);
        assert_eq!(&s.parents[9..], &[Some(2), Some(9)]);
        assert!(
            s.parents
                .iter()
                .enumerate()
                .all(|(i, p)| p.is_none_or(|p| p < i))
        );
        assert!(
            s.offsets.iter().all(|o| o.length() < 1e-6),
            "{:?}",
            s.offsets
        );
        assert!(s.mesh.is_none(), "the mesh features no longer fit");
        let names = s.names.as_ref().unwrap();
        assert_eq!((names.len(), names[9][0], names[10][0]), (11, 3.0, 4.0));
        // The same bone lengths (nodes 9 and 10 against 3 and 4; the bone list skips the
        // root), the foot on the floor beside the original one, not on it.
        let bones = bone_lengths(&s.rest, &s.parents);
        assert!((bones[8] - bones[2]).abs() < 1e-5, "{bones:?}");
        assert!((bones[9] - bones[3]).abs() < 1e-5, "{bones:?}");
        assert!((s.rest[10].y - s.rest[4].y).abs() < 1e-6);
        assert!(s.rest[10].distance(s.rest[4]) > 0.05);

        // On an ancestor at another height (the arched spine): a hip node steps down to the
        // chest's height, so the copied leg reaches the floor as the original does.
        let mut s = quadruped();
        assert!(graft_limb(&mut s, 3, 1, 0.0));
        assert_eq!(s.rest.len(), 12);
        assert_eq!(&s.parents[9..], &[Some(1), Some(9), Some(10)]);
        assert!(
            s.offsets.iter().all(|o| o.length() < 1e-6),
            "{:?}",
            s.offsets
        );
        assert!(
            (s.rest[9].y - s.rest[2].y).abs() < 1e-6,
            "the hip is at the chest's height"
        );
        assert!(
            (s.rest[11].y - s.rest[4].y).abs() < 1e-6,
            "the copied foot on the floor"
        );
        let (copy, leg) = (s.rest[11] - s.rest[9], s.rest[4] - s.rest[2]);
        assert!((copy - leg).length() < 1e-5, "{copy} vs {leg}");
        assert_eq!(
            s.names.as_ref().unwrap()[9][0],
            1.0,
            "the hip takes the spine's names"
        );
    }

    #[test]
    fn the_copy_keeps_its_bones_and_turns_with_the_body() {
        for (attach, first) in [(2usize, 9usize), (1, 9)] {
            for turn in [0.0f32, 0.7, -1.9] {
                let mut a = posed(turn);
                assert!(graft_limb(&mut a, 3, attach, 0.5));
                let n = a.rest.len();
                // Every new bone keeps its rest length in the pose (up to f32 rounding).
                let (rest, pose) = (
                    bone_lengths(&a.rest, &a.parents),
                    bone_lengths(&a.posed(), &a.parents),
                );
                for b in first - 1..n - 1 {
                    assert!(
                        (rest[b] - pose[b]).abs() < 1e-5,
                        "attach {attach}: bone {b}"
                    );
                }
                // The same graft on the unturned pose, then turned: the copy rides on the body.
                let mut b = posed(0.0);
                assert!(graft_limb(&mut b, 3, attach, 0.5));
                let q = Quat::from_rotation_y(turn);
                let (pa, pb) = (a.posed(), b.posed());
                for k in first..n {
                    let (u, v) = (pa[k] - pa[0], q * (pb[k] - pb[0]));
                    assert!((u - v).length() < 1e-4, "turn {turn}: node {k} {u} vs {v}");
                }
            }
        }
    }

    #[test]
    fn the_copy_moves_its_own_way_with_the_limb() {
        // The front leg is bent; its copy is bent the same way, not left at rest, whether it
        // hangs from the chest or from a hip under the spine.
        for (attach, foot) in [(2usize, 10usize), (1, 11)] {
            let mut s = posed(0.0);
            assert!(graft_limb(&mut s, 3, attach, 0.0));
            assert!(s.offsets[foot].length() > 0.1, "{}", s.offsets[foot]);
            assert!((s.offsets[foot] - s.offsets[4]).length() < 1e-4);
        }
    }

    #[test]
    fn bad_grafts_leave_the_sample_as_it_was() {
        for (limb, attach) in [(0, 1), (3, 4), (3, 3), (3, 99), (99, 1)] {
            let mut s = posed(0.3);
            assert!(!graft_limb(&mut s, limb, attach, 0.2), "{limb} on {attach}");
            assert_eq!(s, posed(0.3));
        }
    }

    #[test]
    fn random_grafts_are_reproducible_and_valid() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut sizes = std::collections::BTreeSet::new();
        for _ in 0..50 {
            let mut s = posed(0.4);
            let before = bone_lengths(&s.posed(), &s.parents).len();
            assert!(random_graft(&mut s, &mut rng));
            let n = s.rest.len();
            sizes.insert(n);
            assert!(
                n > 9 && n <= 9 + 4,
                "a limb of 2–3 nodes and maybe a hip, got {n}"
            );
            assert_eq!((s.offsets.len(), s.parents.len()), (n, n));
            assert!(
                s.parents
                    .iter()
                    .enumerate()
                    .all(|(i, p)| p.is_none_or(|p| p < i))
            );
            assert!(bone_lengths(&s.posed(), &s.parents).len() > before);
        }
        assert!(sizes.len() > 1, "different limbs are drawn: {sizes:?}");
        let draw = |seed| {
            let mut s = posed(0.4);
            random_graft(&mut s, &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
            s
        };
        assert_eq!(draw(9), draw(9));
    }

    #[test]
    fn augment_grafts_at_its_rate_and_not_without_it() {
        use crate::data::augment::{AugmentOptions, augment};
        let opts = |graft: f32| AugmentOptions {
            yaw: false,
            drop_leaves: 0.0,
            insert_mid: 0.0,
            graft,
            ..AugmentOptions::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let grown = (0..200)
            .filter(|_| {
                let mut s = posed(0.2);
                augment(&mut s, &opts(0.3), None, &mut rng);
                s.rest.len() > 9
            })
            .count();
        assert!((35..=85).contains(&grown), "{grown} of 200 grafted at 0.3");
        let mut s = posed(0.2);
        augment(&mut s, &opts(0.0), None, &mut rng);
        assert_eq!(s, posed(0.2));
    }
}
