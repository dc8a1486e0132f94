//! Operations: deadlines, cancellation, admission overload, persistence across restarts,
//! client re-upload, health during warmup, auth and graceful shutdown.

mod common;

use std::time::{Duration, Instant};

use client::pb;
use common::*;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

/// A request that keeps the model busy for a while: DDPM over every diffusion step, 64 poses.
async fn long_request(client: &client::Client, rig: &str) -> pb::SampleRequest {
    let limits = client.info().await.expect("info").limits.expect("limits");
    let mut r = sample_req(rig, limits.max_count.min(64), 0, 0);
    r.sampler = pb::Sampler::Ddpm as i32;
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_stop_work_between_steps() {
    let (server, client) = start(config()).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    let req = long_request(&client, &info.rig_id).await;
    let t = Instant::now();
    let e = client
        .with_timeout(Some(Duration::from_millis(30)))
        .sample(req)
        .await
        .expect_err("past its deadline");
    assert_eq!(code(&e), Code::DeadlineExceeded, "{e}");
    assert!(t.elapsed() < Duration::from_secs(5));
    // The model thread itself gave the job up (not just the transport).
    wait_until("the model thread gives the job up", 10, || {
        server.metrics.deadline_exceeded.get() + server.metrics.cancelled.get() > 0
    })
    .await;
    // And the server is free for the next request right away.
    client
        .sample(sample_req(&info.rig_id, 1, 0, 2))
        .await
        .expect("next request");
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_job_does_not_block_a_small_one() {
    // A job four times the step size, over every diffusion step, then a one-pose request:
    // the small one must finish while the large one is still running, not after it.
    let mut cfg = config();
    cfg.max_batch_rows = 4;
    let (server, client) = start(cfg).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    let mut large = sample_req(&info.rig_id, 16, 0, 0);
    large.sampler = pb::Sampler::Ddpm as i32;
    let c = client.clone();
    let large = tokio::spawn(async move {
        let r = c.sample(large).await;
        (r, Instant::now())
    });
    wait_until("the large job starts", 10, || {
        server.metrics.batch_rows.get_sample_count() > 0
    })
    .await;
    let small = client.sample(sample_req(&info.rig_id, 1, 0, 4)).await;
    let small_done = Instant::now();
    let steps_then = server.metrics.step_seconds.get_sample_count();
    small.expect("small request");
    let (large, large_done) = large.await.expect("join");
    large.expect("large request");
    assert!(
        small_done < large_done,
        "the small request waited for the large one"
    );
    // The large job still had most of its 100 steps to run when the small one was done.
    let steps_after = server.metrics.step_seconds.get_sample_count() - steps_then;
    assert!(
        steps_after > 50,
        "only {steps_after} steps after the small request"
    );
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_requests_leave_the_batch() {
    let (server, client) = start(config()).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    let req = long_request(&client, &info.rig_id).await;
    let c = client.clone();
    let call = tokio::spawn(async move { c.sample(req).await });
    // Let it reach the model thread, then drop it (the client cancels the HTTP/2 stream).
    wait_until("the job starts", 10, || {
        server.metrics.batch_rows.get_sample_count() > 0
    })
    .await;
    call.abort();
    wait_until("the model thread drops the cancelled job", 10, || {
        server.metrics.cancelled.get() > 0
    })
    .await;
    let steps_then = server.metrics.step_seconds.get_sample_count();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(
        server.metrics.step_seconds.get_sample_count(),
        steps_then,
        "no model steps after cancellation"
    );
    client
        .sample(sample_req(&info.rig_id, 1, 0, 2))
        .await
        .expect("next request");
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_sheds_with_resource_exhausted() {
    let mut cfg = config();
    cfg.max_in_flight = 2;
    let (server, client) = start(cfg).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    let mut req = sample_req(&info.rig_id, 4, 0, 25);
    req.sampler = pb::Sampler::Ddim as i32;
    let calls: Vec<_> = (0..10)
        .map(|i| {
            let (c, mut r) = (client.clone(), req.clone());
            r.seed = i;
            tokio::spawn(async move { c.sample(r).await })
        })
        .collect();
    let (mut ok, mut shed) = (0, 0);
    for c in calls {
        match c.await.expect("task") {
            Ok(_) => ok += 1,
            Err(e) => {
                assert_eq!(code(&e), Code::ResourceExhausted, "{e}");
                shed += 1;
            }
        }
    }
    assert!(ok >= 2, "admitted requests finish ({ok} ok, {shed} shed)");
    assert!(shed >= 1, "excess requests are shed ({ok} ok, {shed} shed)");
    assert_eq!(server.metrics.rejected.get(), shed);
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_keeps_persisted_rigs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = config();
    cfg.cache_dir = Some(dir.path().join("rigs"));
    let (first, client) = start(cfg.clone()).await;
    let glb_rig = client.upload_glb(biped()).await.expect("upload glb");
    let structured = client
        .upload_structured(two_bones())
        .await
        .expect("upload structured");
    let before = client
        .sample(sample_req(&glb_rig.rig_id, 2, 9, 3))
        .await
        .expect("sample before")
        .poses
        .expect("poses");
    first.shutdown().await.expect("shutdown");

    // A fresh server on the same directory, and a fresh client that never uploaded anything
    // (so it cannot hide a lost rig by re-uploading).
    let (second, fresh) = start(cfg).await;
    let after = fresh
        .sample(sample_req(&glb_rig.rig_id, 2, 9, 3))
        .await
        .expect("the GLB rig survived the restart")
        .poses
        .expect("poses");
    assert!(max_diff(&before, &after) < 1e-4);
    fresh
        .sample(sample_req(&structured.rig_id, 1, 0, 2))
        .await
        .expect("the structured rig survived the restart");
    let disk = second.metrics.cache.with_label_values(&["disk_hit"]).get();
    assert_eq!(disk, 2, "both rigs came from disk");
    second.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_reuploads_evicted_rigs() {
    let mut cfg = config();
    // A memory bound so small only the newest rig stays; no disk.
    cfg.cache_bytes = 1;
    let (server, client) = start(cfg).await;
    let a = client.upload_glb(biped()).await.expect("upload a");
    let b = client.upload_glb(snake()).await.expect("upload b");
    assert_ne!(a.rig_id, b.rig_id);
    // Another client that never uploaded `a` sees it is gone...
    let other = connect(&server, None).await;
    let e = other
        .sample(sample_req(&a.rig_id, 1, 0, 2))
        .await
        .expect_err("evicted");
    assert_eq!(code(&e), Code::NotFound);
    // ...while the uploading client re-uploads it transparently.
    let s = client
        .sample(sample_req(&a.rig_id, 1, 0, 2))
        .await
        .expect("re-uploaded on NOT_FOUND");
    assert_eq!(s.rig_id, a.rig_id);
    assert!(server.metrics.cache.with_label_values(&["evict"]).get() >= 2);
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_not_serving_until_warmup_is_done() {
    let mut cfg = config();
    // A warmup long enough to observe: DDIM with every step over a full batch.
    cfg.warmup_count = 32;
    cfg.warmup_steps = 50;
    let handle = server::run::start(cfg).await.expect("start");
    let client = connect(&handle, None).await;
    let first = client
        .health("")
        .await
        .expect("health answers during warmup");
    assert_eq!(first, ServingStatus::NotServing);
    assert_eq!(
        client
            .health("vips.v1.PoseSpace")
            .await
            .expect("service health"),
        ServingStatus::NotServing
    );
    let mut watch = client.health_watch("").await.expect("watch");
    let start = Instant::now();
    loop {
        let msg = tokio::time::timeout(Duration::from_secs(60), watch.message())
            .await
            .expect("warmup finishes")
            .expect("stream")
            .expect("message");
        if msg.status == ServingStatus::Serving as i32 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(60));
    }
    assert_eq!(
        client.health("").await.expect("health"),
        ServingStatus::Serving
    );
    // An open Watch must not hold the drain: shutdown sends it NOT_SERVING, ends it, and
    // finishes well inside the drain timeout (20 s here).
    let stopping = Instant::now();
    let shutdown = tokio::spawn(handle.shutdown());
    let mut last = None;
    while let Some(msg) = tokio::time::timeout(Duration::from_secs(10), watch.message())
        .await
        .expect("the watch stream ends at shutdown")
        .expect("stream")
    {
        last = Some(msg.status);
    }
    assert_eq!(last, Some(ServingStatus::NotServing as i32));
    shutdown.await.expect("join").expect("shutdown");
    assert!(
        stopping.elapsed() < Duration::from_secs(10),
        "shutdown waited {:?} on an open Watch",
        stopping.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_token_is_required_when_configured() {
    let mut cfg = config();
    cfg.auth_token = Some("s3cret".into());
    let handle = server::run::start(cfg).await.expect("start");
    let anonymous = connect(&handle, None).await;
    // Health stays open for probes.
    wait_serving(&anonymous).await;
    let e = anonymous.upload_glb(biped()).await.expect_err("no token");
    assert_eq!(code(&e), Code::Unauthenticated);
    let wrong = connect(&handle, Some("guess")).await;
    assert_eq!(
        code(&wrong.info().await.expect_err("wrong token")),
        Code::Unauthenticated
    );
    let authed = connect(&handle, Some("s3cret")).await;
    let info = authed.upload_glb(biped()).await.expect("with token");
    authed
        .sample(sample_req(&info.rig_id, 1, 0, 2))
        .await
        .expect("sample with token");
    handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_in_flight_requests() {
    let (server, client) = start(config()).await;
    let info = client.upload_glb(biped()).await.expect("upload");
    let mut req = sample_req(&info.rig_id, 8, 0, 50);
    req.sampler = pb::Sampler::Ddim as i32;
    let c = client.clone();
    let call = tokio::spawn(async move { c.sample(req).await });
    wait_until("the job starts", 10, || {
        server.metrics.batch_rows.get_sample_count() > 0
    })
    .await;
    let addr = server.addr;
    server.shutdown().await.expect("shutdown");
    let done = call
        .await
        .expect("task")
        .expect("the in-flight request finished");
    assert_eq!(done.poses.expect("poses").poses.len(), 8);
    // The listener is gone.
    let again =
        client::Client::connect(client::ConnectOptions::new(format!("http://{addr}"))).await;
    assert!(again.is_err(), "no new connections after shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_with_the_configured_certificate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("cert");
    let (cert_pem, key_pem) = (ck.cert.pem(), ck.signing_key.serialize_pem());
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert, &cert_pem).expect("write cert");
    std::fs::write(&key, &key_pem).expect("write key");
    let mut cfg = config();
    cfg.tls_cert = Some(cert);
    cfg.tls_key = Some(key);
    let handle = server::run::start(cfg).await.expect("start with TLS");

    let mut opts = client::ConnectOptions::new(format!("https://127.0.0.1:{}", handle.addr.port()));
    opts.tls = Some(client::TlsOptions {
        ca_pem: Some(cert_pem.into_bytes()),
        domain: Some("localhost".into()),
    });
    let tls = client::Client::connect(opts)
        .await
        .expect("TLS client connects");
    wait_serving(&tls).await;
    let info = tls.upload_glb(biped()).await.expect("upload over TLS");
    tls.sample(sample_req(&info.rig_id, 1, 0, 2))
        .await
        .expect("sample over TLS");

    // A plaintext client cannot talk to the TLS port.
    let plain = client::Client::connect(client::ConnectOptions::new(format!(
        "http://{}",
        handle.addr
    )))
    .await;
    if let Ok(plain) = plain {
        assert!(
            plain.info().await.is_err(),
            "plaintext call on a TLS port must fail"
        );
    }
    handle.shutdown().await.expect("shutdown");
}
