//! One rig's distribution scores: FSD, precision/recall, O_NN and bone-length error, on the
//! sample sizes DESIGN.md §6 prescribes.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{
    Baseline, EvalError, baseline_samples, bone_length_error, check, flatten_offsets, fsd_parts,
    o_nn, precision_recall,
};

/// Poses per set that [`score`] compares (DESIGN.md §6: 200 samples against the rig's held-out
/// ground-truth frames; the ViPS supplement's O_NN uses 200 per set too).
pub const MAX_SCORE_SAMPLES: usize = 200;

/// The k of the k-NN manifolds in [`score`] (Kynkäänniemi et al. use 3).
pub const PR_K: usize = 3;

/// The distribution scores of one method on one rig.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigScores {
    /// Fréchet distance of the flattened normalised offsets ([`super::fsd()`]); lower is better.
    pub fsd: f64,
    /// The mean-shift part of the FSD, `‖μ_gen − μ_gt‖²` ([`super::fsd::FsdParts`]).
    #[serde(default)]
    pub fsd_mean: f64,
    /// Total variance of the generated offsets over the ground truth's
    /// ([`super::fsd::FsdParts::spread`]): below 1 means under-dispersed.
    #[serde(default)]
    pub spread: f64,
    /// Improved precision, k = [`PR_K`] ([`precision_recall`]): plausibility, in [0, 1].
    pub precision: f64,
    /// Improved recall, k = [`PR_K`]: diversity, in [0, 1].
    pub recall: f64,
    /// The memorisation ratio [`o_nn`]: ≤ 1 no over-fitting, ≫ 1 memorised, ≪ 1 misaligned.
    /// May be `f64::INFINITY` for exact copies of the reference.
    pub o_nn: f64,
    /// Mean relative bone-length error of the generated poses ([`bone_length_error`]), a
    /// fraction (0.03 = 3 %).
    pub bone_err: f64,
}

/// At most `max` items of `items`, chosen uniformly without replacement by `seed`, in their
/// original order. When `items.len() ≤ max`, all of them in order.
pub fn subsample<T: Clone>(items: &[T], max: usize, seed: u64) -> Vec<T> {
    subsample_with(items, max, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// [`subsample`] drawing from a caller's generator.
fn subsample_with<T: Clone>(items: &[T], max: usize, rng: &mut ChaCha8Rng) -> Vec<T> {
    if items.len() <= max {
        return items.to_vec();
    }
    let mut order: Vec<usize> = (0..items.len()).collect();
    let (chosen, _) = order.partial_shuffle(rng, max);
    chosen.sort_unstable();
    chosen.iter().map(|&i| items[i].clone()).collect()
}

/// Scores the poses `generated` for one rig against its reference ground-truth frames.
///
/// Each set is first subsampled to at most [`MAX_SCORE_SAMPLES`] poses (seeded by `seed`; one
/// generator draws the `generated` subset, then the `reference` subset). FSD, precision/recall
/// (k = [`PR_K`]) and O_NN are computed on the flattened normalised offsets `(pose − rest)` of
/// the subsets, not divided by σ_P. The bone-length error uses *all* of `generated` (raw poses).
///
/// All poses are in the normalised frame. Errors if the skeleton or a pose is invalid, or if
/// either set has fewer than `PR_K + 1` poses.
pub fn score(
    generated: &[Vec<[f32; 3]>],
    reference: &[Vec<[f32; 3]>],
    rest: &[[f32; 3]],
    parents: &[Option<usize>],
    seed: u64,
) -> Result<RigScores, EvalError> {
    check::skeleton(rest, parents)?;
    check::poses("generated", generated, rest.len())?;
    check::poses("reference", reference, rest.len())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let gen_sub = flatten_offsets(
        &subsample_with(generated, MAX_SCORE_SAMPLES, &mut rng),
        rest,
    )?;
    let ref_sub = flatten_offsets(
        &subsample_with(reference, MAX_SCORE_SAMPLES, &mut rng),
        rest,
    )?;
    let (precision, recall) = precision_recall(&gen_sub, &ref_sub, PR_K)?;
    let parts = fsd_parts(&gen_sub, &ref_sub)?;
    Ok(RigScores {
        fsd: parts.total(),
        fsd_mean: parts.mean_term,
        spread: parts.spread(),
        precision,
        recall,
        o_nn: o_nn(&gen_sub, &ref_sub)?,
        bone_err: bone_length_error(generated, rest, parents)?,
    })
}

/// Scores every baseline of [`Baseline::ALL`] on one rig against its held-out ground truth
/// `gt`: each non-split baseline draws [`MAX_SCORE_SAMPLES`] poses and is scored against `gt`;
/// `gt-split` scores half of `gt` against the other half. Seeded by `seed` throughout.
///
/// Errors as [`baseline_samples`] and [`score`] (`gt` needs at least 2·([`PR_K`] + 1) frames
/// for the split).
pub fn score_baselines(
    rest: &[[f32; 3]],
    parents: &[Option<usize>],
    gt: &[Vec<[f32; 3]>],
    seed: u64,
) -> Result<Vec<(Baseline, RigScores)>, EvalError> {
    Baseline::ALL
        .iter()
        .map(|&kind| {
            let (generated, reference) =
                baseline_samples(kind, rest, parents, gt, MAX_SCORE_SAMPLES, seed)?;
            Ok((kind, score(&generated, &reference, rest, parents, seed)?))
        })
        .collect()
}
