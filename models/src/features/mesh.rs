//! Mesh descriptors per node: per-vertex descriptors of the rest mesh, averaged over each node's
//! skinned vertices with the paper's skin-weight mean `F_i = Σ_v W_iv F_v / Σ_v W_iv`.

use glam::Vec3;

use crate::rig::Rig;

/// Number of mesh descriptor dimensions.
pub const MESH_DIM: usize = 12;

/// Offset of the mean vertex position (3 dims, normalised frame). Rotates with the character.
pub const MEAN_POSITION: usize = 0;

/// Offset of the mean vertex normal (3 dims). Rotates with the character.
pub const MEAN_NORMAL: usize = 3;

/// Offset of the has-mesh flag (1 when the rig has a mesh; 0 for skeleton-only rigs).
pub const HAS_MESH: usize = 11;

/// Weighted sums for one node, turned into descriptors by [`Accumulator::finish`].
#[derive(Clone, Copy, Default)]
struct Accumulator {
    weight: f64,
    position: [f64; 3],
    position_sq: [f64; 3],
    normal: [f64; 3],
    thickness: f64,
    core: f64,
}

impl Accumulator {
    fn add(&mut self, w: f32, p: Vec3, n: Vec3, thickness: f32, core: f32) {
        let w = w as f64;
        self.weight += w;
        for (k, (pk, nk)) in p.to_array().into_iter().zip(n.to_array()).enumerate() {
            self.position[k] += w * pk as f64;
            self.position_sq[k] += w * (pk as f64) * (pk as f64);
            self.normal[k] += w * nk as f64;
        }
        self.thickness += w * thickness as f64;
        self.core += w * core as f64;
    }

    fn finish(&self, fallback_position: Vec3, vertex_count: usize) -> [f32; MESH_DIM] {
        let mut f = [0.0f32; MESH_DIM];
        f[HAS_MESH] = 1.0;
        if self.weight <= 0.0 {
            // A node that moves no vertex (say, a rigid-part joint whose mesh is elsewhere):
            // describe it by where it is, with zero extent and mass.
            f[MEAN_POSITION..MEAN_POSITION + 3].copy_from_slice(&fallback_position.to_array());
            return f;
        }
        let w = self.weight;
        let mean = self.position.map(|s| s / w);
        let var: Vec<f64> = (0..3)
            .map(|k| (self.position_sq[k] / w - mean[k] * mean[k]).max(0.0))
            .collect();
        for k in 0..3 {
            f[MEAN_POSITION + k] = mean[k] as f32;
            f[MEAN_NORMAL + k] = (self.normal[k] / w) as f32;
        }
        f[6] = (var[0] + var[2]).sqrt() as f32;
        f[7] = var[1].sqrt() as f32;
        f[8] = (self.thickness / w) as f32;
        f[9] = (self.core / w) as f32;
        f[10] = (w / vertex_count.max(1) as f64).sqrt() as f32;
        f
    }
}

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(p: Vec3, a: Vec3, b: Vec3) -> f32 {
    let ab = b - a;
    let len2 = ab.length_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    p.distance(a + ab * t)
}

/// Mesh descriptors of every model node of `rig`, `nodes × MESH_DIM`, or `None` when the rig has
/// no mesh. `to_model` maps a scene-frame point into the normalised frame. Dimensions:
///
/// | dim | meaning |
/// |---|---|
/// | 0–2 | mean vertex position (normalised frame) |
/// | 3–5 | mean vertex normal (its length shows how consistently the part faces one way) |
/// | 6 | horizontal spread: √(var x + var z) of the vertex positions |
/// | 7 | vertical spread: √(var y) |
/// | 8 | local thickness: mean distance of the vertices to the node's bone (node → mean of its children) |
/// | 9 | distance to the body's core: mean horizontal distance to the mesh centroid's vertical axis |
/// | 10 | skin mass: √(Σ weights / vertex count), the share of the mesh the node moves |
/// | 11 | has-mesh flag (1) |
///
/// Influences on joints that are not model nodes (which carry no weight by definition, but a
/// repaired file might) count for the nearest node ancestor.
pub fn mesh_features(rig: &Rig, to_model: impl Fn(Vec3) -> Vec3) -> Option<Vec<[f32; MESH_DIM]>> {
    let mesh = rig.mesh.as_ref()?;
    let n = rig.nodes.len();
    // Joint → node, walking up to the nearest node ancestor.
    let mut node_of_joint = vec![None; rig.joints.len()];
    for (ni, &j) in rig.nodes.iter().enumerate() {
        if let Some(slot) = node_of_joint.get_mut(j) {
            *slot = Some(ni);
        }
    }
    for j in 0..rig.joints.len() {
        if node_of_joint[j].is_none() {
            node_of_joint[j] = rig.joints[j]
                .parent
                .filter(|&p| p < j)
                .and_then(|p| node_of_joint[p]);
        }
    }
    let rest: Vec<Vec3> = rig
        .node_rest_positions()
        .into_iter()
        .map(&to_model)
        .collect();
    // Each node's bone runs from the node to the mean of its children (a point for leaves).
    let mut child_sum = vec![Vec3::ZERO; n];
    let mut child_count = vec![0u32; n];
    for (i, p) in rig.node_parents.iter().enumerate() {
        if let Some(p) = p.filter(|&p| p < n) {
            child_sum[p] += rest[i];
            child_count[p] += 1;
        }
    }
    let bone_end: Vec<Vec3> = (0..n)
        .map(|i| match child_count[i] {
            0 => rest[i],
            c => child_sum[i] / c as f32,
        })
        .collect();
    let positions: Vec<Vec3> = mesh.positions.iter().map(|&p| to_model(p)).collect();
    let centroid = positions.iter().copied().sum::<Vec3>() / positions.len().max(1) as f32;
    let mut acc = vec![Accumulator::default(); n];
    let verts = positions.len().min(mesh.influences.vertex_count());
    for (v, &p) in positions.iter().enumerate().take(verts) {
        let normal = mesh.normals.get(v).copied().unwrap_or(Vec3::ZERO);
        let core = ((p.x - centroid.x).powi(2) + (p.z - centroid.z).powi(2)).sqrt();
        for (j, w) in mesh.influences.of(v) {
            let Some(ni) = node_of_joint.get(j).copied().flatten() else {
                continue;
            };
            let thickness = segment_distance(p, rest[ni], bone_end[ni]);
            acc[ni].add(w, p, normal, thickness, core);
        }
    }
    Some(
        acc.iter()
            .zip(&rest)
            .map(|(a, &r)| a.finish(r, verts))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_distance_cases() {
        let (a, b) = (Vec3::ZERO, Vec3::X);
        assert!((segment_distance(Vec3::new(0.5, 1.0, 0.0), a, b) - 1.0).abs() < 1e-6);
        assert!((segment_distance(Vec3::new(2.0, 0.0, 0.0), a, b) - 1.0).abs() < 1e-6);
        assert!((segment_distance(Vec3::Y, a, a) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn weighted_mean_matches_hand_computation() {
        let mut acc = Accumulator::default();
        acc.add(1.0, Vec3::new(0.0, 0.0, 0.0), Vec3::Y, 0.1, 0.0);
        acc.add(3.0, Vec3::new(4.0, 0.0, 0.0), Vec3::Y, 0.3, 1.0);
        let f = acc.finish(Vec3::ZERO, 2);
        assert!((f[0] - 3.0).abs() < 1e-6, "mean x = (0·1 + 4·3)/4");
        assert!((f[4] - 1.0).abs() < 1e-6);
        assert!((f[6] - 3f32.sqrt()).abs() < 1e-5, "var x = 16·3/4 − 9 = 3");
        assert!((f[8] - 0.25).abs() < 1e-6);
        assert!((f[10] - 2f32.sqrt()).abs() < 1e-6);
    }

    #[test]
    fn weightless_node_falls_back_to_its_position() {
        let f = Accumulator::default().finish(Vec3::new(1.0, 2.0, 3.0), 10);
        assert_eq!(&f[0..3], &[1.0, 2.0, 3.0]);
        assert_eq!(f[10], 0.0);
        assert_eq!(f[HAS_MESH], 1.0);
    }
}
