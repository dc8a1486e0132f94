//! Branch dropout for training: per layer, the attention and the FFN branch are each scaled
//! by a random 0-or-1/(1−p) mask before they join the residual stream (inverted dropout, as
//! in the original transformer). The masks come from the caller's seeded generator, so a
//! training run stays reproducible; inference never uses them.

use candle_core::{Device, Tensor};
use rand::Rng;

use super::NetError;

/// The largest dropout probability accepted: above it the surviving branch is scaled by
/// more than 4× and training is unstable.
pub const MAX_BRANCH_DROPOUT: f32 = 0.75;

/// The masks of one training forward: two `[tokens, d]` masks per layer (attention, FFN).
#[derive(Debug)]
pub struct BranchDropout {
    masks: Vec<Tensor>,
    tokens: usize,
    d: usize,
}

impl BranchDropout {
    /// Draws the masks for `layers` layers over `tokens` rows (batch × padded nodes) of
    /// width `d`, each value kept with probability 1 − p and then scaled by 1/(1 − p).
    pub fn draw(
        p: f32,
        layers: usize,
        tokens: usize,
        d: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self, NetError> {
        if !(0.0..=MAX_BRANCH_DROPOUT).contains(&p) {
            return Err(NetError::Input {
                field: "branch_dropout",
                msg: format!("{p} is not in [0, {MAX_BRANCH_DROPOUT}]"),
            });
        }
        let keep = 1.0 / (1.0 - p);
        let masks = (0..2 * layers)
            .map(|_| {
                let m: Vec<f32> = (0..tokens * d)
                    .map(|_| if rng.random::<f32>() < p { 0.0 } else { keep })
                    .collect();
                Tensor::from_vec(m, (tokens, d), device)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { masks, tokens, d })
    }

    /// The attention and FFN masks of layer `l`, after checking that they were drawn for
    /// `layers` layers of `tokens × d` activations.
    pub(crate) fn layer(
        &self,
        l: usize,
        layers: usize,
        tokens: usize,
        d: usize,
    ) -> Result<[&Tensor; 2], NetError> {
        if self.masks.len() != 2 * layers || self.tokens != tokens || self.d != d {
            return Err(NetError::Input {
                field: "branch_dropout",
                msg: format!(
                    "masks for {} layers of [{}, {}] do not fit {layers} layers of [{tokens}, {d}]",
                    self.masks.len() / 2,
                    self.tokens,
                    self.d
                ),
            });
        }
        Ok([&self.masks[2 * l], &self.masks[2 * l + 1]])
    }
}
