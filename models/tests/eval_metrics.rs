//! Tests of the evaluation metrics on synthetic vector sets with known answers: the
//! eigensolver, FSD, improved precision/recall, O_NN, pose errors and the table.

use models::eval::linalg::{matmul, psd_sqrt, sym_eigen, sym_eigenvalues, transpose};
use models::eval::{
    EvalError, EvalRow, RigScores, bone_length_error, edit_error, fsd, fsd_parts, geometric_mean,
    markdown_table, mpjpe, o_nn, precision_recall,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// `n` vectors of dimension `dim` with i.i.d. N(mean[i], sigma²) coordinates.
fn gaussian_set(n: usize, mean: &[f64], sigma: f64, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            mean.iter()
                .map(|&m| (m + sigma * rng.sample::<f64, _>(StandardNormal)) as f32)
                .collect()
        })
        .collect()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// A random SPD matrix B·Bᵀ + 0.1·I of size n.
fn random_spd(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b: Vec<f64> = (0..n * n)
        .map(|_| rng.sample::<f64, _>(StandardNormal))
        .collect();
    let mut a = matmul(&b, &transpose(&b, n), n).unwrap();
    for i in 0..n {
        a[i * n + i] += 0.1;
    }
    a
}

#[test]
fn eigen_reconstructs_random_spd_matrix() {
    for &n in &[1usize, 2, 7, 60] {
        let a = random_spd(n, 11 + n as u64);
        let eig = sym_eigen(&a, n).unwrap();
        // Ascending, positive eigenvalues.
        assert!(eig.values.windows(2).all(|w| w[0] <= w[1]), "n={n}");
        assert!(
            eig.values[0] > 0.0,
            "n={n}: SPD eigenvalue {}",
            eig.values[0]
        );
        // A = V Λ Vᵀ.
        let back = eig.reconstruct_with(|l| l);
        let scale = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(
            max_abs_diff(&a, &back) < 1e-10 * scale,
            "n={n}: reconstruction error {}",
            max_abs_diff(&a, &back)
        );
        // Orthonormal eigenvectors: V Vᵀ = I.
        let vvt = matmul(&eig.vectors, &transpose(&eig.vectors, n), n).unwrap();
        let mut identity = vec![0.0; n * n];
        for i in 0..n {
            identity[i * n + i] = 1.0;
        }
        assert!(max_abs_diff(&vvt, &identity) < 1e-10, "n={n}");
        // A vᵢ = λᵢ vᵢ for the largest eigenpair.
        let v = &eig.vectors[(n - 1) * n..];
        let lambda = eig.values[n - 1];
        for r in 0..n {
            let av: f64 = (0..n).map(|c| a[r * n + c] * v[c]).sum();
            assert!((av - lambda * v[r]).abs() < 1e-9 * scale, "n={n} row {r}");
        }
    }
}

#[test]
fn eigenvalues_alone_match_the_full_decomposition() {
    for &n in &[1usize, 3, 40, 153] {
        // Indefinite symmetric: an SPD matrix shifted by its mean diagonal.
        let mut a = random_spd(n, 100 + n as u64);
        let shift = (0..n).map(|i| a[i * n + i]).sum::<f64>() / n as f64;
        for i in 0..n {
            a[i * n + i] -= shift;
        }
        let full = sym_eigen(&a, n).unwrap().values;
        let only = sym_eigenvalues(&a, n).unwrap();
        let scale = full.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        assert!(max_abs_diff(&full, &only) < 1e-11 * scale, "n={n}");
        // The trace is the sum of the eigenvalues.
        let trace: f64 = (0..n).map(|i| a[i * n + i]).sum();
        assert!(
            (only.iter().sum::<f64>() - trace).abs() < 1e-9 * scale,
            "n={n}"
        );
    }
}

#[test]
fn eigen_of_known_matrix_and_rank_deficient_sqrt() {
    // [[2, 1], [1, 2]] has eigenvalues 1 and 3.
    let eig = sym_eigen(&[2.0, 1.0, 1.0, 2.0], 2).unwrap();
    assert!((eig.values[0] - 1.0).abs() < 1e-12 && (eig.values[1] - 3.0).abs() < 1e-12);

    // Rank 3 in dimension 12: nine (numerically) zero eigenvalues; the PSD square root still
    // squares back to the matrix.
    let n = 12;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let b: Vec<f64> = (0..n * n)
        .map(|i| {
            if i % n < 3 {
                rng.sample::<f64, _>(StandardNormal)
            } else {
                0.0
            }
        })
        .collect();
    let a = matmul(&b, &transpose(&b, n), n).unwrap();
    let eig = sym_eigen(&a, n).unwrap();
    let nonzero = eig.values.iter().filter(|l| l.abs() > 1e-9).count();
    assert_eq!(nonzero, 3, "eigenvalues {:?}", eig.values);
    let root = psd_sqrt(&a, n).unwrap();
    let sq = matmul(&root, &root, n).unwrap();
    assert!(max_abs_diff(&sq, &a) < 1e-8, "{}", max_abs_diff(&sq, &a));
}

#[test]
fn eigen_rejects_bad_input() {
    assert!(matches!(
        sym_eigen(&[1.0, 2.0, 3.0], 2),
        Err(EvalError::Length { .. })
    ));
    assert!(matches!(
        sym_eigen(&[1.0, f64::NAN, f64::NAN, 1.0], 2),
        Err(EvalError::NonFinite { .. })
    ));
    assert!(matches!(sym_eigen(&[], 0), Err(EvalError::Empty { .. })));
}

#[test]
fn fsd_of_a_set_with_itself_is_zero_even_when_rank_deficient() {
    // 200 samples in 153 dimensions (the largest rig size), and 50 in 153: rank-deficient.
    for &n in &[200usize, 50] {
        let x = gaussian_set(n, &vec![0.1; 153], 0.05, 1);
        let d = fsd(&x, &x).unwrap();
        assert!(d.abs() < 1e-8, "n={n}: FSD(x, x) = {d}");
    }
}

#[test]
fn fsd_matches_the_analytic_value_for_isotropic_gaussians() {
    // FSD(N(μ₁, s₁²I), N(μ₂, s₂²I)) = ‖μ₁ − μ₂‖² + d (s₁ − s₂)².
    let dim = 5;
    let m1 = vec![0.0; dim];
    let mut m2 = vec![0.0; dim];
    m2[0] = 0.5;
    m2[3] = -1.0;
    let (s1, s2) = (1.0, 2.0);
    let expected = 0.25 + 1.0 + dim as f64 * (s1 - s2) * (s1 - s2);
    let a = gaussian_set(20_000, &m1, s1, 2);
    let b = gaussian_set(20_000, &m2, s2, 3);
    let d = fsd(&a, &b).unwrap();
    assert!(
        (d - expected).abs() < 0.03 * expected,
        "FSD {d}, expected {expected}"
    );
    // Symmetric in its arguments.
    let d_rev = fsd(&b, &a).unwrap();
    assert!((d - d_rev).abs() < 1e-9 * expected);
}

#[test]
fn fsd_of_tiny_sets_by_hand() {
    // 1-D: FSD = (μ₁ − μ₂)² + (σ₁ − σ₂)² with unbiased variances. [0, 2]: μ 1, σ² 2;
    // [0, 4]: μ 2, σ² 8. So 1 + (√2 − √8)² = 1 + 2 = 3.
    let a = vec![vec![0.0f32], vec![2.0]];
    let b = vec![vec![0.0f32], vec![4.0]];
    assert!((fsd(&a, &b).unwrap() - 3.0).abs() < 1e-12);
}

#[test]
fn fsd_grows_with_mean_shift() {
    let base = gaussian_set(500, &[0.0; 8], 1.0, 4);
    let mut last = fsd(&base, &gaussian_set(500, &[0.0; 8], 1.0, 5)).unwrap();
    for shift in [0.5, 1.0, 2.0, 4.0] {
        let other = gaussian_set(500, &[shift; 8], 1.0, 5);
        let d = fsd(&base, &other).unwrap();
        // The mean term alone is 8·shift²; covariance terms are near 0 here.
        assert!(d > last, "shift {shift}: {d} <= {last}");
        assert!((d - 8.0 * shift * shift).abs() < 0.2 + 0.1 * 8.0 * shift * shift);
        last = d;
    }
}

#[test]
fn fsd_rejects_bad_sets() {
    let a = gaussian_set(10, &[0.0; 3], 1.0, 1);
    let b = gaussian_set(10, &[0.0; 4], 1.0, 1);
    assert!(matches!(fsd(&a, &b), Err(EvalError::Length { .. })));
    assert!(matches!(fsd(&a[..1], &a), Err(EvalError::TooFew { .. })));
    assert!(matches!(fsd(&[], &a), Err(EvalError::Empty { .. })));
    let mut bad = a.clone();
    bad[4][1] = f32::NAN;
    assert_eq!(
        fsd(&bad, &a),
        Err(EvalError::NonFinite {
            what: "generated",
            index: 4
        })
    );
    let mut ragged = a.clone();
    ragged[2].pop();
    assert!(matches!(
        fsd(&a, &ragged),
        Err(EvalError::Length {
            what: "gt",
            index: 2,
            ..
        })
    ));
}

#[test]
fn precision_recall_of_identical_and_disjoint_sets() {
    let x = gaussian_set(100, &[0.0; 6], 1.0, 7);
    assert_eq!(precision_recall(&x, &x, 3).unwrap(), (1.0, 1.0));
    let far = gaussian_set(100, &[100.0; 6], 1.0, 8);
    assert_eq!(precision_recall(&far, &x, 3).unwrap(), (0.0, 0.0));
}

#[test]
fn precision_recall_separate_plausibility_from_diversity() {
    // Ground truth has two well-separated modes; the generated set covers one of them.
    let mode_a = gaussian_set(100, &[0.0; 4], 0.1, 9);
    let mode_b = gaussian_set(100, &[5.0; 4], 0.1, 10);
    let gt: Vec<Vec<f32>> = mode_a.iter().chain(&mode_b).cloned().collect();
    let generated = gaussian_set(200, &[0.0; 4], 0.1, 11);
    let (p, r) = precision_recall(&generated, &gt, 3).unwrap();
    assert!(p > 0.9, "precision {p}");
    assert!((0.35..0.55).contains(&r), "recall {r}");
    // Swapped roles: every ground-truth point is plausible, but the half in mode B is missed.
    let (p2, r2) = precision_recall(&gt, &generated, 3).unwrap();
    assert!((0.35..0.55).contains(&p2) && r2 > 0.9, "{p2} {r2}");
}

#[test]
fn precision_recall_by_hand_in_one_dimension() {
    // k = 1. Ground-truth radii: 0→1, 1→1, 2→1, 3→1, 10→7. Generated radii: 0.5→2.5, 3→2,
    // 5→2, 17→3, 20→3. Precision: 0.5, 3, 5 (in 10's ball) and 17 (exactly on 10's boundary)
    // are inside; 20 is not: 4/5. Recall: 0, 1, 2, 3 are covered, 10 is not: 4/5.
    let set = |xs: &[f32]| xs.iter().map(|&x| vec![x]).collect::<Vec<_>>();
    let gt = set(&[0.0, 1.0, 2.0, 3.0, 10.0]);
    let generated = set(&[0.5, 3.0, 5.0, 17.0, 20.0]);
    assert_eq!(precision_recall(&generated, &gt, 1).unwrap(), (0.8, 0.8));
}

#[test]
fn precision_recall_rejects_bad_k() {
    let x = gaussian_set(4, &[0.0; 2], 1.0, 1);
    assert!(matches!(
        precision_recall(&x, &x, 0),
        Err(EvalError::BadParameter { what: "k", .. })
    ));
    // k-th neighbour must exist: 4 vectors allow k ≤ 3.
    assert!(precision_recall(&x, &x, 3).is_ok());
    assert!(matches!(
        precision_recall(&x, &x, 4),
        Err(EvalError::TooFew {
            need: 5,
            got: 4,
            ..
        })
    ));
}

#[test]
fn o_nn_by_hand_in_one_dimension() {
    // Ground truth 0, 1, 3: nearest-other distances 1, 1, 2 (mean 4/3). Generated 0.5 and 3.5
    // are 0.5 from the ground truth (mean 0.5). O_NN = (4/3) / 0.5 = 8/3.
    let gt = vec![vec![0.0f32], vec![1.0], vec![3.0]];
    let generated = vec![vec![0.5f32], vec![3.5]];
    assert!((o_nn(&generated, &gt).unwrap() - 8.0 / 3.0).abs() < 1e-12);
}

#[test]
fn o_nn_detects_memorisation_and_misalignment() {
    let gt = gaussian_set(200, &[0.0; 10], 1.0, 12);
    // Another sample of the same distribution: about 1.
    let fresh = gaussian_set(200, &[0.0; 10], 1.0, 13);
    let ratio = o_nn(&fresh, &gt).unwrap();
    assert!((0.85..1.15).contains(&ratio), "same distribution: {ratio}");
    // Memorised copies (ground truth plus tiny noise): far above 1.
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let copies: Vec<Vec<f32>> = gt
        .iter()
        .map(|v| {
            v.iter()
                .map(|x| x + 1e-3 * rng.sample::<f32, _>(StandardNormal))
                .collect()
        })
        .collect();
    let ratio = o_nn(&copies, &gt).unwrap();
    assert!(ratio > 50.0, "memorised: {ratio}");
    // Exact copies: infinite.
    assert_eq!(o_nn(&gt, &gt).unwrap(), f64::INFINITY);
    // A shifted distribution: well below 1.
    let shifted = gaussian_set(200, &[3.0; 10], 1.0, 15);
    let ratio = o_nn(&shifted, &gt).unwrap();
    assert!(ratio < 0.5, "misaligned: {ratio}");
    // 0/0 is an error, not NaN.
    let same = vec![vec![1.0f32; 3]; 5];
    assert!(matches!(o_nn(&same, &same), Err(EvalError::Degenerate(_))));
}

/// A 4-node chain along +Y with unit bones, plus a zero-length bone at the tip.
fn chain_rest() -> (Vec<[f32; 3]>, Vec<Option<usize>>) {
    (
        vec![
            [0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 2.0, 0.0],
        ],
        vec![None, Some(0), Some(1), Some(2)],
    )
}

#[test]
fn bone_length_error_measures_relative_stretch() {
    let (rest, parents) = chain_rest();
    assert_eq!(
        bone_length_error(std::slice::from_ref(&rest), &rest, &parents).unwrap(),
        0.0
    );
    // Stretching everything by 10 % about the root: 10 % on each usable bone (the
    // zero-length tip bone is skipped).
    let stretched: Vec<[f32; 3]> = rest.iter().map(|p| p.map(|x| x * 1.1)).collect();
    let e = bone_length_error(std::slice::from_ref(&stretched), &rest, &parents).unwrap();
    assert!((e - 0.1).abs() < 1e-6, "{e}");
    // Averaged over poses: one exact, one stretched.
    let e = bone_length_error(&[rest.clone(), stretched], &rest, &parents).unwrap();
    assert!((e - 0.05).abs() < 1e-6, "{e}");
    // A bent but length-preserving pose has no error.
    let bent = vec![
        [0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ];
    assert!(bone_length_error(&[bent], &rest, &parents).unwrap() < 1e-7);
}

#[test]
fn pose_errors_reject_bad_input() {
    let (rest, parents) = chain_rest();
    assert!(matches!(
        bone_length_error(&[rest[..3].to_vec()], &rest, &parents),
        Err(EvalError::Length {
            what: "poses",
            index: 0,
            expected: 4,
            got: 3
        })
    ));
    let bad_parents = vec![None, Some(2), Some(1), Some(2)];
    assert!(matches!(
        bone_length_error(std::slice::from_ref(&rest), &rest, &bad_parents),
        Err(EvalError::ParentOrder {
            index: 1,
            parent: 2
        })
    ));
    // A lone root has no bone.
    assert!(matches!(
        bone_length_error(&[vec![[0.0; 3]]], &[[0.0; 3]], &[None]),
        Err(EvalError::Degenerate(_))
    ));
    assert!(matches!(
        mpjpe(std::slice::from_ref(&rest), &[]),
        Err(EvalError::Length { what: "b", .. })
    ));
}

#[test]
fn mpjpe_and_edit_error_average_the_right_joints() {
    let (rest, _) = chain_rest();
    let mut moved = rest.clone();
    moved[1][0] += 0.3; // joint 1 off by 0.3
    moved[3][2] -= 0.5; // joint 3 off by 0.5
    let m = mpjpe(std::slice::from_ref(&rest), std::slice::from_ref(&moved)).unwrap();
    assert!((m - 0.8 / 4.0).abs() < 1e-7, "{m}");
    // Constraining joint 3 leaves joints 0, 1, 2: mean 0.1.
    let e = edit_error(&moved, &rest, &[3]).unwrap();
    assert!((e - 0.1).abs() < 1e-7, "{e}");
    // Constraining joint 1 instead: (0.5) / 3.
    let e = edit_error(&moved, &rest, &[1]).unwrap();
    assert!((e - 0.5 / 3.0).abs() < 1e-7, "{e}");
    assert!(matches!(
        edit_error(&moved, &rest, &[4]),
        Err(EvalError::OutOfRange { value: 4, .. })
    ));
    assert!(matches!(
        edit_error(&moved, &rest, &[1, 1]),
        Err(EvalError::Duplicate { joint: 1, .. })
    ));
    assert!(matches!(
        edit_error(&moved, &rest, &[0, 1, 2, 3]),
        Err(EvalError::Degenerate(_))
    ));
}

#[test]
fn geometric_mean_values_and_errors() {
    assert!((geometric_mean(&[1.0, 4.0, 16.0]).unwrap() - 4.0).abs() < 1e-12);
    assert_eq!(geometric_mean(&[3.0, 0.0]).unwrap(), 0.0);
    assert!(matches!(geometric_mean(&[]), Err(EvalError::Empty { .. })));
    assert!(matches!(
        geometric_mean(&[1.0, -2.0]),
        Err(EvalError::BadParameter { .. })
    ));
    assert!(matches!(
        geometric_mean(&[f64::NAN]),
        Err(EvalError::NonFinite { .. })
    ));
}

#[test]
fn fsd_parts_separate_a_mean_shift_from_a_spread_mismatch() {
    let gt = gaussian_set(2000, &[0.0; 6], 1.0, 21);
    let shifted = fsd_parts(&gaussian_set(2000, &[0.5; 6], 1.0, 22), &gt).unwrap();
    assert!((shifted.mean_term - 6.0 * 0.25).abs() < 0.2, "{shifted:?}");
    assert!((shifted.spread() - 1.0).abs() < 0.1, "{shifted:?}");
    let shrunk = fsd_parts(&gaussian_set(2000, &[0.0; 6], 0.5, 23), &gt).unwrap();
    assert!(shrunk.mean_term < 0.05, "{shrunk:?}");
    assert!((shrunk.spread() - 0.25).abs() < 0.05, "{shrunk:?}");
    // The parts add up to the distance.
    let d = fsd(&gaussian_set(2000, &[0.0; 6], 0.5, 23), &gt).unwrap();
    assert!((shrunk.total() - d).abs() < 1e-12);
    // Two identical constant sets: spread 1, distance 0.
    let flat = vec![vec![1.0f32; 3]; 5];
    let same = fsd_parts(&flat, &flat).unwrap();
    assert_eq!((same.spread(), same.total()), (1.0, 0.0));
}

fn row(rig: &str, method: &str, fsd: f64, extra: Vec<(String, f64)>) -> EvalRow {
    EvalRow {
        rig: rig.into(),
        family: format!("fam-{rig}"),
        method: method.into(),
        scores: RigScores {
            fsd,
            fsd_mean: 0.25 * fsd,
            spread: 0.8,
            precision: 0.75,
            recall: 0.5,
            o_nn: 0.9,
            bone_err: 0.02,
        },
        extra,
    }
}

/// The cells of the first table line whose first cells are `prefix`.
fn cells_of(table: &str, prefix: &[&str]) -> Vec<String> {
    table
        .lines()
        .map(|l| {
            l.trim_matches('|')
                .split('|')
                .map(|c| c.trim().to_string())
                .collect::<Vec<_>>()
        })
        .find(|cells| cells.iter().zip(prefix).all(|(c, p)| c == p))
        .unwrap_or_else(|| panic!("no row {prefix:?} in\n{table}"))
}

#[test]
fn markdown_table_computes_fsd_ratios_and_means() {
    let rows = vec![
        row("a", "model", 1.0, vec![("edit err".into(), 0.2)]),
        row("a", "gaussian", 4.0, vec![]),
        row("a", "random-rotations", 2.0, vec![]),
        row("b", "model", 0.5, vec![("edit err".into(), 0.4)]),
        row("b", "gaussian", 4.0, vec![]),
        row("b", "random-rotations", 8.0, vec![]),
        row("c", "model", 0.5, vec![]), // no baselines: no ratio
    ];
    let table = markdown_table(&rows);
    // Per rig: a → 1 / min(4, 2) = 0.5; b → 0.5 / 4 = 0.125.
    let a = cells_of(&table, &["a", "fam-a", "model"]);
    assert_eq!(a[3], "1.0000");
    assert_eq!(a[4], "0.5000");
    assert_eq!(a[5], "0.2500", "FSD mean part");
    assert_eq!(a[6], "0.8000", "spread");
    assert_eq!(a[7], "0.750");
    assert_eq!(a[10], "2.00");
    assert_eq!(a[11], "0.2000");
    let b = cells_of(&table, &["b", "fam-b", "model"]);
    assert_eq!(b[4], "0.1250");
    let c = cells_of(&table, &["c", "fam-c", "model"]);
    assert_eq!(c[4], "—");
    assert_eq!(c[11], "—");
    // Gaussian's own ratio on rig a is 4 / 2.
    assert_eq!(cells_of(&table, &["a", "fam-a", "gaussian"])[4], "2.0000");
    // Mean row: 3 rigs, mean FSD 2/3, geometric mean of (0.5, 0.125) = 0.25, mean extra 0.3.
    let mean = cells_of(&table, &["model", "3"]);
    assert_eq!(mean[2], "0.6667");
    assert_eq!(mean[3], "0.2500");
    assert_eq!(mean[10], "0.3000");
    let rr = cells_of(&table, &["random-rotations", "2"]);
    // (2/2 = 1) and (8/4 = 2): geometric mean √2.
    assert_eq!(rr[3], "1.4142");
}
