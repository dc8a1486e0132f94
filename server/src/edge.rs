//! The gRPC edge: the one place where errors become `tonic::Status`, plus deadline parsing and
//! bearer-token authentication. Client-input errors map to INVALID_ARGUMENT or NOT_FOUND with a
//! message naming the field; everything else is the server's fault and says so.

use std::time::{Duration, Instant};

use models::pose_space::ModelError;
use tonic::{Code, Status};

use crate::output::OutputError;
use crate::request::RequestError;
use crate::store::StoreError;
use crate::worker::WorkerError;

/// Metadata key set on NOT_FOUND for an unknown rig, so clients can re-upload without parsing
/// messages.
pub const RIG_NOT_FOUND_KEY: &str = "vips-rig-not-found";

/// Every error a handler can end with.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// Bad client input.
    #[error(transparent)]
    Request(#[from] RequestError),
    /// The rig store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The model thread failed the job.
    #[error(transparent)]
    Worker(#[from] WorkerError),
    /// Output rendering failed.
    #[error(transparent)]
    Output(#[from] OutputError),
    /// Too many requests in flight.
    #[error("server busy: {0} requests in flight; retry with backoff")]
    Overloaded(usize),
    /// The request's deadline passed.
    #[error("deadline exceeded")]
    DeadlineExceeded,
    /// The model has not finished loading or warming up.
    #[error("the model is not ready: {0}")]
    NotReady(String),
    /// Something the server did not expect (a bug).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Status {
        match e {
            ServiceError::Request(r) => request_status(r),
            ServiceError::Store(StoreError::Request(r)) => request_status(r),
            ServiceError::Store(StoreError::Worker(w)) | ServiceError::Worker(w) => {
                worker_status(w)
            }
            ServiceError::Store(s) => Status::internal(s.to_string()),
            ServiceError::Output(o) => Status::internal(o.to_string()),
            ServiceError::Overloaded(_) => Status::resource_exhausted(e.to_string()),
            ServiceError::DeadlineExceeded => Status::deadline_exceeded(e.to_string()),
            ServiceError::NotReady(_) => Status::unavailable(e.to_string()),
            ServiceError::Internal(_) => Status::internal(e.to_string()),
        }
    }
}

fn request_status(r: RequestError) -> Status {
    match &r {
        RequestError::Invalid { .. } => Status::invalid_argument(r.to_string()),
        RequestError::RigNotFound { id, .. } => {
            let mut s = Status::not_found(r.to_string());
            if let Ok(v) = id.parse() {
                s.metadata_mut().insert(RIG_NOT_FOUND_KEY, v);
            }
            s
        }
    }
}

fn worker_status(w: WorkerError) -> Status {
    match w {
        WorkerError::Model(ModelError::InvalidArgument { field, reason }) => {
            Status::invalid_argument(format!("{field}: {reason}"))
        }
        WorkerError::DeadlineExceeded { .. } => Status::deadline_exceeded(w.to_string()),
        WorkerError::Stopped => Status::unavailable(w.to_string()),
        WorkerError::Model(_) | WorkerError::Panicked(_) => Status::internal(w.to_string()),
    }
}

/// A stable lowercase name of a status code, for metrics labels and load-test reports.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// The request's deadline: its grpc-timeout, capped by the server maximum (which also applies
/// when the client sent none). A small margin makes the server answer DEADLINE_EXCEEDED itself
/// before the transport's own timer cancels the call.
pub fn deadline(metadata: &tonic::metadata::MetadataMap, max: Duration, start: Instant) -> Instant {
    let margin = Duration::from_millis(2);
    let asked = metadata
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout);
    let d = asked.map_or(max, |a| a.min(max));
    start + d.saturating_sub(margin)
}

/// Parses a grpc-timeout value: up to 8 digits and a unit (H, M, S, m, u, n).
pub fn parse_grpc_timeout(s: &str) -> Option<Duration> {
    let unit = s.chars().last()?;
    let digits = &s[..s.len() - unit.len_utf8()];
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let v: u64 = digits.parse().ok()?;
    Some(match unit {
        'H' => Duration::from_secs(v * 3600),
        'M' => Duration::from_secs(v * 60),
        'S' => Duration::from_secs(v),
        'm' => Duration::from_millis(v),
        'u' => Duration::from_micros(v),
        'n' => Duration::from_nanos(v),
        _ => return None,
    })
}

/// Checks `authorization: Bearer <token>` when a token is configured.
#[derive(Clone)]
pub struct Auth {
    token: Option<std::sync::Arc<str>>,
}

impl Auth {
    /// An interceptor requiring `token` (or allowing everything when `None`).
    pub fn new(token: Option<String>) -> Auth {
        Auth {
            token: token.filter(|t| !t.is_empty()).map(Into::into),
        }
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        let Some(want) = &self.token else {
            return Ok(req);
        };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match got {
            Some(got) if constant_time_eq(got.as_bytes(), want.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("invalid bearer token")),
            None => Err(Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata",
            )),
        }
    }
}

/// Compares without an early exit, so timing does not reveal how much of a token matched.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    #[test]
    fn grpc_timeouts_parse() {
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("123456789S"), None);
        assert_eq!(parse_grpc_timeout("S"), None);
        assert_eq!(parse_grpc_timeout("5x"), None);
        assert_eq!(parse_grpc_timeout("5é"), None);
    }

    #[test]
    fn deadline_is_capped_by_the_server_max() {
        let mut md = tonic::metadata::MetadataMap::new();
        let now = Instant::now();
        assert!(deadline(&md, Duration::from_secs(1), now) <= now + Duration::from_secs(1));
        md.insert("grpc-timeout", "100S".parse().unwrap());
        assert!(deadline(&md, Duration::from_secs(1), now) <= now + Duration::from_secs(1));
        md.insert("grpc-timeout", "100m".parse().unwrap());
        assert!(deadline(&md, Duration::from_secs(1), now) <= now + Duration::from_millis(100));
    }

    #[test]
    fn client_errors_keep_their_field() {
        let s: Status =
            ServiceError::Request(RequestError::invalid("handles[2].target.x", "not finite"))
                .into();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "handles[2].target.x: not finite");
        let s: Status = ServiceError::Request(RequestError::RigNotFound {
            field: "rig.rig_id".into(),
            id: "ab".into(),
        })
        .into();
        assert_eq!(s.code(), Code::NotFound);
        assert!(s.metadata().get(RIG_NOT_FOUND_KEY).is_some());
    }

    #[test]
    fn auth_checks_the_bearer_token() {
        let mut auth = Auth::new(Some("s3cret".into()));
        assert_eq!(
            auth.call(tonic::Request::new(())).unwrap_err().code(),
            Code::Unauthenticated
        );
        let mut bad = tonic::Request::new(());
        bad.metadata_mut()
            .insert("authorization", "Bearer nope".parse().unwrap());
        assert_eq!(auth.call(bad).unwrap_err().code(), Code::Unauthenticated);
        let mut good = tonic::Request::new(());
        good.metadata_mut()
            .insert("authorization", "Bearer s3cret".parse().unwrap());
        assert!(auth.call(good).is_ok());
        assert!(Auth::new(None).call(tonic::Request::new(())).is_ok());
    }
}
