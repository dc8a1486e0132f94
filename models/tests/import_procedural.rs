//! Round trip: every procedural creature, written as GLB by the exporter, imports back to the
//! same skeleton, node set, rest pose, mesh and clip.

use glam::Vec3;
use models::rig::import::{ImportOptions, import_rig};
use models::rig::procedural::{self, Creature, FPS};

#[test]
fn procedural_creatures_round_trip_through_glb() {
    for kind in Creature::ALL {
        let made = procedural::build(kind, 7);
        let glb = made.glb().expect("export");
        let opts = ImportOptions {
            fps: FPS,
            ..ImportOptions::default()
        };
        let rig = import_rig(&glb, kind.name(), &opts).expect("import");
        let want = &made.rig;
        let name = kind.name();
        assert_eq!(rig.joints.len(), want.joints.len(), "{name}");
        for (a, b) in rig.joints.iter().zip(&want.joints) {
            assert_eq!(
                (a.node, &a.name, a.parent),
                (b.node, &b.name, b.parent),
                "{name}"
            );
            assert_eq!(a.is_node, b.is_node, "{name} {}", a.name);
            assert!(
                a.rest_world.abs_diff_eq(b.rest_world, 1e-4),
                "{name} {}",
                a.name
            );
            assert!(a.pre.abs_diff_eq(b.pre, 1e-4), "{name} {} pre", a.name);
        }
        assert_eq!(rig.nodes, want.nodes, "{name}");
        assert_eq!(rig.node_parents, want.node_parents, "{name}");
        let (m, w) = (rig.mesh.as_ref().unwrap(), want.mesh.as_ref().unwrap());
        assert_eq!(m.positions.len(), w.positions.len(), "{name}");
        assert_eq!(m.triangles, w.triangles, "{name}");
        let max_err = m
            .positions
            .iter()
            .zip(&w.positions)
            .map(|(a, b)| (*a - *b).length())
            .fold(0.0f32, f32::max);
        assert!(max_err < 1e-4, "{name}: vertices off by {max_err}");
        for v in 0..m.positions.len() {
            // Compare as sets: the order of a vertex's influences is not part of the contract.
            let mut a: Vec<(usize, f32)> = m.influences.of(v).collect();
            let mut b: Vec<(usize, f32)> = w.influences.of(v).collect();
            a.sort_by_key(|x| x.0);
            b.sort_by_key(|x| x.0);
            assert_eq!(a.len(), b.len(), "{name} vertex {v}");
            for ((ja, wa), (jb, wb)) in a.iter().zip(&b) {
                assert_eq!(ja, jb);
                // The exporter may quantise weights; they stay within a small tolerance.
                assert!((wa - wb).abs() < 1e-2, "{name} vertex {v}");
            }
        }
        // The clip: one frame per keyframe at the keyframe rate, same FK positions.
        assert_eq!(rig.clips.len(), 1, "{name}");
        let (ca, cb) = (&rig.clips[0], &want.clips[0]);
        assert_eq!(ca.name, cb.name);
        assert_eq!(ca.frames.len(), cb.frames.len(), "{name}");
        let size = bbox_diag(&w.positions);
        for (f, (fa, fb)) in ca.frames.iter().zip(&cb.frames).enumerate() {
            for (pa, pb) in fa.iter().zip(fb) {
                assert!((*pa - *pb).length() < 1e-4 * size, "{name} frame {f}");
            }
        }
        let unexpected: Vec<_> = rig
            .warnings
            .iter()
            .filter(|w| w.code != "rest_ne_bind")
            .collect();
        assert!(unexpected.is_empty(), "{name}: {unexpected:?}");
    }
}

fn bbox_diag(p: &[Vec3]) -> f32 {
    let lo = p
        .iter()
        .copied()
        .fold(Vec3::splat(f32::INFINITY), Vec3::min);
    let hi = p
        .iter()
        .copied()
        .fold(Vec3::splat(f32::NEG_INFINITY), Vec3::max);
    (hi - lo).length()
}
