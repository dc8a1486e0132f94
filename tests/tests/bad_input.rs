//! Bad client input gets INVALID_ARGUMENT or NOT_FOUND with a message naming the field, and
//! the server keeps serving.

mod common;

use client::pb;
use common::*;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_name_their_field() {
    let (server, client) = start(config()).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    let limits = client.info().await.expect("info").limits.expect("limits");
    let rig = || client::rig_id(&info.rig_id);

    // Corrupt GLBs: garbage, a truncated file, a broken header.
    let glb = biped();
    for bad in [
        b"not a glb at all".to_vec(),
        glb[..glb.len() / 2].to_vec(),
        {
            let mut b = glb.clone();
            b[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
            b
        },
    ] {
        let e = client
            .upload_glb(bad)
            .await
            .expect_err("corrupt GLB refused");
        assert_eq!(code(&e), Code::InvalidArgument, "{e}");
        assert!(message(&e).starts_with("glb: "), "{e}");
    }
    // Inline corrupt GLB on Sample names the RigRef field.
    let mut inline = sample_req(&info.rig_id, 1, 0, 2);
    inline.rig = Some(pb::RigRef {
        rig: Some(pb::rig_ref::Rig::Glb(b"junk".to_vec())),
    });
    let e = client.sample(inline).await.expect_err("inline junk");
    assert_eq!(code(&e), Code::InvalidArgument);
    assert!(message(&e).starts_with("rig.glb: "), "{e}");

    // Unknown and malformed rig ids.
    let e = client
        .sample(sample_req(&"0".repeat(64), 1, 0, 2))
        .await
        .expect_err("unknown id");
    assert_eq!(code(&e), Code::NotFound);
    assert!(message(&e).starts_with("rig.rig_id: unknown rig id"), "{e}");
    let e = client
        .sample(sample_req("../../etc/passwd", 1, 0, 2))
        .await
        .expect_err("bad id");
    assert_eq!(code(&e), Code::InvalidArgument);
    assert!(message(&e).starts_with("rig.rig_id: "), "{e}");
    let mut no_rig = sample_req(&info.rig_id, 1, 0, 2);
    no_rig.rig = None;
    let e = client.sample(no_rig).await.expect_err("missing rig");
    assert_eq!(message(&e), "rig: missing: set rig_id or glb");

    // Count and steps over their limits; unknown sampler; bad eta.
    let e = client
        .sample(sample_req(&info.rig_id, limits.max_count + 1, 0, 2))
        .await
        .expect_err("count over limit");
    assert_eq!(code(&e), Code::InvalidArgument);
    assert!(message(&e).starts_with("count: "), "{e}");
    let e = client
        .sample(sample_req(&info.rig_id, 1, 0, limits.max_steps + 1))
        .await
        .expect_err("steps over limit");
    assert!(message(&e).starts_with("steps: "), "{e}");
    let mut r = sample_req(&info.rig_id, 1, 0, 2);
    r.sampler = 9;
    assert!(message(&client.sample(r).await.unwrap_err()).starts_with("sampler: "));
    let mut r = sample_req(&info.rig_id, 1, 0, 2);
    r.eta = Some(f32::NAN);
    assert!(message(&client.sample(r).await.unwrap_err()).starts_with("eta: "));
    for bad in [0.0, -2.0, f32::NAN, 50.0] {
        let mut r = sample_req(&info.rig_id, 1, 0, 2);
        r.plan_shift = Some(bad);
        let e = client.sample(r).await.expect_err("bad plan_shift");
        assert_eq!(code(&e), Code::InvalidArgument);
        assert!(message(&e).starts_with("plan_shift: "), "{e}");
    }
    for bad in [-1.0, f32::NAN, 1e6] {
        let mut r = sample_req(&info.rig_id, 1, 0, 2);
        r.bone_guidance = Some(bad);
        let e = client.sample(r).await.expect_err("bad bone_guidance");
        assert_eq!(code(&e), Code::InvalidArgument);
        assert!(message(&e).starts_with("bone_guidance: "), "{e}");
    }
    let mut r = sample_req(&info.rig_id, 1, 0, 2);
    r.output = Some(pb::OutputOptions {
        glb: true,
        glb_fps: -3.0,
        ..Default::default()
    });
    assert!(message(&client.sample(r).await.unwrap_err()).starts_with("output.glb_fps: "));

    // ProjectEdit: joint out of range, NaN target, bad pin, bad weight, no handles.
    let edit = |handles: Vec<pb::Handle>, pins: Vec<u32>| pb::ProjectEditRequest {
        rig: rig(),
        handles,
        pins,
        start: None,
        strength: None,
        steps: 2,
        count: 1,
        seed: 0,
        output: None,
    };
    let h = |joint: u32, x: f32| pb::Handle {
        joint,
        target: Some(pb::Vec3 { x, y: 0.0, z: 0.0 }),
        weight: None,
    };
    let n = info.joints.len() as u32;
    let e = client
        .project_edit(edit(vec![h(0, 0.0), h(1, 0.0), h(n + 5, 0.0)], vec![]))
        .await
        .expect_err("joint out of range");
    assert_eq!(code(&e), Code::InvalidArgument);
    assert_eq!(
        message(&e),
        format!(
            "handles[2].joint: {} out of range (the rig has {n} joints)",
            n + 5
        )
    );
    let e = client
        .project_edit(edit(vec![h(0, 0.0), h(1, 0.0), h(1, f32::NAN)], vec![]))
        .await
        .expect_err("NaN target");
    assert_eq!(message(&e), "handles[2].target.x: not finite");
    let e = client
        .project_edit(edit(vec![h(0, 0.0)], vec![0, n]))
        .await
        .expect_err("bad pin");
    assert!(message(&e).starts_with("pins[1]: "), "{e}");
    let mut weighted = h(0, 0.0);
    weighted.weight = Some(f32::INFINITY);
    let e = client
        .project_edit(edit(vec![weighted], vec![]))
        .await
        .expect_err("bad weight");
    assert!(message(&e).starts_with("handles[0].weight: "), "{e}");
    let e = client
        .project_edit(edit(vec![], vec![]))
        .await
        .expect_err("no handles");
    assert!(message(&e).starts_with("handles: "), "{e}");

    // Invert: wrong pose length, NaN position, no poses.
    let mut short = rest_pose(&info);
    short.positions.pop();
    let inv = |poses: Vec<pb::Pose>| pb::InvertRequest {
        rig: rig(),
        poses,
        steps: 2,
    };
    let e = client
        .invert(inv(vec![rest_pose(&info), short]))
        .await
        .expect_err("short pose");
    assert!(message(&e).starts_with("poses[1].positions: has "), "{e}");
    let mut nan = rest_pose(&info);
    nan.positions[2].z = f32::NAN;
    let e = client.invert(inv(vec![nan])).await.expect_err("NaN pose");
    assert_eq!(message(&e), "poses[0].positions[2].z: not finite");
    let e = client.invert(inv(vec![])).await.expect_err("no poses");
    assert!(message(&e).starts_with("poses: "), "{e}");

    // Interpolate: missing end, one frame, infinite latent.
    let interp = |from: Option<pb::Endpoint>, frames: u32| pb::InterpolateRequest {
        rig: rig(),
        from,
        to: Some(pb::Endpoint {
            value: Some(pb::endpoint::Value::Pose(rest_pose(&info))),
        }),
        frames,
        steps: 2,
        output: None,
    };
    let e = client
        .interpolate(interp(None, 4))
        .await
        .expect_err("no from");
    assert!(message(&e).starts_with("from: "), "{e}");
    let pose_end = Some(pb::Endpoint {
        value: Some(pb::endpoint::Value::Pose(rest_pose(&info))),
    });
    let e = client
        .interpolate(interp(pose_end, 1))
        .await
        .expect_err("one frame");
    assert!(message(&e).starts_with("frames: "), "{e}");
    let latent = Some(pb::Endpoint {
        value: Some(pb::endpoint::Value::Latent(pb::Latent {
            values: vec![0.0, f32::INFINITY, 0.0],
        })),
    });
    let e = client
        .interpolate(interp(latent, 4))
        .await
        .expect_err("inf latent");
    assert_eq!(message(&e), "from.latent.values[1]: not finite");

    // Skinned vertices of a skeleton-only rig.
    let bones = client
        .upload_structured(two_bones())
        .await
        .expect("skeleton");
    let mut r = sample_req(&bones.rig_id, 1, 0, 2);
    r.output = Some(pb::OutputOptions {
        skinned_vertices: true,
        ..Default::default()
    });
    let e = client.sample(r).await.expect_err("no mesh");
    assert_eq!(message(&e), "output.skinned_vertices: the rig has no mesh");

    // Structured rig with a cycle.
    let e = client
        .upload_structured(pb::StructuredRig {
            nodes: vec![bone("a", Some(1), [0.0; 3]), bone("b", Some(0), [0.0; 3])],
            mesh: None,
        })
        .await
        .expect_err("cycle");
    assert!(
        message(&e).starts_with("structured.nodes[0].parent: "),
        "{e}"
    );

    // After all that, the server still serves.
    let ok = client
        .sample(sample_req(&info.rig_id, 1, 0, 2))
        .await
        .expect("still serving");
    assert_eq!(ok.poses.expect("poses").poses.len(), 1);
    server.shutdown().await.expect("shutdown");
}

/// Messages over the configured size are refused by the transport (tonic answers OUT_OF_RANGE)
/// before any decoding work; messages under it pass.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_are_refused() {
    let glb = biped();
    let mut cfg = config();
    cfg.max_message_bytes = glb.len() + 4096;
    let (server, client) = start(cfg).await;
    let e = client
        .upload_glb(vec![0u8; glb.len() * 2])
        .await
        .expect_err("too big");
    assert_eq!(code(&e), Code::OutOfRange, "{e}");
    assert!(message(&e).contains("too large"), "{e}");
    client
        .upload_glb(glb)
        .await
        .expect("a message under the limit passes");
    server.shutdown().await.expect("shutdown");
}
