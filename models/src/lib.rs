//! vips models: rigs, kinematics, features, the pose-space denoiser, samplers, training and
//! evaluation.
//!
//! Data flows one way: glTF bytes → [`rig`] → [`features`] → [`net`] → [`diffusion`] → poses →
//! glTF/JSON out. Training ([`data`], [`train`]) and evaluation ([`eval`]) sit beside that flow.

pub mod data;
pub mod diffusion;
pub mod eval;
pub mod features;
pub mod net;
pub mod pose_json;
pub mod pose_space;
pub mod rig;
pub mod train;
