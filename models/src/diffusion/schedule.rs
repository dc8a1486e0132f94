//! The cosine noise schedule (Nichol & Dhariwal 2021) and the timestep plans of the samplers.
//!
//! Timesteps are indices `t ∈ [0, T−1]`; `q(x_t | x0) = N(√ᾱ_t x0, (1−ᾱ_t) I)` with
//! `ᾱ_t = Π_{s≤t} (1 − β_s)`. The clean level below t = 0 is written `None` (ᾱ = 1).

/// Errors building a schedule or a plan.
#[derive(Debug, thiserror::Error)]
pub enum ScheduleError {
    /// A schedule length, step count or timestep is out of range.
    #[error("invalid {field}: {msg}")]
    Range {
        /// The offending argument.
        field: &'static str,
        /// What is wrong with it.
        msg: String,
    },
}

/// A discrete variance-preserving noise schedule.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    betas: Vec<f64>,
    alphas_cumprod: Vec<f64>,
}

/// Largest β of the cosine schedule (its last steps would otherwise reach 1).
const MAX_BETA: f64 = 0.999;
/// The cosine schedule's offset s.
const COSINE_S: f64 = 0.008;

impl Schedule {
    /// The cosine schedule with `steps` timesteps (T = 100 in this project):
    /// `ᾱ(τ) = cos²((τ/T + s)/(1 + s) · π/2)`, `β_t = min(1 − ᾱ(t+1)/ᾱ(t), 0.999)`.
    pub fn cosine(steps: usize) -> Result<Self, ScheduleError> {
        if !(2..=10_000).contains(&steps) {
            return Err(ScheduleError::Range {
                field: "steps",
                msg: format!("{steps} is not in 2..=10000"),
            });
        }
        let f = |tau: f64| {
            ((tau / steps as f64 + COSINE_S) / (1.0 + COSINE_S) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let betas: Vec<f64> = (0..steps)
            .map(|t| (1.0 - f(t as f64 + 1.0) / f(t as f64)).min(MAX_BETA))
            .collect();
        let mut acc = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Ok(Self {
            betas,
            alphas_cumprod,
        })
    }

    /// Number of timesteps T.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    /// Always false (T ≥ 2).
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// β_t for every t.
    pub fn betas(&self) -> &[f64] {
        &self.betas
    }

    /// ᾱ_t for every t.
    pub fn alphas_cumprod(&self) -> &[f64] {
        &self.alphas_cumprod
    }

    /// ᾱ at a level: `Some(t)` is timestep t, `None` the clean level (1).
    pub fn alpha_bar(&self, level: Option<usize>) -> Result<f64, ScheduleError> {
        match level {
            None => Ok(1.0),
            Some(t) => self
                .alphas_cumprod
                .get(t)
                .copied()
                .ok_or_else(|| ScheduleError::Range {
                    field: "t",
                    msg: format!("{t} is not in 0..{}", self.len()),
                }),
        }
    }

    /// ᾱ at a fractional timestep in `[0, T−1]`, interpolated linearly between indices.
    pub fn alpha_bar_frac(&self, t: f32) -> Result<f64, ScheduleError> {
        let last = (self.len() - 1) as f32;
        if !(t.is_finite() && (0.0..=last).contains(&t)) {
            return Err(ScheduleError::Range {
                field: "t",
                msg: format!("{t} is not in [0, {last}]"),
            });
        }
        let lo = t.floor() as usize;
        let hi = (lo + 1).min(self.len() - 1);
        let w = f64::from(t) - lo as f64;
        Ok(self.alphas_cumprod[lo] * (1.0 - w) + self.alphas_cumprod[hi] * w)
    }

    /// The descending timesteps of a `steps`-step sampler, `steps ∈ 1..=T`, "trailing"
    /// spacing: `t_k = round(T − k·T/steps) − 1`, so every plan starts at T−1 (pure noise)
    /// and `steps = T` visits every timestep.
    pub fn plan(&self, steps: usize) -> Result<Vec<usize>, ScheduleError> {
        let total = self.len();
        if steps == 0 || steps > total {
            return Err(ScheduleError::Range {
                field: "steps",
                msg: format!("{steps} is not in 1..={total}"),
            });
        }
        let ratio = total as f64 / steps as f64;
        let mut ts: Vec<usize> = (0..steps)
            .map(|k| ((total as f64 - k as f64 * ratio).round() as usize).saturating_sub(1))
            .collect();
        ts.dedup();
        Ok(ts)
    }

    /// A `steps`-step plan whose spacing is shifted by `shift` ∈ [[`MIN_PLAN_SHIFT`],
    /// [`MAX_PLAN_SHIFT`]]: with `u = 1 − k/steps`, step k sits at level
    /// `round(T·v(u)) − 1`, `v(u) = s·u / (1 + (s − 1)·u)` (the time shift of SD3, applied
    /// to the plan rather than to training). `shift < 1` puts more of the steps near the
    /// clean end, where a skeleton's fine detail (bone lengths, contacts) is settled; `shift
    /// > 1` puts them at high noise. `shift = 1` is [`Schedule::plan`], bit for bit.
    ///
    /// Every plan starts at T−1 and descends strictly with exactly `steps` entries: a level
    /// that rounds onto the one before moves down by one, and none drops below the room the
    /// steps after it need, so `steps = T` still visits every level.
    pub fn plan_shifted(&self, steps: usize, shift: f32) -> Result<Vec<usize>, ScheduleError> {
        check_plan_shift(shift).map_err(|msg| ScheduleError::Range {
            field: "plan_shift",
            msg,
        })?;
        if shift == 1.0 {
            return self.plan(steps);
        }
        let total = self.len();
        if steps == 0 || steps > total {
            return Err(ScheduleError::Range {
                field: "steps",
                msg: format!("{steps} is not in 1..={total}"),
            });
        }
        let s = f64::from(shift);
        let mut ts: Vec<usize> = Vec::with_capacity(steps);
        for k in 0..steps {
            let u = 1.0 - k as f64 / steps as f64;
            let v = s * u / (1.0 + (s - 1.0) * u);
            let raw = ((total as f64 * v).round() as usize).saturating_sub(1);
            let below_prev = ts.last().map_or(total - 1, |&p: &usize| p - 1);
            // `steps − 1 − k` levels must remain below this one for the steps after it.
            ts.push(raw.min(below_prev).max(steps - 1 - k));
        }
        Ok(ts)
    }
}

/// Smallest plan shift [`Schedule::plan_shifted`] accepts.
pub const MIN_PLAN_SHIFT: f32 = 0.1;
/// Largest plan shift [`Schedule::plan_shifted`] accepts.
pub const MAX_PLAN_SHIFT: f32 = 10.0;

/// Checks a plan shift against [`MIN_PLAN_SHIFT`]..=[`MAX_PLAN_SHIFT`]; the error says what
/// is wrong, for the caller to put under its own field name.
pub fn check_plan_shift(shift: f32) -> Result<(), String> {
    if shift.is_finite() && (MIN_PLAN_SHIFT..=MAX_PLAN_SHIFT).contains(&shift) {
        Ok(())
    } else {
        Err(format!(
            "{shift} is not in [{MIN_PLAN_SHIFT}, {MAX_PLAN_SHIFT}]"
        ))
    }
}
