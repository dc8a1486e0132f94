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

#[cfg(test)]
mod tests {
    use super::*;
    use models::rig::import::{ImportOptions, import_rig};
    use models::rig::procedural::{Creature, build};

    fn spec(
        positions: bool,
        bone_exact: bool,
        local_trs: bool,
        vertices: bool,
        glb: bool,
    ) -> OutputSpec {
        OutputSpec {
            positions,
            bone_exact,
            local_trs,
            vertices,
            glb,
            fps: 30.0,
        }
    }

    /// A pose with every joint pushed off its rest position (bones stretched), so the
    /// bone-length-exact solve has something to fix.
    fn stretched(rig: &Rig) -> Vec<Vec3> {
        rig.joints
            .iter()
            .enumerate()
            .map(|(i, j)| j.rest_position() * 1.1 + Vec3::new(0.01 * i as f32, 0.0, 0.0))
            .collect()
    }

    #[test]
    fn raw_positions_pass_through_untouched() {
        let rig = build(Creature::Biped, 0).rig;
        let pose = stretched(&rig);
        let out = render(
            &rig,
            vec![pose.clone()],
            &spec(true, false, false, false, false),
            "t",
        )
        .unwrap();
        assert_eq!(out.poses[0].positions.as_ref().unwrap(), &pose);
        assert!(out.poses[0].local.is_none() && out.glb.is_none());
    }

    #[test]
    fn bone_exact_outputs_keep_rest_bone_lengths() {
        let rig = build(Creature::Quadruped, 3).rig;
        let pose = stretched(&rig);
        let out = render(&rig, vec![pose], &spec(true, true, true, true, true), "t").unwrap();
        let p = &out.poses[0];
        let positions = p.positions.as_ref().unwrap();
        for (i, j) in rig.joints.iter().enumerate() {
            let Some(parent) = j.parent else { continue };
            // A root model node under an unweighted joint is placed freely (DESIGN.md §2).
            if j.is_node && !rig.joints[parent].is_node {
                continue;
            }
            let rest = j
                .rest_position()
                .distance(rig.joints[parent].rest_position());
            let posed = positions[i].distance(positions[parent]);
            assert!(
                (posed - rest).abs() <= 1e-4 * rest.max(1.0),
                "bone {i}: {posed} vs {rest}"
            );
        }
        assert_eq!(p.local.as_ref().unwrap().len(), rig.joints.len());
        let nv = rig.mesh.as_ref().unwrap().positions.len();
        assert_eq!(p.vertices.as_ref().unwrap().len(), nv);
        // The GLB is a rig with the same skeleton and one keyframe per pose.
        let glb = out.glb.unwrap();
        let back = import_rig(&glb, "back", &ImportOptions::default()).unwrap();
        assert_eq!(back.joints.len(), rig.joints.len());
    }

    #[test]
    fn wrong_pose_sizes_are_reported() {
        let rig = build(Creature::Snake, 1).rig;
        let e = render(
            &rig,
            vec![vec![Vec3::ZERO; 2]],
            &spec(true, false, false, false, false),
            "t",
        )
        .unwrap_err();
        assert!(
            matches!(
                e,
                OutputError::PoseSize {
                    index: 0,
                    got: 2,
                    ..
                }
            ),
            "{e}"
        );
    }
}
