//! The rig's geometry: every primitive bound to the chosen skin (or to a skin over a subset of
//! its joints), plus rigid meshes parented under joints, merged at rest in the scene frame.
//!
//! Skinned vertices are placed by linear blend skinning at the rest pose:
//! v = Σ w_k · rest_world(joint_k) · IBM_k · v_bind. For the chosen skin that is exactly
//! bind_frame · v_bind (the skinned mesh node's world matrix, DESIGN.md §2); for another skin
//! over the same joints it is usually the same matrix, and the blend handles it when not.
//!
//! Weight repairs (each reported as a warning): NaN, infinite or negative weights become 0;
//! a joint listed twice in one vertex gets the sum of its weights; weights are renormalised;
//! a vertex with no weight left is bound with weight 1 to the joint nearest to it among the
//! joints that carry weight elsewhere (the root joint when none does). Nearest-weighted rather
//! than the skin root, because such vertices are usually stray bits of a limb that should move
//! with it, and binding to a weighted joint never turns a control bone into a model node.

use glam::{Mat3, Mat4, Vec3};

use super::accessor;
use super::container::Document;
use super::draco;
use super::error::{ImportError, lookup};
use super::scene::Scene;
use super::skeleton;
use super::warn::Warnings;
use crate::rig::types::{Influences, Joint, Mesh};

/// Why a Draco primitive is refused when decoding is switched off.
pub(crate) const DRACO_OFF: &str = "Draco decoding is switched off (ImportOptions::decode_draco); set ImportOptions::skeleton_only_if_mesh_undecodable to import the skeleton and clips without the mesh";

/// Limits that bound the work a file can ask for.
pub(crate) struct Limits {
    pub max_vertices: usize,
    /// Upper bound on triangle corners (indices) over all primitives.
    pub max_indices: usize,
    /// Decode `KHR_draco_mesh_compression` primitives (else they are refused).
    pub decode_draco: bool,
}

/// How one mesh node's vertices reach the scene frame.
enum Binding {
    /// Skinned by `skin`, whose slot k maps to rig joint `rig_of_slot[k]` with skinning matrix
    /// `skin_mats[k]` = rest_world · IBM (all equal to `uniform` when it is `Some`).
    Skinned {
        skin: usize,
        rig_of_slot: Vec<u16>,
        skin_mats: Vec<Mat4>,
        uniform: Option<Mat4>,
    },
    /// Rigidly attached to rig joint `joint` through the static transform `to_scene`.
    Rigid { joint: u16, to_scene: Mat4 },
}

/// The merged geometry and which joints carry a rigid mesh.
pub(crate) struct Geometry {
    /// `None` when no vertex was imported (a skeleton-only file).
    pub mesh: Option<Mesh>,
    /// Per rig joint: carries a rigid (unskinned) mesh.
    pub rigid: Vec<bool>,
}

/// Vertices of one primitive, before placement.
pub(crate) struct PrimData {
    pub positions: Vec<Vec3>,
    pub normals: Option<Vec<Vec3>>,
    pub indices: Option<Vec<u32>>,
    /// JOINTS_n sets, 4 per vertex each.
    pub joints: Vec<Vec<u32>>,
    /// WEIGHTS_n sets, 4 per vertex each (same count as `joints`).
    pub weights: Vec<Vec<f32>>,
}

/// Per-file counts of repairs, turned into warnings at the end.
#[derive(Default)]
struct Repairs {
    bad_weights: Vec<(usize, usize, usize)>,
    duplicates: Vec<(usize, usize, usize)>,
    oob_zero: Vec<(usize, usize, usize)>,
    unweighted: Vec<(usize, usize, usize)>,
    normals_replaced: Vec<(usize, usize)>,
}

fn prim_err(mesh: usize, primitive: usize, reason: impl Into<String>) -> ImportError {
    ImportError::Primitive {
        mesh,
        primitive,
        reason: reason.into(),
    }
}

/// Which mesh nodes the rig takes, and how.
fn bindings(
    doc: &Document,
    scene: &Scene,
    joints: &[Joint],
    joint_of_node: &[Option<usize>],
    skin: usize,
    bind_frame: Mat4,
    warnings: &mut Warnings,
) -> Result<Vec<(usize, usize, Binding)>, ImportError> {
    let mut out = Vec::new();
    let nodes = &doc.root.nodes;
    for &node in &scene.order {
        let Some(mesh) = nodes[node].mesh else {
            continue;
        };
        lookup(&doc.root.meshes, mesh, "mesh", || {
            format!("node {node} mesh")
        })?;
        if let Some(s) = nodes[node].skin {
            let slots = skeleton::skin_joints(doc, s, nodes.len())?;
            let rig: Option<Vec<u16>> = slots
                .iter()
                .map(|&j| joint_of_node[j].map(|r| r as u16))
                .collect();
            let Some(rig_of_slot) = rig else {
                warnings.push(
                    "other_skin_ignored",
                    format!(
                        "node {node} (mesh {mesh}) is bound to skin {s}, whose joints are not all joints of the chosen skin {skin}; its geometry is not part of the rig"
                    ),
                );
                continue;
            };
            let (skin_mats, uniform) = if s == skin {
                (vec![bind_frame; slots.len()], Some(bind_frame))
            } else {
                let ibm = skeleton::inverse_binds(doc, s, slots.len())?;
                let mats: Vec<Mat4> = rig_of_slot
                    .iter()
                    .zip(&ibm)
                    .map(|(&r, b)| joints[r as usize].rest_world * *b)
                    .collect();
                let first = mats.first().copied().unwrap_or(bind_frame);
                let tol = 1e-4 * first.x_axis.length().max(1.0);
                let same = mats.iter().all(|m| m.abs_diff_eq(first, tol));
                if !same {
                    warnings.push(
                        "skin_bind_differs",
                        format!(
                            "skin {s} (node {node}) binds its joints differently from skin {skin}; its vertices are placed by blending at the rest pose"
                        ),
                    );
                }
                (mats, same.then_some(first))
            };
            out.push((
                node,
                mesh,
                Binding::Skinned {
                    skin: s,
                    rig_of_slot,
                    skin_mats,
                    uniform,
                },
            ));
        } else if let Some(jn) = scene.nearest_ancestor(node, |a| joint_of_node[a].is_some()) {
            // Rigid part: the static chain from the joint down to the mesh node, then the
            // joint's rest frame.
            let mut rel = Mat4::IDENTITY;
            let mut a = Some(node);
            while let Some(x) = a {
                if x == jn {
                    break;
                }
                rel = scene.local[x] * rel;
                a = scene.parent[x];
            }
            let r = joint_of_node[jn].unwrap_or(0);
            out.push((
                node,
                mesh,
                Binding::Rigid {
                    joint: r as u16,
                    to_scene: joints[r].rest_world * rel,
                },
            ));
        } else {
            warnings.push(
                "static_mesh_ignored",
                format!(
                    "node {node} (mesh {mesh}) is neither skinned nor under a joint; it does not move with the skeleton and is not part of the rig"
                ),
            );
        }
    }
    Ok(out)
}

/// Reads a primitive's attributes from accessors, or from its Draco stream for the
/// attributes the stream carries. `declared` is the POSITION accessor's count.
fn read_primitive(
    doc: &Document,
    mesh: usize,
    p: usize,
    want_skin: bool,
    declared: usize,
    limits: &Limits,
) -> Result<PrimData, ImportError> {
    let prim = &doc.root.meshes[mesh].primitives[p];
    let ext = match prim.extensions.as_ref().and_then(|e| e.draco.as_ref()) {
        Some(_) if !limits.decode_draco => {
            return Err(ImportError::Draco {
                mesh,
                primitive: p,
                reason: DRACO_OFF.into(),
            });
        }
        Some(v) => Some(draco::Extension::parse(v, mesh, p)?),
        None => None,
    };
    if ext.is_some() && prim.mode.unwrap_or(4) != 4 {
        return Err(ImportError::Draco {
            mesh,
            primitive: p,
            reason: format!(
                "mode {} is not decoded; a Draco primitive must be TRIANGLES (4)",
                prim.mode.unwrap_or(4)
            ),
        });
    }
    let ceilings = draco::Ceilings {
        max_points: declared,
        max_faces: limits.max_indices / 3,
    };
    let stream = match &ext {
        Some(e) => Some(draco::decode(doc, mesh, p, e, &ceilings)?),
        None => None,
    };
    let in_stream = |name: &str| ext.as_ref().is_some_and(|e| e.has(name));
    let at = |name: &str| prim.attributes.get(name).copied();
    let what = |name: &str| format!("mesh {mesh} primitive {p} {name}");
    // A float attribute of `width` components from the stream or from its accessor.
    let floats = |name: &str, width: usize| -> Result<Option<Vec<f32>>, ImportError> {
        match (&stream, at(name)) {
            (Some(d), acc) if in_stream(name) => {
                let normalized = acc
                    .and_then(|a| doc.root.accessors.get(a))
                    .is_some_and(|a| a.normalized);
                d.f32s(name, width, normalized)
            }
            (_, Some(a)) => accessor::read_f32(doc, a, &what(name), width).map(Some),
            (_, None) => Ok(None),
        }
    };
    let to_vec3 = |v: Vec<f32>| -> Vec<Vec3> {
        v.chunks_exact(3)
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect()
    };
    let positions =
        to_vec3(floats("POSITION", 3)?.ok_or_else(|| prim_err(mesh, p, "has no POSITION"))?);
    let n = positions.len();
    let normals = match floats("NORMAL", 3)? {
        Some(v) if v.len() != n * 3 => {
            return Err(prim_err(
                mesh,
                p,
                format!("NORMAL has {} vertices, POSITION {n}", v.len() / 3),
            ));
        }
        Some(v) => Some(to_vec3(v)),
        None => None,
    };
    let indices = match (&stream, prim.indices) {
        // With Draco the faces are the stream's, whatever the indices accessor says.
        (Some(d), _) => Some(d.indices()),
        (None, Some(a)) => Some(accessor::read_u32(doc, a, &what("indices"), 1)?),
        (None, None) => None,
    };
    let mut joints = Vec::new();
    let mut weights = Vec::new();
    if want_skin {
        for set in 0.. {
            let (jn, wn) = (format!("JOINTS_{set}"), format!("WEIGHTS_{set}"));
            let has = |name: &str| in_stream(name) || at(name).is_some();
            if !(has(&jn) && has(&wn)) {
                break;
            }
            let j = match (&stream, at(&jn)) {
                (Some(d), _) if in_stream(&jn) => d.u32s(&jn, 4)?.unwrap_or_default(),
                (_, Some(a)) => accessor::read_u32(doc, a, &what(&jn), 4)?,
                (_, None) => Vec::new(),
            };
            let w = match (&stream, at(&wn)) {
                (Some(_), _) if in_stream(&wn) => floats(&wn, 4)?.unwrap_or_default(),
                (_, Some(a)) => read_weights(doc, a, &what(&wn))?,
                (_, None) => Vec::new(),
            };
            if j.len() != n * 4 || w.len() != n * 4 {
                return Err(prim_err(
                    mesh,
                    p,
                    format!("{jn}/{wn} do not have one entry per vertex ({n} vertices)"),
                ));
            }
            joints.push(j);
            weights.push(w);
        }
    }
    Ok(PrimData {
        positions,
        normals,
        indices,
        joints,
        weights,
    })
}

/// A WEIGHTS_n accessor as floats: float, or normalised unsigned bytes or shorts.
fn read_weights(doc: &Document, a: usize, what: &str) -> Result<Vec<f32>, ImportError> {
    let wv = accessor::read(doc, a, what)?;
    accessor::expect(
        &wv,
        a,
        what,
        &[4],
        &[accessor::F32, accessor::U8, accessor::U16],
        true,
    )?;
    if wv.component_type != accessor::F32 && !wv.normalized {
        return Err(ImportError::Accessor {
            accessor: a,
            reason: format!("{what}: integer weights must be normalized"),
        });
    }
    Ok(wv.data.into_iter().map(|x| x as f32).collect())
}

/// Triangle corner list for a primitive mode; `None` for non-triangle modes.
fn triangles(mode: u32, idx: &[u32]) -> Option<Vec<[u32; 3]>> {
    match mode {
        4 => Some(idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()),
        // Strip: alternate winding so every triangle keeps the strip's orientation.
        5 => Some(
            idx.windows(3)
                .enumerate()
                .map(|(i, w)| {
                    if i % 2 == 0 {
                        [w[0], w[1], w[2]]
                    } else {
                        [w[1], w[0], w[2]]
                    }
                })
                .collect(),
        ),
        6 => Some(
            idx.get(1..)
                .unwrap_or(&[])
                .windows(2)
                .map(|w| [idx[0], w[0], w[1]])
                .collect(),
        ),
        _ => None,
    }
}

/// Area-weighted vertex normals from triangles (for primitives without NORMAL, and for
/// structured uploads); a vertex on no non-degenerate triangle gets +Y.
pub fn face_normals(positions: &[Vec3], tris: &[[u32; 3]]) -> Vec<Vec3> {
    let mut n = vec![Vec3::ZERO; positions.len()];
    for t in tris {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let f = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += f;
        }
    }
    n.into_iter()
        .map(|v| v.try_normalize().unwrap_or(Vec3::Y))
        .collect()
}

fn normal_matrix(m: &Mat4) -> Mat3 {
    Mat3::from_mat4(*m).inverse().transpose()
}

/// Imports the geometry of the rig.
#[allow(clippy::too_many_arguments)]
pub(crate) fn build(
    doc: &Document,
    scene: &Scene,
    joints: &[Joint],
    joint_of_node: &[Option<usize>],
    skin: usize,
    bind_frame: Mat4,
    limits: &Limits,
    warnings: &mut Warnings,
) -> Result<Geometry, ImportError> {
    let binds = bindings(
        doc,
        scene,
        joints,
        joint_of_node,
        skin,
        bind_frame,
        warnings,
    )?;
    let mut rigid = vec![false; joints.len()];
    let mut positions: Vec<Vec3> = Vec::new();
    let mut normals: Vec<Vec3> = Vec::new();
    let mut tris: Vec<[u32; 3]> = Vec::new();
    // Per vertex: (rig joint, weight) pairs; empty = unweighted, bound at the end.
    let mut infl: Vec<Vec<(u16, f32)>> = Vec::new();
    let mut repairs = Repairs::default();
    let mut morph_meshes = Vec::new();
    let mut skipped_modes = Vec::new();
    let mut ignored_skin_attrs = Vec::new();
    let mut index_total = 0usize;
    for (node, mesh, binding) in &binds {
        let (mesh, node) = (*mesh, *node);
        for (p, prim) in doc.root.meshes[mesh].primitives.iter().enumerate() {
            let mode = prim.mode.unwrap_or(4);
            if !(4..=6).contains(&mode) {
                skipped_modes.push(format!("mesh {mesh} primitive {p} (mode {mode})"));
                continue;
            }
            if prim.targets.as_ref().is_some_and(|t| !t.is_empty()) && !morph_meshes.contains(&mesh)
            {
                morph_meshes.push(mesh);
            }
            let pos_acc = prim
                .attributes
                .get("POSITION")
                .copied()
                .ok_or_else(|| prim_err(mesh, p, "has no POSITION"))?;
            let n_here =
                accessor::count(doc, pos_acc, &format!("mesh {mesh} primitive {p} POSITION"))?;
            if positions.len().saturating_add(n_here) > limits.max_vertices {
                return Err(ImportError::TooManyVertices {
                    count: positions.len().saturating_add(n_here),
                    max: limits.max_vertices,
                    at: format!("node {node} mesh {mesh} primitive {p}"),
                });
            }
            let skinned = matches!(binding, Binding::Skinned { .. });
            if !skinned && prim.attributes.contains_key("JOINTS_0") {
                ignored_skin_attrs.push(format!("node {node} mesh {mesh} primitive {p}"));
            }
            let data = read_primitive(doc, mesh, p, skinned, n_here, limits)?;
            let n = data.positions.len();
            if n > n_here {
                return Err(prim_err(
                    mesh,
                    p,
                    format!("decoded {n} vertices but POSITION declares {n_here}"),
                ));
            }
            if let Some(v) = data.positions.iter().position(|v| !v.is_finite()) {
                return Err(ImportError::NonFinite(format!(
                    "mesh {mesh} primitive {p} POSITION of vertex {v}"
                )));
            }
            let idx: Vec<u32> = match &data.indices {
                Some(i) => {
                    if let Some(&bad) = i.iter().find(|&&x| x as usize >= n) {
                        return Err(prim_err(
                            mesh,
                            p,
                            format!("vertex index {bad} out of range ({n} vertices)"),
                        ));
                    }
                    i.clone()
                }
                None => (0..n as u32).collect(),
            };
            index_total = index_total.saturating_add(idx.len());
            if index_total > limits.max_indices {
                return Err(ImportError::TooManyIndices {
                    count: index_total,
                    max: limits.max_indices,
                    at: format!("mesh {mesh} primitive {p}"),
                });
            }
            let local_tris = triangles(mode, &idx).unwrap_or_default();
            // Influences of this primitive's vertices (rig joint indices).
            let mut vinfl: Vec<Vec<(u16, f32)>> = Vec::with_capacity(n);
            match binding {
                Binding::Skinned {
                    skin: s,
                    rig_of_slot,
                    ..
                } => {
                    if data.joints.is_empty() {
                        repairs.unweighted.push((mesh, p, n));
                        vinfl.resize(n, Vec::new());
                    } else {
                        let loc = Loc {
                            mesh,
                            prim: p,
                            skin: *s,
                        };
                        for v in 0..n {
                            vinfl.push(vertex_influences(
                                &data,
                                v,
                                rig_of_slot,
                                &loc,
                                &mut repairs,
                            )?);
                        }
                    }
                }
                Binding::Rigid { joint, .. } => {
                    rigid[*joint as usize] = true;
                    vinfl.resize(n, vec![(*joint, 1.0)]);
                }
            }
            // Placement in the scene frame.
            let base = positions.len() as u32;
            let placed: Vec<(Vec3, Mat3)> = match binding {
                Binding::Rigid { to_scene, .. } => {
                    let nm = normal_matrix(to_scene);
                    data.positions
                        .iter()
                        .map(|&v| (to_scene.transform_point3(v), nm))
                        .collect()
                }
                Binding::Skinned {
                    uniform: Some(m), ..
                } => {
                    let nm = normal_matrix(m);
                    data.positions
                        .iter()
                        .map(|&v| (m.transform_point3(v), nm))
                        .collect()
                }
                Binding::Skinned {
                    uniform: None,
                    skin_mats,
                    rig_of_slot,
                    ..
                } => data
                    .positions
                    .iter()
                    .zip(&vinfl)
                    .map(|(&v, w)| {
                        let m = blend(w, rig_of_slot, skin_mats).unwrap_or(bind_frame);
                        (m.transform_point3(v), normal_matrix(&m))
                    })
                    .collect(),
            };
            let new_pos: Vec<Vec3> = placed.iter().map(|(p, _)| *p).collect();
            let new_nrm: Vec<Vec3> = match &data.normals {
                Some(ns) if ns.iter().all(|n| n.is_finite()) => ns
                    .iter()
                    .zip(&placed)
                    .map(|(n, (_, nm))| (*nm * *n).try_normalize().unwrap_or(Vec3::Y))
                    .collect(),
                other => {
                    if other.is_some() {
                        repairs.normals_replaced.push((mesh, p));
                    }
                    face_normals(&new_pos, &local_tris)
                }
            };
            positions.extend(new_pos);
            normals.extend(new_nrm);
            tris.extend(local_tris.iter().map(|t| t.map(|i| i + base)));
            infl.extend(vinfl);
        }
    }
    if !morph_meshes.is_empty() {
        warnings.push(
            "morph_targets_ignored",
            format!("morph targets of mesh(es) {morph_meshes:?} are ignored; the rig uses the base shape"),
        );
    }
    if !skipped_modes.is_empty() {
        warnings.push(
            "primitive_mode_skipped",
            format!(
                "non-triangle primitives skipped: {}",
                skipped_modes.join(", ")
            ),
        );
    }
    if !ignored_skin_attrs.is_empty() {
        warnings.push(
            "unbound_skin_attributes",
            format!(
                "JOINTS/WEIGHTS of unskinned mesh nodes ignored (the meshes move rigidly with their joint): {}",
                ignored_skin_attrs.join(", ")
            ),
        );
    }
    repairs.report(warnings);
    if positions.is_empty() {
        return Ok(Geometry { mesh: None, rigid });
    }
    bind_unweighted(&mut infl, &positions, joints, &rigid);
    let mut influences = Influences {
        offsets: Vec::with_capacity(infl.len() + 1),
        ..Influences::default()
    };
    influences.offsets.push(0);
    for v in &infl {
        for &(j, w) in v {
            influences.joints.push(j);
            influences.weights.push(w);
        }
        influences.offsets.push(influences.joints.len() as u32);
    }
    Ok(Geometry {
        mesh: Some(Mesh {
            positions,
            normals,
            triangles: tris,
            influences,
        }),
        rigid,
    })
}

/// The weighted blend of skinning matrices for one vertex; `None` when it has no weight.
fn blend(w: &[(u16, f32)], rig_of_slot: &[u16], skin_mats: &[Mat4]) -> Option<Mat4> {
    if w.is_empty() {
        return None;
    }
    let mut m = Mat4::ZERO;
    for &(r, wt) in w {
        // Influences hold rig indices; find the slot of that rig joint in this skin.
        let slot = rig_of_slot.iter().position(|&x| x == r)?;
        m += skin_mats[slot] * wt;
    }
    Some(m)
}

struct Loc {
    mesh: usize,
    prim: usize,
    skin: usize,
}

/// One vertex's influences from every JOINTS_n/WEIGHTS_n set, repaired and normalised.
fn vertex_influences(
    data: &PrimData,
    v: usize,
    rig_of_slot: &[u16],
    loc: &Loc,
    repairs: &mut Repairs,
) -> Result<Vec<(u16, f32)>, ImportError> {
    let mut out: Vec<(u16, f32)> = Vec::with_capacity(4);
    let (mut bad, mut dup, mut oob) = (false, false, false);
    for (js, ws) in data.joints.iter().zip(&data.weights) {
        for c in 0..4 {
            let j = js[v * 4 + c];
            let mut w = ws[v * 4 + c];
            if !w.is_finite() || w < 0.0 {
                bad = true;
                w = 0.0;
            }
            let slot = j as usize;
            if slot >= rig_of_slot.len() {
                if w > 0.0 {
                    return Err(ImportError::JointIndex {
                        mesh: loc.mesh,
                        primitive: loc.prim,
                        vertex: v,
                        joint: j,
                        weight: w,
                        skin: loc.skin,
                        joints: rig_of_slot.len(),
                    });
                }
                oob = true;
                continue;
            }
            if w == 0.0 {
                continue;
            }
            let r = rig_of_slot[slot];
            match out.iter_mut().find(|(x, _)| *x == r) {
                Some(e) => {
                    dup = true;
                    e.1 += w;
                }
                None => out.push((r, w)),
            }
        }
    }
    let total: f32 = out.iter().map(|(_, w)| w).sum();
    if total > 0.0 && total.is_finite() {
        for e in &mut out {
            e.1 /= total;
        }
    } else {
        out.clear();
    }
    let key = (loc.mesh, loc.prim, 1);
    for (flag, list) in [
        (bad, &mut repairs.bad_weights),
        (dup, &mut repairs.duplicates),
        (oob, &mut repairs.oob_zero),
        (out.is_empty(), &mut repairs.unweighted),
    ] {
        if flag {
            match list.last_mut() {
                Some(last) if last.0 == key.0 && last.1 == key.1 => last.2 += 1,
                _ => list.push(key),
            }
        }
    }
    Ok(out)
}

/// Binds each vertex without weight to the nearest joint that carries weight (or a rigid
/// mesh); to the first root joint when no joint does.
fn bind_unweighted(
    infl: &mut [Vec<(u16, f32)>],
    positions: &[Vec3],
    joints: &[Joint],
    rigid: &[bool],
) {
    let mut weighted = rigid.to_vec();
    for v in infl.iter() {
        for &(j, _) in v {
            weighted[j as usize] = true;
        }
    }
    let candidates: Vec<(u16, Vec3)> = joints
        .iter()
        .enumerate()
        .filter(|(j, _)| weighted[*j])
        .map(|(j, joint)| (j as u16, joint.rest_position()))
        .collect();
    for (v, w) in infl.iter_mut().enumerate() {
        if !w.is_empty() {
            continue;
        }
        let p = positions[v];
        let best = candidates
            .iter()
            .min_by(|a, b| a.1.distance_squared(p).total_cmp(&b.1.distance_squared(p)))
            .map_or(0, |c| c.0);
        w.push((best, 1.0));
    }
}

impl Repairs {
    fn report(&self, warnings: &mut Warnings) {
        fn list(v: &[(usize, usize, usize)]) -> (usize, String) {
            let total = v.iter().map(|x| x.2).sum();
            let at = v
                .iter()
                .take(6)
                .map(|(m, p, c)| format!("mesh {m} primitive {p}: {c}"))
                .collect::<Vec<_>>()
                .join("; ");
            (
                total,
                if v.len() > 6 {
                    format!("{at}; …")
                } else {
                    at
                },
            )
        }
        let items = [
            (
                "nan_weights",
                &self.bad_weights,
                "vertices had NaN, infinite or negative skin weights, set to 0",
            ),
            (
                "duplicate_joint_indices",
                &self.duplicates,
                "vertices listed one joint more than once; the weights were summed",
            ),
            (
                "joint_index_out_of_range",
                &self.oob_zero,
                "vertices named a joint beyond the skin with zero weight; ignored",
            ),
            (
                "unweighted_vertices",
                &self.unweighted,
                "vertices had no skin weight; each is bound to its nearest weighted joint",
            ),
        ];
        for (code, v, what) in items {
            if !v.is_empty() {
                let (n, at) = list(v);
                warnings.push(code, format!("{n} {what} ({at})"));
            }
        }
        if !self.normals_replaced.is_empty() {
            warnings.push(
                "bad_normals",
                format!(
                    "non-finite NORMAL values replaced by normals computed from the triangles in {:?} (mesh, primitive)",
                    self.normals_replaced
                ),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(joints: Vec<u32>, weights: Vec<f32>) -> PrimData {
        PrimData {
            positions: vec![Vec3::ZERO],
            normals: None,
            indices: None,
            joints: vec![joints],
            weights: vec![weights],
        }
    }

    const LOC: Loc = Loc {
        mesh: 0,
        prim: 0,
        skin: 0,
    };

    #[test]
    fn nan_and_duplicates_are_repaired_and_renormalised() {
        let mut r = Repairs::default();
        let d = data(vec![0, 1, 1, 2], vec![f32::NAN, 0.25, 0.25, 0.5]);
        let out = vertex_influences(&d, 0, &[10, 11, 12], &LOC, &mut r).unwrap();
        assert_eq!(out, vec![(11, 0.5), (12, 0.5)]);
        assert_eq!(r.bad_weights, vec![(0, 0, 1)]);
        assert_eq!(r.duplicates, vec![(0, 0, 1)]);
    }

    #[test]
    fn out_of_range_joint_with_weight_is_refused() {
        let mut r = Repairs::default();
        let d = data(vec![5, 0, 0, 0], vec![0.5, 0.5, 0.0, 0.0]);
        let e = vertex_influences(&d, 0, &[0, 1], &LOC, &mut r)
            .err()
            .unwrap();
        assert!(
            matches!(
                e,
                ImportError::JointIndex {
                    joint: 5,
                    joints: 2,
                    ..
                }
            ),
            "{e}"
        );
        let d = data(vec![5, 0, 0, 0], vec![0.0, 1.0, 0.0, 0.0]);
        let out = vertex_influences(&d, 0, &[0, 1], &LOC, &mut r).unwrap();
        assert_eq!(out, vec![(0, 1.0)]);
        assert_eq!(r.oob_zero.len(), 1);
    }

    #[test]
    fn strips_and_fans_become_triangles() {
        assert_eq!(
            triangles(5, &[0, 1, 2, 3]).unwrap(),
            vec![[0, 1, 2], [2, 1, 3]]
        );
        assert_eq!(
            triangles(6, &[0, 1, 2, 3]).unwrap(),
            vec![[0, 1, 2], [0, 2, 3]]
        );
        assert!(triangles(1, &[0, 1]).is_none());
        assert!(triangles(6, &[]).unwrap().is_empty());
    }
}
