//! Exponential moving average of the weights; the shipped model uses the averaged weights.

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var};

/// A shadow copy of named variables, updated as `ema = d·ema + (1 − d)·w`.
pub struct Ema {
    /// Decay per step.
    pub decay: f64,
    shadow: Vec<(String, Var, Tensor)>,
}

impl Ema {
    /// Starts the average at the variables' current values.
    pub fn new(vars: &[(String, Var)], decay: f64) -> Result<Ema> {
        let shadow = vars
            .iter()
            .map(|(n, v)| Ok((n.clone(), v.clone(), v.as_tensor().detach().copy()?)))
            .collect::<Result<_>>()?;
        Ok(Ema { decay, shadow })
    }

    /// Folds the variables' current values into the average. Early on the decay is smaller
    /// (`min(decay, (1 + step) / (10 + step))`) so the average is not stuck at the random start.
    pub fn update(&mut self, step: u64) -> Result<()> {
        let d = self.decay.min((1.0 + step as f64) / (10.0 + step as f64));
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
}
