//! The procedural creatures: sizes, node sets, skin weights, mesh, clip and determinism.

use glam::Vec3;
use models::rig::kinematics::fk;
use models::rig::procedural::{self, Creature, KEYFRAMES, centipede};

#[test]
fn joint_counts_are_in_their_ranges() {
    for seed in 0..6 {
        for (kind, lo, hi) in [
            (Creature::Quadruped, 20, 30),
            (Creature::Biped, 20, 25),
            (Creature::Snake, 12, 20),
            (Creature::Centipede, 40, 60),
            (Creature::Bird, 18, 30),
            (Creature::Theropod, 26, 28),
            (Creature::Sauropod, 27, 31),
        ] {
            let n = procedural::build(kind, seed).rig.joints.len();
            assert!((lo..=hi).contains(&n), "{kind:?} seed {seed}: {n} joints");
        }
    }
    let bench = centipede(9, 0).rig;
    assert_eq!(bench.joints.len(), 50);
    assert_eq!(bench.nodes.len(), 50);
}

#[test]
fn node_set_is_exactly_the_weighted_joints() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 1).rig;
        let mesh = rig.mesh.as_ref().unwrap();
        let mut weighted = vec![false; rig.joints.len()];
        for (&j, &w) in mesh.influences.joints.iter().zip(&mesh.influences.weights) {
            assert!(w > 0.0);
            weighted[j as usize] = true;
        }
        for (j, joint) in rig.joints.iter().enumerate() {
            assert_eq!(joint.is_node, weighted[j], "{kind:?} {}", joint.name);
            if let Some(p) = joint.parent {
                assert!(p < j);
            }
        }
        let flagged: Vec<usize> = (0..rig.joints.len()).filter(|&j| weighted[j]).collect();
        assert_eq!(rig.nodes, flagged);
    }
    // The creatures that exercise unweighted joints have them where documented.
    let unweighted = |kind| -> Vec<String> {
        let rig = procedural::build(kind, 0).rig;
        rig.joints
            .iter()
            .filter(|j| !j.is_node)
            .map(|j| j.name.clone())
            .collect()
    };
    assert_eq!(unweighted(Creature::Quadruped), ["IK_paw_L"]);
    assert_eq!(unweighted(Creature::Biped), ["Root", "IK_knee_pole_L"]);
    assert_eq!(unweighted(Creature::Snake), ["neck_roll"]);
    let biped = procedural::build(Creature::Biped, 0).rig;
    let hips = biped.joints.iter().position(|j| j.name == "hips").unwrap();
    let hips_node = biped.nodes.iter().position(|&j| j == hips).unwrap();
    assert_eq!(
        biped.node_parents[hips_node], None,
        "hips are a root node under Root"
    );
    assert!(!biped.joints[0].pre.abs_diff_eq(glam::Mat4::IDENTITY, 1e-3));
}

#[test]
fn skin_weights_are_smooth_normalised_and_few() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 2).rig;
        let mesh = rig.mesh.as_ref().unwrap();
        let n = mesh.positions.len();
        assert!((500..10_000).contains(&n), "{kind:?}: {n} vertices");
        assert_eq!(mesh.normals.len(), n);
        let mut blended = 0;
        for v in 0..n {
            let row: Vec<(usize, f32)> = mesh.influences.of(v).collect();
            assert!((1..=3).contains(&row.len()));
            let sum: f32 = row.iter().map(|r| r.1).sum();
            assert!(
                (sum - 1.0).abs() < 1e-5,
                "{kind:?} vertex {v}: weights sum to {sum}"
            );
            if row.len() > 1 {
                blended += 1;
            }
        }
        assert!(
            blended * 3 > n,
            "{kind:?}: weights should blend between bones"
        );
    }
}

#[test]
fn mesh_is_closed_outward_and_has_unit_normals() {
    for kind in Creature::ALL {
        let rig = procedural::build(kind, 3).rig;
        let mesh = rig.mesh.as_ref().unwrap();
        for nrm in &mesh.normals {
            assert!((nrm.length() - 1.0).abs() < 1e-4);
        }
        for (t, tri) in mesh.triangles.iter().enumerate() {
            let [a, b, c] = tri.map(|i| mesh.positions[i as usize]);
            let face = (b - a).cross(c - a);
            assert!(face.length() > 0.0, "{kind:?} triangle {t} is degenerate");
            let avg: Vec3 = tri.iter().map(|&i| mesh.normals[i as usize]).sum();
            assert!(face.dot(avg) > 0.0, "{kind:?} triangle {t} faces inward");
        }
        // Every edge is shared by exactly two triangles: each capsule is closed.
        let mut edges = std::collections::HashMap::new();
        for tri in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
        }
        assert!(
            edges.values().all(|&c| c == 2),
            "{kind:?}: open or non-manifold mesh"
        );
    }
}

#[test]
fn clip_matches_fk_of_the_keyframes() {
    for kind in Creature::ALL {
        let built = procedural::build(kind, 0);
        assert_eq!(built.rig.clips[0].name, kind.clip_name());
        assert!((20..=40).contains(&KEYFRAMES));
        assert_clip_is_fk_of_keyframes(&built);
    }
}

/// The rig's one clip has [`KEYFRAMES`] frames, each the FK of its keyframe, and non-root
/// joints keep their rest translation and scale (bone lengths are exact).
fn assert_clip_is_fk_of_keyframes(built: &procedural::ProceduralRig) {
    let clip = &built.rig.clips[0];
    assert_eq!(built.keyframes.len(), KEYFRAMES);
    assert_eq!(clip.frames.len(), KEYFRAMES);
    for (k, locals) in built.keyframes.iter().enumerate() {
        let world = fk(&built.rig, locals).unwrap();
        for (j, m) in world.iter().enumerate() {
            assert!((m.w_axis.truncate() - clip.frames[k][j]).length() < 1e-5);
        }
        for (l, joint) in locals.iter().zip(&built.rig.joints) {
            if joint.parent.is_some() {
                assert_eq!(l.translation, joint.rest_local.translation);
                assert_eq!(l.scale, joint.rest_local.scale);
            }
        }
    }
}

#[test]
fn same_seed_same_rig_other_seed_other_proportions() {
    for kind in Creature::ALL {
        let a = procedural::build(kind, 11);
        let b = procedural::build(kind, 11);
        assert_eq!(a, b);
        let c = procedural::build(kind, 12);
        assert_ne!(
            a.rig.joint_rest_positions(),
            c.rig.joint_rest_positions(),
            "{kind:?}"
        );
    }
}

#[test]
fn creature_names_round_trip() {
    for kind in Creature::ALL {
        assert_eq!(Creature::from_name(kind.name()), Some(kind));
    }
    assert_eq!(Creature::from_name("dragon"), None);
}

/// Mean height of every joint in one frame.
fn mean_height(frame: &[Vec3]) -> f32 {
    frame.iter().map(|p| p.y).sum::<f32>() / frame.len() as f32
}

#[test]
fn repertoire_starts_with_the_cycle_then_moves_the_whole_body() {
    for kind in Creature::ALL {
        let takes = procedural::repertoire(kind, 3);
        let names: Vec<&str> = takes.iter().map(|t| t.rig.clips[0].name.as_str()).collect();
        assert_eq!(
            names,
            [kind.clip_name(), "idle", "run", "jump", "attack", "death"],
            "{kind:?}"
        );
        assert_eq!(
            takes[0],
            procedural::build(kind, 3),
            "{kind:?}: the cycle is build's"
        );
        for take in &takes {
            assert_eq!(take.rig.joints, takes[0].rig.joints, "{kind:?}: one rig");
            assert_clip_is_fk_of_keyframes(take);
        }
        let rest: Vec<Vec3> = takes[0].rig.joint_rest_positions();
        let height = rest.iter().map(|p| p.y).fold(0.0f32, f32::max);
        // The jump lifts the root by at least a third of the creature's height at its peak.
        let root = takes[0]
            .rig
            .joints
            .iter()
            .position(|j| j.parent.is_none())
            .unwrap();
        let peak = takes[3].rig.clips[0]
            .frames
            .iter()
            .map(|f| f[root].y)
            .fold(f32::MIN, f32::max);
        assert!(
            peak - rest[root].y > 0.3 * height,
            "{kind:?}: jump peak {peak}"
        );
        // The death ends lying down (a snake, already down, goes limp): the joints sit far
        // lower than at rest.
        let last = takes[5].rig.clips[0].frames.last().unwrap();
        if kind == Creature::Snake {
            let moved = last
                .iter()
                .zip(&rest)
                .map(|(p, q)| (*p - *q).length())
                .fold(0.0, f32::max);
            assert!(moved > 0.1 * height, "{kind:?}: limp by {moved}");
            continue;
        }
        assert!(
            mean_height(last) < 0.6 * mean_height(&rest),
            "{kind:?}: died at mean height {} against {} at rest",
            mean_height(last),
            mean_height(&rest)
        );
    }
    // Deterministic in (kind, seed), other seeds other moves.
    let kind = Creature::Quadruped;
    assert_eq!(
        procedural::repertoire(kind, 5),
        procedural::repertoire(kind, 5)
    );
    assert_ne!(
        procedural::repertoire(kind, 5)[5].keyframes,
        procedural::repertoire(kind, 6)[5].keyframes
    );
}

/// The largest turn about +Y, in degrees, of the root-to-chest heading over the attack clip.
fn attack_turn_degrees(kind: Creature, seed: u64) -> f32 {
    let takes = procedural::repertoire(kind, seed);
    let rig = &takes[0].rig;
    let at = |name: &str| rig.joints.iter().position(|j| j.name == name).unwrap();
    let root = rig.joints.iter().position(|j| j.parent.is_none()).unwrap();
    let chest = at("chest");
    let heading = |f: &[Vec3]| {
        let d = f[chest] - f[root];
        d.x.atan2(d.z)
    };
    let rest = rig.joint_rest_positions();
    let attack = &takes[4].rig.clips[0];
    assert_eq!(attack.name, "attack");
    attack
        .frames
        .iter()
        .map(|f| (heading(f) - heading(&rest)).abs().to_degrees())
        .fold(0.0, f32::max)
}

#[test]
fn tailed_creatures_turn_to_strike_and_half_are_forests() {
    for kind in [Creature::Theropod, Creature::Sauropod] {
        let mut forests = 0;
        for seed in 0..8 {
            let turn = attack_turn_degrees(kind, seed);
            assert!(turn > 40.0, "{kind:?} seed {seed}: attack turns {turn}°");
            let rig = procedural::build(kind, seed).rig;
            let roots = rig.node_parents.iter().filter(|p| p.is_none()).count();
            if roots > 1 {
                forests += 1;
                assert!(
                    !rig.joints[0].is_node,
                    "{kind:?} seed {seed}: body unweighted"
                );
            }
        }
        assert!(
            (2..=6).contains(&forests),
            "{kind:?}: {forests} of 8 are forests"
        );
    }
    // The other kinds' attacks rear up without turning.
    for seed in 0..4 {
        let turn = attack_turn_degrees(Creature::Quadruped, seed);
        assert!(turn < 25.0, "quadruped seed {seed}: attack turns {turn}°");
    }
}

#[test]
fn every_creature_stands_on_or_above_the_floor_at_rest() {
    for kind in Creature::ALL {
        for seed in 0..8 {
            let rig = procedural::build(kind, seed).rig;
            let low = rig
                .joint_rest_positions()
                .iter()
                .map(|p| p.y)
                .fold(f32::MAX, f32::min);
            assert!(low >= 0.0, "{kind:?} seed {seed}: a joint at y {low}");
        }
    }
}
