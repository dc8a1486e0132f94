//! The model's normalised frame and the paper's static-clip filter (DESIGN.md §2).
//!
//! The normalised frame is model-internal: origin at the rest root's (x, z) with y = 0 at the
//! floor (the rest mesh's minimum y), scaled so the rest mesh's bounding-box diagonal is 1.
//! Every pose that crosses an API stays in the scene frame; convert at the model's edge.

use glam::Vec3;
use thiserror::Error;

use super::types::Rig;

/// The paper's static-clip threshold on the RMS joint displacement against the first frame, in
/// normalised units (bounding-box diagonal = 1).
pub const STATIC_RMS_THRESHOLD: f32 = 0.0015;

/// A clip is static when at least this percentage of its frames lie below
/// [`STATIC_RMS_THRESHOLD`] (an integer, so "9 of 10 frames" is exactly 90%).
pub const STATIC_FRAME_PERCENT: usize = 90;

/// A bounding-box diagonal at or below this (in scene units) has no usable scale; the
/// normaliser then keeps scale 1.
pub const MIN_DIAGONAL: f32 = 1e-12;

/// Why a normalisation helper refused its input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum NormalizeError {
    /// A frame has a different joint count from the frame it is compared with.
    #[error("frame {frame}: {got} joints, expected {expected}")]
    FrameLength {
        /// Index of the frame.
        frame: usize,
        /// Joint count it should have.
        expected: usize,
        /// Joint count it has.
        got: usize,
    },
    /// The root index is outside a frame.
    #[error("frame {frame}: root joint {root} out of range ({joints} joints)")]
    RootOutOfRange {
        /// Index of the frame.
        frame: usize,
        /// The root index given.
        root: usize,
        /// Joint count of the frame.
        joints: usize,
    },
}

/// Maps scene-frame positions into the model's normalised frame and back:
/// `model = (scene − origin) · scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalizer {
    /// Scene-frame point that becomes the normalised origin: (rest root x, floor y, rest root z).
    pub origin: Vec3,
    /// Factor from scene units to normalised units: 1 / rest bounding-box diagonal.
    pub scale: f32,
}

/// Axis-aligned bounds of a point set, or `None` when it is empty.
fn bounds(points: impl Iterator<Item = Vec3>) -> Option<(Vec3, Vec3)> {
    points.fold(None, |acc, p| match acc {
        None => Some((p, p)),
        Some((lo, hi)) => Some((lo.min(p), hi.max(p))),
    })
}

impl Normalizer {
    /// The normaliser of a rig's rest pose.
    ///
    /// - Root: the first model node without a node parent (the first joint if the rig has no
    ///   nodes; the scene origin if it has no joints).
    /// - Floor and scale come from the rest mesh's bounding box. A skeleton-only rig (or an
    ///   empty mesh) uses the bounding box of its rest joint positions instead.
    /// - A degenerate box (diagonal ≤ [`MIN_DIAGONAL`], e.g. a one-joint skeleton) keeps scale 1.
    pub fn from_rig(rig: &Rig) -> Normalizer {
        let root = rig
            .nodes
            .iter()
            .zip(&rig.node_parents)
            .find(|(_, p)| p.is_none())
            .map(|(&j, _)| j)
            .or(if rig.joints.is_empty() { None } else { Some(0) })
            .and_then(|j| rig.joints.get(j))
            .map_or(Vec3::ZERO, |j| j.rest_position());
        let mesh_box = rig
            .mesh
            .as_ref()
            .and_then(|m| bounds(m.positions.iter().copied()));
        let the_box = mesh_box.or_else(|| bounds(rig.joints.iter().map(|j| j.rest_position())));
        let (floor, diagonal) = match the_box {
            Some((lo, hi)) => (lo.y, (hi - lo).length()),
            None => (root.y, 0.0),
        };
        let scale = if diagonal.is_finite() && diagonal > MIN_DIAGONAL {
            1.0 / diagonal
        } else {
            1.0
        };
        let floor = if floor.is_finite() { floor } else { 0.0 };
        Normalizer {
            origin: Vec3::new(root.x, floor, root.z),
            scale,
        }
    }

    /// Scene frame → normalised frame.
    pub fn to_model(&self, p: Vec3) -> Vec3 {
        (p - self.origin) * self.scale
    }

    /// Normalised frame → scene frame.
    pub fn from_model(&self, q: Vec3) -> Vec3 {
        q / self.scale + self.origin
    }

    /// [`Self::to_model`] over a slice.
    pub fn to_model_slice(&self, points: &[Vec3]) -> Vec<Vec3> {
        points.iter().map(|&p| self.to_model(p)).collect()
    }

    /// [`Self::from_model`] over a slice.
    pub fn from_model_slice(&self, points: &[Vec3]) -> Vec<Vec3> {
        points.iter().map(|&q| self.from_model(q)).collect()
    }
}

/// Drops the root's horizontal motion (DESIGN.md §2): in every frame, subtracts the root's
/// (x, z) displacement from `rest_root` from all joints, keeping its vertical displacement.
/// `frames[f][root]` is the root; `rest_root` must be in the same frame as `frames`.
pub fn remove_root_horizontal_motion(
    frames: &mut [Vec<Vec3>],
    root: usize,
    rest_root: Vec3,
) -> Result<(), NormalizeError> {
    for (f, frame) in frames.iter_mut().enumerate() {
        let Some(&r) = frame.get(root) else {
            return Err(NormalizeError::RootOutOfRange {
                frame: f,
                root,
                joints: frame.len(),
            });
        };
        let d = r - rest_root;
        let shift = Vec3::new(d.x, 0.0, d.z);
        for p in frame.iter_mut() {
            *p -= shift;
        }
    }
    Ok(())
}

/// Root-mean-square joint displacement of `frame` against `first`:
/// `sqrt(mean_j |frame_j − first_j|²)`. Zero for empty frames.
pub fn rms_displacement(frame: &[Vec3], first: &[Vec3]) -> Result<f32, NormalizeError> {
    if frame.len() != first.len() {
        return Err(NormalizeError::FrameLength {
            frame: 0,
            expected: first.len(),
            got: frame.len(),
        });
    }
    if frame.is_empty() {
        return Ok(0.0);
    }
    let sum: f64 = frame
        .iter()
        .zip(first)
        .map(|(a, b)| f64::from((*a - *b).length_squared()))
        .sum();
    Ok((sum / frame.len() as f64).sqrt() as f32)
}

/// The paper's static-clip filter: a clip (frames in normalised units) is static when at least
/// [`STATIC_FRAME_PERCENT`] % of its frames have an RMS displacement against the first frame
/// below [`STATIC_RMS_THRESHOLD`]. The first frame counts (its displacement is 0). An empty
/// clip is static: it shows no motion.
pub fn is_static_clip(frames_normalised: &[Vec<Vec3>]) -> Result<bool, NormalizeError> {
    let Some(first) = frames_normalised.first() else {
        return Ok(true);
    };
    let mut still = 0usize;
    for (f, frame) in frames_normalised.iter().enumerate() {
        let rms = rms_displacement(frame, first).map_err(|_| NormalizeError::FrameLength {
            frame: f,
            expected: first.len(),
            got: frame.len(),
        })?;
        if rms < STATIC_RMS_THRESHOLD {
            still += 1;
        }
    }
    Ok(still * 100 >= STATIC_FRAME_PERCENT * frames_normalised.len())
}
