//! Plain positional IK from the rest pose (FABRIK, Aristidou & Lasenby 2011), the reference
//! that the model's ProjectEdit must beat (DESIGN.md §6, "edit quality").

use glam::{DQuat, DVec3};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::EvalError;
use super::check;

/// Largest iteration count [`fabrik`] accepts.
pub const MAX_FABRIK_ITERS: usize = 10_000;

/// [`fabrik`] stops early once every target is within this distance (normalised units).
pub const FABRIK_TOL: f64 = 1e-6;

/// Solves multi-target FABRIK on the node skeleton, starting from the rest pose, and returns
/// the posed node positions. Bone lengths are preserved exactly (up to f32 rounding).
///
/// - **Chains.** Each target `(joint, position)` drags the chain from its joint up to its root.
///   The *active* nodes are the targeted joints and all their ancestors; every root stays at
///   its rest position.
/// - **One iteration** is a backward pass (children before parents) and a forward pass.
///   Backward: a targeted node jumps to its target; any other active node is placed at the
///   centroid of the positions its active children propose for it (each child proposes the
///   point at its bone length from itself, towards the parent's current position). This
///   centroid is the multi-end-effector *sub-base* rule of Aristidou & Lasenby, applied at
///   every branching node. A targeted node that is also a sub-base (targets below it) obeys its
///   own target. Forward: from the roots outwards, each active node is put back at its rest
///   bone length from its parent, along its current direction.
/// - **Stopping.** After `iters` iterations, or once every target is within [`FABRIK_TOL`].
///   Unreachable targets leave their chains stretched towards them; a target on a root is never
///   met (roots are fixed).
/// - **Unconstrained subtrees** (nodes that are not active) follow rigidly. Every node gets a
///   world rotation: a root keeps the identity (roots are fixed in position *and* orientation,
///   so dragging a hand does not swing the legs about the hips); a non-root node with active
///   children takes the swing rotation that maps the mean of its active children's rest
///   offsets onto the mean of their solved offsets (the first active child alone when a mean
///   vanishes); any other node inherits its parent's rotation. An inactive node then sits at
///   its rest offset from its parent, turned by the parent's rotation.
///
/// Errors if the skeleton is invalid, a target joint is out of range or repeated, a target
/// position is not finite, or `iters` exceeds [`MAX_FABRIK_ITERS`]. No targets (or `iters` = 0)
/// gives the rest pose.
pub fn fabrik(
    rest: &[[f32; 3]],
    parents: &[Option<usize>],
    targets: &[(usize, [f32; 3])],
    iters: usize,
) -> Result<Vec<[f32; 3]>, EvalError> {
    check::skeleton(rest, parents)?;
    if iters > MAX_FABRIK_ITERS {
        return Err(EvalError::BadParameter {
            what: "iters",
            problem: format!("{iters} exceeds {MAX_FABRIK_ITERS}"),
        });
    }
    let n = rest.len();
    let mut target_of: Vec<Option<DVec3>> = vec![None; n];
    for (index, &(joint, position)) in targets.iter().enumerate() {
        let slot = target_of.get_mut(joint).ok_or(EvalError::OutOfRange {
            what: "targets",
            index,
            value: joint,
            len: n,
        })?;
        if slot.is_some() {
            return Err(EvalError::Duplicate {
                what: "targets",
                index,
                joint,
            });
        }
        if position.iter().any(|x| !x.is_finite()) {
            return Err(EvalError::NonFinite {
                what: "targets",
                index,
            });
        }
        *slot = Some(DVec3::from(position.map(f64::from)));
    }

    let skel = Skeleton::new(rest, parents, &target_of);
    let mut pos = skel.rest.clone();
    for _ in 0..iters {
        if skel.converged(&pos, &target_of) {
            break;
        }
        skel.backward(&mut pos, &target_of);
        skel.forward(&mut pos);
    }
    skel.place_inactive(&mut pos);
    Ok(pos.iter().map(|p| p.as_vec3().to_array()).collect())
}

/// Picks `k` distinct handle joints for an edit test and returns them with their positions in
/// `pose` (the held-out ground-truth pose), as targets for [`fabrik`] or ProjectEdit.
///
/// End effectors (nodes without children) come first, in a seeded random order, since those
/// are what users drag; if the rig has fewer than `k` of them, other non-root nodes (also
/// shuffled) fill up. Roots are never picked: both solvers keep them fixed.
///
/// Errors if the skeleton or `pose` is invalid, `k` is 0, or the rig has fewer than `k`
/// non-root nodes.
pub fn edit_targets(
    pose: &[[f32; 3]],
    parents: &[Option<usize>],
    k: usize,
    seed: u64,
) -> Result<Vec<(usize, [f32; 3])>, EvalError> {
    check::skeleton(pose, parents)?;
    let mut has_child = vec![false; parents.len()];
    for p in parents.iter().flatten() {
        has_child[*p] = true;
    }
    let non_root = |i: &usize| parents[*i].is_some();
    let mut leaves: Vec<usize> = (0..parents.len())
        .filter(non_root)
        .filter(|&i| !has_child[i])
        .collect();
    let mut inner: Vec<usize> = (0..parents.len())
        .filter(non_root)
        .filter(|&i| has_child[i])
        .collect();
    if k == 0 || k > leaves.len() + inner.len() {
        return Err(EvalError::BadParameter {
            what: "k",
            problem: format!(
                "{k} handles requested; the rig has {} non-root nodes",
                leaves.len() + inner.len()
            ),
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    leaves.shuffle(&mut rng);
    inner.shuffle(&mut rng);
    Ok(leaves
        .into_iter()
        .chain(inner)
        .take(k)
        .map(|j| (j, pose[j]))
        .collect())
}

/// The node skeleton in f64 with the per-solve bookkeeping FABRIK needs.
struct Skeleton<'a> {
    parents: &'a [Option<usize>],
    rest: Vec<DVec3>,
    /// Rest length of the bone from each node's parent to it (0 for roots).
    len: Vec<f64>,
    /// Whether each node is targeted or an ancestor of a targeted node.
    active: Vec<bool>,
    /// Each node's active children.
    active_children: Vec<Vec<usize>>,
}

impl<'a> Skeleton<'a> {
    fn new(rest: &[[f32; 3]], parents: &'a [Option<usize>], target_of: &[Option<DVec3>]) -> Self {
        let n = rest.len();
        let rest: Vec<DVec3> = rest.iter().map(|r| DVec3::from(r.map(f64::from))).collect();
        let len = parents
            .iter()
            .enumerate()
            .map(|(i, p)| p.map_or(0.0, |p| rest[i].distance(rest[p])))
            .collect();
        // Parents precede children, so a reverse sweep marks every ancestor of a target.
        let mut active: Vec<bool> = target_of.iter().map(Option::is_some).collect();
        for i in (0..n).rev() {
            if let (true, Some(p)) = (active[i], parents[i]) {
                active[p] = true;
            }
        }
        let mut active_children = vec![Vec::new(); n];
        for (i, p) in parents.iter().enumerate() {
            if let (true, Some(p)) = (active[i], *p) {
                active_children[p].push(i);
            }
        }
        Skeleton {
            parents,
            rest,
            len,
            active,
            active_children,
        }
    }

    /// Whether every target is met within [`FABRIK_TOL`].
    fn converged(&self, pos: &[DVec3], target_of: &[Option<DVec3>]) -> bool {
        target_of
            .iter()
            .zip(pos)
            .zip(self.parents)
            // A target on a (fixed) root can never be met; do not wait for it.
            .filter(|&(_, parent)| parent.is_some())
            .all(|((t, p), _)| t.is_none_or(|t| t.distance(*p) <= FABRIK_TOL))
    }

    /// FABRIK's backward (forward-reaching, in the paper's words) pass.
    fn backward(&self, pos: &mut [DVec3], target_of: &[Option<DVec3>]) {
        for i in (0..pos.len()).rev() {
            if !self.active[i] || self.parents[i].is_none() {
                continue;
            }
            pos[i] = match target_of[i] {
                Some(t) => t,
                None => {
                    let kids = &self.active_children[i];
                    let sum: DVec3 = kids
                        .iter()
                        .map(|&c| {
                            let dir = unit_or(pos[i] - pos[c], self.rest[i] - self.rest[c]);
                            pos[c] + dir * self.len[c]
                        })
                        .sum();
                    // Active non-targeted nodes always have an active child.
                    sum / kids.len().max(1) as f64
                }
            };
        }
    }

    /// FABRIK's forward (backward-reaching) pass: roots at rest, bones back to rest length.
    fn forward(&self, pos: &mut [DVec3]) {
        for i in 0..pos.len() {
            if !self.active[i] {
                continue;
            }
            pos[i] = match self.parents[i] {
                None => self.rest[i],
                Some(p) => {
                    let dir = unit_or(pos[i] - pos[p], self.rest[i] - self.rest[p]);
                    pos[p] + dir * self.len[i]
                }
            };
        }
    }

    /// Places the nodes off every target chain rigidly (see [`fabrik`]'s docs).
    fn place_inactive(&self, pos: &mut [DVec3]) {
        // Roots keep the identity; parents precede children, so rot[p] is final when read.
        let mut rot = vec![DQuat::IDENTITY; pos.len()];
        for i in 0..pos.len() {
            let Some(p) = self.parents[i] else { continue };
            if !self.active[i] {
                pos[i] = pos[p] + rot[p] * (self.rest[i] - self.rest[p]);
            }
            rot[i] = self.swing(i, pos).unwrap_or(rot[p]);
        }
    }

    /// The world swing of node `i` from its active children's rest offsets to their solved
    /// offsets; `None` when it has no active children or the offsets are degenerate.
    fn swing(&self, i: usize, pos: &[DVec3]) -> Option<DQuat> {
        let kids = &self.active_children[i];
        let first = *kids.first()?;
        let mean_rest: DVec3 = kids.iter().map(|&c| self.rest[c] - self.rest[i]).sum();
        let mean_now: DVec3 = kids.iter().map(|&c| pos[c] - pos[i]).sum();
        let (from, to) = if mean_rest.length() > 1e-9 && mean_now.length() > 1e-9 {
            (mean_rest, mean_now)
        } else {
            (self.rest[first] - self.rest[i], pos[first] - pos[i])
        };
        let (from, to) = (from.try_normalize()?, to.try_normalize()?);
        Some(DQuat::from_rotation_arc(from, to))
    }
}

/// `d` normalised, or `fallback` normalised (zero if that is zero too) when `d` vanishes:
/// coincident joints keep their rest bone direction.
fn unit_or(d: DVec3, fallback: DVec3) -> DVec3 {
    let l = d.length();
    if l > 1e-12 {
        d / l
    } else {
        fallback.normalize_or_zero()
    }
}
