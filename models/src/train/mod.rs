//! Training: the optimiser, the weight average, and the trainer loop behind `vips-train`.

pub mod ema;
pub mod optim;
pub mod trainer;

pub use trainer::{TrainConfig, TrainError, Trainer};
