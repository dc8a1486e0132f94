//! Euclidean nearest-neighbour primitives shared by the manifold and memorisation metrics.
//! Callers validate their sets first (equal dimensions, finite values).

/// Squared Euclidean distance between two vectors, accumulated in f64.
fn sq_dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = f64::from(x) - f64::from(y);
            d * d
        })
        .sum()
}

/// Row-major `a.len() × b.len()` matrix of Euclidean distances.
pub(crate) fn distances(a: &[Vec<f32>], b: &[Vec<f32>]) -> Vec<f64> {
    let mut out = Vec::with_capacity(a.len() * b.len());
    for x in a {
        out.extend(b.iter().map(|y| sq_dist(x, y).sqrt()));
    }
    out
}

/// Distances within one set, `set.len()²` row-major (diagonal 0).
pub(crate) fn self_distances(set: &[Vec<f32>]) -> Vec<f64> {
    let n = set.len();
    let mut out = vec![0.0; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let d = sq_dist(&set[i], &set[j]).sqrt();
            out[i * n + j] = d;
            out[j * n + i] = d;
        }
    }
    out
}

/// For each item of a set, the distance to its `k`-th nearest *other* item (k ≥ 1), given the
/// set's [`self_distances`]. The item itself is excluded by index, so exact duplicates count as
/// neighbours at distance 0. The caller guarantees `n > k`.
pub(crate) fn kth_neighbour_radii(self_dist: &[f64], n: usize, k: usize) -> Vec<f64> {
    let mut row = Vec::with_capacity(n.saturating_sub(1));
    (0..n)
        .map(|i| {
            row.clear();
            row.extend(
                self_dist[i * n..(i + 1) * n]
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, &d)| d),
            );
            let (_, kth, _) = row.select_nth_unstable_by(k - 1, f64::total_cmp);
            *kth
        })
        .collect()
}
