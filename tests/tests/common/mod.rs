//! Shared helpers: start the real server in-process on an ephemeral port and connect the client
//! crate to it. Inputs are procedural rigs built by the project's own code.

#![allow(dead_code)]

use std::time::Duration;

/// Draco test files, shared with the models crate's import tests.
#[path = "../../../models/tests/import_util/draco.rs"]
pub mod draco;

use client::{Client, ConnectOptions, pb};
use models::rig::procedural::{self, Creature};
use server::config::Config;
use server::run::{self, ServerHandle};

/// A small, fast configuration for tests.
pub fn config() -> Config {
    let mut c = Config::for_tests();
    c.warmup_count = 1;
    c.warmup_steps = 1;
    c.max_deadline = Duration::from_secs(60);
    c.drain_timeout = Duration::from_secs(20);
    c
}

/// Starts a server and waits until health reports SERVING.
pub async fn start(config: Config) -> (ServerHandle, Client) {
    let handle = run::start(config).await.expect("server starts");
    let client = connect(&handle, None).await;
    wait_serving(&client).await;
    (handle, client)
}

/// Connects the client crate to a running server.
pub async fn connect(handle: &ServerHandle, token: Option<&str>) -> Client {
    let mut opts = ConnectOptions::new(format!("http://{}", handle.addr));
    opts.token = token.map(str::to_string);
    Client::connect(opts).await.expect("client connects")
}

/// Polls health until SERVING (30 s at most).
pub async fn wait_serving(client: &Client) {
    use tonic_health::pb::health_check_response::ServingStatus;
    let start = std::time::Instant::now();
    loop {
        if let Ok(ServingStatus::Serving) = client.health("").await {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "server never became SERVING"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The procedural biped as GLB.
pub fn biped() -> Vec<u8> {
    procedural::glb(Creature::Biped, 0).expect("biped GLB")
}

/// The procedural snake as GLB.
/// The biped with its mesh Draco-compressed (positions quantised to 14 bits).
pub fn draco_biped() -> Vec<u8> {
    draco::dracoify(&biped(), Some(14))
}

pub fn snake() -> Vec<u8> {
    procedural::glb(Creature::Snake, 1).expect("snake GLB")
}

/// A Sample request by rig id.
pub fn sample_req(rig: &str, count: u32, seed: u64, steps: u32) -> pb::SampleRequest {
    pb::SampleRequest {
        rig: client::rig_id(rig),
        count,
        seed,
        sampler: pb::Sampler::Ddim as i32,
        steps,
        eta: Some(0.0),
        output: None,
        chunk_size: 0,
        bone_guidance: None,
        plan_shift: None,
    }
}

/// The rest pose of a rig as the service reports it.
pub fn rest_pose(info: &pb::RigInfo) -> pb::Pose {
    pb::Pose {
        positions: info
            .joints
            .iter()
            .map(|j| j.rest_position.unwrap_or_default())
            .collect(),
    }
}

/// The diagonal of a pose's bounding box (the scale of a rig).
pub fn bbox_diagonal(pose: &pb::Pose) -> f32 {
    let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
    for p in &pose.positions {
        for (k, v) in [p.x, p.y, p.z].into_iter().enumerate() {
            lo[k] = lo[k].min(v);
            hi[k] = hi[k].max(v);
        }
    }
    (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f32>().sqrt()
}

/// Index of the first model node (the hips in the procedural rigs).
pub fn first_node(info: &pb::RigInfo) -> u32 {
    info.joints
        .iter()
        .position(|j| j.is_node)
        .expect("the rig has model nodes") as u32
}

/// Index of the last model node (a leaf in the procedural rigs).
pub fn last_node(info: &pb::RigInfo) -> u32 {
    info.joints
        .iter()
        .rposition(|j| j.is_node)
        .expect("the rig has model nodes") as u32
}

/// Largest coordinate difference between two pose sets' positions.
pub fn max_diff(a: &pb::PoseSet, b: &pb::PoseSet) -> f32 {
    assert_eq!(a.poses.len(), b.poses.len());
    a.poses
        .iter()
        .zip(&b.poses)
        .flat_map(|(p, q)| {
            assert_eq!(p.positions.len(), q.positions.len());
            p.positions.iter().zip(&q.positions).map(|(u, v)| {
                (u.x - v.x)
                    .abs()
                    .max((u.y - v.y).abs())
                    .max((u.z - v.z).abs())
            })
        })
        .fold(0.0, f32::max)
}

/// The gRPC code of a client error.
pub fn code(e: &client::ClientError) -> tonic::Code {
    e.code()
        .unwrap_or_else(|| panic!("expected a status, got {e}"))
}

/// The message of a client error's status.
pub fn message(e: &client::ClientError) -> String {
    match e {
        client::ClientError::Status(s) => s.message().to_string(),
        other => panic!("expected a status, got {other}"),
    }
}

/// A structured node.
pub fn bone(name: &str, parent: Option<u32>, p: [f32; 3]) -> pb::StructuredNode {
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

/// A skeleton-only structured rig: a root and one child bone.
pub fn two_bones() -> pb::StructuredRig {
    pb::StructuredRig {
        nodes: vec![
            bone("root", None, [0.0, 0.0, 0.0]),
            bone("tip", Some(0), [0.0, 1.0, 0.0]),
        ],
        mesh: None,
    }
}

/// Polls `cond` every few milliseconds until it holds; fails the test after `secs` seconds.
pub async fn wait_until(what: &str, secs: u64, cond: impl Fn() -> bool) {
    let start = std::time::Instant::now();
    while !cond() {
        assert!(
            start.elapsed() < Duration::from_secs(secs),
            "timed out: {what}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}
