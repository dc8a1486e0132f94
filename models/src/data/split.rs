//! The deterministic dev split: whole lineages held out from training (MANIFEST.tsv's
//! `lineage` column joins families that share a base rig, so holding out lineages is stricter
//! than holding out families).
//!
//! Held out (8 families, 13 files):
//! - `L_j39_28ec4815`: Spider — a many-legged creature, unlike every training topology;
//! - `L_j09_bd173f61`: Bee — a winged flyer, unlike every training topology;
//! - `L_j07_08d94871`: Crab and Enemy — a many-legged crab;
//! - `L_j29_18fcac62`: the dinosaurs (Apatosaurus, Parasaurolophus, Stegosaurus, Trex,
//!   Triceratops) and Rat — reptile quadrupeds and bipeds;
//! - `L_j15_d8819242`: Snake and Snake_angry — a chain;
//! - `L_j17_1dd66ca1`: Leela — a mech humanoid.

use super::ManifestEntry;

/// Lineages held out for the dev split.
pub const DEV_LINEAGES: [&str; 6] = [
    "L_j39_28ec4815",
    "L_j09_bd173f61",
    "L_j07_08d94871",
    "L_j29_18fcac62",
    "L_j15_d8819242",
    "L_j17_1dd66ca1",
];

/// Which part of the data a file belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Split {
    /// Used for training.
    Train,
    /// Held out for evaluation.
    Dev,
}

/// The split of one manifest entry.
pub fn split_of(entry: &ManifestEntry) -> Split {
    if DEV_LINEAGES.contains(&entry.lineage.as_str()) {
        Split::Dev
    } else {
        Split::Train
    }
}
