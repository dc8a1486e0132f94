//! The pose-space facade: one trained model applied to rigs in their own scene frame.
//!
//! This is where a [`Rig`] meets the network. [`PoseSpace::prepare`] normalises a rig,
//! computes its node features and caches the network's per-rig tensors; [`PoseSpace::new_job`]
//! validates a request and turns it into a [`PoseJob`]; [`PoseSpace::step`] advances any set of
//! jobs by one denoising step in one batched forward, so a server can batch continuously at
//! step granularity; [`PoseJob::into_output`] maps the result back to world positions of every
//! skin joint, in the file's units.
//!
//! Multi-phase requests (invert then re-sample; interpolate between poses; edit from a start
//! pose) run their phases one after another inside the same job, each phase stepped like any
//! other job.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::Device;
use glam::Vec3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::data::builder::NormalisedRig;
use crate::diffusion::{self, GradientPath, Guidance, Job, JobKind, JobSpec, Sampler, step_jobs};
use crate::features::{NAME_DIM, model_features, name_features};
use crate::net::{Denoiser, ModelMeta, PreparedRig, RigCondition, weights};
use crate::rig::Rig;
use crate::rig::kinematics::joint_positions_from_nodes;

/// The shipped default weights (safetensors with the model card in its header).
static DEFAULT_WEIGHTS: &[u8] = include_bytes!("../weights/default/model.safetensors");

/// Errors of the facade. `InvalidArgument` is the caller's fault and names the field.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A request field is out of range or malformed.
    #[error("{field}: {reason}")]
    InvalidArgument {
        /// The offending field, e.g. `handles[2].target`.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The weights could not be loaded.
    #[error("model weights: {0}")]
    Weights(String),
    /// Something failed inside the model (not the caller's fault).
    #[error("internal: {0}")]
    Internal(String),
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ModelError {
    ModelError::InvalidArgument {
        field: field.into(),
        reason: reason.into(),
    }
}

impl From<diffusion::DiffusionError> for ModelError {
    fn from(e: diffusion::DiffusionError) -> Self {
        match e {
            diffusion::DiffusionError::Input { field, msg } => invalid(field, msg),
            other => ModelError::Internal(other.to_string()),
        }
    }
}

impl From<crate::net::NetError> for ModelError {
    fn from(e: crate::net::NetError) -> Self {
        match e {
            crate::net::NetError::Input { field, msg } => invalid(field, msg),
            other => ModelError::Internal(other.to_string()),
        }
    }
}

/// Request limits the facade enforces (the server may set tighter ones).
#[derive(Clone, Debug, serde::Serialize)]
pub struct ModelLimits {
    /// Most poses per request.
    pub max_count: usize,
    /// Most sampler steps (the schedule's T).
    pub max_steps: usize,
    /// Most model nodes per rig.
    pub max_nodes: usize,
    /// Most handles plus pins per edit.
    pub max_handles: usize,
    /// Most interpolation frames.
    pub max_frames: usize,
    /// Most poses per inversion.
    pub max_poses: usize,
}

impl Default for ModelLimits {
    fn default() -> Self {
        ModelLimits {
            max_count: 1024,
            max_steps: 100,
            max_nodes: 256,
            max_handles: 64,
            max_frames: 256,
            max_poses: 256,
        }
    }
}

/// A sampler choice.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SamplerSpec {
    /// Ancestral DDPM over all T steps.
    Ddpm,
    /// DDIM with `steps` steps, stochasticity `eta` and the plan spacing `plan_shift`.
    Ddim {
        /// 1..=T.
        steps: usize,
        /// 0 (deterministic) ..= 1.
        eta: f32,
        /// Spacing of the steps ([`crate::diffusion::Schedule::plan_shifted`]), in
        /// [`crate::diffusion::MIN_PLAN_SHIFT`]..=[`crate::diffusion::MAX_PLAN_SHIFT`]: 1 is
        /// even spacing, below 1 puts more steps near the clean end. The model card's
        /// [`crate::net::ModelMeta::ddim_plan_shift`] is the tuned value.
        plan_shift: f32,
    },
}

impl SamplerSpec {
    /// DDIM with `steps` steps and the given η and plan shift, each falling back to the
    /// weights' tuned value in `meta` when `None` (what the service does for unset fields).
    pub fn ddim_or_card(
        steps: usize,
        eta: Option<f32>,
        plan_shift: Option<f32>,
        meta: &ModelMeta,
    ) -> Self {
        SamplerSpec::Ddim {
            steps,
            eta: eta.unwrap_or(meta.ddim_eta),
            plan_shift: plan_shift.unwrap_or(meta.ddim_plan_shift),
        }
    }
}

/// An edit handle: pull `joint` towards `target`.
#[derive(Clone, Debug, PartialEq)]
pub struct Handle {
    /// Index into [`Rig::joints`]; it must be a model node (a weighted joint).
    pub joint: usize,
    /// Target world position in the scene frame.
    pub target: Vec3,
    /// Relative weight (> 0).
    pub weight: f32,
}

/// One end of an interpolation.
#[derive(Clone, Debug, PartialEq)]
pub enum PoseOrLatent {
    /// A pose: world positions of every skin joint, scene frame.
    Pose(Vec<Vec3>),
    /// A latent from [`JobOutput::Latents`].
    Latent(Vec<f32>),
}

/// What a job should compute.
#[derive(Clone, Debug, PartialEq)]
pub enum JobRequest {
    /// Sample `count` poses.
    Sample {
        /// Poses to draw.
        count: usize,
        /// Seed of the noise.
        seed: u64,
        /// The sampler.
        sampler: SamplerSpec,
        /// Strength of the bone-length guidance over the last low-noise steps, in
        /// 0..=[`MAX_BONE_GUIDANCE`]: 0 is the plain sampler; [`DEFAULT_BONE_GUIDANCE`] is
        /// the setting the model card measures.
        bone_guidance: f32,
    },
    /// Invert poses (every skin joint, scene frame) to their noise with `steps`-step DDIM,
    /// then decode the noise again to report the reconstruction error.
    Invert {
        /// The poses.
        poses: Vec<Vec<Vec3>>,
        /// DDIM steps.
        steps: usize,
    },
    /// Guided sampling towards handle targets, keeping pinned joints where they are.
    Edit {
        /// The handles.
        handles: Vec<Handle>,
        /// Joints (indices into [`Rig::joints`]) to keep at their start (or rest) position.
        pins: Vec<usize>,
        /// The pose to start from (the rest pose when `None`). It is inverted to its noise, and
        /// the guided sampler decodes from there, so the edit stays close to it; with
        /// `count > 1`, pose k ≥ 1 starts from that noise slerped towards fresh noise
        /// ([`EDIT_ALTERNATIVE_MIX`]) for alternative solutions.
        start: Option<Vec<Vec3>>,
        /// Guidance strength (the step along −∇E).
        strength: f32,
        /// DDIM steps.
        steps: usize,
        /// Poses to return.
        count: usize,
        /// Seed.
        seed: u64,
    },
    /// Walk between two poses or latents through noise space.
    Interpolate {
        /// First end.
        a: PoseOrLatent,
        /// Second end.
        b: PoseOrLatent,
        /// Frames, both ends included (≥ 2).
        frames: usize,
        /// DDIM steps for inversion and decoding.
        steps: usize,
    },
}

/// A finished job's result; poses are the raw network pose of every skin joint in the scene
/// frame, in the file's units.
#[derive(Clone, Debug, PartialEq)]
pub enum JobOutput {
    /// Sampled or interpolated poses.
    Poses {
        /// Per pose, per joint.
        poses: Vec<Vec<Vec3>>,
    },
    /// Inverted noise and the reconstruction error of each pose.
    Latents {
        /// One latent per pose (`nodes × 3` values).
        latents: Vec<Vec<f32>>,
        /// Mean joint error of re-sampling each latent, in scene units.
        reconstruction_error: Vec<f32>,
    },
    /// Edited poses with each handle's residual distance to its target.
    Edited {
        /// Per pose, per joint.
        poses: Vec<Vec<Vec3>>,
        /// Per pose, per handle, in scene units.
        residuals: Vec<Vec<f32>>,
    },
}

/// A rig prepared for the model: its normalisation, features and cached network tensors.
pub struct PreparedPoseRig {
    /// The rig.
    pub rig: Arc<Rig>,
    norm: NormalisedRig,
    net: Arc<PreparedRig>,
    /// Node index of each joint, for joints that are model nodes.
    node_of_joint: Vec<Option<usize>>,
    /// The rest pose inverted with each DDIM step count, kept by the first edit without a
    /// start pose so later ones skip the inversion (at most [`REST_LATENTS_PER_RIG`] step
    /// counts of nodes × 3 floats, so the rig store's memory bound stays honest).
    rest_latents: Mutex<HashMap<usize, Arc<[f32]>>>,
}

impl PreparedPoseRig {
    /// Number of model nodes.
    pub fn nodes(&self) -> usize {
        self.norm.rest.len()
    }

    /// Normalised rest positions of the nodes (the model's frame).
    pub fn rest_normalised(&self) -> &[Vec3] {
        &self.norm.rest
    }

    /// The rig's normaliser (scene frame ↔ model frame).
    pub fn normalizer(&self) -> &crate::rig::normalize::Normalizer {
        &self.norm.normalizer
    }

    /// The model-node positions of a pose given for every joint, in the normalised frame.
    pub fn nodes_normalised(&self, pose: &[Vec3]) -> Vec<[f32; 3]> {
        self.rig
            .nodes
            .iter()
            .map(|&j| {
                let p = pose.get(j).copied().unwrap_or(Vec3::ZERO);
                self.norm.normalizer.to_model(p).to_array()
            })
            .collect()
    }

    /// Approximate bytes held (for cache accounting).
    pub fn approx_bytes(&self) -> usize {
        self.net.tensor_bytes() + self.nodes() * 64
    }

    /// x0 (normalised offsets / σ_P, nodes × 3) of a pose given for every joint.
    fn x0_of(&self, pose: &[Vec3], sigma_p: f32, field: &str) -> Result<Vec<f32>, ModelError> {
        let joints = self.rig.joints.len();
        if pose.len() != joints {
            return Err(invalid(
                field,
                format!("has {} joints, the rig has {joints}", pose.len()),
            ));
        }
        if let Some(j) = pose.iter().position(|p| !p.is_finite()) {
            return Err(invalid(format!("{field}[{j}]"), "not finite"));
        }
        let mut x = Vec::with_capacity(self.nodes() * 3);
        for (ni, &j) in self.rig.nodes.iter().enumerate() {
            let p = self.norm.normalizer.to_model(pose[j]);
            let o = (p - self.norm.rest[ni]) / sigma_p;
            x.extend_from_slice(&o.to_array());
        }
        Ok(x)
    }

    /// World positions of every joint from x0 rows (`rows × nodes × 3`).
    fn poses_of(&self, x0: &[f32], sigma_p: f32) -> Result<Vec<Vec<Vec3>>, ModelError> {
        let n = self.nodes();
        x0.chunks_exact(n * 3)
            .map(|row| {
                let nodes: Vec<Vec3> = row
                    .chunks_exact(3)
                    .zip(&self.norm.rest)
                    .map(|(o, r)| {
                        self.norm
                            .normalizer
                            .from_model(*r + Vec3::new(o[0], o[1], o[2]) * sigma_p)
                    })
                    .collect();
                joint_positions_from_nodes(&self.rig, &nodes)
                    .map_err(|e| ModelError::Internal(format!("pose out of the network: {e}")))
            })
            .collect()
    }

    fn node(&self, joint: usize, field: &str) -> Result<usize, ModelError> {
        match self.node_of_joint.get(joint) {
            None => Err(invalid(
                field,
                format!(
                    "joint {joint} is out of range (rig has {})",
                    self.rig.joints.len()
                ),
            )),
            Some(None) => Err(invalid(
                field,
                format!(
                    "joint {joint} ({}) carries no skin weight, so the model does not move it",
                    self.rig.joints[joint].name
                ),
            )),
            Some(Some(n)) => Ok(*n),
        }
    }
}

/// What a job does after its current phase finishes.
enum Next {
    /// Nothing: the phase's output is the result.
    Done,
    /// Decode the inverted latents to measure reconstruction (Invert).
    Reconstruct { poses: Vec<Vec<Vec3>>, steps: usize },
    /// Decode slerped latents between the two ends (Interpolate).
    Interpolate {
        given: [Option<Vec<f32>>; 2],
        frames: usize,
        steps: usize,
    },
    /// Run the guided sampler from the inverted start pose (Edit).
    Guide {
        guidance: Guidance,
        steps: usize,
        count: usize,
        seed: u64,
        /// The start was the rest pose: keep its latent in the rig's cache.
        cache_rest: bool,
    },
}

/// How a job's final engine output maps to a [`JobOutput`].
enum Finish {
    Poses,
    Latents {
        latents: Vec<f32>,
        poses: Vec<Vec<Vec3>>,
    },
    Edited {
        handles: Vec<Handle>,
    },
}

/// One request in flight.
pub struct PoseJob {
    rig: Arc<PreparedPoseRig>,
    job: Job,
    next: Next,
    finish: Finish,
}

impl PoseJob {
    /// Whether the last phase has finished.
    pub fn is_done(&self) -> bool {
        self.job.is_done() && matches!(self.next, Next::Done)
    }

    /// Steps left in the current phase (later phases are not counted).
    pub fn steps_left(&self) -> usize {
        self.job.steps_total() - self.job.steps_done()
    }

    /// Rows (poses) in the current phase.
    pub fn rows(&self) -> usize {
        self.job.rows()
    }

    /// The prepared rig.
    pub fn rig(&self) -> &Arc<PreparedPoseRig> {
        &self.rig
    }
}

/// The model and everything needed to apply it.
pub struct PoseSpace {
    model: Denoiser,
    meta: ModelMeta,
    limits: ModelLimits,
}

impl PoseSpace {
    /// Loads the shipped default weights embedded in the binary.
    pub fn load_default() -> Result<PoseSpace, ModelError> {
        Self::from_loaded(
            weights::load_bytes(DEFAULT_WEIGHTS, None, &Device::Cpu)
                .map_err(|e| ModelError::Weights(e.to_string()))?,
        )
    }

    /// Loads `dir/model.safetensors` and `dir/model.json`.
    pub fn load_dir(dir: &Path) -> Result<PoseSpace, ModelError> {
        Self::from_loaded(
            weights::load_dir(dir, &Device::Cpu).map_err(|e| ModelError::Weights(e.to_string()))?,
        )
    }

    /// Wraps an already loaded model.
    pub fn from_loaded(loaded: weights::LoadedModel) -> Result<PoseSpace, ModelError> {
        let limits = ModelLimits {
            max_steps: loaded.card.config.timesteps,
            ..ModelLimits::default()
        };
        Ok(PoseSpace {
            model: loaded.model,
            meta: loaded.card.meta,
            limits,
        })
    }

    /// Name, version, σ_P and provenance of the weights.
    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// The request limits.
    pub fn limits(&self) -> &ModelLimits {
        &self.limits
    }

    /// The network.
    pub fn denoiser(&self) -> &Denoiser {
        &self.model
    }

    /// Normalises `rig`, computes its features and caches the network's per-rig tensors.
    pub fn prepare(&self, rig: Arc<Rig>) -> Result<Arc<PreparedPoseRig>, ModelError> {
        let n = rig.nodes.len();
        if n == 0 || n > self.limits.max_nodes {
            return Err(invalid(
                "rig.nodes",
                format!(
                    "{n} model nodes; the model takes 1..={}",
                    self.limits.max_nodes
                ),
            ));
        }
        let norm = NormalisedRig::new(&rig);
        // Only a model that reads names pays for tokenising them.
        let names: Option<Vec<[f32; NAME_DIM]>> = self
            .meta
            .name_features
            .then(|| rig.node_names().iter().map(|n| name_features(n)).collect());
        let raw = model_features(
            &norm.rest,
            &rig.node_parents,
            norm.mesh.as_deref(),
            names.as_deref(),
            self.meta.name_features,
        );
        let feats = raw
            .iter()
            .map(|f| self.meta.normalise_features(f))
            .collect::<Result<Vec<_>, _>>()?;
        let rest: Vec<[f32; 3]> = norm.rest.iter().map(|p| p.to_array()).collect();
        let cond = RigCondition::new(&rest, &feats, &rig.node_parents, self.model.device())?;
        let net = Arc::new(self.model.prepare(&cond)?);
        let mut node_of_joint = vec![None; rig.joints.len()];
        for (ni, &j) in rig.nodes.iter().enumerate() {
            if let Some(slot) = node_of_joint.get_mut(j) {
                *slot = Some(ni);
            }
        }
        Ok(Arc::new(PreparedPoseRig {
            rig,
            norm,
            net,
            node_of_joint,
            rest_latents: Mutex::new(HashMap::new()),
        }))
    }

    fn check_steps(&self, steps: usize, field: &str) -> Result<(), ModelError> {
        if steps == 0 || steps > self.limits.max_steps {
            return Err(invalid(
                field,
                format!("{steps} is not in 1..={}", self.limits.max_steps),
            ));
        }
        Ok(())
    }

    fn check_count(&self, count: usize, max: usize, field: &str) -> Result<(), ModelError> {
        if count == 0 || count > max {
            return Err(invalid(field, format!("{count} is not in 1..={max}")));
        }
        Ok(())
    }

    fn engine_job(
        &self,
        rig: &Arc<PreparedPoseRig>,
        kind: JobKind,
        rows: usize,
        seed: u64,
        start: Option<Vec<f32>>,
    ) -> Result<Job, ModelError> {
        let spec = JobSpec {
            kind,
            rows,
            seed,
            start,
        };
        Ok(Job::new(rig.net.clone(), spec, self.model.schedule())?)
    }

    /// Validates `req` against the rig and the limits and builds its job.
    pub fn new_job(
        &self,
        rig: &Arc<PreparedPoseRig>,
        req: JobRequest,
    ) -> Result<PoseJob, ModelError> {
        let sigma = self.meta.sigma_p;
        let (job, next, finish) = match req {
            JobRequest::Sample {
                count,
                seed,
                sampler,
                bone_guidance,
            } => {
                self.check_count(count, self.limits.max_count, "count")?;
                let sampler = match sampler {
                    SamplerSpec::Ddpm => Sampler::Ddpm,
                    SamplerSpec::Ddim {
                        steps,
                        eta,
                        plan_shift,
                    } => {
                        self.check_steps(steps, "steps")?;
                        if !(eta.is_finite() && (0.0..=1.0).contains(&eta)) {
                            return Err(invalid("eta", format!("{eta} is not in [0, 1]")));
                        }
                        diffusion::check_plan_shift(plan_shift)
                            .map_err(|msg| invalid("plan_shift", msg))?;
                        // Only fresh samples take the shift: inversion, reconstruction,
                        // interpolation and edits keep the even plan, whose inversion is the
                        // more exact (MODEL_CARD, "Session-18 experiments").
                        Sampler::Ddim {
                            steps,
                            eta,
                            shift: plan_shift,
                        }
                    }
                };
                let kind = match Guidance::bone_lengths(
                    rig.net.rest(),
                    rig.net.parents(),
                    sigma,
                    bone_guidance,
                )? {
                    Some(guidance) => JobKind::Guided { sampler, guidance },
                    None => JobKind::Sample(sampler),
                };
                let job = self.engine_job(rig, kind, count, seed, None)?;
                (job, Next::Done, Finish::Poses)
            }
            JobRequest::Invert { poses, steps } => {
                self.check_count(poses.len(), self.limits.max_poses, "poses")?;
                self.check_steps(steps, "steps")?;
                let mut x = Vec::new();
                for (i, p) in poses.iter().enumerate() {
                    x.extend(rig.x0_of(p, sigma, &format!("poses[{i}]"))?);
                }
                let job =
                    self.engine_job(rig, JobKind::Invert { steps }, poses.len(), 0, Some(x))?;
                (job, Next::Reconstruct { poses, steps }, Finish::Poses)
            }
            JobRequest::Interpolate {
                a,
                b,
                frames,
                steps,
            } => {
                self.check_count(frames, self.limits.max_frames, "frames")?;
                if frames < 2 {
                    return Err(invalid("frames", "needs at least 2 (both ends)"));
                }
                self.check_steps(steps, "steps")?;
                let want = rig.nodes() * 3;
                let mut given = [None, None];
                let mut to_invert = Vec::new();
                for (k, (end, name)) in [(a, "a"), (b, "b")].into_iter().enumerate() {
                    match end {
                        PoseOrLatent::Latent(z) => {
                            if z.len() != want {
                                return Err(invalid(
                                    name,
                                    format!("latent has {} values, the rig needs {want}", z.len()),
                                ));
                            }
                            if z.iter().any(|v| !v.is_finite()) {
                                return Err(invalid(name, "latent is not finite"));
                            }
                            given[k] = Some(z);
                        }
                        PoseOrLatent::Pose(p) => to_invert.extend(rig.x0_of(&p, sigma, name)?),
                    }
                }
                let next = Next::Interpolate {
                    given,
                    frames,
                    steps,
                };
                if to_invert.is_empty() {
                    // Both ends are latents: nothing to invert, go straight to decoding.
                    let job = self.interpolation_decode(rig, &next, &[])?;
                    (job, Next::Done, Finish::Poses)
                } else {
                    let rows = to_invert.len() / want;
                    let job =
                        self.engine_job(rig, JobKind::Invert { steps }, rows, 0, Some(to_invert))?;
                    (job, next, Finish::Poses)
                }
            }
            JobRequest::Edit {
                handles,
                pins,
                start,
                strength,
                steps,
                count,
                seed,
            } => {
                self.check_count(count, self.limits.max_count, "count")?;
                self.check_steps(steps, "steps")?;
                if handles.len() + pins.len() > self.limits.max_handles {
                    return Err(invalid(
                        "handles",
                        format!(
                            "{} handles and pins exceed {}",
                            handles.len() + pins.len(),
                            self.limits.max_handles
                        ),
                    ));
                }
                if handles.is_empty() {
                    return Err(invalid("handles", "an edit needs at least one handle"));
                }
                if !(strength.is_finite() && strength >= 0.0) {
                    return Err(invalid("strength", format!("{strength} must be ≥ 0")));
                }
                // The rest pose is the zero offset.
                let start_x0 = match &start {
                    Some(p) => rig.x0_of(p, sigma, "start")?,
                    None => vec![0.0; rig.norm.rest.len() * 3],
                };
                let mut gh = Vec::new();
                for (i, h) in handles.iter().enumerate() {
                    let node = rig.node(h.joint, &format!("handles[{i}].joint"))?;
                    if !h.target.is_finite() {
                        return Err(invalid(format!("handles[{i}].target"), "not finite"));
                    }
                    if !(h.weight.is_finite() && h.weight > 0.0) {
                        return Err(invalid(format!("handles[{i}].weight"), "must be > 0"));
                    }
                    let p = rig.norm.normalizer.to_model(h.target);
                    gh.push(diffusion::Handle {
                        node,
                        target: ((p - rig.norm.rest[node]) / sigma).to_array(),
                        weight: h.weight,
                    });
                }
                for (i, &j) in pins.iter().enumerate() {
                    let node = rig.node(j, &format!("pins[{i}]"))?;
                    let target = [
                        start_x0[node * 3],
                        start_x0[node * 3 + 1],
                        start_x0[node * 3 + 2],
                    ];
                    gh.push(diffusion::Handle {
                        node,
                        target,
                        weight: 1.0,
                    });
                }
                let guidance = Guidance {
                    handles: gh,
                    bones: diffusion::BoneTerm::rest_bones(
                        rig.net.rest(),
                        rig.net.parents(),
                        sigma,
                        EDIT_BONE_WEIGHT,
                    ),
                    scale: strength,
                    max_ratio: EDIT_MAX_RATIO,
                    impute: true,
                    last_moves: None,
                    gradient: GradientPath::Network,
                };
                let finish = Finish::Edited { handles };
                let cached = match start {
                    Some(_) => None,
                    None => rig
                        .rest_latents
                        .lock()
                        .ok()
                        .and_then(|m| m.get(&steps).cloned()),
                };
                match cached {
                    Some(latent) => (
                        self.guided_job(rig, guidance, steps, count, seed, &latent)?,
                        Next::Done,
                        finish,
                    ),
                    None => {
                        let job = self.engine_job(
                            rig,
                            JobKind::Invert { steps },
                            1,
                            seed,
                            Some(start_x0),
                        )?;
                        let next = Next::Guide {
                            guidance,
                            steps,
                            count,
                            seed,
                            cache_rest: start.is_none(),
                        };
                        (job, next, finish)
                    }
                }
            }
        };
        Ok(PoseJob {
            rig: rig.clone(),
            job,
            next,
            finish,
        })
    }

    /// The decode phase of an interpolation, given the latents inverted so far (in end order,
    /// skipping ends that came as latents).
    fn interpolation_decode(
        &self,
        rig: &Arc<PreparedPoseRig>,
        next: &Next,
        inverted: &[f32],
    ) -> Result<Job, ModelError> {
        let Next::Interpolate {
            given,
            frames,
            steps,
        } = next
        else {
            return Err(ModelError::Internal("not an interpolation".into()));
        };
        let want = rig.nodes() * 3;
        let mut chunks = inverted.chunks_exact(want);
        let mut end = |k: usize| -> Result<Vec<f32>, ModelError> {
            match &given[k] {
                Some(z) => Ok(z.clone()),
                None => chunks
                    .next()
                    .map(<[f32]>::to_vec)
                    .ok_or_else(|| ModelError::Internal("missing inverted end".into())),
            }
        };
        let (za, zb) = (end(0)?, end(1)?);
        let mut points = Vec::with_capacity(frames * want);
        for f in 0..*frames {
            let alpha = f as f32 / (*frames - 1) as f32;
            points.extend(diffusion::slerp(&za, &zb, alpha));
        }
        let kind = JobKind::Sample(Sampler::even_ddim(*steps));
        self.engine_job(rig, kind, *frames, 0, Some(points))
    }

    /// Starts the next phase of every job whose current phase has finished.
    fn advance(&self, job: &mut PoseJob) -> Result<(), ModelError> {
        if !job.job.is_done() || matches!(job.next, Next::Done) {
            return Ok(());
        }
        let out = job.job.output().map(<[f32]>::to_vec).unwrap_or_default();
        let next = std::mem::replace(&mut job.next, Next::Done);
        let rig = job.rig.clone();
        job.job = match next {
            Next::Done => return Ok(()),
            Next::Reconstruct { poses, steps } => {
                let rows = poses.len();
                job.finish = Finish::Latents {
                    latents: out.clone(),
                    poses,
                };
                let kind = JobKind::Sample(Sampler::even_ddim(steps));
                self.engine_job(&rig, kind, rows, 0, Some(out))?
            }
            ref n @ Next::Interpolate { .. } => self.interpolation_decode(&rig, n, &out)?,
            Next::Guide {
                guidance,
                steps,
                count,
                seed,
                cache_rest,
            } => {
                if cache_rest
                    && let Ok(mut m) = rig.rest_latents.lock()
                    && m.len() < REST_LATENTS_PER_RIG
                {
                    m.insert(steps, out.clone().into());
                }
                self.guided_job(&rig, guidance, steps, count, seed, &out)?
            }
        };
        Ok(())
    }

    /// The guided decode of an edit: `count` rows from the start's latent ([`edit_starts`]).
    fn guided_job(
        &self,
        rig: &Arc<PreparedPoseRig>,
        guidance: Guidance,
        steps: usize,
        count: usize,
        seed: u64,
        latent: &[f32],
    ) -> Result<Job, ModelError> {
        let kind = JobKind::Guided {
            sampler: Sampler::even_ddim(steps),
            guidance,
        };
        self.engine_job(
            rig,
            kind,
            count,
            seed,
            Some(edit_starts(latent, count, seed)),
        )
    }

    /// Advances every unfinished job by one step in one batched forward, then starts the next
    /// phase of jobs whose phase just ended.
    pub fn step(&self, jobs: &mut [&mut PoseJob]) -> Result<(), ModelError> {
        {
            let mut engine: Vec<&mut Job> = jobs
                .iter_mut()
                .filter(|j| !j.job.is_done())
                .map(|j| &mut j.job)
                .collect();
            if !engine.is_empty() {
                step_jobs(&self.model, self.model.schedule(), &mut engine)?;
            }
        }
        for j in jobs.iter_mut() {
            self.advance(j)?;
        }
        Ok(())
    }

    /// Runs one job to completion on the calling thread (for offline tools and tests).
    pub fn run(
        &self,
        rig: &Arc<PreparedPoseRig>,
        req: JobRequest,
    ) -> Result<JobOutput, ModelError> {
        let mut job = self.new_job(rig, req)?;
        while !job.is_done() {
            self.step(&mut [&mut job])?;
        }
        self.finish(job)
    }

    /// The result of a finished job.
    pub fn finish(&self, job: PoseJob) -> Result<JobOutput, ModelError> {
        if !job.is_done() {
            return Err(ModelError::Internal("job is not finished".into()));
        }
        let sigma = self.meta.sigma_p;
        let rig = job.rig.clone();
        let out = job
            .job
            .into_output()
            .ok_or_else(|| ModelError::Internal("job has no output".into()))?;
        let poses = rig.poses_of(&out, sigma)?;
        Ok(match job.finish {
            Finish::Poses => JobOutput::Poses { poses },
            Finish::Latents {
                latents,
                poses: inputs,
            } => {
                let want = rig.nodes() * 3;
                let errors = poses
                    .iter()
                    .zip(&inputs)
                    .map(|(a, b)| mean_node_error(&rig.rig, a, b))
                    .collect();
                JobOutput::Latents {
                    latents: latents.chunks_exact(want).map(<[f32]>::to_vec).collect(),
                    reconstruction_error: errors,
                }
            }
            Finish::Edited { handles } => {
                let residuals = poses
                    .iter()
                    .map(|p| {
                        handles
                            .iter()
                            .map(|h| p[h.joint].distance(h.target))
                            .collect()
                    })
                    .collect();
                JobOutput::Edited { poses, residuals }
            }
        })
    }
}

/// Guidance may move a row at most this many times its unguided update per step (Motion
/// Modes-style clipping).
const EDIT_MAX_RATIO: f32 = 2.0;

/// Weight of the bone-length term in an edit's energy (DESIGN.md §4's optional term), beside
/// the handles' weight 1. On the dev split it lowers the error of the unconstrained joints
/// from 0.0480 to 0.0472 and makes ProjectEdit beat FABRIK on 10 of 13 rigs instead of 7;
/// weights 3 and 10 gave 0.0473 and 0.0475 (`models/MODEL_CARD.md`, "Edits").
const EDIT_BONE_WEIGHT: f32 = 1.0;

/// The bone-length guidance strength of a Sample when the caller does not choose one, and
/// the largest accepted (see [`diffusion::DEFAULT_BONE_GUIDANCE`]).
pub use crate::diffusion::{DEFAULT_BONE_GUIDANCE, MAX_BONE_GUIDANCE};

/// Step counts whose inverted rest pose one rig keeps (callers use one or two).
pub const REST_LATENTS_PER_RIG: usize = 4;

/// How far (slerp fraction towards fresh noise) alternative edit solutions start from the
/// start pose's inverted noise: enough for visibly different poses, little enough that they
/// stay near the start pose.
pub const EDIT_ALTERNATIVE_MIX: f32 = 0.25;

/// The starting noise of each of an edit's `count` rows: row 0 is the inverted start itself,
/// row k ≥ 1 that noise slerped by [`EDIT_ALTERNATIVE_MIX`] towards fresh noise from
/// `(seed, stream k)` (variance-preserving, reproducible).
fn edit_starts(latent: &[f32], count: usize, seed: u64) -> Vec<f32> {
    let mut starts = Vec::with_capacity(latent.len() * count);
    starts.extend_from_slice(latent);
    for k in 1..count {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(k as u64);
        let z: Vec<f32> = (0..latent.len())
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        starts.extend(diffusion::slerp(latent, &z, EDIT_ALTERNATIVE_MIX));
    }
    starts
}

/// Mean distance over the model nodes between two poses given per joint.
fn mean_node_error(rig: &Rig, a: &[Vec3], b: &[Vec3]) -> f32 {
    let n = rig.nodes.len().max(1) as f32;
    rig.nodes
        .iter()
        .map(|&j| match (a.get(j), b.get(j)) {
            (Some(x), Some(y)) => x.distance(*y),
            _ => 0.0,
        })
        .sum::<f32>()
        / n
}
