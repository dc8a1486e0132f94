//! Diffusion over pose offsets (DESIGN.md §4): the cosine schedule, one shared update rule
//! for DDPM / DDIM / inversion, energy guidance through the network, noise-space
//! interpolation, and the step-level engine the server batches with.
//!
//! Everything works on plain `rows × n × 3` f32 arrays of normalised offsets x0 (row-major:
//! row, node, xyz) and on [`crate::net::PreparedRig`]s.

pub mod engine;
pub mod guidance;
pub mod sample;
pub mod schedule;
pub mod step;

pub use engine::{Job, JobKind, JobSpec, MAX_ROWS, Sampler, step_jobs};
pub use guidance::{
    BONE_GUIDANCE_MOVES, BoneTerm, DEFAULT_BONE_GUIDANCE, GradientPath, Guidance, Handle,
    MAX_BONE_GUIDANCE,
};
pub use sample::{decode, guided, interpolate, invert, run_to_completion, sample, slerp};
pub use schedule::{MAX_PLAN_SHIFT, MIN_PLAN_SHIFT, Schedule, ScheduleError, check_plan_shift};
pub use step::{Coeffs, Move};

use crate::net::NetError;

/// Errors of the sampling layer.
#[derive(Debug, thiserror::Error)]
pub enum DiffusionError {
    /// Caller input is malformed: names the field and the problem.
    #[error("invalid {field}: {msg}")]
    Input {
        /// The offending argument or field.
        field: &'static str,
        /// What is wrong with it.
        msg: String,
    },
    /// A plan is inconsistent (an internal invariant; reported, never panicked on).
    #[error("plan: {0}")]
    Plan(String),
    /// The schedule rejected a step count or timestep.
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
    /// The network failed.
    #[error(transparent)]
    Net(#[from] NetError),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
}
