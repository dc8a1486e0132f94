//! Ablation: a self-conditioning model that never sees its previous estimate.
//!
//! A self-conditioning model ([`models::net::DenoiserConfig::self_condition`]) adds
//! `in_sc(x̂0_prev)` to every token. With no estimate the input is zeros, so the term is the
//! constant `in_sc.bias`, the same for every token and step, exactly like the bias of the
//! timestep MLP's last layer. This writes the same weights with `in_sc.bias` folded into
//! `time2.bias`, `in_sc` dropped and the option off: a plain model that computes what the
//! original computes with the estimate always withheld (the first-pass network that training
//! also fits). Scoring both with `vips-eval` separates what the estimate adds at sampling from
//! what the two-pass training did to the weights.
//!
//! ```text
//! cargo run --release -p vips-models --example self_condition_ablation -- runs/sc1/model runs/sc1-noest/model
//! ```

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, ensure};
use candle_core::{Device, Tensor};
use models::net::weights::{self, ModelCard};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: SELF_CONDITIONING_MODEL_DIR OUT_DIR";
    let src = PathBuf::from(args.next().context(usage)?);
    let out = PathBuf::from(args.next().context(usage)?);
    let card: ModelCard = weights::read_card(&src)?;
    ensure!(
        card.config.self_condition,
        "{} is not a self-conditioning model",
        src.display()
    );
    let mut tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load(src.join(weights::WEIGHTS_FILE), &Device::Cpu)?;
    let take = |t: &mut HashMap<String, Tensor>, name: &str| {
        t.remove(name).with_context(|| format!("no tensor {name}"))
    };
    let sc_bias = take(&mut tensors, "in_sc.bias")?;
    take(&mut tensors, "in_sc.weight")?;
    let time_bias = take(&mut tensors, "time2.bias")?;
    tensors.insert("time2.bias".into(), (time_bias + sc_bias)?);
    let mut config = card.config.clone();
    config.self_condition = false;
    let mut meta = card.meta.clone();
    meta.notes = format!(
        "{} | self-conditioning ablation of {}: in_sc.bias folded into time2.bias, in_sc dropped",
        meta.notes,
        src.display()
    );
    weights::save_tensors(&tensors, &config, &meta, &out)?;
    check_equivalent(&src, &out)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// The written model must load, and predict what the original predicts without an estimate
/// (a 6-node chain, every fifth noise level).
fn check_equivalent(src: &std::path::Path, out: &std::path::Path) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let (a, b) = (weights::load_dir(src, &dev)?, weights::load_dir(out, &dev)?);
    let n = 6;
    let rest: Vec<[f32; 3]> = (0..n).map(|i| [0.0, 0.1 * i as f32, 0.02]).collect();
    let features = vec![vec![0.1f32; a.model.config().feature_dim]; n];
    let parents: Vec<Option<usize>> = (0..n).map(|i| i.checked_sub(1)).collect();
    let cond = models::net::RigCondition::new(&rest, &features, &parents, &dev)?;
    let (ra, rb) = (a.model.prepare(&cond)?, b.model.prepare(&cond)?);
    let levels: Vec<f32> = (0..20).map(|k| (5 * k) as f32).collect();
    let rows = levels.len();
    let x: Vec<f32> = (0..rows * n * 3)
        .map(|i| ((i * 37) % 11) as f32 / 5.5 - 1.0)
        .collect();
    let x = Tensor::from_vec(x, (rows, n, 3), &dev)?;
    let t = Tensor::from_vec(levels, rows, &dev)?;
    let ya = a.model.forward(&vec![&ra; rows], &x, &t)?;
    let yb = b.model.forward(&vec![&rb; rows], &x, &t)?;
    let diff = (ya - yb)?.abs()?.max_all()?.to_scalar::<f32>()?;
    ensure!(diff < 1e-4, "the ablation predicts differently by {diff}");
    println!("no-estimate predictions agree to {diff:.2e}");
    Ok(())
}
