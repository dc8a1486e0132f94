//! Conversions between the service's messages and the Pose JSON of DESIGN.md §2
//! ([`models::pose_json::PoseJson`], the one definition every tool shares).

use models::pose_json::{PoseJoint, PoseJson};

use crate::{ClientError, pb};

/// The Pose JSON of `poses` (their positions) on the rig `info` describes.
pub fn to_pose_json(info: &pb::RigInfo, poses: &[pb::PoseOutput]) -> PoseJson {
    PoseJson {
        joints: info
            .joints
            .iter()
            .map(|j| PoseJoint {
                node: j.node as usize,
                name: j.name.clone(),
                parent: j.parent_node.map(|p| p as usize),
            })
            .collect(),
        poses: poses
            .iter()
            .map(|p| p.positions.iter().map(|v| [v.x, v.y, v.z]).collect())
            .collect(),
    }
}

/// Reads poses from Pose JSON onto the rig's joint order, matching joints by glTF node index
/// (so a file written for the same rig in another joint order still fits).
pub fn poses_from_json(info: &pb::RigInfo, json: &PoseJson) -> Result<Vec<pb::Pose>, ClientError> {
    // Column in the file of each rig joint.
    let columns = info
        .joints
        .iter()
        .map(|j| {
            json.joints
                .iter()
                .position(|f| f.node == j.node as usize)
                .ok_or_else(|| {
                    ClientError::Usage(format!(
                        "pose file has no joint with node {} ({}) of this rig",
                        j.node, j.name
                    ))
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    json.poses
        .iter()
        .enumerate()
        .map(|(i, pose)| {
            let positions = columns
                .iter()
                .map(|&c| {
                    pose.get(c)
                        .map(|p| pb::Vec3 {
                            x: p[0],
                            y: p[1],
                            z: p[2],
                        })
                        .ok_or_else(|| {
                            ClientError::Usage(format!(
                                "pose {i} has {} positions; its joint list has {}",
                                pose.len(),
                                json.joints.len()
                            ))
                        })
                })
                .collect::<Result<Vec<_>, _>>()?;
            Ok(pb::Pose { positions })
        })
        .collect()
}
