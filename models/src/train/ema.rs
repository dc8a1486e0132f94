//! Exponential moving average of the weights; the shipped model uses the averaged weights.

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var};

/// The warm-up constant `k` of the shipped average (see [`Ema::update`]): until the decay cap
/// binds, the average lags the weights by about `step / (k + 1)` steps.
pub const DEFAULT_WARMUP: f64 = 9.0;

/// A shadow copy of named variables, updated as `ema = d·ema + (1 − d)·w`.
pub struct Ema {
    /// Decay per step.
    pub decay: f64,
    /// The warm-up constant `k`: the decay of step `s` is at most `(1 + s) / (1 + k + s)`.
    pub warmup: f64,
    shadow: Vec<(String, Var, Tensor)>,
}

impl Ema {
    /// Starts the average at the variables' current values, with the [`DEFAULT_WARMUP`].
    pub fn new(vars: &[(String, Var)], decay: f64) -> Result<Ema> {
        Self::with_warmup(vars, decay, DEFAULT_WARMUP)
    }

    /// Starts the average at the variables' current values, with warm-up constant `warmup`.
    /// A `decay` of 1 leaves the warm-up alone in charge: a power-law average whose window
    /// grows with the run (it lags the weights by about `step / (warmup + 1)` steps), the
    /// kind EDM2's post-hoc EMA uses.
    pub fn with_warmup(vars: &[(String, Var)], decay: f64, warmup: f64) -> Result<Ema> {
        let shadow = vars
            .iter()
            .map(|(n, v)| Ok((n.clone(), v.clone(), v.as_tensor().detach().copy()?)))
            .collect::<Result<_>>()?;
        Ok(Ema {
            decay,
            warmup,
            shadow,
        })
    }

    /// Folds the variables' current values into the average. Early on the decay is smaller
    /// (`min(decay, (1 + step) / (1 + k + step))`, `k` = [`Ema::warmup`]) so the average is not
    /// stuck at the random start.
    pub fn update(&mut self, step: u64) -> Result<()> {
        let s = step as f64;
        let d = self.decay.min((1.0 + s) / (1.0 + self.warmup + s));
        for (_, var, avg) in self.shadow.iter_mut() {
            *avg = ((&*avg * d)? + (var.as_tensor().detach() * (1.0 - d))?)?;
        }
        Ok(())
    }

    /// The averaged weights by variable name.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.shadow
            .iter()
            .map(|(n, _, t)| (n.clone(), t.clone()))
            .collect()
    }

    /// Replaces the averages with saved ones (missing names keep their current value).
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>) {
        for (n, _, t) in self.shadow.iter_mut() {
            if let Some(s) = saved.get(n) {
                *t = s.clone();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn average_trails_the_weights() -> Result<()> {
        let w = Var::from_tensor(&Tensor::new(&[0.0f32], &Device::Cpu)?)?;
        let mut ema = Ema::new(&[("w".into(), w.clone())], 0.9)?;
        w.set(&Tensor::new(&[1.0f32], &Device::Cpu)?)?;
        for s in 0..1000 {
            ema.update(s)?;
        }
        let v = ema.tensors()["w"].to_vec1::<f32>()?[0];
        assert!((v - 1.0).abs() < 1e-3, "{v}");
        Ok(())
    }

    /// The weights climb 0, 1, 2, …; each average's value after `n` steps.
    fn averages_of_a_ramp(warmups: &[f64], n: u64) -> Result<Vec<f32>> {
        let w = Var::from_tensor(&Tensor::new(&[0.0f32], &Device::Cpu)?)?;
        let vars = [("w".to_string(), w.clone())];
        let mut emas: Vec<Ema> = warmups
            .iter()
            .map(|&k| Ema::with_warmup(&vars, 1.0, k))
            .collect::<Result<_>>()?;
        for s in 0..n {
            w.set(&Tensor::new(&[(s + 1) as f32], &Device::Cpu)?)?;
            for e in emas.iter_mut() {
                e.update(s)?;
            }
        }
        emas.iter()
            .map(|e| Ok(e.tensors()["w"].to_vec1::<f32>()?[0]))
            .collect()
    }

    #[test]
    fn a_larger_warmup_constant_averages_a_shorter_recent_window() -> Result<()> {
        // A power-law average of a ramp 1..=n lags the last value by n/(k+1).
        let n = 2000;
        let v = averages_of_a_ramp(&[3.0, 9.0, 25.0], n)?;
        let lag: Vec<f32> = v.iter().map(|x| n as f32 - x).collect();
        assert!(lag[0] > lag[1] && lag[1] > lag[2], "lags {lag:?}");
        for (l, k) in lag.iter().zip([3.0f32, 9.0, 25.0]) {
            let want = n as f32 / (k + 1.0);
            assert!(
                (l / want - 1.0).abs() < 0.02,
                "k {k}: lag {l}, about {want}"
            );
        }
        Ok(())
    }

    #[test]
    fn new_is_the_default_warmup() -> Result<()> {
        let w = Var::from_tensor(&Tensor::new(&[0.0f32], &Device::Cpu)?)?;
        let vars = [("w".to_string(), w.clone())];
        let mut a = Ema::new(&vars, 0.999)?;
        let mut b = Ema::with_warmup(&vars, 0.999, DEFAULT_WARMUP)?;
        for s in 0..50u64 {
            w.set(&Tensor::new(&[(s as f32).sin()], &Device::Cpu)?)?;
            a.update(s)?;
            b.update(s)?;
        }
        assert_eq!(
            a.tensors()["w"].to_vec1::<f32>()?,
            b.tensors()["w"].to_vec1::<f32>()?
        );
        Ok(())
    }
}
