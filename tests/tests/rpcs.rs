//! Every RPC through the client crate against the real server and model.

mod common;

use client::pb;
use common::*;
use futures::StreamExt;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_round_trips() {
    let (server, client) = start(config()).await;

    let info = client.upload_glb(biped()).await.expect("upload");
    assert_eq!(info.rig_id.len(), 64);
    assert!(info.joints.len() > 3, "{} joints", info.joints.len());
    assert_eq!(
        info.node_count as usize,
        info.joints.iter().filter(|j| j.is_node).count()
    );
    assert!(info.vertex_count > 0);
    let n = info.joints.len();
    // Parents precede children and name real joints.
    for (i, j) in info.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            assert!((p as usize) < i);
            assert_eq!(j.parent_node, Some(info.joints[p as usize].node));
        }
    }
    let again = client.upload_glb(biped()).await.expect("second upload");
    assert_eq!(again.rig_id, info.rig_id, "content-addressed ids");

    let svc = client.info().await.expect("info");
    let limits = svc.limits.expect("limits");
    assert!(limits.max_count >= 2 && limits.max_steps >= 4);
    let model = svc.model.expect("model");
    assert!(!model.name.is_empty());
    let default = models::pose_space::PoseSpace::load_default().expect("default model");
    assert_eq!(model.reads_joint_names, default.meta().name_features);
    let defaults = svc.defaults.expect("defaults");
    assert_eq!(
        defaults.bone_guidance,
        models::pose_space::DEFAULT_BONE_GUIDANCE
    );
    // The DDIM η default comes from the weights' card, and an unset η samples with it.
    assert_eq!(defaults.ddim_eta, default.meta().ddim_eta);
    let mut unset = sample_req(&info.rig_id, 2, 5, 4);
    unset.eta = None;
    let mut named = sample_req(&info.rig_id, 2, 5, 4);
    named.eta = Some(defaults.ddim_eta);
    let (unset, named) = (client.sample(unset).await, client.sample(named).await);
    assert_eq!(
        unset.expect("unset eta").poses,
        named.expect("the default eta").poses,
        "an unset eta is the default eta"
    );
    // So does the DDIM plan shift; naming another one changes the poses.
    assert_eq!(defaults.ddim_plan_shift, default.meta().ddim_plan_shift);
    let unset = client.sample(sample_req(&info.rig_id, 2, 5, 4)).await;
    let mut named = sample_req(&info.rig_id, 2, 5, 4);
    named.plan_shift = Some(defaults.ddim_plan_shift);
    let mut other = sample_req(&info.rig_id, 2, 5, 4);
    other.plan_shift = Some(if defaults.ddim_plan_shift == 1.0 {
        0.5
    } else {
        1.0
    });
    let (named, other) = (client.sample(named).await, client.sample(other).await);
    let unset = unset.expect("unset plan shift").poses;
    assert_eq!(unset, named.expect("the default plan shift").poses);
    assert_ne!(unset, other.expect("another plan shift").poses);

    // The bone-length guidance reaches the model: switching it off changes the poses.
    let guided = client.sample(sample_req(&info.rig_id, 2, 3, 4)).await;
    let mut plain = sample_req(&info.rig_id, 2, 3, 4);
    plain.bone_guidance = Some(0.0);
    let plain = client.sample(plain).await;
    assert_ne!(
        guided.expect("guided sample").poses,
        plain.expect("plain sample").poses
    );

    // Sample with every output.
    let mut req = sample_req(&info.rig_id, 2, 11, 4);
    req.output = Some(pb::OutputOptions {
        positions: true,
        bone_exact: false,
        local_trs: true,
        skinned_vertices: true,
        glb: true,
        glb_fps: 24.0,
    });
    let s = client.sample(req.clone()).await.expect("sample");
    assert_eq!(s.rig_id, info.rig_id);
    let set = s.poses.expect("poses");
    assert_eq!(set.poses.len(), 2);
    for p in &set.poses {
        assert_eq!(p.positions.len(), n);
        assert_eq!(p.local.len(), n);
        assert_eq!(p.vertices.len(), info.vertex_count as usize * 3);
        assert!(
            p.positions
                .iter()
                .all(|v| v.x.is_finite() && v.y.is_finite() && v.z.is_finite())
        );
    }
    assert_eq!(&set.glb[..4], b"glTF", "an animated GLB comes back");
    // The GLB is a rig again: the service accepts its own output.
    let round = client
        .upload_glb(set.glb.clone())
        .await
        .expect("exported GLB re-imports");
    assert_eq!(round.joints.len(), n);

    // Same seed, same poses; another seed, other poses.
    let same = client
        .sample(req.clone())
        .await
        .expect("sample again")
        .poses
        .expect("poses");
    assert!(max_diff(&set, &same) < 1e-4);
    req.seed = 12;
    let other = client
        .sample(req)
        .await
        .expect("sample other")
        .poses
        .expect("poses");
    assert!(
        max_diff(&set, &other) > 1e-4,
        "a different seed gives different poses"
    );

    // Bone-exact positions keep rest bone lengths below the root nodes.
    let mut exact = sample_req(&info.rig_id, 1, 3, 4);
    exact.output = Some(pb::OutputOptions {
        positions: true,
        bone_exact: true,
        ..Default::default()
    });
    let e = client
        .sample(exact)
        .await
        .expect("bone exact")
        .poses
        .expect("poses");
    let pose = &e.poses[0].positions;
    for (i, j) in info.joints.iter().enumerate() {
        let Some(p) = j.parent else { continue };
        // A root model node under an unweighted joint is placed freely (DESIGN.md §2).
        if j.is_node && !info.joints[p as usize].is_node {
            continue;
        }
        let (a, b) = (
            j.rest_position.unwrap(),
            info.joints[p as usize].rest_position.unwrap(),
        );
        let rest = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt();
        let (u, v) = (&pose[i], &pose[p as usize]);
        let posed = ((u.x - v.x).powi(2) + (u.y - v.y).powi(2) + (u.z - v.z).powi(2)).sqrt();
        assert!(
            (posed - rest).abs() <= 1e-3 * rest.max(1.0),
            "bone {i}: {posed} vs rest {rest}"
        );
    }

    // Invert two poses.
    let poses: Vec<pb::Pose> = set
        .poses
        .iter()
        .map(|p| pb::Pose {
            positions: p.positions.clone(),
        })
        .collect();
    let inv = client
        .invert(pb::InvertRequest {
            rig: client::rig_id(&info.rig_id),
            poses: poses.clone(),
            steps: 4,
        })
        .await
        .expect("invert");
    assert_eq!(inv.latents.len(), 2);
    assert_eq!(inv.reconstruction_error.len(), 2);
    assert!(
        inv.reconstruction_error
            .iter()
            .all(|e| e.is_finite() && *e >= 0.0)
    );
    assert!(inv.latents.iter().all(|l| !l.values.is_empty()));

    // Interpolate from a latent to a pose.
    let interp = client
        .interpolate(pb::InterpolateRequest {
            rig: client::rig_id(&info.rig_id),
            from: Some(pb::Endpoint {
                value: Some(pb::endpoint::Value::Latent(inv.latents[0].clone())),
            }),
            to: Some(pb::Endpoint {
                value: Some(pb::endpoint::Value::Pose(poses[1].clone())),
            }),
            frames: 3,
            steps: 4,
            output: None,
        })
        .await
        .expect("interpolate");
    let frames = interp.poses.expect("frames");
    assert_eq!(frames.poses.len(), 3);
    assert!(frames.poses.iter().all(|p| p.positions.len() == n));

    // ProjectEdit: one handle, one pin.
    let joint = last_node(&info);
    let rest = rest_pose(&info);
    let mut target = rest.positions[joint as usize];
    target.y += 0.05;
    let edit = client
        .project_edit(pb::ProjectEditRequest {
            rig: client::rig_id(&info.rig_id),
            handles: vec![pb::Handle {
                joint,
                target: Some(target),
                weight: None,
            }],
            pins: vec![first_node(&info)],
            start: Some(rest),
            strength: None,
            steps: 4,
            count: 2,
            seed: 5,
            output: None,
        })
        .await
        .expect("edit");
    assert_eq!(edit.poses.expect("poses").poses.len(), 2);
    assert_eq!(edit.residuals.len(), 2);
    assert!(
        edit.residuals
            .iter()
            .all(|r| r.residuals.len() == 1 && r.residuals[0].is_finite())
    );

    // Without a start pose the edit starts from rest: it moves the handle's joint towards its
    // target, its alternatives differ, and the same seed repeats exactly.
    let offset = 0.15 * bbox_diagonal(&rest_pose(&info));
    let mut target = rest_pose(&info).positions[joint as usize];
    target.y += offset;
    let edit_req = pb::ProjectEditRequest {
        rig: client::rig_id(&info.rig_id),
        handles: vec![pb::Handle {
            joint,
            target: Some(target),
            weight: None,
        }],
        pins: vec![],
        start: None,
        strength: None,
        steps: 10,
        count: 2,
        seed: 9,
        output: None,
    };
    let a = client.project_edit(edit_req.clone()).await.expect("edit");
    let b = client.project_edit(edit_req).await.expect("edit again");
    let (pa, pb_) = (a.poses.expect("poses"), b.poses.expect("poses"));
    assert_eq!(max_diff(&pa, &pb_), 0.0, "same seed, same edit");
    for r in &a.residuals {
        assert!(
            r.residuals[0] < 0.6 * offset,
            "the handle moved too little: residual {} of {offset}",
            r.residuals[0]
        );
    }
    let (p0, p1) = (&pa.poses[0].positions, &pa.poses[1].positions);
    let spread = p0
        .iter()
        .zip(p1)
        .map(|(u, v)| (u.x - v.x).abs() + (u.y - v.y).abs() + (u.z - v.z).abs())
        .fold(0.0f32, f32::max);
    assert!(spread > 1e-4, "alternative solutions are identical");

    // SampleStream: chunk i is exactly Sample(count = chunk length, seed = seed + i).
    let mut sreq = sample_req(&info.rig_id, 5, 40, 3);
    sreq.chunk_size = 2;
    let chunks: Vec<pb::SampleChunk> = client
        .sample_stream(sreq)
        .await
        .expect("stream")
        .map(|c| c.expect("chunk"))
        .collect()
        .await;
    assert_eq!(
        chunks.iter().map(|c| c.offset).collect::<Vec<_>>(),
        [0, 2, 4]
    );
    for (i, c) in chunks.iter().enumerate() {
        let len = c.poses.as_ref().expect("poses").poses.len() as u32;
        assert_eq!(len, if i < 2 { 2 } else { 1 });
        let unary = client
            .sample(sample_req(&info.rig_id, len, 40 + i as u64, 3))
            .await
            .expect("unary")
            .poses
            .expect("poses");
        assert!(
            max_diff(c.poses.as_ref().unwrap(), &unary) < 1e-4,
            "chunk {i}"
        );
    }

    // Inline GLB instead of an id.
    let mut inline = sample_req(&info.rig_id, 1, 1, 2);
    inline.rig = Some(pb::RigRef {
        rig: Some(pb::rig_ref::Rig::Glb(snake())),
    });
    let s = client.sample(inline).await.expect("inline glb");
    assert_ne!(s.rig_id, info.rig_id);

    server.shutdown().await.expect("clean shutdown");
}

/// A structured skeleton (nodes, parents, rest positions, optional mesh) built from the
/// procedural biped uploads and samples like a GLB rig.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn structured_rig_uploads_and_samples() {
    let (server, client) = start(config()).await;
    let rig = models::rig::procedural::build(models::rig::procedural::Creature::Biped, 0).rig;
    let v = |p: glam::Vec3| pb::Vec3 {
        x: p.x,
        y: p.y,
        z: p.z,
    };
    // Reverse the node order: the server must sort parents before children itself.
    let n = rig.joints.len();
    let rev = |i: usize| (n - 1 - i) as u32;
    let mut nodes = vec![pb::StructuredNode::default(); n];
    for (i, j) in rig.joints.iter().enumerate() {
        nodes[rev(i) as usize] = pb::StructuredNode {
            name: j.name.clone(),
            parent: j.parent.map(rev),
            rest_position: Some(v(j.rest_position())),
        };
    }
    let mesh = rig.mesh.as_ref().map(|m| pb::StructuredMesh {
        positions: m.positions.iter().map(|p| v(*p)).collect(),
        indices: m.triangles.iter().flatten().copied().collect(),
        weights: (0..m.influences.vertex_count())
            .map(|vtx| {
                let (nodes, weights): (Vec<u32>, Vec<f32>) =
                    m.influences.of(vtx).map(|(j, w)| (rev(j), w)).unzip();
                pb::VertexWeights { nodes, weights }
            })
            .collect(),
    });
    let structured = pb::StructuredRig { nodes, mesh };
    let info = client
        .upload_structured(structured.clone())
        .await
        .expect("structured upload");
    assert_eq!(info.joints.len(), n);
    assert_eq!(info.node_count as usize, rig.nodes.len());
    let names: Vec<&str> = info.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names[0], rig.joints[0].name, "roots first");
    let again = client.upload_structured(structured).await.expect("again");
    assert_eq!(again.rig_id, info.rig_id);

    let mut req = sample_req(&info.rig_id, 2, 1, 3);
    req.output = Some(pb::OutputOptions {
        positions: true,
        skinned_vertices: true,
        ..Default::default()
    });
    let s = client
        .sample(req)
        .await
        .expect("sample structured")
        .poses
        .expect("poses");
    assert_eq!(s.poses.len(), 2);
    assert_eq!(s.poses[0].positions.len(), n);
    assert_eq!(s.poses[0].vertices.len(), info.vertex_count as usize * 3);

    // Skeleton only: every node is a model node.
    let bones = two_bones();
    let info = client
        .upload_structured(bones)
        .await
        .expect("skeleton only");
    assert_eq!(info.node_count, 2);
    assert!(info.dropped_joints.is_empty());
    server.shutdown().await.expect("shutdown");
}

/// A Draco-compressed GLB (`KHR_draco_mesh_compression`, as gltf-transform or Blender export
/// it) uploads to the same rig as the plain file and samples; a damaged stream is refused by
/// name and the server goes on serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn draco_rigs_upload_and_sample() {
    let (server, client) = start(config()).await;
    let plain = client.upload_glb(biped()).await.expect("plain upload");
    let draco = client
        .upload_glb(draco_biped())
        .await
        .expect("Draco upload");
    assert_ne!(draco.rig_id, plain.rig_id, "other bytes, other id");
    assert_eq!(draco.node_count, plain.node_count);
    let names =
        |i: &pb::RigInfo| -> Vec<String> { i.joints.iter().map(|j| j.name.clone()).collect() };
    assert_eq!(names(&draco), names(&plain));
    assert!(draco.vertex_count > 0);
    let s = client
        .sample(sample_req(&draco.rig_id, 2, 5, 4))
        .await
        .expect("sample the Draco rig")
        .poses
        .expect("poses");
    assert_eq!(s.poses.len(), 2);

    // The stream cut to 8 bytes.
    let parts = models::rig::glb::read_glb(&draco_biped()).unwrap();
    let mut doc = parts.json;
    let ext = &doc["meshes"][0]["primitives"][0]["extensions"]["KHR_draco_mesh_compression"];
    let view = ext["bufferView"].as_u64().unwrap() as usize;
    doc["bufferViews"][view]["byteLength"] = serde_json::json!(8);
    let bad = models::rig::glb::write_glb(&doc, &parts.bin.unwrap()).unwrap();
    let e = client.upload_glb(bad).await.expect_err("a cut stream");
    assert_eq!(code(&e), tonic::Code::InvalidArgument);
    assert!(
        message(&e).contains("KHR_draco_mesh_compression"),
        "{}",
        message(&e)
    );
    client
        .sample(sample_req(&draco.rig_id, 1, 6, 4))
        .await
        .expect("still serving");
    server.shutdown().await.expect("shutdown");
}

/// Reflection lists the service; metrics count requests by RPC and code.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_and_metrics() {
    let mut cfg = config();
    cfg.metrics_listen = server::config::OptionalAddr(Some("127.0.0.1:0".parse().unwrap()));
    let (server, client) = start(cfg).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    client
        .sample(sample_req(&info.rig_id, 1, 0, 2))
        .await
        .expect("sample");
    let _ = client.sample(sample_req(&"f".repeat(64), 1, 0, 2)).await;

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr))
        .expect("endpoint")
        .connect()
        .await
        .expect("reflection connects");
    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = refl
        .server_reflection_info(futures::stream::iter([req]))
        .await
        .expect("reflection")
        .into_inner();
    let resp = stream
        .message()
        .await
        .expect("answer")
        .expect("one message");
    let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else {
        panic!("unexpected reflection answer {resp:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.iter().any(|n| n == "vips.v1.PoseSpace"), "{names:?}");
    assert!(
        names.iter().any(|n| n == "grpc.health.v1.Health"),
        "{names:?}"
    );

    let addr = server.metrics_addr.expect("metrics bound");
    let body = http_get(addr, "/metrics").await;
    assert!(
        body.contains("vips_requests_total{code=\"OK\",rpc=\"Sample\"} 1"),
        "{body}"
    );
    assert!(
        body.contains("vips_requests_total{code=\"NOT_FOUND\",rpc=\"Sample\"} 1"),
        "{body}"
    );
    assert!(
        body.contains("vips_rig_cache_total{event=\"miss\"} 1"),
        "{body}"
    );
    assert!(body.contains("vips_batch_rows_count"), "{body}");
    assert!(
        body.contains("vips_inference_duration_seconds_count"),
        "{body}"
    );
    assert!(body.contains("vips_queue_duration_seconds_count"), "{body}");
    server.shutdown().await.expect("shutdown");
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr)
        .await
        .expect("metrics connect");
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").as_bytes())
        .await
        .expect("write");
    let mut buf = String::new();
    s.read_to_string(&mut buf).await.expect("read");
    assert!(buf.starts_with("HTTP/1.1 200"), "{buf}");
    buf
}
