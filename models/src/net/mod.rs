//! The pose denoiser f_θ (DESIGN.md §3): tokens per node, skeletal graph attention, an MLP
//! head predicting the clean normalised offsets x0; its config and weights I/O.
//!
//! The API works on plain normalised arrays, not on `Rig`s:
//! 1. [`RigCondition::new`] takes normalised rest positions, normalised node features and
//!    parents, and derives the topology relations.
//! 2. [`Denoiser::prepare`] turns it into a [`PreparedRig`]: the per-rig cache that stays
//!    constant over the denoising steps.
//! 3. [`Denoiser::forward`] denoises a batch whose rows may mix rigs, sizes and timesteps.
//!
//! Training: build a `VarMap`, `Denoiser::new(VarBuilder::from_varmap(..), &cfg)`, call
//! `prepare` + `forward` (default [`Ops::Differentiable`]) and back-propagate
//! ([`init::seeded`] gives a reproducible initialisation of the same VarMap); save with
//! [`weights::save`]. Inference: [`weights::load_dir`] / [`weights::load_bytes`].

pub mod attention;
pub mod config;
pub mod denoiser;
pub mod dropout;
mod fast;
pub mod init;
pub mod layers;
pub mod relations;
pub mod rigid;
pub mod weights;

pub use config::{DenoiserConfig, MAX_NODES, ModelMeta, RootLinks};
pub use denoiser::{Denoiser, PreparedRig};
pub use dropout::BranchDropout;
pub use layers::Ops;
pub use relations::{
    EdgeType, HEIGHT_CLASSES, HEIGHT_EDGES, LATERAL_CLASSES, MIDLINE_HALF_WIDTH, RelationKinds,
    RigCondition, height_class, lateral_class, spatial_bucket,
};
pub use weights::{LoadedModel, ModelCard};

/// The compute threads the kernels use: `RAYON_NUM_THREADS`, else the physical cores, as read
/// on first use (1 inside [`single_threaded`] or [`on_one_thread`]).
pub fn compute_threads() -> usize {
    fast::threads()
}

/// Runs `f` on a dedicated one-thread rayon pool (with [`single_threaded`] set there), so
/// that every rayon-parallel kernel inside it, candle's split matrix products included, stays
/// on that one thread. For small differentiable work, where cross-core hand-offs cost more than
/// they save. Runs `f` on the calling thread if the pool cannot be created.
pub fn on_one_thread<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    let pool = POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "vips-one-thread".into())
            .build()
            .ok()
    });
    match pool {
        Some(p) => p.install(|| fast::serial(f)),
        None => fast::serial(f),
    }
}

/// Runs `f` with the fused inference kernels on the calling thread only: no data-parallel
/// shards of batch rows, no GEMM or element-wise work split across the pool. For callers
/// that already run one forward per core on their own threads, and for tests.
pub fn single_threaded<R>(f: impl FnOnce() -> R) -> R {
    fast::serial(f)
}

use crate::diffusion::schedule::ScheduleError;

/// Errors of the network layer.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// Caller input is malformed: names the field and the problem.
    #[error("invalid {field}: {msg}")]
    Input {
        /// The offending argument or field.
        field: &'static str,
        /// What is wrong with it.
        msg: String,
    },
    /// A config or metadata value is unusable.
    #[error("bad config field {field}: {msg}")]
    Config {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        msg: String,
    },
    /// A weights file is malformed or does not match its config.
    #[error("weights: {0}")]
    Weights(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A JSON document did not parse.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    /// A model directory's card file did not parse.
    #[error("{path}: {source}")]
    Card {
        /// The card file.
        path: std::path::PathBuf,
        /// The parse error.
        source: serde_json::Error,
    },
    /// The noise schedule could not be built.
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
}
