//! Prometheus metrics and the small HTTP server that exposes them on their own port.

use std::net::SocketAddr;
use std::sync::Arc;

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts,
    Registry, TextEncoder, exponential_buckets,
};

/// Every metric the server records.
pub struct Metrics {
    registry: Registry,
    /// Finished requests by RPC and gRPC status code.
    pub requests: IntCounterVec,
    /// End-to-end handler time by RPC.
    pub request_seconds: HistogramVec,
    /// Time jobs wait in the model queue before joining a batch.
    pub queue_seconds: Histogram,
    /// Time from joining a batch to finishing.
    pub inference_seconds: Histogram,
    /// Time of one model step (one batched forward).
    pub step_seconds: Histogram,
    /// Rows per model step.
    pub batch_rows: Histogram,
    /// Jobs per model step.
    pub batch_jobs: Histogram,
    /// Jobs waiting for batch room.
    pub queue_depth: IntGauge,
    /// Requests holding an admission permit.
    pub in_flight: IntGauge,
    /// Requests refused at admission.
    pub rejected: IntCounter,
    /// Jobs dropped because their caller went away.
    pub cancelled: IntCounter,
    /// Jobs failed at their deadline.
    pub deadline_exceeded: IntCounter,
    /// Rig cache events: memory_hit, disk_hit, miss, insert, evict.
    pub cache: IntCounterVec,
    /// Estimated bytes in the rig cache.
    pub cache_bytes: IntGauge,
    /// Rigs in the rig cache.
    pub cache_rigs: IntGauge,
    /// Resident set size of the process (Linux), refreshed at every scrape.
    pub resident_bytes: IntGauge,
    /// Peak resident set size of the process (Linux), refreshed at every scrape.
    pub peak_resident_bytes: IntGauge,
}

impl Metrics {
    /// Creates and registers every metric.
    pub fn new() -> Result<Metrics, prometheus::Error> {
        let registry = Registry::new();
        let latency = exponential_buckets(0.001, 2.0, 16)?;
        let sizes = exponential_buckets(1.0, 2.0, 12)?;
        let requests = IntCounterVec::new(
            Opts::new(
                "vips_requests_total",
                "Finished requests by RPC and status code",
            ),
            &["rpc", "code"],
        )?;
        let request_seconds = HistogramVec::new(
            HistogramOpts::new("vips_request_duration_seconds", "Handler time by RPC")
                .buckets(latency.clone()),
            &["rpc"],
        )?;
        let h = |name: &str, help: &str, b: &[f64]| {
            Histogram::with_opts(HistogramOpts::new(name, help).buckets(b.to_vec()))
        };
        let m = Metrics {
            requests,
            request_seconds,
            queue_seconds: h(
                "vips_queue_duration_seconds",
                "Time queued before joining a batch",
                &latency,
            )?,
            inference_seconds: h(
                "vips_inference_duration_seconds",
                "Time from joining a batch to finishing",
                &latency,
            )?,
            step_seconds: h(
                "vips_step_duration_seconds",
                "Time of one batched model step",
                &latency,
            )?,
            batch_rows: h("vips_batch_rows", "Rows per model step", &sizes)?,
            batch_jobs: h("vips_batch_jobs", "Jobs per model step", &sizes)?,
            queue_depth: IntGauge::new("vips_queue_depth", "Jobs waiting for batch room")?,
            in_flight: IntGauge::new("vips_in_flight", "Requests holding an admission permit")?,
            rejected: IntCounter::new(
                "vips_admission_rejected_total",
                "Requests refused at admission",
            )?,
            cancelled: IntCounter::new(
                "vips_cancelled_total",
                "Jobs dropped because the caller went away",
            )?,
            deadline_exceeded: IntCounter::new(
                "vips_deadline_exceeded_total",
                "Jobs failed at their deadline",
            )?,
            cache: IntCounterVec::new(
                Opts::new("vips_rig_cache_total", "Rig cache events"),
                &["event"],
            )?,
            cache_bytes: IntGauge::new("vips_rig_cache_bytes", "Estimated bytes in the rig cache")?,
            cache_rigs: IntGauge::new("vips_rig_cache_rigs", "Rigs in the rig cache")?,
            resident_bytes: IntGauge::new("vips_process_resident_bytes", "Resident set size")?,
            peak_resident_bytes: IntGauge::new(
                "vips_process_peak_resident_bytes",
                "Peak resident set size",
            )?,
            registry,
        };
        m.registry.register(Box::new(m.requests.clone()))?;
        m.registry.register(Box::new(m.request_seconds.clone()))?;
        for c in [
            &m.queue_seconds,
            &m.inference_seconds,
            &m.step_seconds,
            &m.batch_rows,
            &m.batch_jobs,
        ] {
            m.registry.register(Box::new(c.clone()))?;
        }
        for g in [
            &m.queue_depth,
            &m.in_flight,
            &m.cache_bytes,
            &m.cache_rigs,
            &m.resident_bytes,
            &m.peak_resident_bytes,
        ] {
            m.registry.register(Box::new(g.clone()))?;
        }
        for c in [&m.rejected, &m.cancelled, &m.deadline_exceeded] {
            m.registry.register(Box::new(c.clone()))?;
        }
        m.registry.register(Box::new(m.cache.clone()))?;
        Ok(m)
    }

    /// Renders every metric in the Prometheus text format.
    pub fn render(&self) -> String {
        if let Some((rss, hwm)) = process_memory() {
            self.resident_bytes.set(rss);
            self.peak_resident_bytes.set(hwm);
        }
        let mut buf = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut buf) {
            tracing::warn!(error = %e, "encoding metrics");
        }
        String::from_utf8_lossy(&buf).into_owned()
    }
}

/// (VmRSS, VmHWM) of this process in bytes.
fn process_memory() -> Option<(i64, i64)> {
    let rss = proc_status_bytes(None, "VmRSS:")?;
    let hwm = proc_status_bytes(None, "VmHWM:")?;
    Some((rss as i64, hwm as i64))
}

/// A memory field (`VmRSS:`, `VmHWM:`, ...) of `/proc/<pid>/status` in bytes (Linux); `None`
/// for this process. `None` where the file or field is missing.
pub fn proc_status_bytes(pid: Option<u32>, key: &str) -> Option<u64> {
    let path = match pid {
        Some(p) => format!("/proc/{p}/status"),
        None => "/proc/self/status".to_string(),
    };
    let status = std::fs::read_to_string(path).ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Serves `GET /metrics` on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let m = metrics.clone();
            async move {
                (
                    [(axum::http::header::CONTENT_TYPE, prometheus::TEXT_FORMAT)],
                    m.render(),
                )
            }
        }),
    );
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}

/// Binds the metrics listener.
pub async fn bind(addr: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await
}
