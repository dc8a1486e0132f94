//! Experiment: how much of the samples' whole-body motion the rigid-motion head carries, and
//! whether exaggerating it helps on unseen rigs.
//!
//! A model trained with `vips-train --rigid-motion` predicts one rotation and shift per pose
//! (`net::rigid`). This scales that motion by each gain given (`Denoiser::set_rigid_gain`: 0
//! switches the head's motion off, 1 is the trained model) and scores the plain DDIM-25 η 1
//! sampler on the dev rigs with `vips-eval`'s seeds, so the rows are a paired comparison on
//! one set of weights from the same noise.
//!
//! ```text
//! cargo build --release -p vips-models --example rigid_gain_sweep
//! RAYON_NUM_THREADS=1 target/release/examples/rigid_gain_sweep runs/RUN/model 200 1 0 1.5 2
//! ```
//! Reads `../shared/data/rigs` through the dataset cache in `cache/`.
mod common;

use anyhow::Context;
use models::diffusion::{self, Sampler};
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .context("usage: rigid_gain_sweep MODEL_DIR COUNT GAIN...")?;
    let count: usize = args.next().context("COUNT")?.parse()?;
    let gains: Vec<f32> = args.map(|a| a.parse()).collect::<Result<_, _>>()?;
    let (ds, mut loaded) = common::dataset_and_model(dir.as_ref())?;
    let rigs = common::scored_dev_rigs(&ds)?;
    let sp = loaded.card.meta.sigma_p;
    for gain in gains {
        loaded.model.set_rigid_gain(gain)?;
        let mut tally = common::Tally::default();
        let mut per_rig = Vec::new();
        for r in &rigs {
            let prep = Arc::new(r.rig.prepare(&loaded)?);
            let sampler = Sampler::Ddim {
                steps: 25,
                eta: 1.0,
                shift: 1.0,
            };
            let x = diffusion::sample(&loaded.model, &prep, count, sampler, r.seed)?;
            let s = r.score(&x, sp)?;
            per_rig.push(format!("{} {:.3}", r.name(), tally.add(&s, r.denom)));
        }
        println!("gain {gain}: {}", tally.summary()?);
        println!("  {}", per_rig.join(", "));
    }
    Ok(())
}
