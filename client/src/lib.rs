//! vips client: a thin typed async API over the generated `vips.v1` stubs, the `vips` CLI
//! ([`cli`]) and its load tester ([`loadtest`]).
//!
//! [`Client`] remembers the bytes of every rig it uploaded. When a call names a rig by id and
//! the server answers NOT_FOUND (a fresh replica, or an evicted rig), the client uploads the rig
//! again and retries once, so callers can treat rig ids as stable across replicas.

pub mod cli;
pub mod loadtest;
pub mod posejson;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tonic::Status;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

pub use server::proto as pb;
use server::proto::pose_space_client::PoseSpaceClient;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The endpoint is malformed or TLS setup failed.
    #[error("endpoint `{endpoint}`: {reason}")]
    Endpoint {
        /// The endpoint.
        endpoint: String,
        /// What is wrong.
        reason: String,
    },
    /// Connecting failed.
    #[error("connecting to {endpoint}: {source}")]
    Connect {
        /// The endpoint.
        endpoint: String,
        /// The transport error.
        source: tonic::transport::Error,
    },
    /// The server answered with an error status (or the call's own deadline passed).
    #[error("{}: {}", server::edge::code_name(.0.code()), .0.message())]
    Status(Status),
    /// A call needs something the client does not have.
    #[error("{0}")]
    Usage(String),
}

impl From<Status> for ClientError {
    fn from(s: Status) -> ClientError {
        // tonic's client transport enforces grpc-timeout itself and reports its own expiry as
        // CANCELLED "Timeout expired"; gRPC semantics (and the server) call it
        // DEADLINE_EXCEEDED.
        if s.code() == tonic::Code::Cancelled && s.message() == "Timeout expired" {
            return ClientError::Status(Status::deadline_exceeded(
                "deadline exceeded (the call's own timeout expired before the answer came)",
            ));
        }
        ClientError::Status(s)
    }
}

impl ClientError {
    /// The gRPC code of a status error (`None` for connection and usage errors).
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            ClientError::Status(s) => Some(s.code()),
            _ => None,
        }
    }
}

/// TLS settings.
#[derive(Clone, Debug, Default)]
pub struct TlsOptions {
    /// PEM of the CA that signed the server certificate.
    pub ca_pem: Option<Vec<u8>>,
    /// The name to verify the server certificate against (defaults to the endpoint's host).
    pub domain: Option<String>,
}

/// How to connect.
#[derive(Clone, Debug)]
pub struct ConnectOptions {
    /// `http://host:port` or `https://host:port`.
    pub endpoint: String,
    /// Per-call deadline sent as grpc-timeout (none: the server's maximum applies).
    pub timeout: Option<Duration>,
    /// Connection timeout.
    pub connect_timeout: Duration,
    /// TLS; `None` for plaintext (an `https` endpoint then uses TLS with default settings).
    pub tls: Option<TlsOptions>,
    /// Bearer token sent as `authorization` metadata.
    pub token: Option<String>,
}

impl ConnectOptions {
    /// Plaintext options for `endpoint` with a 5 s connect timeout and no call deadline.
    pub fn new(endpoint: impl Into<String>) -> ConnectOptions {
        ConnectOptions {
            endpoint: endpoint.into(),
            timeout: None,
            connect_timeout: Duration::from_secs(5),
            tls: None,
            token: None,
        }
    }
}

/// Adds the bearer token to every call.
#[derive(Clone)]
pub struct TokenInterceptor {
    header: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(h) = &self.header {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    }
}

type Channelled = InterceptedService<Channel, TokenInterceptor>;

/// The source of a rig this client uploaded, kept for re-uploads.
#[derive(Clone, Debug)]
enum Uploaded {
    Glb(Arc<[u8]>),
    Structured(pb::StructuredRig),
}

/// A connected client. Cheap to clone; clones share the connection and the upload memory.
#[derive(Clone)]
pub struct Client {
    stub: PoseSpaceClient<Channelled>,
    health: HealthClient<Channelled>,
    timeout: Option<Duration>,
    uploaded: Arc<Mutex<HashMap<String, Uploaded>>>,
}

/// Requests that name a rig.
pub trait RigRequest: Clone {
    /// The rig id the request names, if it names one by id.
    fn rig_id(&self) -> Option<&str>;
}

macro_rules! rig_request {
    ($($t:ty),*) => {$(
        impl RigRequest for $t {
            fn rig_id(&self) -> Option<&str> {
                match self.rig.as_ref().and_then(|r| r.rig.as_ref()) {
                    Some(pb::rig_ref::Rig::RigId(id)) => Some(id),
                    _ => None,
                }
            }
        }
    )*};
}
rig_request!(
    pb::SampleRequest,
    pb::InvertRequest,
    pb::ProjectEditRequest,
    pb::InterpolateRequest
);

/// A RigRef naming a rig by id.
pub fn rig_id(id: impl Into<String>) -> Option<pb::RigRef> {
    Some(pb::RigRef {
        rig: Some(pb::rig_ref::Rig::RigId(id.into())),
    })
}

impl Client {
    /// Connects to the server.
    pub async fn connect(opts: ConnectOptions) -> Result<Client, ClientError> {
        let bad = |reason: String| ClientError::Endpoint {
            endpoint: opts.endpoint.clone(),
            reason,
        };
        let mut endpoint = Endpoint::from_shared(opts.endpoint.clone())
            .map_err(|e| bad(e.to_string()))?
            .connect_timeout(opts.connect_timeout)
            .tcp_nodelay(true);
        let tls = match (&opts.tls, opts.endpoint.starts_with("https://")) {
            (Some(t), _) => Some(t.clone()),
            (None, true) => Some(TlsOptions::default()),
            (None, false) => None,
        };
        if let Some(t) = tls {
            let mut cfg = ClientTlsConfig::new();
            if let Some(ca) = &t.ca_pem {
                cfg = cfg.ca_certificate(Certificate::from_pem(ca));
            }
            if let Some(d) = &t.domain {
                cfg = cfg.domain_name(d.clone());
            }
            endpoint = endpoint.tls_config(cfg).map_err(|e| bad(e.to_string()))?;
        }
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| ClientError::Connect {
                endpoint: opts.endpoint.clone(),
                source,
            })?;
        let header =
            match &opts.token {
                Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| {
                    ClientError::Usage("the token is not valid ASCII metadata".into())
                })?),
                None => None,
            };
        let interceptor = TokenInterceptor { header };
        let stub = PoseSpaceClient::with_interceptor(channel.clone(), interceptor.clone())
            .max_decoding_message_size(usize::MAX)
            .max_encoding_message_size(usize::MAX);
        Ok(Client {
            stub,
            health: HealthClient::with_interceptor(channel, interceptor),
            timeout: opts.timeout,
            uploaded: Arc::new(Mutex::new(HashMap::new())),
        })
    }

    /// A client sharing this one's connection with another per-call deadline.
    pub fn with_timeout(&self, timeout: Option<Duration>) -> Client {
        Client {
            timeout,
            ..self.clone()
        }
    }

    fn request<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        if let Some(t) = self.timeout {
            r.set_timeout(t);
        }
        r
    }

    fn remember(&self, id: &str, source: Uploaded) {
        self.uploaded
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string(), source);
    }

    /// Uploads a GLB (or data-URI glTF) file; the client keeps the bytes for re-uploads.
    pub async fn upload_glb(
        &self,
        bytes: impl Into<Arc<[u8]>>,
    ) -> Result<pb::RigInfo, ClientError> {
        let bytes = bytes.into();
        let info = self
            .upload_raw(pb::upload_rig_request::Source::Glb(bytes.to_vec()))
            .await?;
        self.remember(&info.rig_id, Uploaded::Glb(bytes));
        Ok(info)
    }

    /// Uploads a structured rig; the client keeps it for re-uploads.
    pub async fn upload_structured(
        &self,
        rig: pb::StructuredRig,
    ) -> Result<pb::RigInfo, ClientError> {
        let info = self
            .upload_raw(pb::upload_rig_request::Source::Structured(rig.clone()))
            .await?;
        self.remember(&info.rig_id, Uploaded::Structured(rig));
        Ok(info)
    }

    async fn upload_raw(
        &self,
        source: pb::upload_rig_request::Source,
    ) -> Result<pb::RigInfo, ClientError> {
        let msg = pb::UploadRigRequest {
            source: Some(source),
            name: String::new(),
        };
        Ok(self
            .stub
            .clone()
            .upload_rig(self.request(msg))
            .await?
            .into_inner())
    }

    /// Runs `call`, and if the server does not know the request's rig but this client uploaded
    /// it, uploads it again and retries once.
    async fn with_reupload<Req, Resp, Fut>(
        &self,
        msg: Req,
        call: impl Fn(PoseSpaceClient<Channelled>, tonic::Request<Req>) -> Fut,
    ) -> Result<Resp, ClientError>
    where
        Req: RigRequest,
        Fut: Future<Output = Result<tonic::Response<Resp>, Status>>,
    {
        match call(self.stub.clone(), self.request(msg.clone())).await {
            Ok(r) => Ok(r.into_inner()),
            Err(s)
                if s.code() == tonic::Code::NotFound
                    && s.metadata().get(server::edge::RIG_NOT_FOUND_KEY).is_some() =>
            {
                let Some(id) = msg.rig_id() else {
                    return Err(s.into());
                };
                let source = self
                    .uploaded
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .get(id)
                    .cloned();
                let Some(source) = source else {
                    return Err(s.into());
                };
                tracing::debug!(rig_id = id, "server lost the rig; uploading it again");
                let info = match source {
                    Uploaded::Glb(b) => {
                        self.upload_raw(pb::upload_rig_request::Source::Glb(b.to_vec()))
                            .await?
                    }
                    Uploaded::Structured(r) => {
                        self.upload_raw(pb::upload_rig_request::Source::Structured(r))
                            .await?
                    }
                };
                if info.rig_id != id {
                    return Err(ClientError::Usage(format!(
                        "re-uploaded rig {id} came back as {}: the server hashes rigs differently",
                        info.rig_id
                    )));
                }
                Ok(call(self.stub.clone(), self.request(msg))
                    .await?
                    .into_inner())
            }
            Err(s) => Err(s.into()),
        }
    }

    /// Samples poses.
    pub async fn sample(&self, req: pb::SampleRequest) -> Result<pb::SampleResponse, ClientError> {
        self.with_reupload(req, |mut c, r| async move { c.sample(r).await })
            .await
    }

    /// Samples poses as a stream of chunks.
    pub async fn sample_stream(
        &self,
        req: pb::SampleRequest,
    ) -> Result<tonic::Streaming<pb::SampleChunk>, ClientError> {
        self.with_reupload(req, |mut c, r| async move { c.sample_stream(r).await })
            .await
    }

    /// Inverts poses into latents.
    pub async fn invert(&self, req: pb::InvertRequest) -> Result<pb::InvertResponse, ClientError> {
        self.with_reupload(req, |mut c, r| async move { c.invert(r).await })
            .await
    }

    /// Projects handle edits onto the pose space.
    pub async fn project_edit(
        &self,
        req: pb::ProjectEditRequest,
    ) -> Result<pb::ProjectEditResponse, ClientError> {
        self.with_reupload(req, |mut c, r| async move { c.project_edit(r).await })
            .await
    }

    /// Interpolates between two poses or latents.
    pub async fn interpolate(
        &self,
        req: pb::InterpolateRequest,
    ) -> Result<pb::InterpolateResponse, ClientError> {
        self.with_reupload(req, |mut c, r| async move { c.interpolate(r).await })
            .await
    }

    /// Model, limits and defaults.
    pub async fn info(&self) -> Result<pb::ServiceInfo, ClientError> {
        Ok(self
            .stub
            .clone()
            .get_info(self.request(pb::GetInfoRequest {}))
            .await?
            .into_inner())
    }

    /// grpc.health.v1 Check for `service` ("" = the whole server).
    pub async fn health(&self, service: &str) -> Result<ServingStatus, ClientError> {
        let msg = tonic_health::pb::HealthCheckRequest {
            service: service.to_string(),
        };
        let r = self
            .health
            .clone()
            .check(self.request(msg))
            .await?
            .into_inner();
        Ok(ServingStatus::try_from(r.status).unwrap_or(ServingStatus::Unknown))
    }

    /// grpc.health.v1 Watch for `service`.
    pub async fn health_watch(
        &self,
        service: &str,
    ) -> Result<tonic::Streaming<tonic_health::pb::HealthCheckResponse>, ClientError> {
        let msg = tonic_health::pb::HealthCheckRequest {
            service: service.to_string(),
        };
        Ok(self
            .health
            .clone()
            .watch(tonic::Request::new(msg))
            .await?
            .into_inner())
    }
}
