//! The evaluation table: per-rig rows, a mean row per method, and the FSD ratio of the issue's
//! quality target (a method's FSD ÷ the better of the `gaussian` and `random-rotations`
//! baselines on the same rig), averaged geometrically.

use std::fmt::Write as _;

use super::{Baseline, EvalError, RigScores};

/// One method's scores on one rig.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRow {
    /// The rig's name (say, its file stem).
    pub rig: String,
    /// The rig's family (`MANIFEST.tsv`'s `family` column).
    pub family: String,
    /// The method: the model's name, or a [`Baseline::name`] (`gaussian` and
    /// `random-rotations` rows are what the FSD ratio divides by).
    pub method: String,
    /// The distribution scores.
    pub scores: RigScores,
    /// Extra named columns (say, inversion MPJPE or edit error), in the order to print them.
    /// Rows may carry different extras; a missing value prints as "—".
    pub extra: Vec<(String, f64)>,
}

/// Geometric mean `exp(mean(ln xᵢ))` of non-negative values (0 if any is 0).
///
/// Errors if `xs` is empty or holds a negative or non-finite value.
pub fn geometric_mean(xs: &[f64]) -> Result<f64, EvalError> {
    if xs.is_empty() {
        return Err(EvalError::Empty { what: "xs" });
    }
    if let Some(index) = xs.iter().position(|x| !x.is_finite()) {
        return Err(EvalError::NonFinite { what: "xs", index });
    }
    if let Some(index) = xs.iter().position(|&x| x < 0.0) {
        return Err(EvalError::BadParameter {
            what: "xs",
            problem: format!("xs[{index}] = {} is negative", xs[index]),
        });
    }
    if xs.contains(&0.0) {
        return Ok(0.0);
    }
    Ok((xs.iter().map(|x| x.ln()).sum::<f64>() / xs.len() as f64).exp())
}

/// The FSD ratio of `row`: its FSD ÷ min(FSD of `gaussian`, FSD of `random-rotations`) on the
/// same rig, using whichever of the two baselines is present. `None` if neither is, or the
/// denominator is not positive.
fn fsd_ratio(row: &EvalRow, rows: &[EvalRow]) -> Option<f64> {
    let names = [Baseline::Gaussian.name(), Baseline::RandomRotations.name()];
    let denom = rows
        .iter()
        .filter(|r| r.rig == row.rig && names.contains(&r.method.as_str()))
        .map(|r| r.scores.fsd)
        .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.min(x))))?;
    (denom > 0.0 && denom.is_finite()).then(|| row.scores.fsd / denom)
}

/// A number for the table: 4 decimals in the usual range, scientific notation outside it.
fn num(x: f64) -> String {
    if !x.is_finite() {
        return format!("{x}");
    }
    if x == 0.0 || (1e-2..1e4).contains(&x.abs()) {
        format!("{x:.4}")
    } else {
        format!("{x:.3e}")
    }
}

/// An optional number; "—" when absent.
fn opt_num(x: Option<f64>) -> String {
    x.map_or_else(|| "—".into(), num)
}

/// Escapes a cell's text so it cannot break the table.
fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

/// Arithmetic mean, `None` when empty.
fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// Items in the order of their first appearance, without repeats.
fn unique_in_order<'a>(items: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for s in items {
        if !out.contains(&s) {
            out.push(s);
        }
    }
    out
}

/// The value of extra column `name` in `row`.
fn extra_of(row: &EvalRow, name: &str) -> Option<f64> {
    row.extra.iter().find(|(n, _)| n == name).map(|&(_, v)| v)
}

/// Writes one markdown table row.
fn write_row(out: &mut String, cells: &[String]) {
    let _ = writeln!(out, "| {} |", cells.join(" | "));
}

/// Writes a markdown header and its separator.
fn write_header(out: &mut String, headers: &[&str]) {
    let _ = writeln!(out, "| {} |", headers.join(" | "));
    let _ = writeln!(out, "|{}", "---|".repeat(headers.len()));
}

/// The score columns both tables share.
const SCORE_HEADERS: [&str; 8] = [
    "FSD",
    "FSD ratio",
    "FSD mean part",
    "spread",
    "precision",
    "recall",
    "O_NN",
    "bone err %",
];

/// The cells under [`SCORE_HEADERS`].
fn score_cells(s: &RigScores, ratio: Option<f64>) -> [String; 8] {
    [
        num(s.fsd),
        opt_num(ratio),
        num(s.fsd_mean),
        num(s.spread),
        format!("{:.3}", s.precision),
        format!("{:.3}", s.recall),
        num(s.o_nn),
        format!("{:.2}", 100.0 * s.bone_err),
    ]
}

/// Renders the evaluation as markdown: a per-rig table (rows grouped by rig in order of first
/// appearance, methods in input order) and a table with one mean row per method.
///
/// Columns: FSD; the FSD ratio (FSD ÷ min(gaussian FSD, random-rotations FSD) on the same rig,
/// "—" where neither baseline row exists); the FSD's mean-shift part; the spread (generated
/// over ground-truth total variance); precision; recall; O_NN; bone-length error in
/// percent; then every extra column. The mean table has one row per method (in order of first
/// appearance) with its rig count; its FSD ratio is the *geometric* mean over the rigs that
/// have one (the quality target), every other column the arithmetic mean over the method's
/// rows (extras: over the rows that carry them).
pub fn markdown_table(rows: &[EvalRow]) -> String {
    let extras = unique_in_order(
        rows.iter()
            .flat_map(|r| r.extra.iter().map(|(n, _)| n.as_str())),
    );
    let mut out = String::new();

    let mut headers = vec!["rig", "family", "method"];
    headers.extend(SCORE_HEADERS);
    headers.extend(extras.iter().copied());
    write_header(&mut out, &headers);
    for rig in unique_in_order(rows.iter().map(|r| r.rig.as_str())) {
        for row in rows.iter().filter(|r| r.rig == rig) {
            let mut cells = vec![cell(&row.rig), cell(&row.family), cell(&row.method)];
            cells.extend(score_cells(&row.scores, fsd_ratio(row, rows)));
            cells.extend(extras.iter().map(|name| opt_num(extra_of(row, name))));
            write_row(&mut out, &cells);
        }
    }

    out.push_str(
        "\nMean over rigs, per method (FSD ratio: geometric mean; other columns: arithmetic \
         mean):\n\n",
    );
    let mut headers = vec!["method", "rigs"];
    headers.extend(SCORE_HEADERS);
    headers.extend(extras.iter().copied());
    write_header(&mut out, &headers);
    for method in unique_in_order(rows.iter().map(|r| r.method.as_str())) {
        let mine: Vec<&EvalRow> = rows.iter().filter(|r| r.method == method).collect();
        let col = |f: fn(&RigScores) -> f64| {
            mine.iter().map(|r| f(&r.scores)).sum::<f64>() / mine.len() as f64
        };
        let means = RigScores {
            fsd: col(|s| s.fsd),
            fsd_mean: col(|s| s.fsd_mean),
            spread: col(|s| s.spread),
            precision: col(|s| s.precision),
            recall: col(|s| s.recall),
            o_nn: col(|s| s.o_nn),
            bone_err: col(|s| s.bone_err),
        };
        let ratios: Vec<f64> = mine.iter().filter_map(|r| fsd_ratio(r, rows)).collect();
        let mut cells = vec![cell(method), mine.len().to_string()];
        cells.extend(score_cells(&means, geometric_mean(&ratios).ok()));
        cells.extend(extras.iter().map(|name| {
            let vals: Vec<f64> = mine.iter().filter_map(|r| extra_of(r, name)).collect();
            opt_num(mean(&vals))
        }));
        write_row(&mut out, &cells);
    }
    out
}
