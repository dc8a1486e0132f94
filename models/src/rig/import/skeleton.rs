//! The skeleton from one skin: joints, parents through non-joint nodes, the rest (bind) pose
//! from the inverse bind matrices, and the check of that rest pose against the nodes' defaults.

use glam::{Mat4, Vec3};

use super::accessor;
use super::container::Document;
use super::error::ImportError;
use super::scene::Scene;
use crate::rig::types::{Joint, Trs, Warning};

/// The joints of the chosen skin, topologically sorted.
pub(crate) struct Skeleton {
    /// Rig joints (all with `is_node = false` until the mesh says otherwise).
    pub joints: Vec<Joint>,
    /// glTF node index → rig joint index, for the skin's joint nodes.
    pub joint_of_node: Vec<Option<usize>>,
}

/// The checked joint node list of skin `skin`.
pub(crate) fn skin_joints<'d>(
    doc: &'d Document,
    skin: usize,
    node_count: usize,
) -> Result<&'d [usize], ImportError> {
    let s = doc
        .root
        .skins
        .get(skin)
        .ok_or(ImportError::SkinOutOfRange {
            requested: skin,
            available: doc.root.skins.len(),
        })?;
    let mut slot = vec![None; node_count];
    for (k, &j) in s.joints.iter().enumerate() {
        let seen = slot.get_mut(j).ok_or_else(|| ImportError::BadReference {
            what: format!("skin {skin} joint {k}"),
            kind: "node",
            index: j,
            len: node_count,
        })?;
        if let Some(first) = *seen {
            return Err(ImportError::DuplicateJoint {
                skin,
                node: j,
                first,
                second: k,
            });
        }
        *seen = Some(k);
    }
    Ok(&s.joints)
}

/// The inverse bind matrices of skin `skin` (identity when absent, per spec), checked finite
/// and invertible.
pub(crate) fn inverse_binds(
    doc: &Document,
    skin: usize,
    joints: usize,
) -> Result<Vec<Mat4>, ImportError> {
    let Some(acc) = doc
        .root
        .skins
        .get(skin)
        .and_then(|s| s.inverse_bind_matrices)
    else {
        return Ok(vec![Mat4::IDENTITY; joints]);
    };
    let what = format!("skin {skin} inverseBindMatrices");
    let v = accessor::read(doc, acc, &what)?;
    accessor::expect(&v, acc, &what, &[16], &[accessor::F32], false)?;
    if v.count < joints {
        return Err(ImportError::Accessor {
            accessor: acc,
            reason: format!("{what}: {} matrices for {joints} joints", v.count),
        });
    }
    let mut out = Vec::with_capacity(joints);
    for k in 0..joints {
        let mut a = [0f32; 16];
        for (d, s) in a.iter_mut().zip(&v.data[k * 16..k * 16 + 16]) {
            *d = *s as f32;
        }
        if !a.iter().all(|x| x.is_finite()) {
            return Err(ImportError::NonFinite(format!(
                "skin {skin} inverse bind matrix {k}"
            )));
        }
        let m = Mat4::from_cols_array(&a);
        if !invertible(&m) {
            return Err(ImportError::Degenerate(format!(
                "skin {skin} inverse bind matrix {k} is singular"
            )));
        }
        out.push(m);
    }
    Ok(out)
}

/// Whether a matrix has a usable inverse: its 3×3 part is not (numerically) singular relative
/// to its own scale.
pub(crate) fn invertible(m: &Mat4) -> bool {
    let det = m.determinant();
    let scale = m.x_axis.length() * m.y_axis.length() * m.z_axis.length();
    det.is_finite() && scale.is_finite() && det.abs() > 1e-9 * scale.max(f32::MIN_POSITIVE)
}

fn joint_name(doc: &Document, node: usize) -> String {
    match doc.root.nodes.get(node).and_then(|n| n.name.as_deref()) {
        Some(n) if !n.is_empty() => n.to_string(),
        _ => format!("node_{node}"),
    }
}

/// Builds the joints of skin `skin`. `bind_frame` maps the skin's bind space to the scene: the
/// world matrix of the skinned mesh node (DESIGN.md §2), so rest_world = bind_frame · IBM⁻¹.
pub(crate) fn build(
    doc: &Document,
    scene: &Scene,
    skin: usize,
    bind_frame: Mat4,
) -> Result<Skeleton, ImportError> {
    let n_nodes = scene.parent.len();
    let skin_nodes = skin_joints(doc, skin, n_nodes)?;
    if skin_nodes.is_empty() {
        return Err(ImportError::EmptySkin(skin));
    }
    let ibm = inverse_binds(doc, skin, skin_nodes.len())?;
    let mut slot_of_node = vec![None; n_nodes];
    for (k, &j) in skin_nodes.iter().enumerate() {
        slot_of_node[j] = Some(k);
    }
    // Parent joint (as a skin slot) = nearest glTF ancestor that is a joint.
    let parent_slot: Vec<Option<usize>> = skin_nodes
        .iter()
        .map(|&j| {
            scene
                .nearest_ancestor(j, |a| slot_of_node[a].is_some())
                .and_then(|a| slot_of_node[a])
        })
        .collect();
    // Topological order that keeps skin order wherever it already is topological: repeatedly
    // emit the first pending slot whose parent is out. n ≤ max_nodes, so O(n²) is fine.
    let n = skin_nodes.len();
    let mut rig_of_slot: Vec<Option<usize>> = vec![None; n];
    let mut order = Vec::with_capacity(n);
    while order.len() < n {
        let next = (0..n).find(|&k| {
            rig_of_slot[k].is_none() && parent_slot[k].is_none_or(|p| rig_of_slot[p].is_some())
        });
        // The node graph is a forest (checked), so some pending joint always has its parent out.
        let Some(k) = next else {
            return Err(ImportError::Cycle {
                node: skin_nodes[order.len()],
            });
        };
        rig_of_slot[k] = Some(order.len());
        order.push(k);
    }
    let mut joints: Vec<Joint> = Vec::with_capacity(n);
    for &k in &order {
        let node = skin_nodes[k];
        let parent = parent_slot[k].and_then(|p| rig_of_slot[p]);
        let parent_node = parent_slot[k].map(|p| skin_nodes[p]);
        // pre: the non-joint nodes from the parent joint (exclusive) down to this joint's glTF
        // parent (inclusive); for a root joint, the whole chain above it.
        let mut pre = Mat4::IDENTITY;
        let mut a = scene.parent[node];
        while let Some(x) = a {
            if Some(x) == parent_node {
                break;
            }
            pre = scene.local[x] * pre;
            a = scene.parent[x];
        }
        let rest_world = bind_frame * ibm[k].inverse();
        if !rest_world.is_finite() {
            return Err(ImportError::NonFinite(format!(
                "rest world matrix of skin {skin} joint {k} (node {node})"
            )));
        }
        let parent_frame = parent.map_or(Mat4::IDENTITY, |p: usize| joints[p].rest_world) * pre;
        if !invertible(&parent_frame) {
            return Err(ImportError::Degenerate(format!(
                "the rest frame of node {node}'s parent is singular"
            )));
        }
        let rest_local = Trs::from_matrix(&(parent_frame.inverse() * rest_world));
        if !(rest_local.translation.is_finite()
            && rest_local.rotation.is_finite()
            && rest_local.scale.is_finite())
        {
            return Err(ImportError::Degenerate(format!(
                "the rest local transform of node {node} does not decompose into TRS"
            )));
        }
        joints.push(Joint {
            node,
            name: joint_name(doc, node),
            parent,
            pre,
            rest_local,
            rest_world,
            is_node: false,
        });
    }
    let mut joint_of_node = vec![None; n_nodes];
    for (r, j) in joints.iter().enumerate() {
        joint_of_node[j.node] = Some(r);
    }
    Ok(Skeleton {
        joints,
        joint_of_node,
    })
}

/// Whether a rest world matrix agrees with a joint's default (FK) world matrix, within the
/// tolerances of the `rest_ne_bind` check; `size` is the skeleton's size.
fn agrees(rest: &Mat4, fk: &Mat4, size: f32) -> bool {
    angle_deg(rest, fk) <= REST_ANGLE_TOL_DEG
        && (rest.w_axis.truncate() - fk.w_axis.truncate()).length() <= REST_POS_TOL * size
}

/// Chooses the bind frame C of skin `skin` (rest_world = C · IBM⁻¹).
///
/// `primary` is DESIGN.md §2's choice, the skinned mesh node's world matrix (the armature for a
/// mesh-less skin). Exporters do not all agree on the frame of the inverse bind matrices, so
/// the candidates are `primary` and, for every joint k, world_default(k) · IBM_k (the frame in
/// which joint k's default transform is its bind transform). A candidate replaces `primary`
/// only when `primary` makes at most half of the skin's joints agree with their defaults and
/// the candidate makes more than half agree (the most of all candidates). On the
/// Quaternius files the two coincide; on KayKit's the IBMs are relative to the scene and the
/// mesh node's +90° X would rotate the whole rest pose away from the clips.
pub(crate) fn choose_bind_frame(
    doc: &Document,
    scene: &Scene,
    skin: usize,
    primary: Mat4,
) -> Result<(Mat4, Option<Warning>), ImportError> {
    let slots = skin_joints(doc, skin, scene.parent.len())?;
    let ibm = inverse_binds(doc, skin, slots.len())?;
    let inv: Vec<Mat4> = ibm.iter().map(|m| m.inverse()).collect();
    let fk: Vec<Mat4> = slots.iter().map(|&j| scene.world[j]).collect();
    let (lo, hi) = fk.iter().fold(
        (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
        |(lo, hi), m| (lo.min(m.w_axis.truncate()), hi.max(m.w_axis.truncate())),
    );
    let size = (hi - lo).length().max(f32::MIN_POSITIVE);
    let score = |c: &Mat4| {
        inv.iter()
            .zip(&fk)
            .filter(|(i, f)| agrees(&(*c * **i), f, size))
            .count()
    };
    let primary_score = score(&primary);
    let mut best = (primary_score, primary, None);
    // The primary frame stands unless it explains at most half of the joints.
    if 2 * primary_score <= slots.len() {
        for (k, b) in ibm.iter().enumerate() {
            let c = fk[k] * *b;
            if !c.is_finite() || !invertible(&c) {
                continue;
            }
            let sc = score(&c);
            // Only a majority overrides it: on posed files a few joints agreeing by chance say
            // nothing about the frame.
            if sc > best.0 && 2 * sc > slots.len() {
                best = (sc, c, Some(k));
            }
        }
    }
    let warning = best.2.map(|k| Warning {
        code: "bind_frame_from_joints".into(),
        message: format!(
            "the skinned mesh node's world matrix maps {primary_score} of skin {skin}'s {} joints onto their default transforms; the bind frame of joint {} ({}) maps {}, so the rest pose and mesh use that frame",
            slots.len(),
            slots[k],
            joint_name(doc, slots[k]),
            best.0
        ),
    });
    Ok((best.1, warning))
}

/// Degrees of rotation between the rotation parts of two affine matrices (scale removed).
pub(crate) fn angle_deg(a: &Mat4, b: &Mat4) -> f32 {
    let (_, qa, _) = a.to_scale_rotation_translation();
    let (_, qb, _) = b.to_scale_rotation_translation();
    let d = qa.normalize().dot(qb.normalize()).abs().min(1.0);
    (2.0 * d.acos()).to_degrees()
}

/// Rotation disagreement (degrees) above which the rest pose counts as differing from the
/// nodes' defaults. The shared MANIFEST tags from about 1° up.
const REST_ANGLE_TOL_DEG: f32 = 1.0;
/// Position disagreement, as a fraction of the rest skeleton's bounding-box diagonal.
const REST_POS_TOL: f32 = 0.01;

/// Compares the bind rest pose with FK of the nodes' default transforms over the model nodes
/// (every joint when there are none) and describes the largest disagreement.
pub(crate) fn rest_vs_defaults(joints: &[Joint], scene: &Scene) -> Option<Warning> {
    let considered: Vec<&Joint> = if joints.iter().any(|j| j.is_node) {
        joints.iter().filter(|j| j.is_node).collect()
    } else {
        joints.iter().collect()
    };
    let (lo, hi) = joints.iter().fold(
        (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
        |(lo, hi), j| (lo.min(j.rest_position()), hi.max(j.rest_position())),
    );
    let diag = (hi - lo).length().max(f32::MIN_POSITIVE);
    let mut worst_angle = (0.0f32, None::<&Joint>);
    let mut worst_pos = (0.0f32, None::<&Joint>);
    // The spread of the bind offsets D = FK · rest⁻¹ relative to the first model node: the
    // shared MANIFEST's rest_ne_bind measure (blind to an offset that all joints share).
    let offset = |j: &Joint| scene.world[j.node] * j.rest_world.inverse();
    let reference = considered.first().map(|j| offset(j));
    let mut spread = 0.0f32;
    for j in considered {
        if let Some(r) = &reference {
            spread = spread.max(angle_deg(&offset(j), r));
        }
        let fk = scene.world[j.node];
        let a = angle_deg(&j.rest_world, &fk);
        if a > worst_angle.0 {
            worst_angle = (a, Some(j));
        }
        let d = (j.rest_position() - fk.w_axis.truncate()).length() / diag;
        if d > worst_pos.0 {
            worst_pos = (d, Some(j));
        }
    }
    if worst_angle.0 <= REST_ANGLE_TOL_DEG && worst_pos.0 <= REST_POS_TOL {
        return None;
    }
    let who =
        |j: Option<&Joint>| j.map_or(String::new(), |j| format!("{} (node {})", j.name, j.node));
    Some(Warning {
        code: "rest_ne_bind".into(),
        message: format!(
            "the nodes' default transforms differ from the bind pose (inverse bind matrices): up to {:.1}° at {}, and up to {:.1}% of the skeleton size in position at {}; the joints' bind offsets spread over {:.1}°; the rest pose follows the bind pose",
            worst_angle.0,
            who(worst_angle.1),
            worst_pos.0 * 100.0,
            who(worst_pos.1),
            spread
        ),
    })
}
