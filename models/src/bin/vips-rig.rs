//! `vips-rig`: inspect rigs as the importer sees them.
//!
//! - `vips-rig inspect FILE [--fps 10] [--json]`: nodes, hierarchy, dropped control bones,
//!   clips, frames, rest bounding box, a units guess and the warnings.
//! - `vips-rig inspect-all PATH... [--manifest MANIFEST.tsv]`: one line per file (directories
//!   are searched for .glb/.gltf), then counts of clean imports, imports with warnings and
//!   failures. With `--manifest`, the shared rigs' MANIFEST columns joints, weighted_joints,
//!   vertex_count and clips are checked against the import and mismatches listed.

use std::collections::HashMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use glam::Vec3;
use models::rig::Rig;
use models::rig::import::{ImportOptions, import_rig};
use serde::Serialize;

#[derive(Parser)]
#[command(name = "vips-rig", about = "Inspect glTF rigs as vips imports them")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct ImportArgs {
    /// Clip sampling rate (frames per second).
    #[arg(long, default_value_t = 10.0)]
    fps: f32,
    /// Skin index to import (default: the skin covering the most vertices).
    #[arg(long)]
    skin: Option<usize>,
    /// Import files whose Draco-compressed mesh does not decode as skeleton-only rigs instead
    /// of refusing them.
    #[arg(long)]
    skeleton_only_if_undecodable: bool,
    /// Do not decode Draco-compressed meshes (they are then undecodable; see above).
    #[arg(long)]
    no_draco: bool,
}

impl ImportArgs {
    fn options(&self) -> ImportOptions {
        ImportOptions {
            fps: self.fps,
            skin: self.skin,
            skeleton_only_if_mesh_undecodable: self.skeleton_only_if_undecodable,
            decode_draco: !self.no_draco,
            ..ImportOptions::default()
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Print one rig's summary.
    Inspect {
        /// A .glb or .gltf file (buffers as data: URIs).
        file: PathBuf,
        #[command(flatten)]
        import: ImportArgs,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Print one summary line per file and the totals.
    InspectAll {
        /// Files or directories (searched recursively for .glb and .gltf).
        paths: Vec<PathBuf>,
        #[command(flatten)]
        import: ImportArgs,
        /// The shared rigs' MANIFEST.tsv, to check the import against.
        #[arg(long)]
        manifest: Option<PathBuf>,
    },
}

/// What `inspect` reports about a rig.
#[derive(Serialize)]
struct Summary {
    name: String,
    joints: usize,
    model_nodes: usize,
    roots: usize,
    rigid_or_weighted: Vec<String>,
    dropped_control_bones: Vec<String>,
    vertices: usize,
    triangles: usize,
    clips: Vec<(String, usize)>,
    total_frames: usize,
    rest_bbox_min: [f32; 3],
    rest_bbox_max: [f32; 3],
    rest_height: f32,
    units_guess: &'static str,
    warnings: Vec<(String, String)>,
    hierarchy: Vec<String>,
}

fn bbox(points: impl Iterator<Item = Vec3>) -> (Vec3, Vec3) {
    points.fold(
        (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
        |(lo, hi), p| (lo.min(p), hi.max(p)),
    )
}

/// A guess from the rest height alone: glTF says metres, but exporters disagree.
fn units_guess(height: f32) -> &'static str {
    match height {
        h if !h.is_finite() || h <= 0.0 => "unknown (flat or empty)",
        h if h < 0.05 => "unknown (tiny: millimetres or a mis-scaled export?)",
        h if h < 30.0 => "metres (plausible character size)",
        _ => "centimetres? (taller than 30 units)",
    }
}

fn summarize(rig: &Rig) -> Summary {
    let (lo, hi) = match &rig.mesh {
        Some(m) => bbox(m.positions.iter().copied()),
        None => bbox(rig.joints.iter().map(|j| j.rest_position())),
    };
    let mut depth = vec![0usize; rig.joints.len()];
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); rig.joints.len()];
    for (i, j) in rig.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            depth[i] = depth[p] + 1;
            children[p].push(i);
        }
    }
    let mut hierarchy = Vec::new();
    let mut stack: Vec<usize> = (0..rig.joints.len())
        .filter(|&i| rig.joints[i].parent.is_none())
        .rev()
        .collect();
    while let Some(i) = stack.pop() {
        let j = &rig.joints[i];
        hierarchy.push(format!(
            "{}[{}] {}{}",
            "  ".repeat(depth[i]),
            j.node,
            j.name,
            if j.is_node {
                ""
            } else {
                "  (unweighted: not a model node)"
            }
        ));
        stack.extend(children[i].iter().rev());
    }
    let label = |j: &models::rig::Joint| format!("{} (node {})", j.name, j.node);
    Summary {
        name: rig.name.clone(),
        joints: rig.joints.len(),
        model_nodes: rig.nodes.len(),
        roots: rig.joints.iter().filter(|j| j.parent.is_none()).count(),
        rigid_or_weighted: rig.joints.iter().filter(|j| j.is_node).map(label).collect(),
        dropped_control_bones: rig
            .joints
            .iter()
            .filter(|j| !j.is_node)
            .map(label)
            .collect(),
        vertices: rig.mesh.as_ref().map_or(0, |m| m.positions.len()),
        triangles: rig.mesh.as_ref().map_or(0, |m| m.triangles.len()),
        clips: rig
            .clips
            .iter()
            .map(|c| (c.name.clone(), c.frames.len()))
            .collect(),
        total_frames: rig.clips.iter().map(|c| c.frames.len()).sum(),
        rest_bbox_min: lo.to_array(),
        rest_bbox_max: hi.to_array(),
        rest_height: hi.y - lo.y,
        units_guess: units_guess(hi.y - lo.y),
        warnings: rig
            .warnings
            .iter()
            .map(|w| (w.code.clone(), w.message.clone()))
            .collect(),
        hierarchy,
    }
}

fn print_summary(out: &mut impl Write, s: &Summary) -> io::Result<()> {
    writeln!(out, "rig {}", s.name)?;
    writeln!(
        out,
        "joints {} (roots {}), model nodes {}, dropped control bones {}",
        s.joints,
        s.roots,
        s.model_nodes,
        s.dropped_control_bones.len()
    )?;
    writeln!(out, "hierarchy ([glTF node] name):")?;
    for l in &s.hierarchy {
        writeln!(out, "  {l}")?;
    }
    if !s.dropped_control_bones.is_empty() {
        writeln!(
            out,
            "dropped control bones: {}",
            s.dropped_control_bones.join(", ")
        )?;
    }
    writeln!(
        out,
        "mesh: {} vertices, {} triangles",
        s.vertices, s.triangles
    )?;
    writeln!(
        out,
        "clips: {} ({} frames in all)",
        s.clips.len(),
        s.total_frames
    )?;
    for (name, frames) in &s.clips {
        writeln!(out, "  {name}: {frames} frames")?;
    }
    let f = |v: [f32; 3]| format!("({:.3}, {:.3}, {:.3})", v[0], v[1], v[2]);
    writeln!(
        out,
        "rest bbox {} .. {}, height {:.3}: units {}",
        f(s.rest_bbox_min),
        f(s.rest_bbox_max),
        s.rest_height,
        s.units_guess
    )?;
    writeln!(out, "warnings: {}", s.warnings.len())?;
    for (code, msg) in &s.warnings {
        writeln!(out, "  {code}: {msg}")?;
    }
    Ok(())
}

fn collect(paths: &[PathBuf]) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut entries: Vec<PathBuf> = std::fs::read_dir(p)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .collect();
            entries.sort();
            let (dirs, files): (Vec<_>, Vec<_>) = entries.into_iter().partition(|e| e.is_dir());
            out.extend(files.into_iter().filter(|f| {
                f.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    e.eq_ignore_ascii_case("glb") || e.eq_ignore_ascii_case("gltf")
                })
            }));
            out.extend(collect(&dirs)?);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// The MANIFEST rows by path, as column name → value.
fn read_manifest(path: &Path) -> Result<HashMap<String, HashMap<String, String>>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split('\t').collect();
    let mut rows = HashMap::new();
    for l in lines {
        let row: HashMap<String, String> = header
            .iter()
            .zip(l.split('\t'))
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        if let Some(p) = row.get("path").cloned() {
            rows.insert(p, row);
        }
    }
    Ok(rows)
}

/// Manifest columns compared with the import: (column, value from the rig).
fn manifest_checks(rig: &Rig) -> [(&'static str, String); 4] {
    let weighted = rig
        .mesh
        .as_ref()
        .map(|m| {
            let mut w = vec![false; rig.joints.len()];
            for (&j, &x) in m.influences.joints.iter().zip(&m.influences.weights) {
                // The MANIFEST counts a joint as weighted above 1e-4.
                if x > 1e-4 {
                    w[j as usize] = true;
                }
            }
            w.iter().filter(|&&b| b).count()
        })
        .map_or("0".to_string(), |n| n.to_string());
    [
        ("joints", rig.joints.len().to_string()),
        ("weighted_joints", weighted),
        (
            "vertex_count",
            rig.mesh
                .as_ref()
                .map_or(0, |m| m.positions.len())
                .to_string(),
        ),
        ("clips", rig.clips.len().to_string()),
    ]
}

fn inspect_all(
    out: &mut impl Write,
    paths: &[PathBuf],
    args: &ImportArgs,
    manifest: Option<&Path>,
) -> io::Result<ExitCode> {
    let files = match collect(paths) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(ExitCode::FAILURE);
        }
    };
    let manifest = match manifest.map(read_manifest).transpose() {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(ExitCode::FAILURE);
        }
    };
    let opts = args.options();
    let (mut clean, mut warned, mut failed) = (0, 0, Vec::new());
    let mut mismatches = Vec::new();
    let mut warning_codes: HashMap<String, usize> = HashMap::new();
    let t0 = Instant::now();
    for f in &files {
        let name = f.file_stem().and_then(|s| s.to_str()).unwrap_or("rig");
        let bytes = match std::fs::read(f) {
            Ok(b) => b,
            Err(e) => {
                writeln!(out, "FAIL  {}: cannot read: {e}", f.display())?;
                failed.push((f.display().to_string(), e.to_string()));
                continue;
            }
        };
        match import_rig(&bytes, name, &opts) {
            Ok(rig) => {
                let s = summarize(&rig);
                let mut codes: Vec<&str> = rig.warnings.iter().map(|w| w.code.as_str()).collect();
                codes.dedup();
                for c in &codes {
                    *warning_codes.entry(c.to_string()).or_default() += 1;
                }
                let status = if rig.warnings.is_empty() {
                    clean += 1;
                    "OK  "
                } else {
                    warned += 1;
                    "WARN"
                };
                writeln!(
                    out,
                    "{status}  {}: joints {} nodes {} verts {} clips {} frames {} height {:.2}{}",
                    f.display(),
                    s.joints,
                    s.model_nodes,
                    s.vertices,
                    s.clips.len(),
                    s.total_frames,
                    s.rest_height,
                    if codes.is_empty() {
                        String::new()
                    } else {
                        format!(" [{}]", codes.join(","))
                    }
                )?;
                if let Some(m) = &manifest {
                    check_row(f, m, &rig, &mut mismatches);
                }
            }
            Err(e) => {
                writeln!(out, "FAIL  {}: {e}", f.display())?;
                failed.push((f.display().to_string(), e.to_string()));
            }
        }
    }
    writeln!(out)?;
    writeln!(
        out,
        "{} files in {:.2} s: {clean} clean, {warned} with warnings, {} failed",
        files.len(),
        t0.elapsed().as_secs_f64(),
        failed.len()
    )?;
    let mut codes: Vec<_> = warning_codes.into_iter().collect();
    codes.sort();
    for (c, n) in codes {
        writeln!(out, "  warning {c}: {n} files")?;
    }
    for (f, e) in &failed {
        writeln!(out, "  failed {f}: {e}")?;
    }
    if manifest.is_some() {
        writeln!(out, "manifest mismatches: {}", mismatches.len())?;
        for m in &mismatches {
            writeln!(out, "  {m}")?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn check_row(
    file: &Path,
    manifest: &HashMap<String, HashMap<String, String>>,
    rig: &Rig,
    out: &mut Vec<String>,
) {
    let key = manifest.keys().find(|k| file.ends_with(k.as_str()));
    let Some(row) = key.and_then(|k| manifest.get(k)) else {
        out.push(format!("{}: not in the manifest", file.display()));
        return;
    };
    for (col, ours) in manifest_checks(rig) {
        let theirs = row.get(col).map(String::as_str).unwrap_or("");
        if theirs != ours {
            out.push(format!(
                "{}: {col} manifest {theirs:?} import {ours:?}",
                file.display()
            ));
        }
    }
    let quirk = row
        .get("quirks")
        .and_then(|q| q.split(';').find_map(|t| t.strip_prefix("rest_ne_bind:")))
        .map(str::to_string);
    let ours = rig
        .warnings
        .iter()
        .find(|w| w.code == "rest_ne_bind")
        .and_then(|w| w.message.split("spread over ").nth(1))
        .and_then(|s| s.split('°').next())
        .map(str::to_string);
    // rest_height: the mesh's y extent after skinning at the nodes' default transforms. It
    // should match our rest mesh wherever the defaults are the bind pose.
    if let (Some(m), Some(h)) = (
        &rig.mesh,
        row.get("rest_height").and_then(|h| h.parse::<f32>().ok()),
    ) {
        let (lo, hi) = bbox(m.positions.iter().copied());
        let ours = hi.y - lo.y;
        if (ours - h).abs() > 0.02 * h.max(1e-6) {
            let posed = rig.warnings.iter().any(|w| w.code == "rest_ne_bind");
            out.push(format!(
                "{}: rest_height manifest {h:.3} import {ours:.3}{}",
                file.display(),
                if posed {
                    " (rest_ne_bind: the defaults are posed)"
                } else {
                    ""
                }
            ));
        }
    }
    // The MANIFEST tags rest_ne_bind from about 1°; no tag and no warning both read as 0°.
    let deg = |v: &Option<String>| {
        v.as_deref()
            .map_or(Some(0.0), |x| x.trim_end_matches("deg").parse::<f32>().ok())
    };
    match (deg(&quirk), deg(&ours)) {
        (Some(q), Some(o)) if (q - o).abs() <= 1.5 => {}
        _ => out.push(format!(
            "{}: rest_ne_bind spread manifest {} import {}",
            file.display(),
            quirk.as_deref().unwrap_or("none"),
            ours.map_or("none".to_string(), |o| format!("{o}deg"))
        )),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let mut out = io::stdout().lock();
    let result = match cli.cmd {
        Cmd::Inspect { file, import, json } => inspect(&mut out, &file, &import, json),
        Cmd::InspectAll {
            paths,
            import,
            manifest,
        } => inspect_all(&mut out, &paths, &import, manifest.as_deref()),
    };
    match result {
        Ok(code) => code,
        // A closed pipe (`| head`) is not an error of ours.
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn inspect(
    out: &mut impl Write,
    file: &Path,
    import: &ImportArgs,
    json: bool,
) -> io::Result<ExitCode> {
    let bytes = match std::fs::read(file) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("error: {}: {e}", file.display());
            return Ok(ExitCode::FAILURE);
        }
    };
    let name = file.file_stem().and_then(|s| s.to_str()).unwrap_or("rig");
    match import_rig(&bytes, name, &import.options()) {
        Ok(rig) => {
            let s = summarize(&rig);
            if json {
                serde_json::to_writer_pretty(&mut *out, &s)?;
                writeln!(out)?;
            } else {
                print_summary(out, &s)?;
            }
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("error: {}: {e}", file.display());
            Ok(ExitCode::FAILURE)
        }
    }
}
