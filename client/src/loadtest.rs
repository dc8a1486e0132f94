//! The load tester behind `vips load-test`: closed-loop (N concurrent callers) or open-loop
//! (fixed arrival rate) traffic, for a duration or a request count, over a weighted mix of RPCs.
//! It reports totals, RPS, poses/s, latency min/mean/p50/p90/p99/max and counts by status code,
//! as text and as JSON, the way ghz reports.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::{Client, ClientError, pb, rig_id};

/// An RPC the load tester can call.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rpc {
    /// Sample.
    Sample,
    /// ProjectEdit.
    Edit,
    /// Invert.
    Invert,
    /// Interpolate.
    Interpolate,
}

impl Rpc {
    fn name(self) -> &'static str {
        match self {
            Rpc::Sample => "sample",
            Rpc::Edit => "edit",
            Rpc::Invert => "invert",
            Rpc::Interpolate => "interpolate",
        }
    }
}

/// Parses a mix such as `sample=8,edit=1,invert=1` (a bare name means weight 1).
pub fn parse_mix(s: &str) -> Result<Vec<(Rpc, u32)>, String> {
    let mut mix = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (name, w) = part.split_once('=').unwrap_or((part, "1"));
        let rpc = match name.trim() {
            "sample" => Rpc::Sample,
            "edit" | "project_edit" => Rpc::Edit,
            "invert" => Rpc::Invert,
            "interpolate" => Rpc::Interpolate,
            other => {
                return Err(format!(
                    "unknown RPC `{other}` (sample, edit, invert, interpolate)"
                ));
            }
        };
        let w: u32 = w
            .trim()
            .parse()
            .map_err(|_| format!("`{part}`: weight must be a whole number"))?;
        if w > 1000 {
            return Err(format!("`{part}`: weight over 1000"));
        }
        if w > 0 {
            mix.push((rpc, w));
        }
    }
    if mix.is_empty() {
        return Err("the mix selects no RPC".into());
    }
    Ok(mix)
}

/// How traffic arrives.
#[derive(Clone, Copy, Debug, Serialize)]
#[serde(rename_all = "snake_case", tag = "mode")]
pub enum Mode {
    /// N callers, each sending its next request when the last one returns.
    Closed {
        /// Callers.
        concurrency: usize,
    },
    /// Requests start at a fixed rate whatever the latency (latency counts from the scheduled
    /// start, so a slow server cannot hide queueing: no coordinated omission).
    Open {
        /// Requests per second.
        rate: f64,
        /// Most requests outstanding; arrivals beyond are counted as `CLIENT_OVERFLOW`.
        max_outstanding: usize,
    },
}

/// When to stop.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Stop {
    /// Stop issuing after this long.
    pub duration: Option<Duration>,
    /// Stop after this many requests.
    pub requests: Option<u64>,
}

/// The request shapes.
#[derive(Clone, Debug, Serialize)]
pub struct Shapes {
    /// Poses per Sample / ProjectEdit.
    pub count: u32,
    /// Sampler.
    pub ddpm: bool,
    /// DDIM steps (and steps of the other RPCs).
    pub steps: u32,
    /// Interpolation frames.
    pub frames: u32,
    /// Sample's bone-length guidance strength (`None` = the server default).
    pub bone_guidance: Option<f32>,
}

/// A load test.
#[derive(Clone, Debug)]
pub struct LoadTest {
    /// Traffic mode.
    pub mode: Mode,
    /// Stop condition.
    pub stop: Stop,
    /// Weighted RPC mix.
    pub mix: Vec<(Rpc, u32)>,
    /// Request shapes.
    pub shapes: Shapes,
    /// Rig id (already uploaded).
    pub rig: pb::RigInfo,
    /// A process whose resident memory to sample (the server, when local).
    pub server_pid: Option<u32>,
}

/// Latency statistics, milliseconds.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Latency {
    /// Fastest.
    pub min_ms: f64,
    /// Mean.
    pub mean_ms: f64,
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Slowest.
    pub max_ms: f64,
}

/// Per-RPC results.
#[derive(Clone, Debug, Serialize)]
pub struct RpcReport {
    /// Requests.
    pub count: u64,
    /// Latency of OK responses.
    pub ok_latency: Latency,
    /// Counts by status code.
    pub status: BTreeMap<String, u64>,
}

/// The whole report.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// Traffic mode.
    pub mode: Mode,
    /// Request shapes.
    pub shapes: Shapes,
    /// Requests finished (any status).
    pub count: u64,
    /// Wall time, seconds.
    pub total_s: f64,
    /// Requests per second.
    pub rps: f64,
    /// OK requests per second.
    pub ok_rps: f64,
    /// Poses returned by OK responses per second.
    pub poses_per_s: f64,
    /// Latency of every finished request.
    pub latency: Latency,
    /// Latency of OK responses.
    pub ok_latency: Latency,
    /// Counts by status code.
    pub status: BTreeMap<String, u64>,
    /// Per RPC.
    pub rpcs: BTreeMap<String, RpcReport>,
    /// Peak resident memory of `server_pid` (VmHWM), bytes.
    pub server_peak_rss_bytes: Option<u64>,
    /// Largest resident memory sampled during the run, bytes.
    pub server_max_sampled_rss_bytes: Option<u64>,
}

struct RpcStats {
    ok: Histogram<u64>,
    status: BTreeMap<String, u64>,
    count: u64,
}

struct Recorder {
    all: Histogram<u64>,
    ok: Histogram<u64>,
    status: BTreeMap<String, u64>,
    per_rpc: BTreeMap<Rpc, RpcStats>,
    poses: u64,
}

fn new_hist() -> Result<Histogram<u64>, ClientError> {
    // 1 µs to 1 h at 3 significant digits.
    Histogram::new_with_bounds(1, 3_600_000_000, 3)
        .map_err(|e| ClientError::Usage(format!("histogram: {e}")))
}

impl Recorder {
    fn new() -> Result<Recorder, ClientError> {
        let mut per_rpc = BTreeMap::new();
        for rpc in [Rpc::Sample, Rpc::Edit, Rpc::Invert, Rpc::Interpolate] {
            per_rpc.insert(
                rpc,
                RpcStats {
                    ok: new_hist()?,
                    status: BTreeMap::new(),
                    count: 0,
                },
            );
        }
        Ok(Recorder {
            all: new_hist()?,
            ok: new_hist()?,
            status: BTreeMap::new(),
            per_rpc,
            poses: 0,
        })
    }

    fn record(&mut self, rpc: Rpc, latency: Duration, outcome: &Result<u64, String>) {
        // Saturate rather than fail on out-of-range values.
        let us = (latency.as_micros() as u64).clamp(1, 3_600_000_000);
        let code = match outcome {
            Ok(_) => "OK".to_string(),
            Err(c) => c.clone(),
        };
        let _ = self.all.record(us);
        *self.status.entry(code.clone()).or_default() += 1;
        if let Some(entry) = self.per_rpc.get_mut(&rpc) {
            entry.count += 1;
            *entry.status.entry(code).or_default() += 1;
            if outcome.is_ok() {
                let _ = entry.ok.record(us);
            }
        }
        if let Ok(poses) = outcome {
            self.poses += poses;
            let _ = self.ok.record(us);
        }
    }
}

fn latency(h: &Histogram<u64>) -> Latency {
    if h.is_empty() {
        return Latency::default();
    }
    let ms = |us: u64| us as f64 / 1000.0;
    Latency {
        min_ms: ms(h.min()),
        mean_ms: h.mean() / 1000.0,
        p50_ms: ms(h.value_at_quantile(0.50)),
        p90_ms: ms(h.value_at_quantile(0.90)),
        p99_ms: ms(h.value_at_quantile(0.99)),
        max_ms: ms(h.max()),
    }
}

/// Prepared requests, one template per RPC.
struct Templates {
    sample: pb::SampleRequest,
    edit: pb::ProjectEditRequest,
    invert: pb::InvertRequest,
    interpolate: pb::InterpolateRequest,
}

impl Templates {
    fn new(rig: &pb::RigInfo, s: &Shapes) -> Result<Templates, ClientError> {
        let rest: Vec<pb::Vec3> = rig
            .joints
            .iter()
            .map(|j| j.rest_position.unwrap_or_default())
            .collect();
        // Drag the last model node (usually a leaf) a little.
        let (handle_joint, target) = rig
            .joints
            .iter()
            .enumerate()
            .rev()
            .find(|(_, j)| j.is_node)
            .map(|(i, j)| {
                let p = j.rest_position.unwrap_or_default();
                (
                    i as u32,
                    pb::Vec3 {
                        x: p.x + 0.05,
                        y: p.y + 0.05,
                        z: p.z,
                    },
                )
            })
            .ok_or_else(|| ClientError::Usage("the rig has no model nodes".into()))?;
        let sampler = if s.ddpm {
            pb::Sampler::Ddpm
        } else {
            pb::Sampler::Ddim
        };
        let rest_pose = pb::Pose { positions: rest };
        let mut moved = rest_pose.clone();
        if let Some(p) = moved.positions.get_mut(handle_joint as usize) {
            *p = target;
        }
        Ok(Templates {
            sample: pb::SampleRequest {
                rig: rig_id(&rig.rig_id),
                count: s.count,
                seed: 0,
                sampler: sampler as i32,
                steps: s.steps,
                // The server's default η: the load test measures the service as callers get it.
                eta: None,
                output: None,
                chunk_size: 0,
                bone_guidance: s.bone_guidance,
                plan_shift: None,
            },
            edit: pb::ProjectEditRequest {
                rig: rig_id(&rig.rig_id),
                handles: vec![pb::Handle {
                    joint: handle_joint,
                    target: Some(target),
                    weight: None,
                }],
                pins: vec![],
                start: None,
                strength: None,
                steps: s.steps,
                count: s.count,
                seed: 0,
                output: None,
            },
            invert: pb::InvertRequest {
                rig: rig_id(&rig.rig_id),
                poses: vec![rest_pose.clone()],
                steps: s.steps,
            },
            interpolate: pb::InterpolateRequest {
                rig: rig_id(&rig.rig_id),
                from: Some(pb::Endpoint {
                    value: Some(pb::endpoint::Value::Pose(rest_pose)),
                }),
                to: Some(pb::Endpoint {
                    value: Some(pb::endpoint::Value::Pose(moved)),
                }),
                frames: s.frames,
                steps: s.steps,
                output: None,
            },
        })
    }

    /// Runs one request; Ok(poses returned) or Err(status code name).
    async fn call(&self, client: &Client, rpc: Rpc, seq: u64) -> Result<u64, String> {
        let code = |e: ClientError| match e.code() {
            Some(c) => server::edge::code_name(c).to_string(),
            None => "TRANSPORT".to_string(),
        };
        match rpc {
            Rpc::Sample => {
                let mut r = self.sample.clone();
                r.seed = seq;
                let resp = client.sample(r).await.map_err(code)?;
                Ok(resp.poses.map_or(0, |p| p.poses.len() as u64))
            }
            Rpc::Edit => {
                let mut r = self.edit.clone();
                r.seed = seq;
                let resp = client.project_edit(r).await.map_err(code)?;
                Ok(resp.poses.map_or(0, |p| p.poses.len() as u64))
            }
            Rpc::Invert => {
                let resp = client.invert(self.invert.clone()).await.map_err(code)?;
                Ok(resp.latents.len() as u64)
            }
            Rpc::Interpolate => {
                let resp = client
                    .interpolate(self.interpolate.clone())
                    .await
                    .map_err(code)?;
                Ok(resp.poses.map_or(0, |p| p.poses.len() as u64))
            }
        }
    }
}

/// A deterministic weighted schedule: request `seq` calls `schedule[seq % len]`.
fn schedule(mix: &[(Rpc, u32)]) -> Vec<Rpc> {
    let total: u32 = mix.iter().map(|(_, w)| w).sum();
    let mut out = Vec::with_capacity(total as usize);
    let mut credit: Vec<i64> = vec![0; mix.len()];
    // Smooth weighted round-robin, so a mix interleaves instead of running in blocks.
    for _ in 0..total {
        for (c, (_, w)) in credit.iter_mut().zip(mix) {
            *c += *w as i64;
        }
        let best = credit
            .iter()
            .enumerate()
            .max_by_key(|(_, c)| **c)
            .map_or(0, |(i, _)| i);
        credit[best] -= total as i64;
        out.push(mix[best].0);
    }
    out
}

fn rss_of(pid: u32, key: &str) -> Option<u64> {
    server::metrics::proc_status_bytes(Some(pid), key)
}

impl LoadTest {
    /// Runs the test and reports. Bounded: it stops by itself at the duration or count.
    pub async fn run(&self, client: &Client) -> Result<Report, ClientError> {
        if self.stop.duration.is_none() && self.stop.requests.is_none() {
            return Err(ClientError::Usage(
                "give a duration or a request count".into(),
            ));
        }
        let templates = Arc::new(Templates::new(&self.rig, &self.shapes)?);
        let schedule = Arc::new(schedule(&self.mix));
        let recorder = Arc::new(Mutex::new(Recorder::new()?));
        let issued = Arc::new(AtomicU64::new(0));
        let start = Instant::now();
        let end = self.stop.duration.map(|d| start + d);
        let limit = self.stop.requests;
        // Claims the next request number, or None when the test is over.
        let claim = {
            let issued = issued.clone();
            move || -> Option<u64> {
                if end.is_some_and(|e| Instant::now() >= e) {
                    return None;
                }
                let seq = issued.fetch_add(1, Ordering::Relaxed);
                if limit.is_some_and(|l| seq >= l) {
                    return None;
                }
                Some(seq)
            }
        };

        let sampler = self.server_pid.map(|pid| {
            let max = Arc::new(AtomicU64::new(0));
            let m = max.clone();
            let task = tokio::spawn(async move {
                loop {
                    if let Some(rss) = rss_of(pid, "VmRSS:") {
                        m.fetch_max(rss, Ordering::Relaxed);
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            });
            (max, task)
        });

        match self.mode {
            Mode::Closed { concurrency } => {
                let mut tasks = Vec::new();
                for _ in 0..concurrency.max(1) {
                    let (client, templates, schedule, recorder, claim) = (
                        client.clone(),
                        templates.clone(),
                        schedule.clone(),
                        recorder.clone(),
                        claim.clone(),
                    );
                    tasks.push(tokio::spawn(async move {
                        while let Some(seq) = claim() {
                            let rpc = schedule[(seq % schedule.len() as u64) as usize];
                            let t0 = Instant::now();
                            let outcome = templates.call(&client, rpc, seq).await;
                            recorder.lock().unwrap_or_else(|p| p.into_inner()).record(
                                rpc,
                                t0.elapsed(),
                                &outcome,
                            );
                        }
                    }));
                }
                for t in tasks {
                    let _ = t.await;
                }
            }
            Mode::Open {
                rate,
                max_outstanding,
            } => {
                if !(rate.is_finite() && rate > 0.0) {
                    return Err(ClientError::Usage("the rate must be positive".into()));
                }
                let period = Duration::from_secs_f64(1.0 / rate);
                let mut tick = tokio::time::interval(period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
                let outstanding = Arc::new(tokio::sync::Semaphore::new(max_outstanding.max(1)));
                let mut tasks = tokio::task::JoinSet::new();
                loop {
                    let scheduled = tick.tick().await;
                    let Some(seq) = claim() else { break };
                    let rpc = schedule[(seq % schedule.len() as u64) as usize];
                    let Ok(permit) = outstanding.clone().try_acquire_owned() else {
                        recorder.lock().unwrap_or_else(|p| p.into_inner()).record(
                            rpc,
                            Duration::ZERO,
                            &Err("CLIENT_OVERFLOW".into()),
                        );
                        continue;
                    };
                    let (client, templates, recorder) =
                        (client.clone(), templates.clone(), recorder.clone());
                    tasks.spawn(async move {
                        let _permit = permit;
                        let outcome = templates.call(&client, rpc, seq).await;
                        // From the scheduled start: queueing in the client counts too.
                        let elapsed = scheduled.elapsed();
                        recorder
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .record(rpc, elapsed, &outcome);
                    });
                    while tasks.try_join_next().is_some() {}
                }
                while tasks.join_next().await.is_some() {}
            }
        }

        let total = start.elapsed();
        let (peak, sampled) = match sampler {
            Some((max, task)) => {
                task.abort();
                let pid = self.server_pid.unwrap_or(0);
                (rss_of(pid, "VmHWM:"), Some(max.load(Ordering::Relaxed)))
            }
            None => (None, None),
        };
        let rec = recorder.lock().unwrap_or_else(|p| p.into_inner());
        let count: u64 = rec.status.values().sum();
        let ok = rec.status.get("OK").copied().unwrap_or(0);
        let secs = total.as_secs_f64().max(1e-9);
        Ok(Report {
            mode: self.mode,
            shapes: self.shapes.clone(),
            count,
            total_s: secs,
            rps: count as f64 / secs,
            ok_rps: ok as f64 / secs,
            poses_per_s: rec.poses as f64 / secs,
            latency: latency(&rec.all),
            ok_latency: latency(&rec.ok),
            status: rec.status.clone(),
            rpcs: rec
                .per_rpc
                .iter()
                .filter(|(_, st)| st.count > 0)
                .map(|(rpc, st)| {
                    (
                        rpc.name().to_string(),
                        RpcReport {
                            count: st.count,
                            ok_latency: latency(&st.ok),
                            status: st.status.clone(),
                        },
                    )
                })
                .collect(),
            server_peak_rss_bytes: peak,
            server_max_sampled_rss_bytes: sampled,
        })
    }
}

impl Report {
    /// The ghz-style text report.
    pub fn text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let mode = match self.mode {
            Mode::Closed { concurrency } => format!("closed loop, {concurrency} concurrent"),
            Mode::Open { rate, .. } => format!("open loop, {rate} req/s"),
        };
        let _ = writeln!(
            s,
            "Summary ({mode}; count {} steps {} {}):",
            self.shapes.count,
            self.shapes.steps,
            if self.shapes.ddpm { "ddpm" } else { "ddim" }
        );
        let _ = writeln!(s, "  Count:        {}", self.count);
        let _ = writeln!(s, "  Total:        {:.2} s", self.total_s);
        let _ = writeln!(s, "  Slowest:      {:.2} ms", self.latency.max_ms);
        let _ = writeln!(s, "  Fastest:      {:.2} ms", self.latency.min_ms);
        let _ = writeln!(s, "  Average:      {:.2} ms", self.latency.mean_ms);
        let _ = writeln!(s, "  Requests/sec: {:.2}", self.rps);
        let _ = writeln!(s, "  OK/sec:       {:.2}", self.ok_rps);
        let _ = writeln!(s, "  Poses/sec:    {:.2}", self.poses_per_s);
        let _ = writeln!(s, "\nLatency of OK responses:");
        let l = &self.ok_latency;
        for (name, v) in [
            ("min", l.min_ms),
            ("p50", l.p50_ms),
            ("p90", l.p90_ms),
            ("p99", l.p99_ms),
            ("max", l.max_ms),
        ] {
            let _ = writeln!(s, "  {name:<4} {v:>10.2} ms");
        }
        let _ = writeln!(s, "\nStatus code distribution:");
        for (code, n) in &self.status {
            let _ = writeln!(s, "  [{code}]   {n} responses");
        }
        if self.rpcs.len() > 1 {
            let _ = writeln!(s, "\nPer RPC:");
            for (rpc, r) in &self.rpcs {
                let _ = writeln!(
                    s,
                    "  {rpc:<12} {:>7} requests  p50 {:>8.2} ms  p99 {:>8.2} ms",
                    r.count, r.ok_latency.p50_ms, r.ok_latency.p99_ms
                );
            }
        }
        if let Some(peak) = self.server_peak_rss_bytes {
            let _ = writeln!(
                s,
                "\nServer peak RSS (VmHWM): {:.1} MiB",
                peak as f64 / 1048576.0
            );
        }
        if let Some(m) = self.server_max_sampled_rss_bytes {
            let _ = writeln!(
                s,
                "Server max sampled RSS:  {:.1} MiB",
                m as f64 / 1048576.0
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mix_parses_and_schedules_by_weight() {
        let mix = parse_mix("sample=3, edit=1").unwrap();
        let s = schedule(&mix);
        assert_eq!(s.len(), 4);
        assert_eq!(s.iter().filter(|r| **r == Rpc::Sample).count(), 3);
        assert!(parse_mix("teleport=1").is_err());
        assert!(parse_mix("sample=0").is_err());
        assert!(parse_mix("sample=x").is_err());
    }

    #[test]
    fn latency_reads_the_histogram() {
        let mut r = Recorder::new().unwrap();
        for ms in 1..=100u64 {
            r.record(Rpc::Sample, Duration::from_millis(ms), &Ok(1));
        }
        r.record(
            Rpc::Sample,
            Duration::from_millis(5),
            &Err("RESOURCE_EXHAUSTED".into()),
        );
        let l = latency(&r.ok);
        assert!((l.p50_ms - 50.0).abs() < 0.5, "{l:?}");
        assert!((l.p99_ms - 99.0).abs() < 0.5, "{l:?}");
        assert_eq!(r.status["RESOURCE_EXHAUSTED"], 1);
        assert_eq!(r.poses, 100);
    }
}
