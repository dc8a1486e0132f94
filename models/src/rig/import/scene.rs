//! The node graph: parents, a parents-first order, and the default (unanimated) transforms.
//!
//! The graph must be a forest: a node with two parents or a cycle is refused, as is a
//! transform that is not finite.

use glam::{Mat4, Quat, Vec3};

use super::error::ImportError;
use super::json::Node;
use crate::rig::types::Trs;

/// The checked node hierarchy with default transforms.
pub(crate) struct Scene {
    /// Each node's parent node.
    pub parent: Vec<Option<usize>>,
    /// Every node, parents before children.
    pub order: Vec<usize>,
    /// Default local transform as TRS (decomposed when the node gives a matrix; `None` when
    /// that matrix does not decompose, which matters only if the node is animated).
    pub local_trs: Vec<Option<Trs>>,
    /// Default local matrix, exactly as the file gives it.
    pub local: Vec<Mat4>,
    /// Default world matrix (product of the default locals from the root down).
    pub world: Vec<Mat4>,
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// A node's default local transform, validated.
fn local_transform(i: usize, n: &Node) -> Result<(Mat4, Option<Trs>), ImportError> {
    if let Some(m) = &n.matrix {
        if !finite(m) {
            return Err(ImportError::NonFinite(format!("node {i} matrix")));
        }
        let m = Mat4::from_cols_array(m);
        let trs = Trs::from_matrix(&m);
        let ok = trs.translation.is_finite() && trs.rotation.is_finite() && trs.scale.is_finite();
        return Ok((m, ok.then_some(trs)));
    }
    let t = n.translation.unwrap_or([0.0; 3]);
    let r = n.rotation.unwrap_or([0.0, 0.0, 0.0, 1.0]);
    let s = n.scale.unwrap_or([1.0; 3]);
    for (v, field) in [
        (&t[..], "translation"),
        (&r[..], "rotation"),
        (&s[..], "scale"),
    ] {
        if !finite(v) {
            return Err(ImportError::NonFinite(format!("node {i} {field}")));
        }
    }
    let trs = Trs {
        translation: Vec3::from_array(t),
        rotation: unit_quat(Quat::from_array(r))
            .ok_or_else(|| ImportError::Degenerate(format!("node {i} rotation has zero length")))?,
        scale: Vec3::from_array(s),
    };
    Ok((trs.matrix(), Some(trs)))
}

/// Normalises a quaternion; `None` when it has (near) zero length or is not finite.
pub(crate) fn unit_quat(q: Quat) -> Option<Quat> {
    let len = q.length();
    (len.is_finite() && len > 1e-6).then(|| q / len)
}

impl Scene {
    /// Checks the hierarchy and computes default transforms.
    pub(crate) fn build(nodes: &[Node], max_nodes: usize) -> Result<Scene, ImportError> {
        let n = nodes.len();
        if n > max_nodes {
            return Err(ImportError::TooManyNodes {
                count: n,
                max: max_nodes,
            });
        }
        let mut parent: Vec<Option<usize>> = vec![None; n];
        for (i, node) in nodes.iter().enumerate() {
            for &c in &node.children {
                if c >= n {
                    return Err(ImportError::BadReference {
                        what: format!("node {i} children"),
                        kind: "node",
                        index: c,
                        len: n,
                    });
                }
                if c == i {
                    return Err(ImportError::Cycle { node: i });
                }
                match parent[c] {
                    // A child listed twice by the same parent is redundant, not ambiguous.
                    Some(p) if p == i => {}
                    Some(p) => {
                        return Err(ImportError::TwoParents {
                            node: c,
                            first: p,
                            second: i,
                        });
                    }
                    None => parent[c] = Some(i),
                }
            }
        }
        // Parents-first order by walking down from the roots; with single parents, any node not
        // reached lies on a cycle.
        let mut order: Vec<usize> = (0..n).filter(|&i| parent[i].is_none()).collect();
        let mut seen = vec![false; n];
        for &r in &order {
            seen[r] = true;
        }
        let mut k = 0;
        while k < order.len() {
            let i = order[k];
            k += 1;
            for &c in &nodes[i].children {
                if !seen[c] {
                    seen[c] = true;
                    order.push(c);
                }
            }
        }
        if let Some(node) = seen.iter().position(|s| !s) {
            return Err(ImportError::Cycle { node });
        }
        let mut local = Vec::with_capacity(n);
        let mut local_trs = Vec::with_capacity(n);
        for (i, node) in nodes.iter().enumerate() {
            let (m, trs) = local_transform(i, node)?;
            local.push(m);
            local_trs.push(trs);
        }
        let mut world = vec![Mat4::IDENTITY; n];
        for &i in &order {
            let w = match parent[i] {
                Some(p) => world[p] * local[i],
                None => local[i],
            };
            if !w.is_finite() {
                return Err(ImportError::NonFinite(format!(
                    "node {i} world transform (its ancestors' transforms overflow)"
                )));
            }
            world[i] = w;
        }
        Ok(Scene {
            parent,
            order,
            local_trs,
            local,
            world,
        })
    }

    /// The nearest proper ancestor of `node` for which `pred` holds.
    pub(crate) fn nearest_ancestor(
        &self,
        node: usize,
        pred: impl Fn(usize) -> bool,
    ) -> Option<usize> {
        let mut p = self.parent.get(node).copied().flatten();
        while let Some(a) = p {
            if pred(a) {
                return Some(a);
            }
            p = self.parent[a];
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(children: Vec<usize>) -> Node {
        Node {
            children,
            ..Node::default()
        }
    }

    #[test]
    fn forest_orders_parents_first() {
        let nodes = vec![node(vec![]), node(vec![0, 2]), node(vec![]), node(vec![1])];
        let s = Scene::build(&nodes, 10).unwrap();
        assert_eq!(s.parent, vec![Some(1), Some(3), Some(1), None]);
        let pos = |i| s.order.iter().position(|&x| x == i).unwrap();
        assert!(pos(3) < pos(1) && pos(1) < pos(0) && pos(1) < pos(2));
    }

    #[test]
    fn cycles_two_parents_and_limits_are_refused() {
        let cyc = vec![node(vec![1]), node(vec![0])];
        assert!(matches!(
            Scene::build(&cyc, 10),
            Err(ImportError::Cycle { .. })
        ));
        let own = vec![node(vec![0])];
        assert_eq!(
            Scene::build(&own, 10).err(),
            Some(ImportError::Cycle { node: 0 })
        );
        let two = vec![node(vec![2]), node(vec![2]), node(vec![])];
        assert_eq!(
            Scene::build(&two, 10).err(),
            Some(ImportError::TwoParents {
                node: 2,
                first: 0,
                second: 1
            })
        );
        let many: Vec<Node> = (0..5).map(|_| node(vec![])).collect();
        assert_eq!(
            Scene::build(&many, 4).err(),
            Some(ImportError::TooManyNodes { count: 5, max: 4 })
        );
        let oob = vec![node(vec![7])];
        assert!(matches!(
            Scene::build(&oob, 4),
            Err(ImportError::BadReference { index: 7, .. })
        ));
    }

    #[test]
    fn non_finite_and_zero_rotation_are_refused() {
        let mut n = node(vec![]);
        n.translation = Some([0.0, f32::NAN, 0.0]);
        let e = Scene::build(&[n], 4).err().unwrap();
        assert_eq!(e, ImportError::NonFinite("node 0 translation".into()));
        let mut n = node(vec![]);
        n.rotation = Some([0.0; 4]);
        assert!(matches!(
            Scene::build(&[n], 4),
            Err(ImportError::Degenerate(_))
        ));
        let mut n = node(vec![]);
        n.matrix = Some([f32::INFINITY; 16]);
        assert!(matches!(
            Scene::build(&[n], 4),
            Err(ImportError::NonFinite(_))
        ));
    }

    #[test]
    fn world_composes_parent_then_child() {
        let mut a = node(vec![1]);
        a.scale = Some([2.0; 3]);
        let mut b = node(vec![]);
        b.translation = Some([1.0, 0.0, 0.0]);
        let s = Scene::build(&[a, b], 4).unwrap();
        assert!((s.world[1].w_axis.truncate() - Vec3::new(2.0, 0.0, 0.0)).length() < 1e-6);
    }
}
