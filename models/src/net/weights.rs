//! Weights I/O: safetensors for the tensors plus a JSON [`ModelCard`] (config and
//! [`ModelMeta`]) beside them. The card is also embedded in the safetensors header (key
//! `vips.card`), so the weights file alone is enough to load a model, e.g. from
//! `include_bytes!`.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::NetError;
use super::config::{DenoiserConfig, ModelMeta};
use super::denoiser::Denoiser;
use super::layers::Ops;

/// File name of the tensors inside a model directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// File name of the JSON card inside a model directory.
pub const CARD_FILE: &str = "model.json";
/// Header key of the embedded card.
pub const CARD_KEY: &str = "vips.card";
/// Largest weights file accepted (bytes): a bound on what a load may allocate.
pub const MAX_WEIGHTS_BYTES: usize = 1 << 30;

/// The JSON stored beside the weights.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ModelCard {
    /// Architecture.
    pub config: DenoiserConfig,
    /// σ_P, feature normalisation and provenance.
    pub meta: ModelMeta,
}

/// A loaded model ready for inference (its forward defaults to [`Ops::Fused`]).
#[derive(Clone, Debug)]
pub struct LoadedModel {
    /// The network.
    pub model: Denoiser,
    /// Its card.
    pub card: ModelCard,
}

/// The current values of a `VarMap`'s variables, by name.
pub fn varmap_tensors(varmap: &VarMap) -> Result<HashMap<String, Tensor>, NetError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| NetError::Weights("VarMap lock is poisoned".into()))?;
    Ok(data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect())
}

/// Saves a trained `VarMap` as `dir/model.safetensors` + `dir/model.json`.
pub fn save(
    varmap: &VarMap,
    config: &DenoiserConfig,
    meta: &ModelMeta,
    dir: &Path,
) -> Result<(), NetError> {
    save_tensors(&varmap_tensors(varmap)?, config, meta, dir)
}

/// Saves named tensors (e.g. EMA weights) as `dir/model.safetensors` + `dir/model.json`.
pub fn save_tensors(
    tensors: &HashMap<String, Tensor>,
    config: &DenoiserConfig,
    meta: &ModelMeta,
    dir: &Path,
) -> Result<(), NetError> {
    let card = ModelCard {
        config: config.clone(),
        meta: meta.clone(),
    };
    let bytes = to_bytes(tensors, &card)?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| NetError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let wpath = dir.join(WEIGHTS_FILE);
    std::fs::write(&wpath, bytes).map_err(io(&wpath))?;
    let cpath = dir.join(CARD_FILE);
    std::fs::write(&cpath, serde_json::to_vec_pretty(&card)?).map_err(io(&cpath))?;
    Ok(())
}

/// Serialises named f32 tensors to safetensors bytes with the card in the header.
pub fn to_bytes(tensors: &HashMap<String, Tensor>, card: &ModelCard) -> Result<Vec<u8>, NetError> {
    card.config.validate()?;
    card.meta.validate(&card.config)?;
    let mut views = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let data: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        views.push((
            name.clone(),
            F32View {
                shape: t.dims().to_vec(),
                bytes,
            },
        ));
    }
    let header = HashMap::from([(CARD_KEY.to_string(), serde_json::to_string(card)?)]);
    safetensors::serialize(views, Some(header)).map_err(|e| NetError::Weights(e.to_string()))
}

/// Loads `dir/model.safetensors` with the card from `dir/model.json`.
pub fn load_dir(dir: &Path, device: &Device) -> Result<LoadedModel, NetError> {
    // Unchecked here: `load_with_card` checks the card once, for every way in.
    let card = parse_card_file(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let io = |source| NetError::Io {
        path: path.clone(),
        source,
    };
    // Refuse an oversized file before reading it into memory.
    let len = std::fs::metadata(&path).map_err(io)?.len();
    check_size(usize::try_from(len).unwrap_or(usize::MAX))?;
    let weights = std::fs::read(&path).map_err(io)?;
    load_with_card(&weights, card, device)
}

/// Refuses a weights file over [`MAX_WEIGHTS_BYTES`].
fn check_size(len: usize) -> Result<(), NetError> {
    if len > MAX_WEIGHTS_BYTES {
        return Err(NetError::Weights(format!(
            "{len} bytes exceed the limit of {MAX_WEIGHTS_BYTES}"
        )));
    }
    Ok(())
}

/// Reads and checks `dir/model.json` alone, without the tensors: the architecture, σ_P and
/// provenance, for tools that need only a model's shape (`vips-bench --like`). Errors name
/// the file.
pub fn read_card(dir: &Path) -> Result<ModelCard, NetError> {
    let card = parse_card_file(dir)?;
    card.config.validate()?;
    card.meta.validate(&card.config)?;
    Ok(card)
}

/// Reads and parses `dir/model.json`, naming the file in every error; checks nothing else.
fn parse_card_file(dir: &Path) -> Result<ModelCard, NetError> {
    let path = dir.join(CARD_FILE);
    let bytes = std::fs::read(&path).map_err(|source| NetError::Io {
        path: path.clone(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|source| NetError::Card { path, source })
}

/// Loads a model from in-memory safetensors bytes. `card_json` overrides the card embedded
/// in the header; with `None` the embedded card is used.
pub fn load_bytes(
    weights: &[u8],
    card_json: Option<&[u8]>,
    device: &Device,
) -> Result<LoadedModel, NetError> {
    let card: ModelCard = match card_json {
        Some(json) => serde_json::from_slice(json)?,
        None => embedded_card(weights)?,
    };
    load_with_card(weights, card, device)
}

/// Loads safetensors bytes under an already parsed card, after checking the card and that
/// the tensors are the f32 values its config needs.
fn load_with_card(
    weights: &[u8],
    card: ModelCard,
    device: &Device,
) -> Result<LoadedModel, NetError> {
    check_size(weights.len())?;
    card.config.validate()?;
    card.meta.validate(&card.config)?;
    let tensors = candle_core::safetensors::load_buffer(weights, device)?;
    let values: usize = tensors.values().map(Tensor::elem_count).sum();
    let expected = card.config.parameter_count();
    if values != expected {
        return Err(NetError::Weights(format!(
            "the file holds {values} values in {} tensors; the config needs {expected}",
            tensors.len()
        )));
    }
    if let Some((name, t)) = tensors.iter().find(|(_, t)| t.dtype() != DType::F32) {
        return Err(NetError::Weights(format!(
            "tensor {name} is {:?}, not f32",
            t.dtype()
        )));
    }
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let mut model = Denoiser::new(vb, &card.config)?;
    model.set_ops(Ops::Fused);
    Ok(LoadedModel { model, card })
}

/// A randomly initialised model (candle_nn's default init distributions, seeded through
/// [`super::init::seeded`]) whose weights are plain tensors rather than variables, ready for
/// inference benchmarks and sampler tests. Forward defaults to [`Ops::Fused`].
pub fn random_model(
    cfg: &DenoiserConfig,
    seed: u64,
    device: &Device,
) -> Result<Denoiser, NetError> {
    let varmap = VarMap::new();
    Denoiser::new(super::init::seeded(&varmap, seed, device), cfg)?;
    let vb = VarBuilder::from_tensors(varmap_tensors(&varmap)?, DType::F32, device);
    let mut model = Denoiser::new(vb, cfg)?;
    model.set_ops(Ops::Fused);
    Ok(model)
}

/// The card embedded in a weights file's header.
pub fn embedded_card(weights: &[u8]) -> Result<ModelCard, NetError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(weights)
        .map_err(|e| NetError::Weights(e.to_string()))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(CARD_KEY))
        .ok_or_else(|| NetError::Weights(format!("the header has no {CARD_KEY} entry")))?;
    Ok(serde_json::from_str(json)?)
}

/// A little-endian f32 tensor for the safetensors writer.
struct F32View {
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for F32View {
    fn dtype(&self) -> safetensors::Dtype {
        safetensors::Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}
