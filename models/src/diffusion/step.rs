//! The one update rule every sampler, inverter and guided sampler shares.
//!
//! A [`Move`] evaluates the model once at its [`Move::model_t`] to get x̂0, then sets
//! `x ← c_x0·x̂0 + c_x·x + c_noise·z` with `z ~ N(0, I)`. The coefficients follow from the
//! DDIM family (Song et al. 2021) written for an x0-predicting network:
//!
//! ```text
//! ε̂      = (x_t − √ᾱ_t x̂0) / √(1 − ᾱ_t)
//! σ      = η · √((1 − ᾱ_prev)/(1 − ᾱ_t)) · √(1 − ᾱ_t/ᾱ_prev)
//! x_prev = √ᾱ_prev x̂0 + √(1 − ᾱ_prev − σ²) ε̂ + σ z
//! ```
//!
//! With consecutive timesteps and η = 1 this is exactly DDPM's ancestral step (the
//! posterior q(x_{t−1} | x_t, x̂0), paper eq. inference_step); a test checks it against the
//! posterior-mean formula. DDIM inversion runs the η = 0 map towards higher noise.

use super::DiffusionError;
use super::schedule::Schedule;

/// One step of a plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Move {
    /// Denoise from timestep `t` to level `to` (`None` = clean) with stochasticity `eta`
    /// (0 = deterministic DDIM, 1 = DDPM for consecutive steps).
    Denoise {
        /// Current timestep.
        t: usize,
        /// Next level.
        to: Option<usize>,
        /// η.
        eta: f32,
    },
    /// DDIM inversion from level `from` to the noisier timestep `to`.
    ///
    /// From a timestep: `x_to = √ᾱ_to x̂0 + √(1−ᾱ_to) ε̂`, with x̂0 and ε̂ from the model at
    /// (x_from, from). From the clean level (`None`) there is no ε̂ to reuse; instead the
    /// step solves `f(x_to, to) = x_clean` with one fixed-point iteration from
    /// `x_to = x_clean`: `x_to = 2·x_clean − f(x_clean, to)`. Re-sampling ends with
    /// `f(x_to, to)`, so this first step is what lets the round trip return to the pose.
    Invert {
        /// Current level.
        from: Option<usize>,
        /// Next, noisier timestep.
        to: usize,
    },
}

/// `x ← x0·x̂0 + x·x + noise·z`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Coeffs {
    /// Weight of the model's x̂0.
    pub x0: f32,
    /// Weight of the current state.
    pub x: f32,
    /// Standard deviation of the fresh noise.
    pub noise: f32,
}

impl Move {
    /// The timestep the model is evaluated at.
    pub fn model_t(&self) -> usize {
        match *self {
            Move::Denoise { t, .. } => t,
            Move::Invert { from, to } => from.unwrap_or(to),
        }
    }

    /// The update coefficients under `schedule`.
    pub fn coeffs(&self, schedule: &Schedule) -> Result<Coeffs, DiffusionError> {
        match *self {
            Move::Denoise { t, to, eta } => {
                let a_t = schedule.alpha_bar(Some(t))?;
                let a_p = schedule.alpha_bar(to)?;
                if to.is_some_and(|p| p >= t) {
                    return Err(DiffusionError::Plan(format!(
                        "denoise {t} → {to:?} goes up"
                    )));
                }
                let var = f64::from(eta).powi(2) * (1.0 - a_p) / (1.0 - a_t) * (1.0 - a_t / a_p);
                let var = var.max(0.0);
                let c_eps = (1.0 - a_p - var).max(0.0).sqrt();
                let c_x = c_eps / (1.0 - a_t).sqrt();
                Ok(Coeffs {
                    x0: (a_p.sqrt() - c_x * a_t.sqrt()) as f32,
                    x: c_x as f32,
                    noise: var.sqrt() as f32,
                })
            }
            Move::Invert { from: None, .. } => Ok(Coeffs {
                x0: -1.0,
                x: 2.0,
                noise: 0.0,
            }),
            Move::Invert { from: Some(f), to } => {
                if to <= f {
                    return Err(DiffusionError::Plan(format!("invert {f} → {to} goes down")));
                }
                let a_f = schedule.alpha_bar(Some(f))?;
                let a_t = schedule.alpha_bar(Some(to))?;
                let c_x = ((1.0 - a_t) / (1.0 - a_f)).sqrt();
                Ok(Coeffs {
                    x0: (a_t.sqrt() - c_x * a_f.sqrt()) as f32,
                    x: c_x as f32,
                    noise: 0.0,
                })
            }
        }
    }
}

/// Ancestral DDPM over every timestep, T−1 down to the clean level.
pub fn ddpm_moves(schedule: &Schedule) -> Vec<Move> {
    (0..schedule.len())
        .rev()
        .map(|t| Move::Denoise {
            t,
            to: t.checked_sub(1),
            eta: 1.0,
        })
        .collect()
}

/// DDIM with `steps` steps (1..=T), stochasticity η ∈ [0, 1] and the plan spacing `shift`
/// ([`Schedule::plan_shifted`]).
pub fn ddim_moves(
    schedule: &Schedule,
    steps: usize,
    eta: f32,
    shift: f32,
) -> Result<Vec<Move>, DiffusionError> {
    if !(eta.is_finite() && (0.0..=1.0).contains(&eta)) {
        return Err(DiffusionError::Input {
            field: "eta",
            msg: format!("{eta} is not in [0, 1]"),
        });
    }
    let ts = schedule.plan_shifted(steps, shift)?;
    Ok(ts
        .iter()
        .enumerate()
        .map(|(k, &t)| Move::Denoise {
            t,
            to: ts.get(k + 1).copied(),
            eta,
        })
        .collect())
}

/// DDIM inversion with `steps` steps: the η = 0 DDIM plan of the same length, reversed.
pub fn invert_moves(schedule: &Schedule, steps: usize) -> Result<Vec<Move>, DiffusionError> {
    let mut ts = schedule.plan(steps)?;
    ts.reverse();
    let mut moves = Vec::with_capacity(ts.len());
    let mut from = None;
    for &to in &ts {
        moves.push(Move::Invert { from, to });
        from = Some(to);
    }
    Ok(moves)
}
