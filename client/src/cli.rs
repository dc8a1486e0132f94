//! The `vips` command line: sample, edit, invert, interpolate, info, upload, health,
//! example-rig and load-test.

use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};
use models::pose_json::PoseJson;
use models::rig::procedural::{self, Creature};
use serde_json::json;

use crate::loadtest::{self, LoadTest, Mode, Shapes, Stop};
use crate::posejson::{poses_from_json, to_pose_json};
use crate::{Client, ClientError, ConnectOptions, TlsOptions, pb, rig_id};

/// Command-line errors.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A client call failed.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Bad arguments or file contents.
    #[error("{0}")]
    Usage(String),
}

/// The `vips` CLI.
#[derive(Debug, Parser)]
#[command(
    name = "vips",
    version,
    about = "Client, CLI and load tester for the vips pose-space service"
)]
pub struct Cli {
    #[command(flatten)]
    conn: ConnArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Args)]
struct ConnArgs {
    /// Server endpoint.
    #[arg(
        long,
        global = true,
        env = "VIPS_ENDPOINT",
        default_value = "http://127.0.0.1:50051"
    )]
    endpoint: String,
    /// Bearer token.
    #[arg(long, global = true, env = "VIPS_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// CA certificate (PEM) for TLS.
    #[arg(long, global = true, env = "VIPS_CA_CERT")]
    ca_cert: Option<PathBuf>,
    /// Server name to verify under TLS (defaults to the endpoint host).
    #[arg(long, global = true)]
    tls_domain: Option<String>,
    /// Per-call deadline, e.g. 30s or 500ms.
    #[arg(long, global = true, value_parser = server::config::parse_duration)]
    timeout: Option<Duration>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Sample poses of a rig.
    Sample(SampleArgs),
    /// Project handle drags onto the pose space (guided IK).
    Edit(EditArgs),
    /// Invert poses into noise latents.
    Invert(InvertArgs),
    /// Interpolate between two poses (or latents).
    Interpolate(InterpolateArgs),
    /// Print the model, limits and defaults.
    Info,
    /// Upload a rig and print its RigInfo.
    Upload(RigArg),
    /// Check grpc.health.v1; exits non-zero unless SERVING.
    Health {
        /// Service name ("" = the whole server).
        #[arg(long, default_value = "")]
        service: String,
    },
    /// Write a procedural example rig (skinned, animated) as GLB.
    ExampleRig {
        /// Creature.
        #[arg(long, default_value = "biped", value_parser = parse_creature)]
        creature: Creature,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Load-test the server.
    LoadTest(LoadTestArgs),
}

/// Parses a creature by its [`Creature::name`].
fn parse_creature(s: &str) -> Result<Creature, String> {
    Creature::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = Creature::ALL.iter().map(|c| c.name()).collect();
        format!("unknown creature `{s}` ({})", names.join(", "))
    })
}

#[derive(Debug, Args)]
struct RigArg {
    /// The rig: a .glb (or data-URI .gltf) file.
    #[arg(long)]
    rig: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Format {
    /// Pose JSON (DESIGN.md §2).
    Json,
    /// An animated GLB, one keyframe per pose.
    Glb,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum SamplerArg {
    Ddpm,
    Ddim,
}

#[derive(Debug, Args)]
struct OutArgs {
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    format: Format,
    /// Output file (`-` = stdout, JSON only).
    #[arg(long, default_value = "-")]
    out: PathBuf,
    /// Return bone-length-exact positions instead of the raw network pose.
    #[arg(long)]
    bone_exact: bool,
}

#[derive(Debug, Args)]
struct SampleArgs {
    #[command(flatten)]
    rig: RigArg,
    /// Poses.
    #[arg(long, default_value_t = 1)]
    count: u32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Sampler.
    #[arg(long, value_enum, default_value_t = SamplerArg::Ddim)]
    sampler: SamplerArg,
    /// DDIM steps (0 = server default).
    #[arg(long, default_value_t = 0)]
    steps: u32,
    /// DDIM η in [0, 1] (unset = the server default, tuned to its weights).
    #[arg(long)]
    eta: Option<f32>,
    /// DDIM plan shift in [0.1, 10]: 1 spreads the steps evenly over the noise levels, below
    /// 1 puts more of them near the clean end (unset = the server default, tuned to its
    /// weights).
    #[arg(long)]
    plan_shift: Option<f32>,
    /// Bone-length guidance strength over the last steps, 0..=8 (0 = the plain sampler;
    /// unset = the server default).
    #[arg(long)]
    bone_guidance: Option<f32>,
    #[command(flatten)]
    out: OutArgs,
}

#[derive(Debug, Args)]
struct EditArgs {
    #[command(flatten)]
    rig: RigArg,
    /// A handle `JOINT=x,y,z` (target) or `JOINT+=dx,dy,dz` (offset from rest), optionally
    /// `@weight`; JOINT is a joint index or name.
    #[arg(long = "handle", required = true)]
    handles: Vec<String>,
    /// A pinned joint (index or name).
    #[arg(long = "pin")]
    pins: Vec<String>,
    /// Start pose: `FILE.json` or `FILE.json:INDEX` (Pose JSON).
    #[arg(long)]
    start: Option<String>,
    /// Guidance strength (server default when unset).
    #[arg(long)]
    strength: Option<f32>,
    /// Steps (0 = server default).
    #[arg(long, default_value_t = 0)]
    steps: u32,
    /// Solutions.
    #[arg(long, default_value_t = 1)]
    count: u32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    out: OutArgs,
}

#[derive(Debug, Args)]
struct InvertArgs {
    #[command(flatten)]
    rig: RigArg,
    /// Poses to invert (Pose JSON).
    #[arg(long)]
    poses: PathBuf,
    /// Steps (0 = server default).
    #[arg(long, default_value_t = 0)]
    steps: u32,
    /// Output JSON file (`-` = stdout): {"latents": [[...]], "reconstruction_error": [...]}.
    #[arg(long, default_value = "-")]
    out: PathBuf,
}

#[derive(Debug, Args)]
struct InterpolateArgs {
    #[command(flatten)]
    rig: RigArg,
    /// Start: `FILE.json[:INDEX]` (Pose JSON, or latents JSON from `vips invert`).
    #[arg(long)]
    from: String,
    /// End: `FILE.json[:INDEX]`.
    #[arg(long)]
    to: String,
    /// Frames, ends included (0 = server default).
    #[arg(long, default_value_t = 0)]
    frames: u32,
    /// Steps (0 = server default).
    #[arg(long, default_value_t = 0)]
    steps: u32,
    #[command(flatten)]
    out: OutArgs,
}

#[derive(Debug, Args)]
struct LoadTestArgs {
    /// The rig (.glb); a procedural biped when unset.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// Closed loop: concurrent callers.
    #[arg(long, default_value_t = 1, conflicts_with = "rate")]
    concurrency: usize,
    /// Open loop: requests per second.
    #[arg(long)]
    rate: Option<f64>,
    /// Open loop: most outstanding requests.
    #[arg(long, default_value_t = 1024)]
    max_outstanding: usize,
    /// Run for this long (e.g. 30s).
    #[arg(long, value_parser = server::config::parse_duration)]
    duration: Option<Duration>,
    /// Stop after this many requests.
    #[arg(long)]
    requests: Option<u64>,
    /// RPC mix with weights, e.g. `sample=8,edit=1,invert=1,interpolate=1`.
    #[arg(long, default_value = "sample")]
    mix: String,
    /// Poses per Sample / ProjectEdit.
    #[arg(long, default_value_t = 1)]
    count: u32,
    /// Sampler.
    #[arg(long, value_enum, default_value_t = SamplerArg::Ddim)]
    sampler: SamplerArg,
    /// Steps.
    #[arg(long, default_value_t = 25)]
    steps: u32,
    /// Interpolation frames.
    #[arg(long, default_value_t = 8)]
    frames: u32,
    /// Sample's bone-length guidance strength (unset = the server default; 0 = the plain
    /// sampler).
    #[arg(long)]
    bone_guidance: Option<f32>,
    /// Requests sent (and discarded) before measuring.
    #[arg(long, default_value_t = 0)]
    warmup: u64,
    /// Report format on stdout.
    #[arg(long, value_enum, default_value_t = ReportFormat::Text)]
    format: ReportFormat,
    /// Also write the JSON report here.
    #[arg(long)]
    json_out: Option<PathBuf>,
    /// Sample this process's resident memory (the server's PID, when local).
    #[arg(long)]
    server_pid: Option<u32>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ReportFormat {
    Text,
    Json,
}

fn example_rig(creature: Creature, seed: u64) -> Result<Vec<u8>, CliError> {
    procedural::glb(creature, seed)
        .map_err(|e| CliError::Usage(format!("building the {} rig: {e}", creature.name())))
}

fn read(path: &Path) -> Result<Vec<u8>, CliError> {
    std::fs::read(path).map_err(|source| CliError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), CliError> {
    if path == Path::new("-") {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        return out
            .write_all(bytes)
            .and_then(|_| out.write_all(b"\n"))
            .map_err(|source| CliError::Io {
                path: path.to_path_buf(),
                source,
            });
    }
    std::fs::write(path, bytes).map_err(|source| CliError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn to_json<T: serde::Serialize>(v: &T) -> Result<Vec<u8>, CliError> {
    serde_json::to_vec_pretty(v).map_err(|e| CliError::Usage(format!("encoding JSON: {e}")))
}

fn output_options(out: &OutArgs) -> Option<pb::OutputOptions> {
    Some(pb::OutputOptions {
        positions: out.format == Format::Json,
        bone_exact: out.bone_exact,
        glb: out.format == Format::Glb,
        ..Default::default()
    })
}

fn write_poses(
    info: &pb::RigInfo,
    set: Option<pb::PoseSet>,
    out: &OutArgs,
) -> Result<(), CliError> {
    let set = set.unwrap_or_default();
    match out.format {
        Format::Json => write(&out.out, &to_json(&to_pose_json(info, &set.poses))?),
        Format::Glb => {
            if out.out == Path::new("-") {
                return Err(CliError::Usage("--format glb needs --out FILE".into()));
            }
            write(&out.out, &set.glb)
        }
    }
}

/// Splits `FILE[:INDEX]`.
fn file_index(s: &str) -> Result<(PathBuf, usize), CliError> {
    match s.rsplit_once(':') {
        Some((f, i)) if !f.is_empty() && i.chars().all(|c| c.is_ascii_digit()) && !i.is_empty() => {
            let i = i
                .parse()
                .map_err(|_| CliError::Usage(format!("`{s}`: bad index")))?;
            Ok((PathBuf::from(f), i))
        }
        _ => Ok((PathBuf::from(s), 0)),
    }
}

fn read_pose_json(path: &Path) -> Result<PoseJson, CliError> {
    serde_json::from_slice(&read(path)?)
        .map_err(|e| CliError::Usage(format!("{}: not Pose JSON: {e}", path.display())))
}

fn pose_at(info: &pb::RigInfo, spec: &str) -> Result<pb::Pose, CliError> {
    let (path, index) = file_index(spec)?;
    let poses = poses_from_json(info, &read_pose_json(&path)?)?;
    poses
        .into_iter()
        .nth(index)
        .ok_or_else(|| CliError::Usage(format!("{}: no pose {index}", path.display())))
}

/// An Interpolate endpoint from Pose JSON or from `vips invert` latents JSON.
fn endpoint_at(info: &pb::RigInfo, spec: &str) -> Result<pb::Endpoint, CliError> {
    let (path, index) = file_index(spec)?;
    let v: serde_json::Value = serde_json::from_slice(&read(&path)?)
        .map_err(|e| CliError::Usage(format!("{}: not JSON: {e}", path.display())))?;
    if let Some(latents) = v.get("latents") {
        let latent: Vec<f32> = latents
            .get(index)
            .cloned()
            .map(serde_json::from_value)
            .transpose()
            .map_err(|e| CliError::Usage(format!("{}: latent {index}: {e}", path.display())))?
            .ok_or_else(|| CliError::Usage(format!("{}: no latent {index}", path.display())))?;
        return Ok(pb::Endpoint {
            value: Some(pb::endpoint::Value::Latent(pb::Latent { values: latent })),
        });
    }
    Ok(pb::Endpoint {
        value: Some(pb::endpoint::Value::Pose(pose_at(info, spec)?)),
    })
}

/// A joint by index or name.
fn joint(info: &pb::RigInfo, s: &str) -> Result<u32, CliError> {
    if let Ok(i) = s.parse::<u32>() {
        return Ok(i);
    }
    info.joints
        .iter()
        .position(|j| j.name == s)
        .map(|i| i as u32)
        .ok_or_else(|| CliError::Usage(format!("no joint named `{s}`")))
}

/// Parses `JOINT=x,y,z[@weight]`.
/// Parses `JOINT=x,y,z[@weight]` (absolute target) or `JOINT+=dx,dy,dz[@weight]` (offset from
/// the joint's rest position).
fn handle(info: &pb::RigInfo, s: &str) -> Result<pb::Handle, CliError> {
    let bad = || {
        CliError::Usage(format!(
            "--handle `{s}`: expected JOINT=x,y,z or JOINT+=dx,dy,dz, optionally @weight"
        ))
    };
    let (j, rest) = s.split_once('=').ok_or_else(bad)?;
    let (j, relative) = match j.strip_suffix('+') {
        Some(j) => (j, true),
        None => (j, false),
    };
    let (xyz, weight) = match rest.split_once('@') {
        Some((xyz, w)) => (xyz, Some(w.trim().parse::<f32>().map_err(|_| bad())?)),
        None => (rest, None),
    };
    let v: Vec<f32> = xyz
        .split(',')
        .map(|c| c.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    let [x, y, z] = v[..] else { return Err(bad()) };
    let joint = joint(info, j.trim())?;
    let base = if relative {
        info.joints
            .get(joint as usize)
            .and_then(|j| j.rest_position)
            .ok_or_else(|| CliError::Usage(format!("--handle `{s}`: no joint {joint}")))?
    } else {
        pb::Vec3::default()
    };
    Ok(pb::Handle {
        joint,
        target: Some(pb::Vec3 {
            x: base.x + x,
            y: base.y + y,
            z: base.z + z,
        }),
        weight,
    })
}

fn sampler(s: SamplerArg) -> i32 {
    match s {
        SamplerArg::Ddpm => pb::Sampler::Ddpm as i32,
        SamplerArg::Ddim => pb::Sampler::Ddim as i32,
    }
}

async fn connect(c: &ConnArgs) -> Result<Client, CliError> {
    let tls = match (&c.ca_cert, &c.tls_domain) {
        (None, None) => None,
        (ca, domain) => Some(TlsOptions {
            ca_pem: ca.as_deref().map(read).transpose()?,
            domain: domain.clone(),
        }),
    };
    Ok(Client::connect(ConnectOptions {
        endpoint: c.endpoint.clone(),
        timeout: c.timeout,
        connect_timeout: Duration::from_secs(5),
        tls,
        token: c.token.clone(),
    })
    .await?)
}

async fn upload(client: &Client, rig: &Path) -> Result<pb::RigInfo, CliError> {
    Ok(client.upload_glb(read(rig)?).await?)
}

fn rig_info_json(info: &pb::RigInfo) -> serde_json::Value {
    json!({
        "rig_id": info.rig_id,
        "name": info.name,
        "node_count": info.node_count,
        "vertex_count": info.vertex_count,
        "joints": info.joints.iter().map(|j| json!({
            "node": j.node, "name": j.name, "parent": j.parent_node, "is_node": j.is_node,
        })).collect::<Vec<_>>(),
        "dropped_joints": info.dropped_joints,
        "warnings": info.warnings.iter().map(|w| json!({"code": w.code, "message": w.message})).collect::<Vec<_>>(),
    })
}

fn service_info_json(i: &pb::ServiceInfo) -> serde_json::Value {
    let m = i.model.clone().unwrap_or_default();
    let l = i.limits.unwrap_or_default();
    let d = i.defaults.unwrap_or_default();
    json!({
        "server_version": i.server_version,
        "model": {"name": m.name, "version": m.version, "diffusion_steps": m.diffusion_steps,
                  "sigma_p": m.sigma_p, "train_steps": m.train_steps,
                  "reads_joint_names": m.reads_joint_names},
        "limits": {"max_count": l.max_count, "max_stream_count": l.max_stream_count,
                   "max_steps": l.max_steps, "max_nodes": l.max_nodes, "max_joints": l.max_joints,
                   "max_vertices": l.max_vertices, "max_frames": l.max_frames,
                   "max_handles": l.max_handles, "max_invert_poses": l.max_invert_poses,
                   "max_message_bytes": l.max_message_bytes, "max_deadline_ms": l.max_deadline_ms,
                   "max_in_flight": l.max_in_flight, "max_output_values": l.max_output_values},
        "defaults": {"count": d.count, "sampler": pb::Sampler::try_from(d.sampler).map(|s| s.as_str_name()).unwrap_or("?"),
                     "ddim_steps": d.ddim_steps, "invert_steps": d.invert_steps, "edit_steps": d.edit_steps,
                     "edit_strength": d.edit_strength, "frames": d.frames, "chunk_size": d.chunk_size,
                     "bone_guidance": d.bone_guidance, "ddim_eta": d.ddim_eta,
                     "ddim_plan_shift": d.ddim_plan_shift},
    })
}

/// Samples `count` poses, through SampleStream when the count is over the unary limit.
async fn sample_poses(client: &Client, req: pb::SampleRequest) -> Result<pb::PoseSet, CliError> {
    let max = client.info().await?.limits.unwrap_or_default().max_count;
    if req.count <= max {
        return Ok(client.sample(req).await?.poses.unwrap_or_default());
    }
    if req.output.as_ref().is_some_and(|o| o.glb) {
        return Err(CliError::Usage(format!(
            "--format glb takes at most {max} poses per file (the server's per-request limit)"
        )));
    }
    let mut stream = client.sample_stream(req).await?;
    let mut set = pb::PoseSet::default();
    while let Some(chunk) = stream.message().await.map_err(ClientError::from)? {
        set.poses.extend(chunk.poses.unwrap_or_default().poses);
    }
    Ok(set)
}

/// Runs the CLI; returns the process exit code.
pub async fn run(cli: Cli) -> Result<i32, CliError> {
    let conn = &cli.conn;
    match cli.command {
        Command::ExampleRig {
            creature,
            seed,
            out,
        } => {
            write(&out, &example_rig(creature, seed)?)?;
        }
        Command::Sample(a) => {
            let client = connect(conn).await?;
            let info = upload(&client, &a.rig.rig).await?;
            let set = sample_poses(
                &client,
                pb::SampleRequest {
                    rig: rig_id(&info.rig_id),
                    count: a.count,
                    seed: a.seed,
                    sampler: sampler(a.sampler),
                    steps: a.steps,
                    eta: a.eta,
                    output: output_options(&a.out),
                    chunk_size: 0,
                    bone_guidance: a.bone_guidance,
                    plan_shift: a.plan_shift,
                },
            )
            .await?;
            write_poses(&info, Some(set), &a.out)?;
        }
        Command::Edit(a) => {
            let client = connect(conn).await?;
            let info = upload(&client, &a.rig.rig).await?;
            let handles = a
                .handles
                .iter()
                .map(|h| handle(&info, h))
                .collect::<Result<_, _>>()?;
            let pins = a
                .pins
                .iter()
                .map(|p| joint(&info, p))
                .collect::<Result<_, _>>()?;
            let start = a.start.as_deref().map(|s| pose_at(&info, s)).transpose()?;
            let r = client
                .project_edit(pb::ProjectEditRequest {
                    rig: rig_id(&info.rig_id),
                    handles,
                    pins,
                    start,
                    strength: a.strength,
                    steps: a.steps,
                    count: a.count,
                    seed: a.seed,
                    output: output_options(&a.out),
                })
                .await?;
            for (i, res) in r.residuals.iter().enumerate() {
                eprintln!("pose {i}: handle residuals {:?}", res.residuals);
            }
            write_poses(&info, r.poses, &a.out)?;
        }
        Command::Invert(a) => {
            let client = connect(conn).await?;
            let info = upload(&client, &a.rig.rig).await?;
            let poses = poses_from_json(&info, &read_pose_json(&a.poses)?)?;
            let r = client
                .invert(pb::InvertRequest {
                    rig: rig_id(&info.rig_id),
                    poses,
                    steps: a.steps,
                })
                .await?;
            let latents: Vec<&Vec<f32>> = r.latents.iter().map(|l| &l.values).collect();
            write(
                &a.out,
                &to_json(
                    &json!({"latents": latents, "reconstruction_error": r.reconstruction_error}),
                )?,
            )?;
        }
        Command::Interpolate(a) => {
            let client = connect(conn).await?;
            let info = upload(&client, &a.rig.rig).await?;
            let r = client
                .interpolate(pb::InterpolateRequest {
                    rig: rig_id(&info.rig_id),
                    from: Some(endpoint_at(&info, &a.from)?),
                    to: Some(endpoint_at(&info, &a.to)?),
                    frames: a.frames,
                    steps: a.steps,
                    output: output_options(&a.out),
                })
                .await?;
            write_poses(&info, r.poses, &a.out)?;
        }
        Command::Info => {
            let client = connect(conn).await?;
            let i = client.info().await?;
            write(Path::new("-"), &to_json(&service_info_json(&i))?)?;
        }
        Command::Upload(a) => {
            let client = connect(conn).await?;
            let info = upload(&client, &a.rig).await?;
            write(Path::new("-"), &to_json(&rig_info_json(&info))?)?;
        }
        Command::Health { service } => {
            let client = connect(conn).await?;
            let status = client.health(&service).await?;
            println!("{}", status.as_str_name());
            if status != tonic_health::pb::health_check_response::ServingStatus::Serving {
                return Ok(1);
            }
        }
        Command::LoadTest(a) => {
            let client = connect(conn).await?;
            let report = load_test(&client, a).await?;
            return Ok(report);
        }
    }
    Ok(0)
}

async fn load_test(client: &Client, a: LoadTestArgs) -> Result<i32, CliError> {
    let bytes = match &a.rig {
        Some(p) => read(p)?,
        None => example_rig(Creature::Biped, 0)?,
    };
    let info = client.upload_glb(bytes).await?;
    let mix = loadtest::parse_mix(&a.mix).map_err(CliError::Usage)?;
    let mode = match a.rate {
        Some(rate) => Mode::Open {
            rate,
            max_outstanding: a.max_outstanding,
        },
        None => Mode::Closed {
            concurrency: a.concurrency,
        },
    };
    let shapes = Shapes {
        count: a.count,
        ddpm: a.sampler == SamplerArg::Ddpm,
        steps: a.steps,
        frames: a.frames,
        bone_guidance: a.bone_guidance,
    };
    let mut test = LoadTest {
        mode,
        stop: Stop {
            duration: None,
            requests: Some(a.warmup),
        },
        mix,
        shapes,
        rig: info,
        server_pid: None,
    };
    if a.warmup > 0 {
        test.run(client).await?;
    }
    test.stop = Stop {
        duration: a.duration,
        requests: a.requests,
    };
    test.server_pid = a.server_pid;
    let report = test.run(client).await?;
    let json = to_json(&report)?;
    if let Some(p) = &a.json_out {
        write(p, &json)?;
    }
    match a.format {
        ReportFormat::Text => print!("{}", report.text()),
        ReportFormat::Json => write(Path::new("-"), &json)?,
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> pb::RigInfo {
        pb::RigInfo {
            joints: vec![
                pb::JointInfo {
                    name: "Hips".into(),
                    ..Default::default()
                },
                pb::JointInfo {
                    name: "Head".into(),
                    node: 3,
                    rest_position: Some(pb::Vec3 {
                        x: 1.0,
                        y: 2.0,
                        z: 0.0,
                    }),
                    ..Default::default()
                },
            ],
            ..Default::default()
        }
    }

    #[test]
    fn handles_parse_by_index_or_name() {
        let h = handle(&info(), "Head=1,2,3@0.5").unwrap();
        assert_eq!(h.joint, 1);
        assert_eq!(h.target.unwrap().z, 3.0);
        assert_eq!(h.weight, Some(0.5));
        assert_eq!(handle(&info(), "0=1,2,3").unwrap().joint, 0);
        assert!(handle(&info(), "Tail=1,2,3").is_err());
        assert!(handle(&info(), "Head=1,2").is_err());
        let r = handle(&info(), "Head+=0,0.5,0").unwrap().target.unwrap();
        assert_eq!((r.x, r.y, r.z), (1.0, 2.5, 0.0));
    }

    /// The committed example rig of the README quickstart imports.
    #[test]
    fn example_asset_is_a_rig() {
        let bytes = include_bytes!("../assets/biped.glb");
        let opts = models::rig::import::ImportOptions::default();
        let rig = models::rig::import::import_rig(bytes, "biped", &opts).unwrap();
        assert!(rig.joints.iter().any(|j| j.name == "hand_L"));
    }

    #[test]
    fn file_index_splits_only_numeric_suffixes() {
        assert_eq!(
            file_index("a.json:3").unwrap(),
            (PathBuf::from("a.json"), 3)
        );
        assert_eq!(file_index("a.json").unwrap(), (PathBuf::from("a.json"), 0));
        assert_eq!(
            file_index("c:x.json").unwrap(),
            (PathBuf::from("c:x.json"), 0)
        );
    }
}
