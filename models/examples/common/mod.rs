//! What the diagnostics share: the dataset from its default cache and a trained model.

use candle_core::Device;
use models::data::{BuildOptions, Dataset, load_or_build};
use models::net::weights::{self, LoadedModel};

/// The dataset of `../shared/data/rigs` through the cache in `cache/` (built on first use),
/// and the model in `model_dir`, on the CPU.
pub fn dataset_and_model(model_dir: &std::path::Path) -> anyhow::Result<(Dataset, LoadedModel)> {
    let ds = load_or_build(
        "../shared/data/rigs".as_ref(),
        "cache".as_ref(),
        &BuildOptions::default(),
        false,
    )?;
    Ok((ds, weights::load_dir(model_dir, &Device::Cpu)?))
}
