//! Assembles and runs the server: model, model thread, rig store, gRPC services (PoseSpace,
//! health, reflection), the metrics endpoint, TLS and graceful shutdown. The binary and the
//! in-process end-to-end tests both start the server through [`start`].

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use models::pose_space::{ModelError, PoseSpace};
use tokio::sync::{Semaphore, oneshot};
use tokio::task::JoinHandle;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic_health::ServingStatus;

use crate::config::Config;
use crate::edge::Auth;
use crate::metrics::{self, Metrics};
use crate::proto::pose_space_server::PoseSpaceServer;
use crate::request::{Defaults, Limits};
use crate::service::{AppState, PoseSpaceService};
use crate::store::{RigStore, StoreError};
use crate::worker::{Worker, WorkerConfig, WorkerState};

/// The service name health reports under (besides the overall "" entry).
pub const SERVICE_NAME: &str = "vips.v1.PoseSpace";

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Loading the model failed.
    #[error("loading the model: {0}")]
    Model(#[from] ModelError),
    /// The rig store could not be opened.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Binding a listener or reading a TLS file failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// The gRPC transport failed (bad TLS material, serve error).
    #[error("gRPC transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Setting up metrics or reflection failed.
    #[error("setup: {0}")]
    Setup(String),
}

/// A running server.
pub struct ServerHandle {
    /// The bound gRPC address.
    pub addr: SocketAddr,
    /// The bound metrics address, if enabled.
    pub metrics_addr: Option<SocketAddr>,
    /// The metrics, for in-process inspection.
    pub metrics: Arc<Metrics>,
    shutdown: Option<oneshot::Sender<()>>,
    serve: JoinHandle<Result<(), RunError>>,
    worker: Worker,
    model_thread: Option<std::thread::JoinHandle<()>>,
}

impl ServerHandle {
    /// Stops accepting calls, reports NOT_SERVING, lets in-flight requests finish, then stops
    /// the model thread.
    pub async fn shutdown(mut self) -> Result<(), RunError> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        self.wait().await
    }

    /// Waits for the server to stop (after [`ServerHandle::shutdown`] or a fatal error).
    pub async fn wait(mut self) -> Result<(), RunError> {
        let served = (&mut self.serve)
            .await
            .map_err(|e| RunError::Setup(format!("server task: {e}")))?;
        if let Some(t) = self.model_thread.take() {
            self.worker.stop();
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
        served
    }

    /// Serves until `signal` resolves (then shuts down gracefully) or the server fails.
    pub async fn run_until(mut self, signal: impl Future<Output = ()>) -> Result<(), RunError> {
        tokio::select! {
            _ = signal => {}
            r = &mut self.serve => {
                return r.map_err(|e| RunError::Setup(format!("server task: {e}")))?;
            }
        }
        self.shutdown().await
    }
}

/// Loads the model named by the configuration (a directory, or the embedded weights).
pub fn load_model(config: &Config) -> Result<PoseSpace, ModelError> {
    match &config.model_dir {
        Some(dir) => PoseSpace::load_dir(dir),
        None => PoseSpace::load_default(),
    }
}

/// Starts the server. Returns once the listeners are bound; health reports NOT_SERVING until
/// the model thread's warmup sample is done.
pub async fn start(config: Config) -> Result<ServerHandle, RunError> {
    let cfg = config.clone();
    let space = tokio::task::spawn_blocking(move || load_model(&cfg))
        .await
        .map_err(|e| RunError::Setup(format!("model loader: {e}")))??;
    start_with_model(config, space).await
}

/// Like [`start`], with a model already loaded.
pub async fn start_with_model(config: Config, space: PoseSpace) -> Result<ServerHandle, RunError> {
    let metrics = Arc::new(Metrics::new().map_err(|e| RunError::Setup(e.to_string()))?);
    let meta = space.meta().clone();
    let limits = Limits::new(&config, space.limits());
    tracing::info!(model = %meta.name, version = %meta.version, "model loaded");

    let (worker, model_thread) = Worker::spawn(
        Arc::new(space),
        WorkerConfig {
            max_batch_rows: config.max_batch_rows.max(1),
            warmup_count: config.warmup_count,
            warmup_steps: config.warmup_steps,
        },
        metrics.clone(),
    )
    .map_err(|source| RunError::Io {
        what: "starting the model thread".into(),
        source,
    })?;

    let store = RigStore::new(
        config.cache_bytes,
        config.cache_dir.clone(),
        config.cache_disk_bytes,
        limits.clone(),
        worker.clone(),
        metrics.clone(),
    )?;
    let state = Arc::new(AppState {
        store,
        worker: worker.clone(),
        limits: limits.clone(),
        defaults: Defaults::for_model(&meta),
        meta,
        metrics: metrics.clone(),
        admission: Arc::new(Semaphore::new(config.max_in_flight.max(1))),
    });

    // Health: NOT_SERVING until warmup; follows the model thread afterwards.
    let health = tonic_health::server::HealthReporter::new();
    let (health_service, health_shutdown) = crate::health::draining_health(health.clone());
    for name in ["", SERVICE_NAME] {
        health
            .set_service_status(name, ServingStatus::NotServing)
            .await;
    }
    let health_task = {
        let health = health.clone();
        let mut states = worker.state();
        tokio::spawn(async move {
            loop {
                let status = match &*states.borrow_and_update() {
                    WorkerState::Ready => ServingStatus::Serving,
                    _ => ServingStatus::NotServing,
                };
                for name in ["", SERVICE_NAME] {
                    health.set_service_status(name, status).await;
                }
                if states.changed().await.is_err() {
                    break;
                }
            }
        })
    };

    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| RunError::Setup(format!("reflection: {e}")))?;

    let pose_space = PoseSpaceServer::new(PoseSpaceService::new(state))
        .max_decoding_message_size(limits.max_message_bytes)
        .max_encoding_message_size(limits.max_message_bytes);
    let auth = Auth::new(config.auth_token.clone());
    let pose_space = InterceptedService::new(pose_space, auth.clone());
    let reflection = InterceptedService::new(reflection, auth);

    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .map_err(|source| RunError::Io {
            what: format!("binding {}", config.listen),
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| RunError::Io {
        what: "reading the bound address".into(),
        source,
    })?;

    let (shutdown_tx, shutdown_rx) = oneshot::channel::<()>();
    let (metrics_stop_tx, metrics_stop_rx) = oneshot::channel::<()>();
    let metrics_addr = match config.metrics_listen.0 {
        None => None,
        Some(a) => {
            let l = metrics::bind(a).await.map_err(|source| RunError::Io {
                what: format!("binding metrics {a}"),
                source,
            })?;
            let bound = l.local_addr().ok();
            let m = metrics.clone();
            tokio::spawn(async move {
                let stop = async {
                    let _ = metrics_stop_rx.await;
                };
                if let Err(e) = metrics::serve(l, m, stop).await {
                    tracing::error!(error = %e, "metrics server failed");
                }
            });
            bound
        }
    };

    let mut builder = Server::builder()
        // The transport's own timer is a backstop; handlers answer DEADLINE_EXCEEDED first.
        .timeout(config.max_deadline + Duration::from_secs(1));
    if let (Some(cert), Some(key)) = (&config.tls_cert, &config.tls_key) {
        let read = |p: &std::path::Path| {
            std::fs::read(p).map_err(|source| RunError::Io {
                what: format!("reading {}", p.display()),
                source,
            })
        };
        let identity = Identity::from_pem(read(cert)?, read(key)?);
        builder = builder.tls_config(ServerTlsConfig::new().identity(identity))?;
    }
    let router = builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(pose_space);

    tracing::info!(%addr, metrics = ?metrics_addr, tls = config.tls_cert.is_some(), "vips-server listening");
    let drain_timeout = config.drain_timeout;
    let serve = tokio::spawn(async move {
        let (drained_tx, drained_rx) = oneshot::channel::<()>();
        let signal = {
            let health = health.clone();
            async move {
                let _ = shutdown_rx.await;
                tracing::info!("shutting down: draining in-flight requests");
                health_task.abort();
                for name in ["", SERVICE_NAME] {
                    health
                        .set_service_status(name, ServingStatus::NotServing)
                        .await;
                }
                // Watchers get NOT_SERVING and their streams end, so they do not hold the
                // drain open.
                health_shutdown.begin();
                let _ = drained_tx.send(());
            }
        };
        // Our own listener (bound before warmup), so set TCP_NODELAY here: without it small
        // responses wait on delayed ACKs (~40 ms per call).
        let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
        let serving = router.serve_with_incoming_shutdown(incoming, signal);
        tokio::pin!(serving);
        let result = tokio::select! {
            r = &mut serving => r,
            _ = async {
                // After the shutdown signal, give in-flight calls `drain_timeout` to finish.
                let _ = drained_rx.await;
                tokio::time::sleep(drain_timeout).await;
            } => {
                tracing::warn!("drain timeout reached; dropping remaining calls");
                Ok(())
            }
        };
        let _ = metrics_stop_tx.send(());
        result.map_err(RunError::from)
    });

    Ok(ServerHandle {
        addr,
        metrics_addr,
        metrics,
        shutdown: Some(shutdown_tx),
        serve,
        worker,
        model_thread: Some(model_thread),
    })
}
