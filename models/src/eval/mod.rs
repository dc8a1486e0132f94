//! Evaluation metrics, the baselines of DESIGN.md §7 and a plain-IK reference, as a pure library.
//!
//! Everything here works on plain arrays, so it can score any pose source (the model, a
//! baseline, a ground-truth split) the same way:
//!
//! - a **pose** is one `[x, y, z]` per model node, in the model's normalised frame (DESIGN.md §2:
//!   rest bounding-box diagonal = 1, floor at y = 0);
//! - a **pose set** for one rig is `&[Vec<[f32; 3]>]`;
//! - the **skeleton** is `parents: &[Option<usize>]` (every parent index is smaller than its
//!   child's index) and `rest: &[[f32; 3]]`.
//!
//! The distribution metrics ([`fsd()`], [`precision_recall`], [`o_nn`]) take **flattened
//! normalised offsets**: `(pose − rest)` flattened to `J·3` values ([`flatten_offsets`]). They
//! are *not* divided by σ_P: offsets stay in normalised-frame units so that numbers are
//! comparable across models with different σ_P. Dividing by σ_P would multiply FSD by 1/σ_P²
//! (ratios between methods unchanged) and would not change precision, recall or O_NN at all
//! (they compare distances with distances).
//!
//! Numerics run in f64. Every function validates its input and returns an [`EvalError`] naming
//! the offending argument and index instead of panicking.

pub mod baselines;
pub mod check;
pub mod fsd;
pub mod ik;
pub mod linalg;
pub mod manifold;
mod nn;
pub mod onn;
pub mod pose_error;
pub mod score;
pub mod table;

pub use baselines::{Baseline, SamplesAndReference, baseline_samples};
pub use check::{SAME_REST_TOLERANCE, flatten_offsets, same_rest};
pub use fsd::{FsdParts, fsd, fsd_parts};
pub use ik::{edit_targets, fabrik};
pub use manifold::precision_recall;
pub use onn::o_nn;
pub use pose_error::{bone_length_error, edit_error, mpjpe};
pub use score::{MAX_SCORE_SAMPLES, PR_K, RigScores, score, score_baselines, subsample};
pub use table::{EvalRow, geometric_mean, markdown_table};

/// Largest vector dimension the distribution metrics accept (512 nodes · 3). The covariance
/// eigendecomposition is O(d³), so this bounds the work one call can cause.
pub const MAX_DIM: usize = 1536;

/// Largest set the nearest-neighbour metrics accept: they are O(n²·d).
pub const MAX_NN_SET: usize = 20_000;

/// Largest set [`fsd()`] accepts (its cost is linear in the set size).
pub const MAX_FSD_SET: usize = 1_000_000;

/// Largest rig (node count) the pose functions accept.
pub const MAX_NODES: usize = 4096;

/// Errors from the evaluation library. Each names the argument (and index) at fault.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EvalError {
    /// A set or list that must not be empty is.
    #[error("{what}: must not be empty")]
    Empty {
        /// The argument.
        what: &'static str,
    },
    /// A set has fewer items than the metric needs.
    #[error("{what}: needs at least {need} items, got {got}")]
    TooFew {
        /// The argument.
        what: &'static str,
        /// The minimum count.
        need: usize,
        /// The count given.
        got: usize,
    },
    /// A set has more items than the limit allows.
    #[error("{what}: at most {max} items allowed, got {got}")]
    TooMany {
        /// The argument.
        what: &'static str,
        /// The limit.
        max: usize,
        /// The count given.
        got: usize,
    },
    /// An item's length differs from the one expected.
    #[error("{what}[{index}]: length {got}, expected {expected}")]
    Length {
        /// The argument.
        what: &'static str,
        /// The item's index.
        index: usize,
        /// The expected length.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("{what}[{index}]: value is not finite")]
    NonFinite {
        /// The argument.
        what: &'static str,
        /// The item's index.
        index: usize,
    },
    /// An index refers past the end of what it indexes.
    #[error("{what}[{index}]: index {value} out of range (len {len})")]
    OutOfRange {
        /// The argument.
        what: &'static str,
        /// Where in the argument.
        index: usize,
        /// The bad index value.
        value: usize,
        /// The length it must be below.
        len: usize,
    },
    /// A parent index is not smaller than its child's index.
    #[error("parents[{index}]: parent {parent} must be smaller than the node's own index")]
    ParentOrder {
        /// The node.
        index: usize,
        /// Its parent.
        parent: usize,
    },
    /// The same joint appears twice where each may appear once.
    #[error("{what}[{index}]: joint {joint} appears more than once")]
    Duplicate {
        /// The argument.
        what: &'static str,
        /// Where the repeat is.
        index: usize,
        /// The repeated joint.
        joint: usize,
    },
    /// A parameter is outside its allowed range.
    #[error("{what}: {problem}")]
    BadParameter {
        /// The parameter.
        what: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// The input is valid but the measure is undefined for it (say, every distance is zero).
    #[error("{0}")]
    Degenerate(String),
    /// The symmetric eigensolver did not converge (only possible for pathological input).
    #[error("eigendecomposition did not converge (dimension {dim})")]
    NoConvergence {
        /// The matrix dimension.
        dim: usize,
    },
}
