//! The Pose JSON interchange format (DESIGN.md §2), written by every tool that hands poses to
//! people or other programs (`vips-sample`, `vips sample`):
//!
//! ```json
//! {"joints": [{"node": 12, "name": "Hips", "parent": null}, ...],
//!  "poses":  [[[x, y, z], ...one per joint...], ...one per pose...]}
//! ```
//!
//! Positions are world positions in the glTF scene frame, in the file's units. `joints` lists
//! every skin joint; `parent` is the glTF node index of the parent joint.

use glam::Vec3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rig::Rig;

/// One skin joint as named in Pose JSON.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PoseJoint {
    /// The joint's glTF node index.
    pub node: usize,
    /// The joint's name.
    pub name: String,
    /// The glTF node index of the parent joint, or `None` for a root.
    pub parent: Option<usize>,
}

/// A set of poses of one rig in the Pose JSON shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseJson {
    /// Every skin joint, in the rig's joint order.
    pub joints: Vec<PoseJoint>,
    /// Per pose, one `[x, y, z]` per joint, in `joints` order.
    pub poses: Vec<Vec<[f32; 3]>>,
}

/// Why a Pose JSON document does not fit a rig.
#[derive(Debug, Error)]
pub enum PoseJsonError {
    /// The document is not valid Pose JSON.
    #[error("pose json: {0}")]
    Parse(#[from] serde_json::Error),
    /// A pose has the wrong number of joints.
    #[error("poses[{pose}]: has {got} joints, the rig has {want}")]
    JointCount {
        /// Index of the offending pose.
        pose: usize,
        /// Joints in that pose.
        got: usize,
        /// Joints in the rig.
        want: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("poses[{pose}][{joint}]: coordinate is not finite")]
    NotFinite {
        /// Index of the offending pose.
        pose: usize,
        /// Index of the offending joint.
        joint: usize,
    },
}

impl PoseJson {
    /// Builds the document for `rig` from poses given per joint in `rig.joints` order.
    pub fn from_rig(rig: &Rig, poses: &[Vec<Vec3>]) -> PoseJson {
        let joints = rig
            .joints
            .iter()
            .map(|j| PoseJoint {
                node: j.node,
                name: j.name.clone(),
                parent: j.parent.map(|p| rig.joints[p].node),
            })
            .collect();
        let poses = poses
            .iter()
            .map(|p| p.iter().map(|v| v.to_array()).collect())
            .collect();
        PoseJson { joints, poses }
    }

    /// The poses as vectors, checked against a rig with `joint_count` joints.
    pub fn poses_for(&self, joint_count: usize) -> Result<Vec<Vec<Vec3>>, PoseJsonError> {
        self.poses
            .iter()
            .enumerate()
            .map(|(pi, pose)| {
                if pose.len() != joint_count {
                    return Err(PoseJsonError::JointCount {
                        pose: pi,
                        got: pose.len(),
                        want: joint_count,
                    });
                }
                pose.iter()
                    .enumerate()
                    .map(|(ji, p)| {
                        let v = Vec3::from_array(*p);
                        if v.is_finite() {
                            Ok(v)
                        } else {
                            Err(PoseJsonError::NotFinite {
                                pose: pi,
                                joint: ji,
                            })
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Parses a document.
    pub fn parse(text: &str) -> Result<PoseJson, PoseJsonError> {
        Ok(serde_json::from_str(text)?)
    }
}
