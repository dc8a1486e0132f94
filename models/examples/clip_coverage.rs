//! Per-clip coverage of the dev rigs' ground-truth frames by a model's samples: for every dev
//! rig, the RMS node offset from rest of 200 DDIM-25 samples (median, 90th percentile, max),
//! and per clip the mean RMS offset of its frames beside the mean RMS distance from each
//! frame to its nearest sample. A clip whose nearest-sample distance is close to its own
//! offset is not covered at all (the samples sit nearer rest than that clip's poses).
//!
//! ```text
//! cargo build --release -p vips-models --example clip_coverage
//! RAYON_NUM_THREADS=1 target/release/examples/clip_coverage runs/nm1/model
//! ```
//! Reads `../shared/data/rigs` through the dataset cache in `cache/`; the seeds match
//! `vips-eval`'s defaults. Offsets are in the normalised frame (bbox diagonal 1).
mod common;
use models::data::split::Split;
/// RMS distance between two poses' nodes.
fn rms(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    (a.iter()
        .zip(b)
        .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>())
        .sum::<f32>()
        / a.len() as f32)
        .sqrt()
}
fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .ok_or_else(|| anyhow::anyhow!("usage: clip_coverage MODEL_DIR"))?;
    let (ds, loaded) = common::dataset_and_model(dir.as_ref())?;
    for (ri, r) in ds.rigs.iter().filter(|r| r.split == Split::Dev).enumerate() {
        let n = r.rest.len();
        let samples = common::ddim_offsets(&loaded, r, 200, 7 + ri as u64)?;
        let zero = vec![[0f32; 3]; n];
        let mut sn: Vec<f32> = samples.iter().map(|s| rms(s, &zero)).collect();
        sn.sort_by(f32::total_cmp);
        let name = r.path.rsplit('/').next().unwrap_or(&r.path);
        println!(
            "{name}: sample |off| p50 {:.4} p90 {:.4} max {:.4}",
            sn[100], sn[180], sn[199]
        );
        for c in &r.clips {
            let fr = &r.offsets[c.start..c.start + c.len];
            let gnorm: f32 = fr.iter().map(|f| rms(f, &zero)).sum::<f32>() / c.len as f32;
            let cover: f32 = fr
                .iter()
                .map(|f| {
                    samples
                        .iter()
                        .map(|s| rms(s, f))
                        .fold(f32::INFINITY, f32::min)
                })
                .sum::<f32>()
                / c.len as f32;
            println!(
                "   {:40} frames {:3} |off| {:.4} nearest-sample {:.4}",
                c.name, c.len, gnorm, cover
            );
        }
    }
    Ok(())
}
