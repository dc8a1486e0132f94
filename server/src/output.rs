//! Turns the model's raw poses into the representations a request selected: raw or
//! bone-length-exact joint positions, glTF-local TRS, skinned vertices and an animated GLB.
//! Runs on a blocking thread, never on the model thread.

use glam::Vec3;
use models::rig::export::{ExportOptions, export_glb};
use models::rig::kinematics::solve_pose;
use models::rig::skinning::skin_vertices;
use models::rig::{Rig, Trs};

use crate::request::OutputSpec;

/// Why output rendering failed (the model's pose could not be turned into a representation).
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The model returned a pose of the wrong size.
    #[error("pose {index} has {got} positions, expected {want}")]
    PoseSize {
        /// Pose index.
        index: usize,
        /// Positions received.
        got: usize,
        /// Joints in the rig.
        want: usize,
    },
    /// Solving rotations from positions failed.
    #[error("solving pose {index}: {reason}")]
    Solve {
        /// Pose index.
        index: usize,
        /// The kinematics error.
        reason: String,
    },
    /// Writing the GLB failed.
    #[error("exporting the GLB: {0}")]
    Export(String),
}

/// One rendered pose.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderedPose {
    /// World joint positions.
    pub positions: Option<Vec<Vec3>>,
    /// glTF-local TRS per joint.
    pub local: Option<Vec<Trs>>,
    /// Skinned vertices.
    pub vertices: Option<Vec<Vec3>>,
}

/// Rendered poses and the optional GLB.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseOutputs {
    /// One entry per pose.
    pub poses: Vec<RenderedPose>,
    /// The animated GLB.
    pub glb: Option<Vec<u8>>,
}

/// Renders `poses` (one position per skin joint each, scene frame) as `spec` asks.
pub fn render(
    rig: &Rig,
    poses: Vec<Vec<Vec3>>,
    spec: &OutputSpec,
    clip_name: &str,
) -> Result<PoseOutputs, OutputError> {
    let mut out = PoseOutputs::default();
    let mut all_locals = Vec::new();
    for (index, raw) in poses.into_iter().enumerate() {
        if raw.len() != rig.joints.len() {
            return Err(OutputError::PoseSize {
                index,
                got: raw.len(),
                want: rig.joints.len(),
            });
        }
        if !spec.needs_solve() {
            out.poses.push(RenderedPose {
                positions: Some(raw),
                ..RenderedPose::default()
            });
            continue;
        }
        let node_positions: Vec<Vec3> = rig
            .nodes
            .iter()
            .filter_map(|&j| raw.get(j).copied())
            .collect();
        let solved = solve_pose(rig, &node_positions).map_err(|e| OutputError::Solve {
            index,
            reason: e.to_string(),
        })?;
        let positions = spec.positions.then(|| {
            if spec.bone_exact {
                solved.positions.clone()
            } else {
                raw
            }
        });
        let vertices = if spec.vertices {
            Some(
                skin_vertices(rig, &solved.world).map_err(|e| OutputError::Solve {
                    index,
                    reason: format!("skinning: {e}"),
                })?,
            )
        } else {
            None
        };
        if spec.glb {
            all_locals.push(solved.locals.clone());
        }
        out.poses.push(RenderedPose {
            positions,
            local: spec.local_trs.then_some(solved.locals),
            vertices,
        });
    }
    if spec.glb {
        let opts = ExportOptions {
            fps: spec.fps,
            clip_name: clip_name.to_string(),
        };
        out.glb = Some(
            export_glb(rig, &all_locals, &opts).map_err(|e| OutputError::Export(e.to_string()))?,
        );
    }
    Ok(out)
}
