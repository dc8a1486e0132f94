//! The one place where protobuf messages become `models` types and back. Incoming messages are
//! validated here into the request types of [`crate::request`]; every error names the field.

mod structured;

use std::sync::Arc;

use glam::{Quat, Vec3};
use models::net::ModelMeta;
use models::pose_space::{Handle, MAX_BONE_GUIDANCE, PoseOrLatent, SamplerSpec};
use models::rig::{Rig, Trs};

use crate::output::PoseOutputs;
use crate::proto as pb;
use crate::request::{
    Defaults, EditReq, InterpolateReq, InvertReq, Limits, OutputSpec, RequestError, RigSource,
    SampleReq, UploadReq, UploadSource,
};

pub use structured::structured_rig;

/// Longest accepted display name, in bytes.
const MAX_NAME_BYTES: usize = 256;

/// Builds a validated upload.
pub fn upload(msg: pb::UploadRigRequest, limits: &Limits) -> Result<UploadReq, RequestError> {
    if msg.name.len() > MAX_NAME_BYTES {
        return Err(RequestError::invalid(
            "name",
            format!(
                "{} bytes, over the limit of {MAX_NAME_BYTES}",
                msg.name.len()
            ),
        ));
    }
    let source = match msg.source {
        None => {
            return Err(RequestError::invalid(
                "source",
                "missing: set glb or structured",
            ));
        }
        Some(pb::upload_rig_request::Source::Glb(bytes)) => {
            UploadSource::Glb(glb_bytes("glb", bytes)?)
        }
        Some(pb::upload_rig_request::Source::Structured(s)) => {
            let name = if msg.name.is_empty() {
                "rig"
            } else {
                &msg.name
            };
            UploadSource::Structured(Box::new(structured_rig("structured", &s, name, limits)?))
        }
    };
    Ok(UploadReq {
        source,
        name: msg.name,
    })
}

/// Builds a validated Sample; `stream` selects the SampleStream count limit.
pub fn sample(
    msg: pb::SampleRequest,
    limits: &Limits,
    defaults: &Defaults,
    stream: bool,
) -> Result<SampleReq, RequestError> {
    let rig = rig_source("rig", msg.rig)?;
    let max = if stream {
        limits.max_stream_count
    } else {
        limits.max_count
    };
    let count = count_or_default("count", msg.count, defaults.count, max)?;
    let sampler = sampler(
        msg.sampler,
        msg.steps,
        msg.eta,
        msg.plan_shift,
        limits,
        defaults,
    )?;
    let output = output_spec(msg.output, defaults)?;
    let chunk_size = count_or_default(
        "chunk_size",
        msg.chunk_size,
        defaults.chunk_size.min(limits.max_count),
        limits.max_count,
    )?;
    let bone_guidance = match msg.bone_guidance {
        None => defaults.bone_guidance,
        Some(s) if s.is_finite() && (0.0..=MAX_BONE_GUIDANCE).contains(&s) => s,
        Some(s) => {
            return Err(RequestError::invalid(
                "bone_guidance",
                format!("{s} is not in [0, {MAX_BONE_GUIDANCE}]"),
            ));
        }
    };
    Ok(SampleReq {
        rig,
        count,
        seed: msg.seed,
        sampler,
        output,
        chunk_size,
        bone_guidance,
    })
}

/// Builds a validated Invert.
pub fn invert(
    msg: pb::InvertRequest,
    limits: &Limits,
    defaults: &Defaults,
) -> Result<InvertReq, RequestError> {
    let rig = rig_source("rig", msg.rig)?;
    if msg.poses.is_empty() {
        return Err(RequestError::invalid(
            "poses",
            "empty: give at least one pose",
        ));
    }
    check_max("poses", msg.poses.len(), limits.max_invert_poses, "poses")?;
    let poses = msg
        .poses
        .iter()
        .enumerate()
        .map(|(i, p)| pose(&format!("poses[{i}]"), p, limits))
        .collect::<Result<Vec<_>, _>>()?;
    let steps = steps_or_default("steps", msg.steps, defaults.invert_steps, limits)?;
    Ok(InvertReq { rig, poses, steps })
}

/// Builds a validated ProjectEdit.
pub fn edit(
    msg: pb::ProjectEditRequest,
    limits: &Limits,
    defaults: &Defaults,
) -> Result<EditReq, RequestError> {
    let rig = rig_source("rig", msg.rig)?;
    if msg.handles.is_empty() {
        return Err(RequestError::invalid(
            "handles",
            "empty: give at least one handle",
        ));
    }
    // The model counts handles and pins together.
    check_max(
        "handles",
        msg.handles.len() + msg.pins.len(),
        limits.max_handles,
        "handles and pins",
    )?;
    let handles = msg
        .handles
        .iter()
        .enumerate()
        .map(|(i, h)| {
            let field = format!("handles[{i}]");
            let weight = match h.weight {
                None => 1.0,
                Some(w) if w.is_finite() && w > 0.0 => w,
                Some(w) => {
                    return Err(RequestError::invalid(
                        format!("{field}.weight"),
                        format!("{w} is not a finite positive number"),
                    ));
                }
            };
            Ok(Handle {
                joint: h.joint as usize,
                target: vec3(&format!("{field}.target"), h.target.as_ref())?,
                weight,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let start = msg
        .start
        .as_ref()
        .map(|p| pose("start", p, limits))
        .transpose()?;
    let strength = match msg.strength {
        None => defaults.edit_strength,
        Some(s) if s.is_finite() && s >= 0.0 => s,
        Some(s) => {
            return Err(RequestError::invalid(
                "strength",
                format!("{s} is not a finite non-negative number"),
            ));
        }
    };
    Ok(EditReq {
        rig,
        handles,
        pins: msg.pins.iter().map(|&p| p as usize).collect(),
        start,
        strength,
        steps: steps_or_default("steps", msg.steps, defaults.edit_steps, limits)?,
        count: count_or_default("count", msg.count, 1, limits.max_count)?,
        seed: msg.seed,
        output: output_spec(msg.output, defaults)?,
    })
}

/// Builds a validated Interpolate.
pub fn interpolate(
    msg: pb::InterpolateRequest,
    limits: &Limits,
    defaults: &Defaults,
) -> Result<InterpolateReq, RequestError> {
    let rig = rig_source("rig", msg.rig)?;
    let from = endpoint("from", msg.from.as_ref(), limits)?;
    let to = endpoint("to", msg.to.as_ref(), limits)?;
    let frames = count_or_default("frames", msg.frames, defaults.frames, limits.max_frames)?;
    if frames < 2 {
        return Err(RequestError::invalid(
            "frames",
            format!("{frames}: need at least 2 (both ends are included)"),
        ));
    }
    Ok(InterpolateReq {
        rig,
        from,
        to,
        frames,
        steps: steps_or_default("steps", msg.steps, defaults.ddim_steps, limits)?,
        output: output_spec(msg.output, defaults)?,
    })
}

fn endpoint(
    field: &str,
    end: Option<&pb::Endpoint>,
    limits: &Limits,
) -> Result<PoseOrLatent, RequestError> {
    match end.and_then(|e| e.value.as_ref()) {
        None => Err(RequestError::invalid(field, "missing: set pose or latent")),
        Some(pb::endpoint::Value::Pose(p)) => Ok(PoseOrLatent::Pose(pose(
            &format!("{field}.pose"),
            p,
            limits,
        )?)),
        Some(pb::endpoint::Value::Latent(l)) => {
            let f = format!("{field}.latent.values");
            if l.values.is_empty() {
                return Err(RequestError::invalid(f, "empty"));
            }
            // A latent holds 3 values per model node.
            check_max(&f, l.values.len(), limits.max_nodes * 3, "values")?;
            if let Some(i) = l.values.iter().position(|v| !v.is_finite()) {
                return Err(RequestError::invalid(format!("{f}[{i}]"), "not finite"));
            }
            Ok(PoseOrLatent::Latent(l.values.clone()))
        }
    }
}

/// Validates a RigRef.
pub fn rig_source(field: &str, rig: Option<pb::RigRef>) -> Result<RigSource, RequestError> {
    match rig.and_then(|r| r.rig) {
        None => Err(RequestError::invalid(field, "missing: set rig_id or glb")),
        Some(pb::rig_ref::Rig::RigId(id)) => {
            let f = format!("{field}.rig_id");
            if id.len() != 64
                || !id
                    .bytes()
                    .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
            {
                let shown: String = id.chars().take(80).collect();
                return Err(RequestError::invalid(
                    f,
                    format!("`{shown}` is not a rig id (64 lowercase hex characters)"),
                ));
            }
            Ok(RigSource::Id(id))
        }
        Some(pb::rig_ref::Rig::Glb(bytes)) => {
            Ok(RigSource::Glb(glb_bytes(&format!("{field}.glb"), bytes)?))
        }
    }
}

fn glb_bytes(field: &str, bytes: Vec<u8>) -> Result<Arc<[u8]>, RequestError> {
    if bytes.is_empty() {
        return Err(RequestError::invalid(field, "empty"));
    }
    Ok(Arc::from(bytes))
}

fn sampler(
    kind: i32,
    steps: u32,
    eta: Option<f32>,
    plan_shift: Option<f32>,
    limits: &Limits,
    defaults: &Defaults,
) -> Result<SamplerSpec, RequestError> {
    let kind = pb::Sampler::try_from(kind)
        .map_err(|_| RequestError::invalid("sampler", format!("unknown value {kind}")))?;
    if let Some(eta) = eta.filter(|e| !(e.is_finite() && (0.0..=1.0).contains(e))) {
        return Err(RequestError::invalid(
            "eta",
            format!("{eta} is not in [0, 1]"),
        ));
    }
    if let Some(shift) = plan_shift {
        models::diffusion::check_plan_shift(shift)
            .map_err(|msg| RequestError::invalid("plan_shift", msg))?;
    }
    Ok(match kind {
        pb::Sampler::Unspecified if steps == 0 && eta.is_none() && plan_shift.is_none() => {
            defaults.sampler
        }
        pb::Sampler::Unspecified | pb::Sampler::Ddim => SamplerSpec::Ddim {
            steps: steps_or_default("steps", steps, defaults.ddim_steps, limits)?,
            eta: eta.unwrap_or(defaults.ddim_eta),
            plan_shift: plan_shift.unwrap_or(defaults.ddim_plan_shift),
        },
        pb::Sampler::Ddpm => SamplerSpec::Ddpm,
    })
}

fn output_spec(
    out: Option<pb::OutputOptions>,
    defaults: &Defaults,
) -> Result<OutputSpec, RequestError> {
    let o = out.unwrap_or_default();
    let fps = if o.glb_fps == 0.0 {
        defaults.glb_fps
    } else if o.glb_fps.is_finite() && o.glb_fps > 0.0 && o.glb_fps <= 1000.0 {
        o.glb_fps
    } else {
        return Err(RequestError::invalid(
            "output.glb_fps",
            format!("{} is not in (0, 1000]", o.glb_fps),
        ));
    };
    let nothing = !(o.positions || o.local_trs || o.skinned_vertices || o.glb);
    Ok(OutputSpec {
        positions: o.positions || nothing,
        bone_exact: o.bone_exact,
        local_trs: o.local_trs,
        vertices: o.skinned_vertices,
        glb: o.glb,
        fps,
    })
}

fn count_or_default(
    field: &str,
    v: u32,
    default: usize,
    max: usize,
) -> Result<usize, RequestError> {
    let v = if v == 0 { default } else { v as usize };
    check_max(field, v, max, "")?;
    Ok(v)
}

fn steps_or_default(
    field: &str,
    v: u32,
    default: usize,
    limits: &Limits,
) -> Result<usize, RequestError> {
    count_or_default(field, v, default.min(limits.max_steps), limits.max_steps)
}

fn check_max(field: &str, v: usize, max: usize, what: &str) -> Result<(), RequestError> {
    if v > max {
        let what = if what.is_empty() {
            String::new()
        } else {
            format!(" {what}")
        };
        return Err(RequestError::invalid(
            field,
            format!("{v}{what} is over the limit of {max}"),
        ));
    }
    Ok(())
}

/// Validates a finite 3-vector.
pub fn vec3(field: &str, v: Option<&pb::Vec3>) -> Result<Vec3, RequestError> {
    let v = v.ok_or_else(|| RequestError::invalid(field, "missing"))?;
    for (axis, c) in [("x", v.x), ("y", v.y), ("z", v.z)] {
        if !c.is_finite() {
            return Err(RequestError::invalid(
                format!("{field}.{axis}"),
                "not finite",
            ));
        }
    }
    Ok(Vec3::new(v.x, v.y, v.z))
}

fn pose(field: &str, p: &pb::Pose, limits: &Limits) -> Result<Vec<Vec3>, RequestError> {
    let f = format!("{field}.positions");
    check_max(&f, p.positions.len(), limits.max_joints, "positions")?;
    p.positions
        .iter()
        .enumerate()
        .map(|(i, v)| vec3(&format!("{f}[{i}]"), Some(v)))
        .collect()
}

fn pb_vec3(v: Vec3) -> pb::Vec3 {
    pb::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn pb_quat(q: Quat) -> pb::Quat {
    pb::Quat {
        x: q.x,
        y: q.y,
        z: q.z,
        w: q.w,
    }
}

fn pb_trs(t: &Trs) -> pb::Trs {
    pb::Trs {
        translation: Some(pb_vec3(t.translation)),
        rotation: Some(pb_quat(t.rotation)),
        scale: Some(pb_vec3(t.scale)),
    }
}

/// Encodes rendered poses.
pub fn pose_set(out: PoseOutputs) -> pb::PoseSet {
    pb::PoseSet {
        poses: out
            .poses
            .into_iter()
            .map(|p| pb::PoseOutput {
                positions: p
                    .positions
                    .unwrap_or_default()
                    .into_iter()
                    .map(pb_vec3)
                    .collect(),
                local: p.local.unwrap_or_default().iter().map(pb_trs).collect(),
                vertices: p
                    .vertices
                    .unwrap_or_default()
                    .into_iter()
                    .flat_map(|v| v.to_array())
                    .collect(),
            })
            .collect(),
        glb: out.glb.unwrap_or_default(),
    }
}

/// Encodes per-pose handle residuals.
pub fn residuals(r: Vec<Vec<f32>>) -> Vec<pb::HandleResiduals> {
    r.into_iter()
        .map(|residuals| pb::HandleResiduals { residuals })
        .collect()
}

/// Encodes latents.
pub fn latents(l: Vec<Vec<f32>>) -> Vec<pb::Latent> {
    l.into_iter().map(|values| pb::Latent { values }).collect()
}

/// Describes a stored rig.
pub fn rig_info(id: &str, rig: &Rig) -> pb::RigInfo {
    let joints = rig
        .joints
        .iter()
        .map(|j| {
            let parent = j
                .parent
                .and_then(|p| rig.joints.get(p).map(|pj| (p, pj.node)));
            pb::JointInfo {
                node: j.node as u32,
                name: j.name.clone(),
                parent_node: parent.map(|(_, n)| n as u32),
                parent: parent.map(|(p, _)| p as u32),
                is_node: j.is_node,
                rest_position: Some(pb_vec3(j.rest_position())),
            }
        })
        .collect();
    pb::RigInfo {
        rig_id: id.to_string(),
        name: rig.name.clone(),
        joints,
        dropped_joints: rig
            .joints
            .iter()
            .enumerate()
            .filter(|(_, j)| !j.is_node)
            .map(|(i, _)| i as u32)
            .collect(),
        warnings: rig
            .warnings
            .iter()
            .map(|w| pb::RigWarning {
                code: w.code.clone(),
                message: w.message.clone(),
            })
            .collect(),
        vertex_count: rig.mesh.as_ref().map_or(0, |m| m.positions.len() as u32),
        node_count: rig.nodes.len() as u32,
    }
}

fn pb_sampler(s: &SamplerSpec) -> pb::Sampler {
    match s {
        SamplerSpec::Ddpm => pb::Sampler::Ddpm,
        SamplerSpec::Ddim { .. } => pb::Sampler::Ddim,
    }
}

/// Describes the service.
pub fn service_info(meta: &ModelMeta, limits: &Limits, defaults: &Defaults) -> pb::ServiceInfo {
    let u32_of = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    pb::ServiceInfo {
        model: Some(pb::ModelInfo {
            name: meta.name.clone(),
            version: meta.version.clone(),
            // The schedule's T, which is also the step limit.
            diffusion_steps: u32_of(limits.max_steps),
            sigma_p: meta.sigma_p,
            train_steps: meta.train_steps,
            reads_joint_names: meta.name_features,
        }),
        limits: Some(pb::Limits {
            max_count: u32_of(limits.max_count),
            max_stream_count: u32_of(limits.max_stream_count),
            max_steps: u32_of(limits.max_steps),
            max_nodes: u32_of(limits.max_nodes),
            max_joints: u32_of(limits.max_joints),
            max_vertices: u32_of(limits.max_vertices),
            max_frames: u32_of(limits.max_frames),
            max_handles: u32_of(limits.max_handles),
            max_invert_poses: u32_of(limits.max_invert_poses),
            max_message_bytes: limits.max_message_bytes as u64,
            max_deadline_ms: limits.max_deadline.as_millis() as u64,
            max_in_flight: u32_of(limits.max_in_flight),
            max_output_values: limits.max_output_values,
        }),
        defaults: Some(pb::Defaults {
            count: u32_of(defaults.count),
            sampler: pb_sampler(&defaults.sampler) as i32,
            ddim_steps: u32_of(defaults.ddim_steps),
            ddim_eta: defaults.ddim_eta,
            ddim_plan_shift: defaults.ddim_plan_shift,
            invert_steps: u32_of(defaults.invert_steps),
            edit_steps: u32_of(defaults.edit_steps),
            edit_strength: defaults.edit_strength,
            frames: u32_of(defaults.frames),
            chunk_size: u32_of(defaults.chunk_size),
            bone_guidance: defaults.bone_guidance,
        }),
        server_version: env!("CARGO_PKG_VERSION").to_string(),
    }
}
