//! The denoiser's hyper-parameters and the metadata stored beside its weights.

use serde::{Deserialize, Serialize};

use super::NetError;

/// Upper bound on the number of nodes of one rig. The relation tables grow with the square of
/// the node count, so this bounds the memory one rig can take (about 25 MB at 512 nodes).
pub const MAX_NODES: usize = 512;

/// Upper bound on `d_model`, `ffn` and `feature_dim`, so a malformed config cannot ask for an
/// absurd allocation.
pub const MAX_WIDTH: usize = 8192;

/// The denoiser's architecture. Serialised as JSON beside the weights (see [`super::weights`]).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct DenoiserConfig {
    /// Token width d.
    pub d_model: usize,
    /// Number of transformer layers L.
    pub layers: usize,
    /// Attention heads; must divide `d_model`.
    pub heads: usize,
    /// Hidden width of each layer's feed-forward block.
    pub ffn: usize,
    /// Length of each node's feature vector F_i (0 = no features).
    pub feature_dim: usize,
    /// Hop distances are clipped at this value (AnyTop and DESIGN.md §3: 5).
    pub max_hops: usize,
    /// Number of sinusoidal frequencies of the timestep embedding (the embedding has twice
    /// as many values: one sine and one cosine per frequency).
    pub time_freqs: usize,
    /// Diffusion steps T of the cosine schedule the network is trained for (100). The
    /// network's output parametrisation depends on ᾱ_t, so the network owns its schedule.
    #[serde(default = "default_timesteps")]
    pub timesteps: usize,
    /// Whether the x0 prediction is preconditioned (see [`super::Denoiser`]):
    /// `x0 = c_skip(t)·x_t + c_out(t)·F(c_in(t)·x_t)`, the Gaussian-optimal linear estimate
    /// plus a learned, unit-scale correction (Karras et al. 2022, "EDM", written for the
    /// variance-preserving schedule). `false` makes the network output x0 directly.
    #[serde(default = "default_true")]
    pub precondition: bool,
    /// Per-coordinate standard deviation of the clean targets x0 used by the preconditioning.
    /// Measure it on the training set (RMS of the normalised offsets) and store it here.
    #[serde(default = "default_sigma_data")]
    pub sigma_data: f32,
    /// Layer-norm epsilon.
    #[serde(default = "default_ln_eps")]
    pub ln_eps: f32,
    /// How the trees of a multi-root rig relate in the attention ([`RootLinks`]). Weights
    /// saved before the option existed load as [`RootLinks::Separate`], the relations they
    /// were trained with.
    #[serde(default)]
    pub root_links: RootLinks,
    /// When > 0, every node's token also reads its bone as the noisy pose has it
    /// ([`super::Denoiser`]'s bone input), and this is σ_P: the normalised length of one unit
    /// of x, which puts rest bones and offsets in one frame. 0 turns the input off (weights
    /// saved before it existed).
    #[serde(default)]
    pub bone_input_scale: f32,
    /// Self-conditioning (Chen et al. 2023, "Analog Bits"): every token also reads the x̂0
    /// that the previous denoising move predicted for its node (zeros on the first move), so
    /// each move refines the last estimate instead of starting over. Off in weights saved
    /// before the option existed.
    #[serde(default)]
    pub self_condition: bool,
    /// When > 0, a whole-body rigid-motion head ([`super::rigid::RigidHead`]) turns and
    /// shifts each row's predicted pose by one rotation and shift read from the pooled
    /// tokens, and this is σ_P (the normalised length of one unit of x), as for
    /// `bone_input_scale`. 0 turns it off (weights saved before it existed).
    #[serde(default)]
    pub rigid_motion_scale: f32,
    /// When > 0, every node's token also reads the noisy pose's best rigid fit to the rest
    /// pose ([`super::Denoiser`]'s rigid-fit input): the node's move under the fitted turn,
    /// and its noisy offset with the turn taken out. This is σ_P, as for
    /// `bone_input_scale`. 0 turns it off (weights saved before it existed).
    #[serde(default)]
    pub rigid_input_scale: f32,
    /// When > 0, every node pair also gets a relation class for the distance between its two
    /// rest positions, in this many doubling buckets ([`super::relations::RelationKinds`]).
    /// 0 (weights saved before the option existed) keeps the topological relations only.
    #[serde(default)]
    pub spatial_buckets: usize,
    /// Every node pair also gets a relation class for the signed height of the second node's
    /// rest position above the first's ([`super::relations::height_class`]). Off in weights
    /// saved before the option existed.
    #[serde(default)]
    pub height_relations: bool,
    /// Every node pair also gets a lateral relation class: whether the two rest positions lie
    /// on the same side of the mid-plane, on opposite sides, or one on it, and whether they
    /// are mirror partners ([`super::relations::lateral_class`]). Off in weights saved
    /// before the option existed.
    #[serde(default)]
    pub lateral_relations: bool,
    /// Every node pair also gets a relation class for how far the second node's rest
    /// position sits in front of the first's (+Z, the height classes' edges;
    /// [`super::relations::RelationKinds::forward`]). Off in weights saved before the option
    /// existed.
    #[serde(default)]
    pub forward_relations: bool,
}

/// How the attention relates nodes that lie in different trees of a rig's node forest.
///
/// A rig's nodes form a forest whenever a joint with no skin weight (not a node) sits above
/// weighted ones: the Quaternius dinosaurs' unweighted `Body` bone leaves legs, tail and neck
/// as ten separate trees, and IK foot bones are roots of their own.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RootLinks {
    /// Nodes in different trees are as far apart as the hop clip allows, with no edge type.
    #[default]
    Separate,
    /// The roots are siblings under one virtual root: hop(i, j) = depth(i) + depth(j) + 2 for
    /// nodes of different trees, and two roots are [`super::EdgeType::Sibling`]s. The parts of
    /// one character stay one skeleton, as they are under the unweighted joints above them.
    Siblings,
}

fn default_timesteps() -> usize {
    100
}
fn default_true() -> bool {
    true
}
fn default_sigma_data() -> f32 {
    0.7
}
fn default_ln_eps() -> f32 {
    1e-5
}

impl Default for DenoiserConfig {
    /// AnyTop's sizes (d 128, 4 layers, 4 heads, FFN 1024) with 32 feature dimensions.
    fn default() -> Self {
        Self {
            d_model: 128,
            layers: 4,
            heads: 4,
            ffn: 1024,
            feature_dim: 32,
            max_hops: 5,
            time_freqs: 64,
            timesteps: default_timesteps(),
            precondition: true,
            sigma_data: default_sigma_data(),
            ln_eps: default_ln_eps(),
            root_links: RootLinks::Separate,
            bone_input_scale: 0.0,
            self_condition: false,
            rigid_motion_scale: 0.0,
            rigid_input_scale: 0.0,
            spatial_buckets: 0,
            height_relations: false,
            lateral_relations: false,
            forward_relations: false,
        }
    }
}

impl DenoiserConfig {
    /// Checks that every size is usable, naming the first bad field.
    pub fn validate(&self) -> Result<(), NetError> {
        let bad = |field: &'static str, msg: String| Err(NetError::Config { field, msg });
        if self.d_model < 2 || self.d_model > MAX_WIDTH {
            return bad(
                "d_model",
                format!("{} is not in 2..={MAX_WIDTH}", self.d_model),
            );
        }
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return bad(
                "heads",
                format!(
                    "{} must be ≥ 1 and divide d_model {}",
                    self.heads, self.d_model
                ),
            );
        }
        if self.layers == 0 || self.layers > 64 {
            return bad("layers", format!("{} is not in 1..=64", self.layers));
        }
        if self.ffn == 0 || self.ffn > MAX_WIDTH {
            return bad("ffn", format!("{} is not in 1..={MAX_WIDTH}", self.ffn));
        }
        if self.feature_dim > MAX_WIDTH {
            return bad(
                "feature_dim",
                format!("{} exceeds {MAX_WIDTH}", self.feature_dim),
            );
        }
        if self.max_hops == 0 || self.max_hops > 64 {
            return bad("max_hops", format!("{} is not in 1..=64", self.max_hops));
        }
        if self.time_freqs == 0 || self.time_freqs > 1024 {
            return bad(
                "time_freqs",
                format!("{} is not in 1..=1024", self.time_freqs),
            );
        }
        if self.timesteps < 2 || self.timesteps > 10_000 {
            return bad(
                "timesteps",
                format!("{} is not in 2..=10000", self.timesteps),
            );
        }
        if !(self.sigma_data.is_finite() && self.sigma_data > 0.0) {
            return bad(
                "sigma_data",
                format!("{} must be finite and > 0", self.sigma_data),
            );
        }
        // σ_P-valued switches: 0 is off, anything else must be a usable length.
        for (field, v) in [
            ("bone_input_scale", self.bone_input_scale),
            ("rigid_motion_scale", self.rigid_motion_scale),
            ("rigid_input_scale", self.rigid_input_scale),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, format!("{v} must be finite and ≥ 0"));
            }
        }
        if !(self.ln_eps.is_finite() && self.ln_eps > 0.0) {
            return bad("ln_eps", format!("{} must be finite and > 0", self.ln_eps));
        }
        let most = super::relations::MAX_SPATIAL_BUCKETS;
        if self.spatial_buckets > most {
            return bad(
                "spatial_buckets",
                format!("{} is not in 0..={most}", self.spatial_buckets),
            );
        }
        Ok(())
    }

    /// The relation classes the attention reads for every node pair.
    pub fn relation_kinds(&self) -> super::relations::RelationKinds {
        super::relations::RelationKinds {
            max_hops: self.max_hops,
            links: self.root_links,
            spatial_buckets: self.spatial_buckets,
            height: self.height_relations,
            lateral: self.lateral_relations,
            forward: self.forward_relations,
        }
    }

    /// Number of relation classes per node pair: hop distances `0..=max_hops`, the six edge
    /// types, then the rest-distance buckets, the height, lateral and front-to-back classes.
    pub fn relation_classes(&self) -> usize {
        self.relation_kinds().count()
    }

    /// Matrix-product FLOPs (2·m·n·k per product, multiply and add counted separately) of one
    /// denoising step of one pose of `joints` nodes, as the forward executes them: input and
    /// time embeddings (with the bone, rigid-fit and self-conditioning inputs the config
    /// turns on), per layer the fused QKV, the block-diagonal relation projections, the
    /// attention products (including the relation-bias contractions), output projection and
    /// FFN, then the head. The per-rig cache (e_P, e_F) is not per step and is excluded, as
    /// are element-wise ops (norms, softmax, activations, adds).
    pub fn flops_per_pose_step(&self, joints: usize) -> u64 {
        let (d, j, h) = (self.d_model as u64, joints as u64, self.heads as u64);
        let (r, f, tf) = (
            self.relation_classes() as u64,
            self.ffn as u64,
            self.time_freqs as u64,
        );
        let layer = 2 * d * 3 * d // qkv
            + 2 * 2 * d * (h * r) // q/k relation projections
            + 2 * j * d // q·kᵀ
            + 2 * 2 * h * r * j // relation-bias contractions
            + 2 * j * d // attention · v
            + 2 * d * d // output projection
            + 2 * 2 * d * f; // FFN
        let sc = if self.self_condition { 2 * 3 * d } else { 0 };
        let fit = if self.rigid_input_scale > 0.0 {
            2 * super::denoiser::RIGID_INPUTS as u64 * d
        } else {
            0
        };
        let bone = if self.bone_input_scale > 0.0 {
            2 * super::denoiser::BONE_INPUTS as u64 * d
        } else {
            0
        };
        let token =
            2 * 3 * d + bone + sc + fit + self.layers as u64 * layer + 2 * d * d + 2 * d * 3;
        let rigid = if self.rigid_motion_scale > 0.0 {
            super::rigid::RigidHead::flops_per_pose(self.d_model)
        } else {
            0
        };
        j * token + 2 * (2 * tf * d + d * d) + rigid
    }

    /// Number of trainable scalars.
    pub fn parameter_count(&self) -> usize {
        let d = self.d_model;
        let half = d / 2;
        let r = self.relation_classes();
        let input = (3 * half + half) + (3 * (d - half) + (d - half));
        let features = if self.feature_dim > 0 {
            self.feature_dim * d + d
        } else {
            0
        };
        let bone = if self.bone_input_scale > 0.0 {
            super::denoiser::BONE_INPUTS * d + d
        } else {
            0
        };
        let sc = if self.self_condition { 3 * d + d } else { 0 };
        let fit = if self.rigid_input_scale > 0.0 {
            super::denoiser::RIGID_INPUTS * d + d
        } else {
            0
        };
        let time = (2 * self.time_freqs * d + d) + (d * d + d);
        let layer = 2 * (2 * d) // two layer norms
            + (d * 3 * d + 3 * d) // qkv
            + 2 * r * d // relation query / key embeddings
            + (d * d + d) // output projection
            + (d * self.ffn + self.ffn)
            + (self.ffn * d + d);
        let head = 2 * d + (d * d + d) + (d * 3 + 3);
        let rigid = if self.rigid_motion_scale > 0.0 {
            super::rigid::RigidHead::parameter_count(d)
        } else {
            0
        };
        input + features + bone + sc + fit + time + self.layers * layer + head + rigid
    }
}

/// What the weights were trained on and how to map data into the network. Stored in the JSON
/// beside the weights (and in the safetensors header, so the weights file alone suffices).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ModelMeta {
    /// σ_P: dataset-wide mean offset length of a node from its rest position, in normalised
    /// units (DESIGN.md §2). The network's targets are offsets divided by this.
    pub sigma_p: f32,
    /// Per feature dimension: the mean subtracted before the network sees the features.
    pub feature_mean: Vec<f32>,
    /// Per feature dimension: the standard deviation divided out after the mean.
    pub feature_std: Vec<f32>,
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// Optimiser steps the weights were trained for.
    pub train_steps: u64,
    /// Free-form notes (data, split, wall time); empty when unknown.
    #[serde(default)]
    pub notes: String,
    /// Whether the features end with the joint-name part
    /// ([`crate::features::model_features`]). Absent (false) in cards from before names.
    #[serde(default)]
    pub name_features: bool,
    /// The DDIM η these weights sample with when a caller names no sampler settings: the
    /// value their dev evaluation chose (`models/MODEL_CARD.md`, "Session-10 experiments"). It
    /// belongs to the weights because it is tuned to them: η = 1 suits weights trained with
    /// falls, η = 0 those without. Absent (0: deterministic DDIM) in cards from before it.
    #[serde(default)]
    pub ddim_eta: f32,
    /// The DDIM plan shift these weights sample with when a caller names none
    /// ([`crate::diffusion::Schedule::plan_shifted`]; 1 = even spacing): the value their dev
    /// evaluation chose (`models/MODEL_CARD.md`, "Session-18 experiments"). Absent (1) in
    /// cards from before it.
    #[serde(default = "even_plan")]
    pub ddim_plan_shift: f32,
}

/// The even DDIM plan: the plan shift of cards from before the shift.
fn even_plan() -> f32 {
    1.0
}

impl ModelMeta {
    /// Metadata for an untrained model: σ_P = 1 and identity feature normalisation.
    pub fn untrained(feature_dim: usize) -> Self {
        Self {
            sigma_p: 1.0,
            feature_mean: vec![0.0; feature_dim],
            feature_std: vec![1.0; feature_dim],
            name: "untrained".into(),
            version: "0".into(),
            train_steps: 0,
            notes: String::new(),
            name_features: false,
            ddim_eta: 0.0,
            ddim_plan_shift: 1.0,
        }
    }

    /// Checks σ_P and the normalisation stats against the config.
    pub fn validate(&self, cfg: &DenoiserConfig) -> Result<(), NetError> {
        let bad = |field: &'static str, msg: String| Err(NetError::Config { field, msg });
        if !(self.sigma_p.is_finite() && self.sigma_p > 0.0) {
            return bad(
                "meta.sigma_p",
                format!("{} must be finite and > 0", self.sigma_p),
            );
        }
        if !(self.ddim_eta.is_finite() && (0.0..=1.0).contains(&self.ddim_eta)) {
            return bad(
                "meta.ddim_eta",
                format!("{} is not in [0, 1]", self.ddim_eta),
            );
        }
        if let Err(msg) = crate::diffusion::check_plan_shift(self.ddim_plan_shift) {
            return bad("meta.ddim_plan_shift", msg);
        }
        if self.feature_mean.len() != cfg.feature_dim {
            return bad(
                "meta.feature_mean",
                format!(
                    "has {} values, feature_dim is {}",
                    self.feature_mean.len(),
                    cfg.feature_dim
                ),
            );
        }
        if self.feature_std.len() != cfg.feature_dim {
            return bad(
                "meta.feature_std",
                format!(
                    "has {} values, feature_dim is {}",
                    self.feature_std.len(),
                    cfg.feature_dim
                ),
            );
        }
        if let Some(i) = self.feature_mean.iter().position(|v| !v.is_finite()) {
            return bad("meta.feature_mean", format!("value {i} is not finite"));
        }
        if let Some(i) = self
            .feature_std
            .iter()
            .position(|v| !(v.is_finite() && *v > 0.0))
        {
            return bad(
                "meta.feature_std",
                format!("value {i} must be finite and > 0"),
            );
        }
        Ok(())
    }

    /// Applies the stored normalisation to one node's raw feature vector.
    pub fn normalise_features(&self, raw: &[f32]) -> Result<Vec<f32>, NetError> {
        if raw.len() != self.feature_mean.len() {
            return Err(NetError::Input {
                field: "features",
                msg: format!(
                    "has {} values, expected {}",
                    raw.len(),
                    self.feature_mean.len()
                ),
            });
        }
        Ok(raw
            .iter()
            .zip(self.feature_mean.iter().zip(&self.feature_std))
            .map(|(v, (m, s))| (v - m) / s)
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::denoiser::{BONE_INPUTS, RIGID_INPUTS};

    /// Each per-step input the config turns on adds its own d-wide product per node, and
    /// nothing else: the FLOP count follows the forward, not a fixed size.
    #[test]
    fn each_per_step_input_adds_its_product_to_the_flop_count() {
        let base = DenoiserConfig {
            layers: 3,
            ffn: 256,
            ..DenoiserConfig::default()
        };
        let (d, j) = (base.d_model as u64, 50u64);
        let flops = |cfg: &DenoiserConfig| cfg.flops_per_pose_step(j as usize);
        let bone = DenoiserConfig {
            bone_input_scale: 1.0,
            ..base.clone()
        };
        assert_eq!(flops(&bone) - flops(&base), j * 2 * BONE_INPUTS as u64 * d);
        let fit = DenoiserConfig {
            rigid_input_scale: 0.1,
            ..base.clone()
        };
        assert_eq!(flops(&fit) - flops(&base), j * 2 * RIGID_INPUTS as u64 * d);
        let sc = DenoiserConfig {
            self_condition: true,
            ..base.clone()
        };
        assert_eq!(flops(&sc) - flops(&base), j * 2 * 3 * d);
        // More nodes, more work; a bigger FFN, more work.
        assert!(base.flops_per_pose_step(51) > flops(&base));
        let wide = DenoiserConfig {
            ffn: 512,
            ..base.clone()
        };
        assert_eq!(
            flops(&wide) - flops(&base),
            j * base.layers as u64 * 2 * 2 * d * 256
        );
    }
}
