//! Diagnostic: what limb grafting (`vips-train --graft`, `models::data::graft`) does to the
//! real training rigs' frames.
//!
//! For every training rig it grafts a random limb onto 20 random frames (seeded) and prints:
//! how often a limb could be grafted, how many nodes it added,
//! how much the new bones' posed lengths differ from their rest lengths beside the same figure
//! for the rig's own bones (a copy should keep its bones exactly as its source limb does), and
//! how far the grafted frame's lowest joint sinks below the original frame's (a copied leg
//! should stand on the floor, not in it).
//!
//! ```text
//! cargo build --release -p vips-models --example graft_check
//! target/release/examples/graft_check
//! ```
//! Reads `../shared/data/rigs` through the dataset cache in `cache/`; lengths are in the
//! normalised frame (bbox diagonal 1).
mod common;
use glam::Vec3;
use models::data::augment::Sample;
use models::data::graft::random_graft;
use models::data::split::Split;
use rand::{Rng, SeedableRng};

/// Mean of |posed length / rest length − 1| over the bones into nodes `from..`.
fn stretch(s: &Sample, from: usize) -> (f64, usize) {
    let posed = s.posed();
    let (mut sum, mut count) = (0.0f64, 0usize);
    for (j, p) in s.parents.iter().enumerate().skip(from) {
        let Some(p) = *p else { continue };
        let rest = s.rest[j].distance(s.rest[p]);
        if rest > 1e-3 {
            sum += f64::from((posed[j].distance(posed[p]) / rest - 1.0).abs());
            count += 1;
        }
    }
    (sum, count)
}

fn lowest(points: &[Vec3]) -> f32 {
    points.iter().map(|p| p.y).fold(f32::INFINITY, f32::min)
}

fn main() -> anyhow::Result<()> {
    let ds = common::dataset()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (mut tried, mut grafted, mut added, mut most) = (0usize, 0, 0, 0);
    let (mut own, mut new) = ((0.0f64, 0usize), (0.0f64, 0usize));
    let mut sink: Vec<f32> = Vec::new();
    for rig in ds.rigs.iter().filter(|r| r.split == Split::Train) {
        for _ in 0..20 {
            let frame = rng.random_range(0..rig.offsets.len().max(1));
            let Some(offsets) = rig.offsets.get(frame) else {
                continue;
            };
            let mut s = Sample {
                rest: rig.rest.iter().map(|p| Vec3::from_array(*p)).collect(),
                parents: rig.parents.clone(),
                mesh: None,
                names: None,
                offsets: offsets.iter().map(|p| Vec3::from_array(*p)).collect(),
            };
            let n = s.rest.len();
            let before = lowest(&s.posed());
            tried += 1;
            if !random_graft(&mut s, &mut rng) {
                continue;
            }
            grafted += 1;
            let grown = s.rest.len() - n;
            added += grown;
            most = most.max(s.rest.len());
            let (a, b) = (stretch(&s, 0), stretch(&s, n));
            own = (own.0 + a.0 - b.0, own.1 + a.1 - b.1);
            new = (new.0 + b.0, new.1 + b.1);
            sink.push(lowest(&s.posed()) - before);
        }
    }
    sink.sort_by(f32::total_cmp);
    let q = |f: f64| sink[((sink.len() as f64 - 1.0) * f) as usize];
    println!("frames tried {tried}, grafted {grafted}");
    println!(
        "nodes added: mean {:.2}, largest grafted rig {most} nodes",
        added as f64 / grafted.max(1) as f64
    );
    println!(
        "bone stretch |posed/rest − 1|: original bones {:.4} (over {}), new bones {:.4} (over {})",
        own.0 / own.1.max(1) as f64,
        own.1,
        new.0 / new.1.max(1) as f64,
        new.1
    );
    println!(
        "lowest joint, grafted − original frame: 5 % {:.4}, median {:.4}, 95 % {:.4}, min {:.4}",
        q(0.05),
        q(0.5),
        q(0.95),
        sink[0]
    );
    Ok(())
}
