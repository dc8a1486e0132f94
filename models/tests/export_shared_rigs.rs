//! Export onto real rigs: for every animated shared rig, solve poses from clip frames, append
//! them to the source GLB, re-import, and check the new clip against the solved positions.
//!
//! Runs only when `VIPS_SHARED_RIGS` names the shared rigs folder (the one holding
//! `animated/`); otherwise it passes with a note, so the suite never needs outside data. With
//! `VIPS_EXPORT_DIR` set, the exported GLBs are written there for `.ci/validate-gltf.sh`.

use std::path::{Path, PathBuf};

use glam::Vec3;
use models::rig::export::{ExportOptions, export_glb};
use models::rig::import::{ImportError, ImportOptions, import_rig};
use models::rig::kinematics::solve_pose;
use models::rig::normalize::Normalizer;

fn glbs(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            glbs(&p, out);
        } else if p.extension().is_some_and(|e| e == "glb") {
            out.push(p);
        }
    }
}

#[test]
fn poses_export_onto_every_animated_shared_rig() {
    let Some(root) = std::env::var_os("VIPS_SHARED_RIGS").map(PathBuf::from) else {
        eprintln!("VIPS_SHARED_RIGS not set: skipping the shared-rig export check");
        return;
    };
    let out_dir = std::env::var_os("VIPS_EXPORT_DIR").map(PathBuf::from);
    if let Some(d) = &out_dir {
        std::fs::create_dir_all(d).unwrap();
    }
    let mut files = Vec::new();
    glbs(&root.join("animated"), &mut files);
    assert!(!files.is_empty(), "no GLBs under {}", root.display());
    let opts = ImportOptions {
        fps: 10.0,
        ..ImportOptions::default()
    };
    let (mut exported, mut draco) = (0, 0);
    let mut worst = 0f32;
    let mut fit: Vec<(f32, String)> = Vec::new();
    for path in &files {
        let bytes = std::fs::read(path).unwrap();
        let name = path.file_stem().unwrap().to_string_lossy().to_string();
        let rig = match import_rig(&bytes, &name, &opts) {
            Ok(r) => r,
            Err(ImportError::Draco { .. }) => {
                draco += 1;
                continue;
            }
            Err(e) => panic!("{}: {e}", path.display()),
        };
        let Some(clip) = rig.clips.iter().find(|c| !c.frames.is_empty()) else {
            continue;
        };
        let step = (clip.frames.len() / 3).max(1);
        let mut locals = Vec::new();
        let mut positions: Vec<Vec<Vec3>> = Vec::new();
        for frame in clip.frames.iter().step_by(step).take(3) {
            let nodes: Vec<Vec3> = rig.nodes.iter().map(|&j| frame[j]).collect();
            let solved = solve_pose(&rig, &nodes).unwrap();
            // How far the bone-length-exact pose is from the clip (clips that stretch bones
            // cannot be matched exactly).
            let d = 1.0 / Normalizer::from_rig(&rig).scale;
            let err = rig
                .nodes
                .iter()
                .zip(&nodes)
                .map(|(&j, p)| (solved.positions[j] - *p).length() / d)
                .sum::<f32>()
                / nodes.len().max(1) as f32;
            fit.push((err, name.clone()));
            locals.push(solved.locals);
            positions.push(solved.positions);
        }
        let out = export_glb(
            &rig,
            &locals,
            &ExportOptions {
                fps: 10.0,
                clip_name: "vips_check".into(),
            },
        )
        .unwrap_or_else(|e| panic!("{}: export: {e}", path.display()));
        if let Some(d) = &out_dir {
            // Pack folders reuse file names: name the output by its path under `animated/`.
            let rel = path.strip_prefix(root.join("animated")).unwrap_or(path);
            let flat = rel.to_string_lossy().replace(['/', '\\'], "__");
            std::fs::write(d.join(flat), &out).unwrap();
        }
        let back = import_rig(&out, &name, &opts).unwrap();
        assert_eq!(back.clips.len(), rig.clips.len() + 1, "{name}: clip added");
        assert_eq!(back.joints.len(), rig.joints.len());
        let new = back.clips.iter().find(|c| c.name == "vips_check").unwrap();
        let d = 1.0 / Normalizer::from_rig(&rig).scale;
        for (f, (g, w)) in new.frames.iter().zip(&positions).enumerate() {
            for (j, (a, b)) in g.iter().zip(w).enumerate() {
                let e = (*a - *b).length() / d;
                worst = worst.max(e);
                assert!(
                    e < 1e-3,
                    "{name}: frame {f} joint {j} off by {e} of the diagonal"
                );
            }
        }
        // The source's own rest pose and clips are untouched.
        for (a, b) in back.joints.iter().zip(&rig.joints) {
            assert!(a.rest_world.abs_diff_eq(b.rest_world, 1e-4 * d.max(1.0)));
        }
        exported += 1;
        assert!(
            rig.source_glb.is_some(),
            "{name}: importer keeps the source bytes"
        );
    }
    eprintln!(
        "exported onto {exported} of {} shared rigs ({draco} refused as undecodable Draco); \
         worst re-import error {worst:e} of the bbox diagonal",
        files.len()
    );
    fit.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mean = fit.iter().map(|f| f.0).sum::<f32>() / fit.len().max(1) as f32;
    eprintln!(
        "solve_pose vs clip frames, mean node error: {mean:e} of the diagonal over {} frames; \
         worst {:?}",
        fit.len(),
        &fit[..fit.len().min(3)]
    );
    assert!(exported > 0);
}
