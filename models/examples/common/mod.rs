//! What the diagnostics share: the dataset from its default cache, a trained model, and that
//! model's samples.

use candle_core::Device;
use models::data::{BuildOptions, Dataset, RigRecord, load_or_build};
use models::diffusion::{self, Sampler};
use models::net::weights::{self, LoadedModel};
use std::sync::Arc;

/// The dataset of `../shared/data/rigs` through the cache in `cache/` (built on first use).
pub fn dataset() -> anyhow::Result<Dataset> {
    Ok(load_or_build(
        "../shared/data/rigs".as_ref(),
        "cache".as_ref(),
        &BuildOptions::default(),
        false,
    )?)
}

/// [`dataset`], and the model in `model_dir`, on the CPU.
pub fn dataset_and_model(model_dir: &std::path::Path) -> anyhow::Result<(Dataset, LoadedModel)> {
    Ok((dataset()?, weights::load_dir(model_dir, &Device::Cpu)?))
}

/// `count` DDIM-25 (η = 0) samples of the rig `r` from `loaded`, seeded by `seed`, as node
/// offsets from rest in the normalised frame (σ_P applied).
// Each example compiles its own copy of this module, and not every example samples.
#[allow(dead_code)]
pub fn ddim_offsets(
    loaded: &LoadedModel,
    r: &RigRecord,
    count: usize,
    seed: u64,
) -> anyhow::Result<Vec<Vec<[f32; 3]>>> {
    let prep = Arc::new(r.prepare(loaded)?);
    let n = r.rest.len();
    let sp = loaded.card.meta.sigma_p;
    let x = diffusion::sample(
        &loaded.model,
        &prep,
        count,
        Sampler::Ddim {
            steps: 25,
            eta: 0.0,
        },
        seed,
    )?;
    Ok(x.chunks(n * 3)
        .map(|c| {
            (0..n)
                .map(|j| std::array::from_fn(|k| c[j * 3 + k] * sp))
                .collect()
        })
        .collect())
}
