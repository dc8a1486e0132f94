//! Skeleton descriptors per node: depth, subtree size, hops to the nearest leaf, bone length and
//! rest direction, degree, and a symmetry cue. Inputs are in the normalised frame.

use glam::Vec3;

/// Number of skeleton descriptor dimensions.
pub const SKELETON_DIM: usize = 13;

/// Offset of the rest bone direction (unit vector from the parent to this node, 3 dims; zero for
/// a root). Rotates with the character.
pub const BONE_DIRECTION: usize = 5;

/// Depth scale: depths and hop counts are divided by this so they stay near 1.
const HOP_SCALE: f32 = 10.0;

/// Two nodes are mirror partners when their heights, distances from the root's vertical axis
/// and bone lengths agree within this (normalised units), and depth and subtree size match.
const MIRROR_TOLERANCE: f32 = 0.01;

/// Skeleton descriptors of every node, `nodes × SKELETON_DIM`. Dimensions:
///
/// | dim | meaning |
/// |---|---|
/// | 0 | depth (hops from its root) / 10 |
/// | 1 | depth / the rig's maximum depth (0 for a one-level rig) |
/// | 2 | subtree size (itself included) / node count |
/// | 3 | hops down to the nearest leaf / 10 |
/// | 4 | rest bone length (distance to the parent; 0 for a root) |
/// | 5–7 | rest bone direction, unit (parent → node; 0 for a root) |
/// | 8 | number of children / 4 |
/// | 9 | 1 for a leaf |
/// | 10 | 1 for a root |
/// | 11 | 1 when a mirror partner exists (same depth, subtree size, height, axis distance, bone length) |
/// | 12 | horizontal distance from the first root's vertical axis |
///
/// `parents[i] < i` is assumed (the rig's nodes are topologically sorted); a parent index that
/// breaks it is treated as a root so the function cannot loop or panic.
pub fn skeleton_features(rest: &[Vec3], parents: &[Option<usize>]) -> Vec<[f32; SKELETON_DIM]> {
    let n = rest.len();
    let parent = |i: usize| parents.get(i).copied().flatten().filter(|&p| p < i);
    let mut depth = vec![0usize; n];
    let mut children = vec![0usize; n];
    for i in 0..n {
        if let Some(p) = parent(i) {
            depth[i] = depth[p] + 1;
            children[p] += 1;
        }
    }
    // Children come after parents, so one reverse sweep accumulates subtree sizes and the hop
    // count down to the nearest leaf.
    let mut subtree = vec![1usize; n];
    let mut to_leaf = vec![usize::MAX; n];
    for i in (0..n).rev() {
        if children[i] == 0 {
            to_leaf[i] = 0;
        }
        if let Some(p) = parent(i) {
            subtree[p] += subtree[i];
            to_leaf[p] = to_leaf[p].min(to_leaf[i].saturating_add(1));
        }
    }
    let max_depth = depth.iter().copied().max().unwrap_or(0);
    let root_axis = (0..n)
        .find(|&i| parent(i).is_none())
        .map_or(Vec3::ZERO, |r| rest[r]);
    let axis_dist: Vec<f32> = rest
        .iter()
        .map(|p| ((p.x - root_axis.x).powi(2) + (p.z - root_axis.z).powi(2)).sqrt())
        .collect();
    let bone: Vec<Vec3> = (0..n)
        .map(|i| parent(i).map_or(Vec3::ZERO, |p| rest[i] - rest[p]))
        .collect();
    let has_mirror = |i: usize| {
        (0..n).any(|j| {
            j != i
                && depth[j] == depth[i]
                && subtree[j] == subtree[i]
                && (rest[j].y - rest[i].y).abs() < MIRROR_TOLERANCE
                && (axis_dist[j] - axis_dist[i]).abs() < MIRROR_TOLERANCE
                && (bone[j].length() - bone[i].length()).abs() < MIRROR_TOLERANCE
                // A true partner sits elsewhere, not on top of this node.
                && rest[j].distance(rest[i]) > MIRROR_TOLERANCE
        })
    };
    (0..n)
        .map(|i| {
            let dir = bone[i].normalize_or_zero();
            [
                depth[i] as f32 / HOP_SCALE,
                if max_depth > 0 {
                    depth[i] as f32 / max_depth as f32
                } else {
                    0.0
                },
                subtree[i] as f32 / n as f32,
                to_leaf[i] as f32 / HOP_SCALE,
                bone[i].length(),
                dir.x,
                dir.y,
                dir.z,
                children[i] as f32 / 4.0,
                (children[i] == 0) as u8 as f32,
                parent(i).is_none() as u8 as f32,
                has_mirror(i) as u8 as f32,
                axis_dist[i],
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn y_rig() -> (Vec<Vec3>, Vec<Option<usize>>) {
        // root — spine — two mirrored arms.
        let rest = vec![
            Vec3::new(0.0, 0.5, 0.0),
            Vec3::new(0.0, 0.7, 0.0),
            Vec3::new(0.2, 0.7, 0.0),
            Vec3::new(-0.2, 0.7, 0.0),
        ];
        (rest, vec![None, Some(0), Some(1), Some(1)])
    }

    #[test]
    fn topology_counts() {
        let (rest, parents) = y_rig();
        let f = skeleton_features(&rest, &parents);
        assert_eq!(f[0][2], 1.0, "root subtree is the whole rig");
        assert_eq!(f[1][8], 0.5, "spine has two children");
        assert_eq!(f[0][3], 0.2, "two hops from root to a leaf");
        assert_eq!(f[2][9], 1.0);
        assert_eq!(f[0][10], 1.0);
        assert!((f[2][4] - 0.2).abs() < 1e-6);
        assert_eq!(f[2][11], 1.0, "left arm mirrors right arm");
        assert_eq!(f[1][11], 0.0, "spine has no partner");
    }

    #[test]
    fn translation_and_yaw_invariant_scalars() {
        let (rest, parents) = y_rig();
        let q = glam::Quat::from_rotation_y(1.1);
        let moved: Vec<Vec3> = rest
            .iter()
            .map(|p| q * *p + Vec3::new(0.0, 0.0, 0.0))
            .collect();
        let a = skeleton_features(&rest, &parents);
        let b = skeleton_features(&moved, &parents);
        for (fa, fb) in a.iter().zip(&b) {
            for d in (0..SKELETON_DIM).filter(|d| !(BONE_DIRECTION..BONE_DIRECTION + 3).contains(d))
            {
                assert!(
                    (fa[d] - fb[d]).abs() < 1e-5,
                    "dim {d}: {} vs {}",
                    fa[d],
                    fb[d]
                );
            }
        }
    }

    #[test]
    fn bad_parent_is_a_root_not_a_panic() {
        let rest = vec![Vec3::ZERO, Vec3::ONE];
        let f = skeleton_features(&rest, &[Some(1), Some(7)]);
        assert_eq!(f[0][10], 1.0);
        assert_eq!(f[1][10], 1.0);
    }
}
