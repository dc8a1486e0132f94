//! Euclidean nearest-neighbour primitives shared by the manifold and memorisation metrics.
//! Callers validate their sets first (equal dimensions, finite values). Everything streams
//! over the sets, so memory stays O(n) however large they are.

/// Euclidean distance between two vectors, accumulated in f64. Eight independent partial sums
/// let the compiler vectorise the loop (a single running sum would serialise it).
fn dist(a: &[f32], b: &[f32]) -> f64 {
    const LANES: usize = 8;
    let mut acc = [0.0f64; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum();
    for (xa, xb) in ca.zip(cb) {
        for ((s, &x), &y) in acc.iter_mut().zip(xa).zip(xb) {
            let d = f64::from(x) - f64::from(y);
            *s += d * d;
        }
    }
    (acc.iter().sum::<f64>() + tail).sqrt()
}

/// For each item of `set`, the distance to its `k`-th nearest *other* item (k ≥ 1). The item
/// itself is excluded by index, so exact duplicates count as neighbours at distance 0. The
/// caller guarantees `set.len() > k`.
pub(crate) fn kth_neighbour_radii(set: &[Vec<f32>], k: usize) -> Vec<f64> {
    let mut row = Vec::with_capacity(set.len());
    set.iter()
        .enumerate()
        .map(|(i, x)| {
            row.clear();
            row.extend(
                set.iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, y)| dist(x, y)),
            );
            let (_, kth, _) = row.select_nth_unstable_by(k - 1, f64::total_cmp);
            *kth
        })
        .collect()
}

/// Distance from `x` to its nearest item of the non-empty `set`.
pub(crate) fn nearest_distance(x: &[f32], set: &[Vec<f32>]) -> f64 {
    set.iter().map(|y| dist(x, y)).fold(f64::INFINITY, f64::min)
}

/// Whether `x` lies in the k-NN manifold of `set`: within `radii[j]` of some `set[j]`
/// (boundary included).
pub(crate) fn in_manifold(x: &[f32], set: &[Vec<f32>], radii: &[f64]) -> bool {
    set.iter().zip(radii).any(|(y, &r)| dist(x, y) <= r)
}
