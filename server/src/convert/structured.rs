//! Builds a [`Rig`] from a structured skeleton (nodes with names, parents and rest positions,
//! optionally a skinned mesh), validating everything a client can get wrong.

use glam::{Mat4, Quat, Vec3};
use models::rig::{Influences, Joint, Mesh, Rig, Trs};

use super::vec3;
use crate::proto as pb;
use crate::request::{Limits, RequestError};

/// Most influences a vertex may list.
const MAX_INFLUENCES: usize = 16;

/// Longest node name, bytes.
const MAX_NODE_NAME_BYTES: usize = 256;

/// Converts and validates a structured rig. `field` prefixes every error path. The joints come
/// out topologically sorted; each joint's `node` is its index in the request's node list.
pub fn structured_rig(
    field: &str,
    s: &pb::StructuredRig,
    name: &str,
    limits: &Limits,
) -> Result<Rig, RequestError> {
    let n = s.nodes.len();
    if n == 0 {
        return Err(RequestError::invalid(
            format!("{field}.nodes"),
            "empty: give at least one node",
        ));
    }
    // Influence joints are stored as u16.
    let max_joints = limits.max_joints.min(u16::MAX as usize);
    if n > max_joints {
        return Err(RequestError::invalid(
            format!("{field}.nodes"),
            format!("{n} nodes is over the limit of {max_joints}"),
        ));
    }
    let mut rest = Vec::with_capacity(n);
    let mut parents = Vec::with_capacity(n);
    for (i, node) in s.nodes.iter().enumerate() {
        let f = format!("{field}.nodes[{i}]");
        if node.name.len() > MAX_NODE_NAME_BYTES {
            return Err(RequestError::invalid(
                format!("{f}.name"),
                format!("over the limit of {MAX_NODE_NAME_BYTES} bytes"),
            ));
        }
        rest.push(vec3(
            &format!("{f}.rest_position"),
            node.rest_position.as_ref(),
        )?);
        let parent = match node.parent {
            None => None,
            Some(p) if p as usize == i => {
                return Err(RequestError::invalid(
                    format!("{f}.parent"),
                    "a node cannot be its own parent",
                ));
            }
            Some(p) if p as usize >= n => {
                return Err(RequestError::invalid(
                    format!("{f}.parent"),
                    format!("{p} out of range ({n} nodes)"),
                ));
            }
            Some(p) => Some(p as usize),
        };
        parents.push(parent);
    }
    let order = topological_order(field, &parents)?;
    // new_index[old] = position of the old node in the sorted joint list.
    let mut new_index = vec![0usize; n];
    for (new, &old) in order.iter().enumerate() {
        new_index[old] = new;
    }

    let mesh = s
        .mesh
        .as_ref()
        .map(|m| mesh(&format!("{field}.mesh"), m, n, &new_index, limits))
        .transpose()?;
    let weighted = match &mesh {
        None => vec![true; n],
        Some(m) => {
            let mut w = vec![false; n];
            for (j, weight) in m.influences.joints.iter().zip(&m.influences.weights) {
                if *weight > 0.0 {
                    w[*j as usize] = true;
                }
            }
            w
        }
    };

    let joints = order
        .iter()
        .map(|&old| {
            let parent = parents[old].map(|p| new_index[p]);
            let translation = match parents[old] {
                Some(p) => rest[old] - rest[p],
                None => rest[old],
            };
            let node_name = &s.nodes[old].name;
            Joint {
                node: old,
                name: if node_name.is_empty() {
                    format!("node_{old}")
                } else {
                    node_name.clone()
                },
                parent,
                pre: Mat4::IDENTITY,
                rest_local: Trs {
                    translation,
                    rotation: Quat::IDENTITY,
                    scale: Vec3::ONE,
                },
                rest_world: Mat4::from_translation(rest[old]),
                is_node: weighted[new_index[old]],
            }
        })
        .collect();

    let mut rig = Rig {
        name: name.to_string(),
        joints,
        nodes: Vec::new(),
        node_parents: Vec::new(),
        mesh,
        clips: Vec::new(),
        warnings: Vec::new(),
        source_glb: None,
    };
    rig.rebuild_node_set();
    if rig.nodes.len() > limits.max_nodes {
        return Err(RequestError::invalid(
            format!("{field}.nodes"),
            format!(
                "{} weighted nodes is over the model limit of {}",
                rig.nodes.len(),
                limits.max_nodes
            ),
        ));
    }
    Ok(rig)
}

/// Orders the nodes so that every parent precedes its children (roots in index order, children
/// depth-first in index order). Nodes that no root reaches sit on a parent cycle.
fn topological_order(field: &str, parents: &[Option<usize>]) -> Result<Vec<usize>, RequestError> {
    let n = parents.len();
    let mut children = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for (i, p) in parents.iter().enumerate() {
        match p {
            Some(p) => children[*p].push(i),
            None => roots.push(i),
        }
    }
    let mut order = Vec::with_capacity(n);
    let mut stack: Vec<usize> = roots.into_iter().rev().collect();
    while let Some(i) = stack.pop() {
        order.push(i);
        stack.extend(children[i].iter().rev());
    }
    if order.len() < n {
        let mut seen = vec![false; n];
        for &i in &order {
            seen[i] = true;
        }
        let first = seen.iter().position(|s| !s).unwrap_or(0);
        return Err(RequestError::invalid(
            format!("{field}.nodes[{first}].parent"),
            "parents form a cycle (they must form a forest)",
        ));
    }
    Ok(order)
}

fn mesh(
    field: &str,
    m: &pb::StructuredMesh,
    nodes: usize,
    new_index: &[usize],
    limits: &Limits,
) -> Result<Mesh, RequestError> {
    let nv = m.positions.len();
    if nv == 0 {
        return Err(RequestError::invalid(
            format!("{field}.positions"),
            "empty (leave the mesh unset for a skeleton-only rig)",
        ));
    }
    if nv > limits.max_vertices {
        return Err(RequestError::invalid(
            format!("{field}.positions"),
            format!("{nv} vertices is over the limit of {}", limits.max_vertices),
        ));
    }
    let positions = m
        .positions
        .iter()
        .enumerate()
        .map(|(i, v)| vec3(&format!("{field}.positions[{i}]"), Some(v)))
        .collect::<Result<Vec<_>, _>>()?;
    if !m.indices.len().is_multiple_of(3) {
        return Err(RequestError::invalid(
            format!("{field}.indices"),
            format!("{} indices is not a multiple of 3", m.indices.len()),
        ));
    }
    if let Some(i) = m.indices.iter().position(|&v| v as usize >= nv) {
        return Err(RequestError::invalid(
            format!("{field}.indices[{i}]"),
            format!("{} out of range ({nv} vertices)", m.indices[i]),
        ));
    }
    let triangles: Vec<[u32; 3]> = m
        .indices
        .chunks_exact(3)
        .map(|t| [t[0], t[1], t[2]])
        .collect();
    if m.weights.len() != nv {
        return Err(RequestError::invalid(
            format!("{field}.weights"),
            format!("{} entries; need one per vertex ({nv})", m.weights.len()),
        ));
    }
    let mut influences = Influences {
        offsets: vec![0],
        joints: Vec::new(),
        weights: Vec::new(),
    };
    for (v, w) in m.weights.iter().enumerate() {
        let f = format!("{field}.weights[{v}]");
        if w.nodes.len() != w.weights.len() {
            return Err(RequestError::invalid(
                &f,
                format!("{} nodes but {} weights", w.nodes.len(), w.weights.len()),
            ));
        }
        if w.nodes.is_empty() || w.nodes.len() > MAX_INFLUENCES {
            return Err(RequestError::invalid(
                format!("{f}.nodes"),
                format!("{} influences; need 1 to {MAX_INFLUENCES}", w.nodes.len()),
            ));
        }
        let mut sum = 0.0f32;
        for (k, (&node, &weight)) in w.nodes.iter().zip(&w.weights).enumerate() {
            if node as usize >= nodes {
                return Err(RequestError::invalid(
                    format!("{f}.nodes[{k}]"),
                    format!("{node} out of range ({nodes} nodes)"),
                ));
            }
            if !weight.is_finite() || weight < 0.0 {
                return Err(RequestError::invalid(
                    format!("{f}.weights[{k}]"),
                    format!("{weight} is not a finite non-negative number"),
                ));
            }
            sum += weight;
        }
        if sum <= 0.0 || !sum.is_finite() {
            return Err(RequestError::invalid(
                format!("{f}.weights"),
                "the weights must have a positive finite sum",
            ));
        }
        for (&node, &weight) in w.nodes.iter().zip(&w.weights) {
            // Fits in u16: the node count was checked against u16::MAX.
            influences.joints.push(new_index[node as usize] as u16);
            influences.weights.push(weight / sum);
        }
        influences.offsets.push(influences.joints.len() as u32);
    }
    let normals = models::rig::import::face_normals(&positions, &triangles);
    Ok(Mesh {
        positions,
        normals,
        triangles,
        influences,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use models::pose_space::ModelLimits;

    fn limits() -> Limits {
        Limits::new(&Config::for_tests(), &ModelLimits::default())
    }

    fn node(name: &str, parent: Option<u32>, p: [f32; 3]) -> pb::StructuredNode {
        pb::StructuredNode {
            name: name.into(),
            parent,
            rest_position: Some(pb::Vec3 {
                x: p[0],
                y: p[1],
                z: p[2],
            }),
        }
    }

    #[test]
    fn sorts_nodes_and_keeps_their_indices() {
        let s = pb::StructuredRig {
            nodes: vec![
                node("hand", Some(2), [2.0, 1.0, 0.0]),
                node("root", None, [0.0, 1.0, 0.0]),
                node("arm", Some(1), [1.0, 1.0, 0.0]),
            ],
            mesh: None,
        };
        let rig = structured_rig("structured", &s, "r", &limits()).unwrap();
        let names: Vec<_> = rig.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ["root", "arm", "hand"]);
        assert_eq!(rig.joints[2].node, 0);
        assert_eq!(rig.joints[2].parent, Some(1));
        assert_eq!(rig.joints[2].rest_local.translation, Vec3::X);
        assert_eq!(rig.nodes, vec![0, 1, 2]);
    }

    #[test]
    fn rejects_cycles_and_bad_values_by_field() {
        let cyc = pb::StructuredRig {
            nodes: vec![
                node("a", None, [0.0; 3]),
                node("b", Some(2), [0.0; 3]),
                node("c", Some(1), [0.0; 3]),
            ],
            mesh: None,
        };
        let e = structured_rig("structured", &cyc, "r", &limits()).unwrap_err();
        assert!(
            e.to_string().starts_with("structured.nodes[1].parent:"),
            "{e}"
        );

        let nan = pb::StructuredRig {
            nodes: vec![node("a", None, [0.0, f32::NAN, 0.0])],
            mesh: None,
        };
        let e = structured_rig("structured", &nan, "r", &limits()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "structured.nodes[0].rest_position.y: not finite"
        );

        let out = pb::StructuredRig {
            nodes: vec![node("a", Some(5), [0.0; 3])],
            mesh: None,
        };
        let e = structured_rig("structured", &out, "r", &limits()).unwrap_err();
        assert!(e.to_string().contains("5 out of range"), "{e}");
    }

    #[test]
    fn mesh_weights_pick_the_model_nodes() {
        let v = |x: f32| pb::Vec3 { x, y: 0.0, z: 0.0 };
        let s = pb::StructuredRig {
            nodes: vec![
                node("root", None, [0.0; 3]),
                node("ctrl", None, [5.0, 0.0, 0.0]),
                node("tip", Some(0), [1.0, 0.0, 0.0]),
            ],
            mesh: Some(pb::StructuredMesh {
                positions: vec![v(0.0), v(1.0), v(0.5)],
                indices: vec![0, 1, 2],
                weights: vec![
                    pb::VertexWeights {
                        nodes: vec![0],
                        weights: vec![2.0],
                    },
                    pb::VertexWeights {
                        nodes: vec![2],
                        weights: vec![1.0],
                    },
                    pb::VertexWeights {
                        nodes: vec![0, 2],
                        weights: vec![1.0, 3.0],
                    },
                ],
            }),
        };
        let rig = structured_rig("structured", &s, "r", &limits()).unwrap();
        let node_names: Vec<_> = rig
            .nodes
            .iter()
            .map(|&j| rig.joints[j].name.as_str())
            .collect();
        assert_eq!(node_names, ["root", "tip"]);
        let mesh = rig.mesh.unwrap();
        let w: Vec<_> = mesh.influences.of(2).collect();
        assert_eq!(w.len(), 2);
        assert!((w[0].1 - 0.25).abs() < 1e-6 && (w[1].1 - 0.75).abs() < 1e-6);

        let mut bad = s.clone();
        if let Some(m) = bad.mesh.as_mut() {
            m.weights[1].weights[0] = f32::INFINITY;
        }
        let e = structured_rig("structured", &bad, "r", &limits()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "structured.mesh.weights[1].weights[0]: inf is not a finite non-negative number"
        );
    }

    /// A structured copy of a procedural skeleton passes the kinematics invariants, and the
    /// bone-length-exact solve of its rest pose is its rest pose.
    #[test]
    fn structured_skeleton_is_a_valid_rig() {
        let src = models::rig::procedural::build(models::rig::procedural::Creature::Biped, 0).rig;
        let s = pb::StructuredRig {
            nodes: src
                .joints
                .iter()
                .map(|j| {
                    let p = j.rest_position();
                    node(&j.name, j.parent.map(|p| p as u32), [p.x, p.y, p.z])
                })
                .collect(),
            mesh: None,
        };
        let rig = structured_rig("structured", &s, "r", &limits()).unwrap();
        models::rig::kinematics::validate_rig(&rig).unwrap();
        let rest = rig.node_rest_positions();
        let solved = models::rig::kinematics::solve_pose(&rig, &rest).unwrap();
        for (a, b) in solved.positions.iter().zip(rig.joint_rest_positions()) {
            assert!(a.distance(b) < 1e-4, "{a} vs {b}");
        }
    }
}
