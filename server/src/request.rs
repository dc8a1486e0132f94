//! Validated requests: what [`crate::convert`] builds from the wire messages before anything
//! reaches the rig store or the model thread. Every field here is finite and within its limit;
//! checks that need the rig (joint counts, joint indices) happen in the `bind` methods.

use std::sync::Arc;
use std::time::Duration;

use glam::Vec3;
use models::pose_space::{Handle, JobRequest, ModelLimits, PoseOrLatent, SamplerSpec};
use models::rig::Rig;

use crate::config::Config;

/// A client-input error: the request names a bad field or an unknown rig.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    /// A field is missing, malformed, not finite or over its limit.
    #[error("{field}: {reason}")]
    Invalid {
        /// The field's path in the request, such as `handles[2].target.x`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A rig id the server does not know (never uploaded, or evicted).
    #[error("{field}: unknown rig id `{id}`; upload the rig first")]
    RigNotFound {
        /// The field that named the rig.
        field: String,
        /// The unknown id.
        id: String,
    },
}

impl RequestError {
    /// An [`RequestError::Invalid`] for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> RequestError {
        RequestError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// The hard limits the edge enforces (reported by GetInfo).
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// Poses per Sample / ProjectEdit request (and per SampleStream chunk).
    pub max_count: usize,
    /// Poses per SampleStream request.
    pub max_stream_count: usize,
    /// Denoising steps.
    pub max_steps: usize,
    /// Model nodes per rig.
    pub max_nodes: usize,
    /// Skin joints per rig.
    pub max_joints: usize,
    /// Mesh vertices per rig.
    pub max_vertices: usize,
    /// Frames per Interpolate request.
    pub max_frames: usize,
    /// Handles per ProjectEdit request.
    pub max_handles: usize,
    /// Poses per Invert request.
    pub max_invert_poses: usize,
    /// Largest message, bytes.
    pub max_message_bytes: usize,
    /// Longest deadline.
    pub max_deadline: Duration,
    /// Requests admitted at once.
    pub max_in_flight: usize,
    /// Output floats per response.
    pub max_output_values: u64,
}

impl Limits {
    /// Combines the server's configured limits with the model's.
    pub fn new(config: &Config, model: &ModelLimits) -> Limits {
        Limits {
            max_count: config.max_count.clamp(1, model.max_count),
            max_stream_count: config.max_stream_count.max(config.max_count),
            max_steps: model.max_steps,
            max_nodes: model.max_nodes,
            max_joints: config.max_joints,
            max_vertices: config.max_vertices,
            max_frames: model.max_frames,
            // The model counts handles and pins together.
            max_handles: model.max_handles,
            max_invert_poses: model.max_poses,
            max_message_bytes: config.max_message_bytes,
            max_deadline: config.max_deadline,
            max_in_flight: config.max_in_flight,
            max_output_values: config.max_output_values,
        }
    }
}

/// Values used when a request leaves a field unset (reported by GetInfo).
#[derive(Clone, Debug)]
pub struct Defaults {
    /// Poses per Sample.
    pub count: usize,
    /// Sampler when unspecified.
    pub sampler: SamplerSpec,
    /// DDIM steps when unset.
    pub ddim_steps: usize,
    /// DDIM η when unset: the model card's tuned value ([`models::net::ModelMeta::ddim_eta`]).
    pub ddim_eta: f32,
    /// DDIM plan shift when unset: the model card's tuned value
    /// ([`models::net::ModelMeta::ddim_plan_shift`]).
    pub ddim_plan_shift: f32,
    /// Inversion steps.
    pub invert_steps: usize,
    /// ProjectEdit steps.
    pub edit_steps: usize,
    /// ProjectEdit guidance strength.
    pub edit_strength: f32,
    /// Interpolation frames.
    pub frames: usize,
    /// SampleStream poses per chunk.
    pub chunk_size: usize,
    /// Keyframe rate of output GLBs.
    pub glb_fps: f32,
    /// Bone-length guidance strength of a Sample.
    pub bone_guidance: f32,
}

impl Defaults {
    /// The defaults for weights whose card is `meta`: DDIM-25 with the card's η and
    /// plan shift.
    pub fn for_model(meta: &models::net::ModelMeta) -> Defaults {
        Defaults {
            sampler: SamplerSpec::Ddim {
                steps: 25,
                eta: meta.ddim_eta,
                plan_shift: meta.ddim_plan_shift,
            },
            ddim_eta: meta.ddim_eta,
            ddim_plan_shift: meta.ddim_plan_shift,
            ..Defaults::default()
        }
    }
}

impl Default for Defaults {
    /// Deterministic, evenly spaced DDIM-25 (η 0, plan shift 1), for weights without
    /// tuned values.
    fn default() -> Defaults {
        Defaults {
            count: 1,
            sampler: SamplerSpec::Ddim {
                steps: 25,
                eta: 0.0,
                plan_shift: 1.0,
            },
            ddim_steps: 25,
            ddim_eta: 0.0,
            ddim_plan_shift: 1.0,
            invert_steps: 25,
            edit_steps: 25,
            edit_strength: 1.0,
            frames: 16,
            chunk_size: 32,
            glb_fps: 30.0,
            bone_guidance: models::pose_space::DEFAULT_BONE_GUIDANCE,
        }
    }
}

/// Which rig a request is about.
#[derive(Clone, Debug)]
pub enum RigSource {
    /// A content-addressed id (validated: 64 lowercase hex characters).
    Id(String),
    /// Inline GLB bytes.
    Glb(Arc<[u8]>),
}

/// The rig of an upload.
#[derive(Clone, Debug)]
pub enum UploadSource {
    /// GLB (or data-URI glTF) bytes.
    Glb(Arc<[u8]>),
    /// A rig built from a structured skeleton (already validated).
    Structured(Box<Rig>),
}

/// A validated UploadRig.
#[derive(Clone, Debug)]
pub struct UploadReq {
    /// The rig source.
    pub source: UploadSource,
    /// Display name (may be empty: the importer picks one).
    pub name: String,
}

/// Which pose representations to return.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputSpec {
    /// World joint positions.
    pub positions: bool,
    /// Positions from the bone-length-exact solve instead of the raw network pose.
    pub bone_exact: bool,
    /// glTF-local TRS per joint.
    pub local_trs: bool,
    /// Skinned vertex positions.
    pub vertices: bool,
    /// Animated GLB.
    pub glb: bool,
    /// GLB keyframe rate.
    pub fps: f32,
}

impl OutputSpec {
    /// Whether the bone-length-exact solve is needed.
    pub fn needs_solve(&self) -> bool {
        self.bone_exact || self.local_trs || self.vertices || self.glb
    }

    /// Checks the output against the rig and the response limit before any compute is spent.
    pub fn check(&self, rig: &Rig, poses: usize, limits: &Limits) -> Result<(), RequestError> {
        let vertices = rig.mesh.as_ref().map_or(0, |m| m.positions.len());
        if self.vertices && vertices == 0 {
            return Err(RequestError::invalid(
                "output.skinned_vertices",
                "the rig has no mesh",
            ));
        }
        let joints = rig.joints.len() as u64;
        let mut per_pose = 0u64;
        if self.positions {
            per_pose += joints * 3;
        }
        if self.local_trs {
            per_pose += joints * 10;
        }
        if self.vertices {
            per_pose += vertices as u64 * 3;
        }
        if self.glb {
            // Export writes a TRS keyframe per joint and pose.
            per_pose += joints * 10;
        }
        let total = per_pose.saturating_mul(poses as u64);
        if total > limits.max_output_values {
            return Err(RequestError::invalid(
                "output",
                format!(
                    "{poses} poses would return {total} values, over the limit of {}; \
                     lower the count or select fewer outputs",
                    limits.max_output_values
                ),
            ));
        }
        Ok(())
    }
}

/// A validated Sample (or one SampleStream).
#[derive(Clone, Debug)]
pub struct SampleReq {
    /// The rig.
    pub rig: RigSource,
    /// Poses in all.
    pub count: usize,
    /// Seed.
    pub seed: u64,
    /// Sampler.
    pub sampler: SamplerSpec,
    /// Outputs.
    pub output: OutputSpec,
    /// SampleStream poses per chunk.
    pub chunk_size: usize,
    /// Bone-length guidance strength (0 = the plain sampler).
    pub bone_guidance: f32,
}

impl SampleReq {
    /// The model job for `count` poses with `seed`.
    pub fn job(&self, count: usize, seed: u64) -> JobRequest {
        JobRequest::Sample {
            count,
            seed,
            sampler: self.sampler,
            bone_guidance: self.bone_guidance,
        }
    }
}

/// A validated Invert.
#[derive(Clone, Debug)]
pub struct InvertReq {
    /// The rig.
    pub rig: RigSource,
    /// Poses, one position per joint each (length checked in `bind`).
    pub poses: Vec<Vec<Vec3>>,
    /// DDIM steps.
    pub steps: usize,
}

impl InvertReq {
    /// Checks the poses against the rig and builds the model job.
    pub fn bind(&self, rig: &Rig) -> Result<JobRequest, RequestError> {
        for (i, p) in self.poses.iter().enumerate() {
            check_pose_len(&format!("poses[{i}].positions"), p, rig)?;
        }
        Ok(JobRequest::Invert {
            poses: self.poses.clone(),
            steps: self.steps,
        })
    }
}

/// A validated ProjectEdit.
#[derive(Clone, Debug)]
pub struct EditReq {
    /// The rig.
    pub rig: RigSource,
    /// Handles (joint indices range-checked in `bind`).
    pub handles: Vec<Handle>,
    /// Pinned joints.
    pub pins: Vec<usize>,
    /// Start pose.
    pub start: Option<Vec<Vec3>>,
    /// Guidance strength.
    pub strength: f32,
    /// Steps.
    pub steps: usize,
    /// Solutions.
    pub count: usize,
    /// Seed.
    pub seed: u64,
    /// Outputs.
    pub output: OutputSpec,
}

impl EditReq {
    /// Checks joint indices and the start pose against the rig and builds the model job.
    pub fn bind(&self, rig: &Rig) -> Result<JobRequest, RequestError> {
        let n = rig.joints.len();
        for (i, h) in self.handles.iter().enumerate() {
            check_joint(&format!("handles[{i}].joint"), h.joint, n)?;
        }
        for (i, &p) in self.pins.iter().enumerate() {
            check_joint(&format!("pins[{i}]"), p, n)?;
        }
        if let Some(start) = &self.start {
            check_pose_len("start.positions", start, rig)?;
        }
        Ok(JobRequest::Edit {
            handles: self.handles.clone(),
            pins: self.pins.clone(),
            start: self.start.clone(),
            strength: self.strength,
            steps: self.steps,
            count: self.count,
            seed: self.seed,
        })
    }
}

/// A validated Interpolate.
#[derive(Clone, Debug)]
pub struct InterpolateReq {
    /// The rig.
    pub rig: RigSource,
    /// Start.
    pub from: PoseOrLatent,
    /// End.
    pub to: PoseOrLatent,
    /// Frames, ends included.
    pub frames: usize,
    /// DDIM steps.
    pub steps: usize,
    /// Outputs.
    pub output: OutputSpec,
}

impl InterpolateReq {
    /// Checks the endpoints against the rig and builds the model job.
    pub fn bind(&self, rig: &Rig) -> Result<JobRequest, RequestError> {
        for (field, end) in [("from", &self.from), ("to", &self.to)] {
            match end {
                PoseOrLatent::Pose(p) => {
                    check_pose_len(&format!("{field}.pose.positions"), p, rig)?
                }
                PoseOrLatent::Latent(z) => {
                    // A latent holds 3 values per model node (JobOutput::Latents).
                    let want = rig.nodes.len() * 3;
                    if z.len() != want {
                        return Err(RequestError::invalid(
                            format!("{field}.latent.values"),
                            format!("has {} values; this rig's latents have {want}", z.len()),
                        ));
                    }
                }
            }
        }
        Ok(JobRequest::Interpolate {
            a: self.from.clone(),
            b: self.to.clone(),
            frames: self.frames,
            steps: self.steps,
        })
    }
}

fn check_pose_len(field: &str, pose: &[Vec3], rig: &Rig) -> Result<(), RequestError> {
    if pose.len() != rig.joints.len() {
        return Err(RequestError::invalid(
            field,
            format!(
                "has {} positions; the rig has {} joints (one position per RigInfo.joints entry)",
                pose.len(),
                rig.joints.len()
            ),
        ));
    }
    Ok(())
}

fn check_joint(field: &str, joint: usize, joints: usize) -> Result<(), RequestError> {
    if joint >= joints {
        return Err(RequestError::invalid(
            field,
            format!("{joint} out of range (the rig has {joints} joints)"),
        ));
    }
    Ok(())
}
