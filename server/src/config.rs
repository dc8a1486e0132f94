//! Server configuration: CLI flags, each also settable by a `VIPS_*` environment variable.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

/// Log output format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line (for log shippers).
    Json,
}

/// vips-server configuration.
#[derive(Clone, Debug, Parser)]
#[command(
    name = "vips-server",
    version,
    about = "The vips gRPC pose-space service"
)]
pub struct Config {
    /// gRPC listen address (port 0 picks a free port).
    #[arg(long, env = "VIPS_LISTEN", default_value = "0.0.0.0:50051")]
    pub listen: SocketAddr,

    /// Prometheus metrics HTTP listen address; `off` disables the endpoint.
    #[arg(long, env = "VIPS_METRICS_LISTEN", default_value = "0.0.0.0:9090", value_parser = parse_optional_addr)]
    pub metrics_listen: OptionalAddr,

    /// Directory with model weights that overrides the embedded default model.
    #[arg(long, env = "VIPS_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,

    /// Longest deadline honoured; requests without grpc-timeout get this one.
    #[arg(long, env = "VIPS_MAX_DEADLINE", default_value = "60s", value_parser = parse_duration)]
    pub max_deadline: Duration,

    /// Requests admitted at once (queued or running); more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "VIPS_MAX_IN_FLIGHT", default_value_t = 64)]
    pub max_in_flight: usize,

    /// Largest request or response message, bytes.
    #[arg(long, env = "VIPS_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_message_bytes: usize,

    /// Rows (poses being denoised) per model step. The model thread runs up to 4 steps' worth
    /// of rows, round-robin; jobs beyond wait in the queue, in order.
    #[arg(long, env = "VIPS_MAX_BATCH_ROWS", default_value_t = 64)]
    pub max_batch_rows: usize,

    /// Memory bound of the in-memory rig cache, bytes.
    #[arg(long, env = "VIPS_CACHE_BYTES", default_value_t = 512 * 1024 * 1024)]
    pub cache_bytes: usize,

    /// Directory where uploaded rigs persist across restarts; unset keeps rigs in memory only.
    #[arg(long, env = "VIPS_CACHE_DIR")]
    pub cache_dir: Option<PathBuf>,

    /// Disk bound of the persisted rig directory, bytes (oldest files go first).
    #[arg(long, env = "VIPS_CACHE_DISK_BYTES", default_value_t = 4 * 1024 * 1024 * 1024)]
    pub cache_disk_bytes: u64,

    /// Bearer token required on every PoseSpace call (health stays open for probes).
    #[arg(long, env = "VIPS_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,

    /// TLS certificate chain (PEM); enables TLS together with --tls-key.
    #[arg(long, env = "VIPS_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// TLS private key (PEM).
    #[arg(long, env = "VIPS_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// Log format.
    #[arg(long, env = "VIPS_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,

    /// Poses in the warmup sample run before health turns SERVING.
    #[arg(long, env = "VIPS_WARMUP_COUNT", default_value_t = 1)]
    pub warmup_count: usize,

    /// DDIM steps of the warmup sample.
    #[arg(long, env = "VIPS_WARMUP_STEPS", default_value_t = 4)]
    pub warmup_steps: usize,

    /// Joints per uploaded rig.
    #[arg(long, env = "VIPS_MAX_JOINTS", default_value_t = 512)]
    pub max_joints: usize,

    /// Mesh vertices per uploaded rig.
    #[arg(long, env = "VIPS_MAX_VERTICES", default_value_t = 500_000)]
    pub max_vertices: usize,

    /// Poses per Sample / ProjectEdit request (capped by the model's own limit). One request's
    /// rows run as one job, so this bounds how long a single call can hold the model; larger
    /// counts go through SampleStream.
    #[arg(long, env = "VIPS_MAX_COUNT", default_value_t = 256)]
    pub max_count: usize,

    /// Poses per SampleStream request.
    #[arg(long, env = "VIPS_MAX_STREAM_COUNT", default_value_t = 100_000)]
    pub max_stream_count: usize,

    /// Output floats per response message.
    #[arg(long, env = "VIPS_MAX_OUTPUT_VALUES", default_value_t = 8 * 1024 * 1024)]
    pub max_output_values: u64,

    /// How long shutdown waits for in-flight requests before it gives up.
    #[arg(long, env = "VIPS_DRAIN_TIMEOUT", default_value = "30s", value_parser = parse_duration)]
    pub drain_timeout: Duration,
}

impl Config {
    /// The configuration with every default (no flags, no environment), listening on an
    /// ephemeral loopback port with metrics off: what in-process tests start from.
    pub fn for_tests() -> Config {
        let mut c = Config::parse_from(["vips-server"]);
        c.listen = SocketAddr::from(([127, 0, 0, 1], 0));
        c.metrics_listen = OptionalAddr(None);
        c.model_dir = None;
        c.cache_dir = None;
        c.auth_token = None;
        c.tls_cert = None;
        c.tls_key = None;
        c
    }
}

/// A listen address that may be switched off.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OptionalAddr(pub Option<SocketAddr>);

fn parse_optional_addr(s: &str) -> Result<OptionalAddr, String> {
    if s.eq_ignore_ascii_case("off") || s.is_empty() {
        return Ok(OptionalAddr(None));
    }
    s.parse::<SocketAddr>()
        .map(|a| OptionalAddr(Some(a)))
        .map_err(|e| format!("`{s}`: {e} (use host:port or `off`)"))
}

/// Parses `250ms`, `30s`, `5m`, `1h` or a bare number of seconds.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let (num, unit) = match s.find(|c: char| !(c.is_ascii_digit() || c == '.')) {
        Some(i) => s.split_at(i),
        None => (s, "s"),
    };
    let v: f64 = num
        .parse()
        .map_err(|_| format!("`{s}`: expected a number with unit ms, s, m or h"))?;
    let secs = match unit {
        "ms" => v / 1000.0,
        "s" => v,
        "m" => v * 60.0,
        "h" => v * 3600.0,
        _ => return Err(format!("`{s}`: unknown unit `{unit}` (ms, s, m, h)")),
    };
    if !secs.is_finite() || !(0.0..=1e9).contains(&secs) {
        return Err(format!("`{s}`: out of range"));
    }
    Ok(Duration::from_secs_f64(secs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse() {
        assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
        assert_eq!(parse_duration("2m").unwrap(), Duration::from_secs(120));
        assert_eq!(parse_duration("3").unwrap(), Duration::from_secs(3));
        assert!(parse_duration("3 parsecs").is_err());
        assert!(parse_duration("-1s").is_err());
    }

    #[test]
    fn metrics_can_be_switched_off() {
        assert_eq!(parse_optional_addr("off").unwrap(), OptionalAddr(None));
        assert!(parse_optional_addr("127.0.0.1:9").unwrap().0.is_some());
        assert!(parse_optional_addr("nope").is_err());
    }
}
