//! Export → import round trips: what the exporter writes, the importer reads back as the same
//! rig (joints, rest pose, node set, mesh, weights) and the same clips.

use std::sync::Arc;

use glam::{Mat4, Vec3};
use models::rig::export::{ExportOptions, export_glb};
use models::rig::glb::glb_to_gltf_json;
use models::rig::import::{ImportOptions, import_rig};
use models::rig::kinematics::solve_pose;
use models::rig::normalize::Normalizer;
use models::rig::procedural::{self, Creature, FPS, ProceduralRig};
use models::rig::{Rig, Trs};

fn import(bytes: &[u8], fps: f32) -> Rig {
    let opts = ImportOptions {
        fps,
        ..ImportOptions::default()
    };
    import_rig(bytes, "roundtrip", &opts).unwrap_or_else(|e| panic!("import failed: {e}"))
}

fn mat_close(a: &Mat4, b: &Mat4, tol: f32) -> bool {
    a.abs_diff_eq(*b, tol)
}

fn trs_close(a: &Trs, b: &Trs, tol: f32) -> bool {
    (a.translation - b.translation).length() <= tol
        && a.rotation.dot(b.rotation).abs() >= 1.0 - tol
        && (a.scale - b.scale).length() <= tol
}

/// Asserts that `got` is `want` read back: same skeleton, rest pose, node set and mesh.
fn assert_same_rig(what: &str, got: &Rig, want: &Rig) {
    let d = 1.0 / Normalizer::from_rig(want).scale;
    let tol = 1e-4 * d;
    assert_eq!(got.joints.len(), want.joints.len(), "{what}: joint count");
    for (g, w) in got.joints.iter().zip(&want.joints) {
        assert_eq!(
            (g.node, &g.name, g.parent),
            (w.node, &w.name, w.parent),
            "{what}"
        );
        assert_eq!(g.is_node, w.is_node, "{what}: {} is_node", w.name);
        let scale = w.rest_world.x_axis.length();
        assert!(
            mat_close(&g.rest_world, &w.rest_world, tol.max(1e-4 * scale)),
            "{what}: {} rest_world\n{:?}\n{:?}",
            w.name,
            g.rest_world,
            w.rest_world
        );
        assert!(mat_close(&g.pre, &w.pre, 1e-4), "{what}: {} pre", w.name);
        assert!(
            trs_close(&g.rest_local, &w.rest_local, 1e-3),
            "{what}: {} rest_local {:?} vs {:?}",
            w.name,
            g.rest_local,
            w.rest_local
        );
    }
    assert_eq!(got.nodes, want.nodes, "{what}: node set");
    assert_eq!(got.node_parents, want.node_parents, "{what}: node parents");
    match (&got.mesh, &want.mesh) {
        (Some(g), Some(w)) => {
            assert_eq!(g.positions.len(), w.positions.len(), "{what}: vertices");
            assert_eq!(g.triangles, w.triangles, "{what}: triangles");
            for v in 0..w.positions.len() {
                assert!(
                    (g.positions[v] - w.positions[v]).length() < tol,
                    "{what}: v{v}"
                );
                assert!(
                    (g.normals[v] - w.normals[v]).length() < 1e-4,
                    "{what}: n{v}"
                );
                let mut gi: Vec<(usize, f32)> = g.influences.of(v).collect();
                let mut wi: Vec<(usize, f32)> = w.influences.of(v).collect();
                gi.sort_by_key(|x| x.0);
                wi.sort_by_key(|x| x.0);
                assert_eq!(gi.len(), wi.len(), "{what}: v{v} influences");
                for (a, b) in gi.iter().zip(&wi) {
                    assert_eq!(a.0, b.0, "{what}: v{v} joints");
                    assert!((a.1 - b.1).abs() < 1e-5, "{what}: v{v} weights");
                }
            }
        }
        (None, None) => {}
        _ => panic!("{what}: mesh presence differs"),
    }
}

fn assert_same_frames(what: &str, got: &[Vec<Vec3>], want: &[Vec<Vec3>], d: f32) {
    assert_eq!(got.len(), want.len(), "{what}: frame count");
    for (f, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(g.len(), w.len());
        for (j, (a, b)) in g.iter().zip(w).enumerate() {
            assert!(
                (*a - *b).length() < 1e-4 * d,
                "{what}: frame {f} joint {j}: {a} vs {b}"
            );
        }
    }
}

fn diag(rig: &Rig) -> f32 {
    1.0 / Normalizer::from_rig(rig).scale
}

#[test]
fn procedural_glbs_import_as_the_same_rig_and_clip() {
    for kind in Creature::ALL {
        for seed in [0, 5] {
            let built = procedural::build(kind, seed);
            let rig = import(&built.glb().unwrap(), FPS);
            let what = format!("{kind:?} seed {seed}");
            assert_same_rig(&what, &rig, &built.rig);
            assert!(
                rig.warnings.is_empty(),
                "{what}: warnings {:?}",
                rig.warnings
            );
            assert_eq!(rig.clips.len(), 1);
            assert_eq!(rig.clips[0].name, kind.clip_name());
            let d = diag(&built.rig);
            assert_same_frames(&what, &rig.clips[0].frames, &built.rig.clips[0].frames, d);
        }
    }
}

#[test]
fn multi_root_and_gltf_json_variants_import_too() {
    let bird = procedural::build(Creature::Bird, 1);
    let two = procedural::with_detached_root(&bird, "tail1").unwrap();
    let rig = import(&two.glb().unwrap(), FPS);
    assert_same_rig("two roots", &rig, &two.rig);
    assert_same_frames(
        "two roots",
        &rig.clips[0].frames,
        &two.rig.clips[0].frames,
        diag(&two.rig),
    );

    let snake = procedural::build(Creature::Snake, 1);
    let json = glb_to_gltf_json(&snake.glb().unwrap()).unwrap();
    assert_same_rig("gltf json", &import(&json, FPS), &snake.rig);
}

/// Poses solved from noisy clip frames, exported onto `source`.
fn solved_poses(built: &ProceduralRig) -> (Vec<Vec<Trs>>, Vec<Vec<Vec3>>) {
    let rig = &built.rig;
    let mut locals = Vec::new();
    let mut positions = Vec::new();
    for (k, frame) in rig.clips[0].frames.iter().enumerate().step_by(7) {
        let wobble = Vec3::new(0.01, -0.02, 0.015) * (k as f32 + 1.0).sin();
        let nodes: Vec<Vec3> = rig.nodes.iter().map(|&j| frame[j] + wobble).collect();
        let solved = solve_pose(rig, &nodes).unwrap();
        locals.push(solved.locals);
        positions.push(solved.positions);
    }
    (locals, positions)
}

#[test]
fn exported_poses_re_import_as_the_solved_positions() {
    for kind in Creature::ALL {
        let built = procedural::build(kind, 2);
        let (locals, positions) = solved_poses(&built);
        let opts = ExportOptions {
            fps: 2.0,
            clip_name: "solved".into(),
        };
        let d = diag(&built.rig);

        // Onto the source GLB: the original clip stays, the new one holds the poses.
        let mut rig = built.rig.clone();
        rig.source_glb = Some(Arc::from(built.glb().unwrap()));
        let back = import(&export_glb(&rig, &locals, &opts).unwrap(), 2.0);
        assert_same_rig(&format!("{kind:?} appended"), &back, &built.rig);
        assert_eq!(back.clips.len(), 2);
        let clip = back.clips.iter().find(|c| c.name == "solved").unwrap();
        assert_same_frames(&format!("{kind:?} appended"), &clip.frames, &positions, d);

        // Structured, from an imported rig (its own node indices and pre transforms).
        let mut imported = import(&built.glb().unwrap(), FPS);
        imported.source_glb = None;
        let back = import(&export_glb(&imported, &locals, &opts).unwrap(), 2.0);
        assert_same_rig(&format!("{kind:?} structured"), &back, &built.rig);
        assert_eq!(back.clips.len(), 1);
        assert_same_frames(
            &format!("{kind:?} structured"),
            &back.clips[0].frames,
            &positions,
            d,
        );
    }
}

#[test]
fn committed_example_rigs_match_the_generator() {
    // examples/rigs/*.glb are `vips-procedural write examples/rigs --no-poses` (seed 0); if the
    // generator changes, regenerate them.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/rigs");
    for kind in Creature::ALL {
        let path = dir.join(format!("{}.glb", kind.name()));
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            bytes.len() < 300_000,
            "{}: {} bytes",
            path.display(),
            bytes.len()
        );
        let built = procedural::build(kind, 0);
        let rig = import(&bytes, FPS);
        assert_same_rig(&format!("example {}", kind.name()), &rig, &built.rig);
        let d = diag(&built.rig);
        assert_same_frames(
            kind.name(),
            &rig.clips[0].frames,
            &built.rig.clips[0].frames,
            d,
        );
    }
}
