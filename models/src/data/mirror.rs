//! Left–right mirroring: a pose augmentation that reflects a frame of a bilaterally symmetric
//! rig through its mid-plane and gives each node the reflected pose of its mirror partner.
//!
//! Why: a symmetric creature's mirror image is as plausible a pose as the frame itself (a
//! walk's right step is its left step reflected), so every such rig's articulation repertoire
//! doubles without a new skeleton or a made-up motion. The rest pose, the parents and the
//! features stay as they are, because the rest pose maps onto itself: only the frame's
//! offsets change, node by node.
//!
//! glTF assets face +Z with +Y up, and the normalised frame puts the root's vertical axis at
//! the origin, so the mid-plane of a symmetric rig is x = 0. A rig whose rest pose does not map
//! onto itself under x → −x (an asymmetric character, or one that faces another way) has no
//! mirror map and is left alone.

use glam::Vec3;

use super::augment::Sample;

/// How far (normalised units, the rest pose's bounding-box diagonal being 1) a reflected rest
/// node may land from its partner: the tolerance of the mirror-partner feature
/// ([`crate::features`]'s skeleton descriptors), so both agree on what symmetric means.
pub const MIRROR_MATCH_TOLERANCE: f32 = 0.01;

/// The reflection through the mid-plane x = 0.
fn reflect(p: Vec3) -> Vec3 {
    Vec3::new(-p.x, p.y, p.z)
}

/// The mirror partner of every node, when the rest pose maps onto itself under x → −x with
/// the tree kept: node `i` reflected lands within [`MIRROR_MATCH_TOLERANCE`] of `map[i]`, and
/// `map[i]`'s parent is the partner of `i`'s parent. Nodes on the mid-plane are their own
/// partners. `None` for an asymmetric rest pose, or one whose partners are ambiguous (two
/// siblings at one spot, which would break the one-to-one map).
pub fn mirror_map(rest: &[Vec3], parents: &[Option<usize>]) -> Option<Vec<usize>> {
    let n = rest.len();
    if n == 0 || parents.len() != n {
        return None;
    }
    let mut map: Vec<usize> = Vec::with_capacity(n);
    for i in 0..n {
        let target = reflect(rest[i]);
        // A parent precedes its child, so its partner is known; a root pairs with a root.
        let partner_parent = match parents[i] {
            Some(p) if p < i => Some(map[p]),
            Some(_) => return None,
            None => None,
        };
        let best = (0..n)
            .filter(|&j| parents[j] == partner_parent)
            .map(|j| (j, rest[j].distance(target)))
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        if best.1.is_nan() || best.1 > MIRROR_MATCH_TOLERANCE {
            return None;
        }
        map.push(best.0);
    }
    // The reflection is its own inverse, so the map must be too; that also makes it one to one.
    (0..n).all(|i| map[map[i]] == i).then_some(map)
}

/// Replaces `sample`'s frame with its mirror image under `map` ([`mirror_map`] of its rest
/// pose and parents): node `map[i]` takes node `i`'s posed position reflected. The rest pose,
/// parents and features are untouched.
pub fn mirror_frame(sample: &mut Sample, map: &[usize]) {
    let posed = sample.posed();
    let mut offsets = vec![Vec3::ZERO; posed.len()];
    for (i, p) in posed.iter().enumerate() {
        let j = map[i];
        offsets[j] = reflect(*p) - sample.rest[j];
    }
    sample.offsets = offsets;
}

/// A left–right symmetric test skeleton: a root on the mid-plane, a spine above it and a leg
/// to each side, each leg of two bones. Its mirror map is `[0, 1, 3, 2, 5, 4]`; node 4 is the
/// left foot and node 5 the right.
#[cfg(test)]
pub(crate) fn symmetric_test_rig() -> (Vec<Vec3>, Vec<Option<usize>>) {
    let rest = vec![
        Vec3::new(0.0, 0.5, 0.0),   // 0 root
        Vec3::new(0.0, 0.8, 0.0),   // 1 spine
        Vec3::new(0.2, 0.4, 0.0),   // 2 left hip
        Vec3::new(-0.2, 0.4, 0.0),  // 3 right hip
        Vec3::new(0.25, 0.0, 0.1),  // 4 left foot
        Vec3::new(-0.25, 0.0, 0.1), // 5 right foot
    ];
    let parents = vec![None, Some(0), Some(0), Some(0), Some(2), Some(3)];
    (rest, parents)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_symmetric_rig_pairs_its_sides_and_keeps_its_midline() {
        let (rest, parents) = symmetric_test_rig();
        assert_eq!(mirror_map(&rest, &parents), Some(vec![0, 1, 3, 2, 5, 4]));
    }

    #[test]
    fn an_asymmetric_rig_has_no_map() {
        let (mut rest, parents) = symmetric_test_rig();
        // One foot 0.05 further out than the other: five times the tolerance.
        rest[4].x += 0.05;
        assert_eq!(mirror_map(&rest, &parents), None);
    }

    #[test]
    fn partners_must_hang_from_partner_parents() {
        let (rest, mut parents) = symmetric_test_rig();
        // The right foot now hangs from the left hip: the positions reflect, the tree does not.
        parents[5] = Some(2);
        assert_eq!(mirror_map(&rest, &parents), None);
    }

    #[test]
    fn coincident_siblings_are_refused_rather_than_paired_twice() {
        let (mut rest, mut parents) = symmetric_test_rig();
        // A second node at the left foot's spot, under the same hip: the right foot would be
        // the reflection of both.
        rest.push(rest[4]);
        parents.push(Some(2));
        assert_eq!(mirror_map(&rest, &parents), None);
    }

    #[test]
    fn mirroring_swaps_the_sides_reflected_and_twice_is_the_identity() {
        let (rest, parents) = symmetric_test_rig();
        let map = mirror_map(&rest, &parents).unwrap();
        // The left foot steps forward and out, the spine leans right.
        let mut offsets = vec![Vec3::ZERO; rest.len()];
        offsets[4] = Vec3::new(0.05, 0.1, 0.2);
        offsets[1] = Vec3::new(-0.1, -0.02, 0.0);
        let original = Sample {
            rest: rest.clone(),
            parents,
            mesh: None,
            names: None,
            offsets,
        };
        let mut s = original.clone();
        mirror_frame(&mut s, &map);
        // The right foot now steps forward and out to its own side; the left one rests.
        assert!(s.offsets[5].distance(Vec3::new(-0.05, 0.1, 0.2)) < 1e-6);
        assert!(s.offsets[4].length() < 1e-6);
        // The spine leans left.
        assert!(s.offsets[1].distance(Vec3::new(0.1, -0.02, 0.0)) < 1e-6);
        // Every bone keeps its length.
        let posed_before = original.posed();
        let posed_after = s.posed();
        for (i, p) in original.parents.iter().enumerate() {
            if let Some(p) = p {
                let before = posed_before[i].distance(posed_before[*p]);
                let after = posed_after[map[i]].distance(posed_after[map[*p]]);
                assert!((before - after).abs() < 1e-6, "bone {i}");
            }
        }
        mirror_frame(&mut s, &map);
        for (a, b) in s.offsets.iter().zip(&original.offsets) {
            assert!(a.distance(*b) < 1e-6);
        }
    }
}
