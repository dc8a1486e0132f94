//! Rigs: glTF import, the skeleton and skinned mesh types, kinematics, skinning, normalisation,
//! export and procedural test rigs.

pub mod export;
pub mod glb;
pub mod import;
pub mod kinematics;
pub mod normalize;
pub mod procedural;
pub mod skinning;
pub mod types;

pub use types::*;
