//! The small dense linear algebra the metrics need, in f64: sample mean and covariance, a
//! symmetric eigendecomposition, the square root of a positive semi-definite matrix and a
//! matrix product.
//!
//! Matrices are square, row-major `Vec<f64>` of `n·n` values.
//!
//! The eigensolver is Householder tridiagonalisation followed by the implicit QL algorithm
//! (EISPACK `tred2`/`tql2`, as in the public-domain JAMA library). It costs about 9n³ flops
//! with eigenvectors and 4n³/3 without, several times less than cyclic Jacobi, and is just as
//! accurate for symmetric input.

use super::{EvalError, check};

/// Eigen-decomposition of a symmetric matrix `A = Σ λᵢ vᵢ vᵢᵀ`.
#[derive(Clone, Debug)]
pub struct SymEigen {
    /// Matrix dimension n.
    pub n: usize,
    /// Eigenvalues λᵢ in ascending order.
    pub values: Vec<f64>,
    /// Orthonormal eigenvectors, one per *row*: `vectors[i·n .. (i+1)·n]` is vᵢ, the
    /// eigenvector of `values[i]`.
    pub vectors: Vec<f64>,
}

impl SymEigen {
    /// Rebuilds `Σ f(λᵢ) vᵢ vᵢᵀ`: a matrix function applied through the eigenbasis.
    pub fn reconstruct_with(&self, f: impl Fn(f64) -> f64) -> Vec<f64> {
        let n = self.n;
        let mut out = vec![0.0; n * n];
        for (i, &lambda) in self.values.iter().enumerate() {
            let w = f(lambda);
            if w == 0.0 {
                continue;
            }
            let v = &self.vectors[i * n..(i + 1) * n];
            for (r, &vr) in v.iter().enumerate() {
                let wr = w * vr;
                let row = &mut out[r * n..(r + 1) * n];
                for (o, &vc) in row.iter_mut().zip(v) {
                    *o += wr * vc;
                }
            }
        }
        out
    }
}

/// Checks that `a` holds an `n×n` matrix of finite values.
fn check_square(what: &'static str, a: &[f64], n: usize) -> Result<(), EvalError> {
    if n == 0 {
        return Err(EvalError::Empty { what });
    }
    let want = n.checked_mul(n).ok_or(EvalError::BadParameter {
        what,
        problem: format!("dimension {n} is too large"),
    })?;
    check::length(what, 0, want, a.len())?;
    if let Some(index) = a.iter().position(|x| !x.is_finite()) {
        return Err(EvalError::NonFinite { what, index });
    }
    Ok(())
}

/// Eigendecomposition of the symmetric `n×n` matrix `a`. Only the lower triangle (and the
/// diagonal) is read: the upper triangle is assumed to mirror it.
///
/// Errors if `a` is not `n·n` finite values, or (for pathological input only) if the QL
/// iteration fails to converge in 64 sweeps per eigenvalue.
pub fn sym_eigen(a: &[f64], n: usize) -> Result<SymEigen, EvalError> {
    let (d, vt) = decompose(a, n, true)?;
    // Sort ascending, carrying the eigenvector rows along.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| d[i].total_cmp(&d[j]));
    let values = order.iter().map(|&i| d[i]).collect();
    let mut vectors = Vec::with_capacity(n * n);
    for &i in &order {
        vectors.extend_from_slice(&vt[i * n..(i + 1) * n]);
    }
    Ok(SymEigen { n, values, vectors })
}

/// The eigenvalues of the symmetric `n×n` matrix `a`, ascending: [`sym_eigen`] without the
/// eigenvectors, at about a seventh of the cost.
///
/// Errors as [`sym_eigen`].
pub fn sym_eigenvalues(a: &[f64], n: usize) -> Result<Vec<f64>, EvalError> {
    let (mut d, _) = decompose(a, n, false)?;
    d.sort_by(f64::total_cmp);
    Ok(d)
}

/// Runs tred2 and tql2 on `a`: the unsorted eigenvalues and, if `vectors`, the eigenvectors as
/// rows of the returned matrix (otherwise its contents are meaningless).
fn decompose(a: &[f64], n: usize, vectors: bool) -> Result<(Vec<f64>, Vec<f64>), EvalError> {
    check_square("matrix", a, n)?;
    // tred2 and tql2 work column by column on V, so they run on Vᵀ, whose columns are
    // contiguous rows. Vᵀ starts as Aᵀ: the transpose of the lower triangle read below.
    let mut vt = transpose(a, n);
    let mut d = vec![0.0; n];
    let mut e = vec![0.0; n];
    tred2(n, &mut vt, &mut d, &mut e, vectors);
    tql2(n, &mut vt, &mut d, &mut e, vectors)?;
    Ok((d, vt))
}

/// Householder reduction of the symmetric matrix to tridiagonal form (EISPACK tred2). `v`
/// holds the matrix V of the algorithm *transposed* (element V[r][c] at `c·n + r`, so that its
/// column sweeps are contiguous). On return `d` is the diagonal, `e[1..]` the sub-diagonal, and
/// `v` the accumulated orthogonal transform, still transposed (only if `vectors`; without it
/// the O(n³) accumulation is skipped).
fn tred2(n: usize, v: &mut [f64], d: &mut [f64], e: &mut [f64], vectors: bool) {
    let at = |r: usize, c: usize| c * n + r;
    for j in 0..n {
        d[j] = v[at(n - 1, j)];
    }
    for i in (1..n).rev() {
        let scale: f64 = d[..i].iter().map(|x| x.abs()).sum();
        let mut h = 0.0;
        if scale == 0.0 {
            e[i] = d[i - 1];
            for j in 0..i {
                d[j] = v[at(i - 1, j)];
                v[at(i, j)] = 0.0;
                v[at(j, i)] = 0.0;
            }
        } else {
            // Generate the Householder vector.
            for dk in d[..i].iter_mut() {
                *dk /= scale;
                h += *dk * *dk;
            }
            let mut f = d[i - 1];
            let mut g = h.sqrt();
            if f > 0.0 {
                g = -g;
            }
            e[i] = scale * g;
            h -= f * g;
            d[i - 1] = f - g;
            e[..i].fill(0.0);
            // Apply the similarity transformation to the remaining columns.
            for j in 0..i {
                f = d[j];
                v[at(j, i)] = f;
                g = e[j] + v[at(j, j)] * f;
                for k in j + 1..i {
                    g += v[at(k, j)] * d[k];
                    e[k] += v[at(k, j)] * f;
                }
                e[j] = g;
            }
            f = 0.0;
            for j in 0..i {
                e[j] /= h;
                f += e[j] * d[j];
            }
            let hh = f / (h + h);
            for j in 0..i {
                e[j] -= hh * d[j];
            }
            for j in 0..i {
                f = d[j];
                g = e[j];
                for k in j..i {
                    v[at(k, j)] -= f * e[k] + g * d[k];
                }
                d[j] = v[at(i - 1, j)];
                v[at(i, j)] = 0.0;
            }
        }
        d[i] = h;
    }
    if !vectors {
        // The reduced matrix's diagonal is left on V's diagonal.
        for (j, dj) in d.iter_mut().enumerate() {
            *dj = v[at(j, j)];
        }
        e[0] = 0.0;
        return;
    }
    // Accumulate the transformations.
    for i in 0..n - 1 {
        v[at(n - 1, i)] = v[at(i, i)];
        v[at(i, i)] = 1.0;
        let h = d[i + 1];
        if h != 0.0 {
            for k in 0..=i {
                d[k] = v[at(k, i + 1)] / h;
            }
            for j in 0..=i {
                let mut g = 0.0;
                for k in 0..=i {
                    g += v[at(k, i + 1)] * v[at(k, j)];
                }
                for k in 0..=i {
                    v[at(k, j)] -= g * d[k];
                }
            }
        }
        for k in 0..=i {
            v[at(k, i + 1)] = 0.0;
        }
    }
    for j in 0..n {
        d[j] = v[at(n - 1, j)];
        v[at(n - 1, j)] = 0.0;
    }
    v[at(n - 1, n - 1)] = 1.0;
    e[0] = 0.0;
}

/// Implicit QL iterations on the tridiagonal matrix (`d`, `e`) (EISPACK tql2). `vt` holds the
/// transform from [`tred2`] transposed, so that eigenvector i ends up in row i; it is only
/// updated if `vectors`.
fn tql2(
    n: usize,
    vt: &mut [f64],
    d: &mut [f64],
    e: &mut [f64],
    vectors: bool,
) -> Result<(), EvalError> {
    const MAX_ITER: usize = 64;
    for i in 1..n {
        e[i - 1] = e[i];
    }
    e[n - 1] = 0.0;
    let mut f = 0.0;
    let mut tst1: f64 = 0.0;
    let eps = f64::EPSILON;
    for l in 0..n {
        // Find a small sub-diagonal element; e[n-1] = 0 always stops the search.
        tst1 = tst1.max(d[l].abs() + e[l].abs());
        let mut m = l;
        while m + 1 < n && e[m].abs() > eps * tst1 {
            m += 1;
        }
        if m > l {
            let mut iter = 0;
            loop {
                iter += 1;
                if iter > MAX_ITER {
                    return Err(EvalError::NoConvergence { dim: n });
                }
                // Implicit shift.
                let mut g = d[l];
                let mut p = (d[l + 1] - g) / (2.0 * e[l]);
                let mut r = p.hypot(1.0);
                if p < 0.0 {
                    r = -r;
                }
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                let dl1 = d[l + 1];
                let mut h = g - d[l];
                for di in d[l + 2..n].iter_mut() {
                    *di -= h;
                }
                f += h;
                // Implicit QL transformation.
                p = d[m];
                let mut c = 1.0;
                let mut c2 = c;
                let mut c3 = c;
                let el1 = e[l + 1];
                let mut s = 0.0;
                let mut s2 = 0.0;
                for i in (l..m).rev() {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    g = c * e[i];
                    h = c * p;
                    r = p.hypot(e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    if !vectors {
                        continue;
                    }
                    // Accumulate: rotate eigenvector rows i and i+1.
                    let (lo, hi) = vt.split_at_mut((i + 1) * n);
                    let row_i = &mut lo[i * n..];
                    let row_i1 = &mut hi[..n];
                    for (a, b) in row_i.iter_mut().zip(row_i1.iter_mut()) {
                        let t = *b;
                        *b = s * *a + c * t;
                        *a = c * *a - s * t;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
                if e[l].abs() <= eps * tst1 {
                    break;
                }
            }
        }
        d[l] += f;
        e[l] = 0.0;
    }
    Ok(())
}

/// Transpose of the row-major `n×n` matrix `a`.
pub fn transpose(a: &[f64], n: usize) -> Vec<f64> {
    let mut t = vec![0.0; n * n];
    for r in 0..n {
        for c in 0..n {
            t[c * n + r] = a[r * n + c];
        }
    }
    t
}

/// Product `a·b` of two row-major `n×n` matrices.
///
/// Errors if either is not `n·n` finite values.
pub fn matmul(a: &[f64], b: &[f64], n: usize) -> Result<Vec<f64>, EvalError> {
    check_square("a", a, n)?;
    check_square("b", b, n)?;
    let mut out = vec![0.0; n * n];
    // i-k-j order: the inner loop streams rows of b and out.
    for i in 0..n {
        let row = &mut out[i * n..(i + 1) * n];
        for k in 0..n {
            let aik = a[i * n + k];
            if aik == 0.0 {
                continue;
            }
            for (o, &bkj) in row.iter_mut().zip(&b[k * n..(k + 1) * n]) {
                *o += aik * bkj;
            }
        }
    }
    Ok(out)
}

/// Square root of a symmetric positive semi-definite matrix, `V·diag(√max(λ, 0))·Vᵀ`.
/// Negative eigenvalues (rounding noise of a rank-deficient covariance) are clamped to 0.
///
/// Errors as [`sym_eigen`].
pub fn psd_sqrt(a: &[f64], n: usize) -> Result<Vec<f64>, EvalError> {
    Ok(sym_eigen(a, n)?.reconstruct_with(|l| l.max(0.0).sqrt()))
}

/// Sample mean and unbiased (n − 1) covariance of `set` (vectors of length `dim`), in f64.
/// The covariance is row-major `dim×dim`. The caller guarantees `set` has at least two vectors
/// of length `dim` (the public metrics validate this first).
pub(crate) fn mean_cov(set: &[Vec<f32>], dim: usize) -> (Vec<f64>, Vec<f64>) {
    let count = set.len() as f64;
    let mut mean = vec![0.0; dim];
    for v in set {
        for (m, &x) in mean.iter_mut().zip(v) {
            *m += f64::from(x);
        }
    }
    for m in &mut mean {
        *m /= count;
    }
    // Upper triangle from centred rank-1 updates, then mirrored.
    let mut cov = vec![0.0; dim * dim];
    let mut centred = vec![0.0; dim];
    for v in set {
        for ((c, &x), &m) in centred.iter_mut().zip(v).zip(&mean) {
            *c = f64::from(x) - m;
        }
        for (r, &cr) in centred.iter().enumerate() {
            let row = &mut cov[r * dim + r..(r + 1) * dim];
            for (o, &cc) in row.iter_mut().zip(&centred[r..]) {
                *o += cr * cc;
            }
        }
    }
    let denom = (count - 1.0).max(1.0);
    for r in 0..dim {
        for c in r..dim {
            let x = cov[r * dim + c] / denom;
            cov[r * dim + c] = x;
            cov[c * dim + r] = x;
        }
    }
    (mean, cov)
}
