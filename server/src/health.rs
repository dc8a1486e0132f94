//! grpc.health.v1 with Watch streams that end on shutdown.
//!
//! tonic-health's service keeps a `Watch` stream open for as long as the client holds it. A
//! graceful shutdown waits for every open call, so a single load balancer or probe watching
//! health would hold the drain until `--drain-timeout`. [`DrainingHealth`] delegates to
//! tonic-health and, once [`HealthShutdown::begin`] is called, sends every watcher a final
//! NOT_SERVING and closes its stream.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tokio::sync::watch;
use tonic::{Request, Response, Status};
use tonic_health::pb::health_check_response::ServingStatus as PbStatus;
use tonic_health::pb::health_server::{Health, HealthServer};
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};
use tonic_health::server::{HealthReporter, HealthService};

/// The health service: tonic-health's answers, with Watch streams closed at shutdown.
pub struct DrainingHealth {
    inner: HealthService,
    stopping: watch::Receiver<bool>,
}

/// Ends the Watch streams of a [`DrainingHealth`].
#[derive(Clone)]
pub struct HealthShutdown(watch::Sender<bool>);

impl HealthShutdown {
    /// Sends every open and future Watch stream a final NOT_SERVING and closes it. Call it
    /// after setting the statuses to NOT_SERVING.
    pub fn begin(&self) {
        self.0.send_replace(true);
    }
}

/// The health server for `reporter`'s statuses and the handle that closes its Watch streams.
pub fn draining_health(reporter: HealthReporter) -> (HealthServer<DrainingHealth>, HealthShutdown) {
    let (tx, rx) = watch::channel(false);
    let service = DrainingHealth {
        inner: HealthService::from_health_reporter(reporter),
        stopping: rx,
    };
    (HealthServer::new(service), HealthShutdown(tx))
}

/// A Watch stream's items.
type WatchItem = Result<HealthCheckResponse, Status>;

#[tonic::async_trait]
impl Health for DrainingHealth {
    async fn check(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<HealthCheckResponse>, Status> {
        self.inner.check(request).await
    }

    type WatchStream = Pin<Box<dyn Stream<Item = WatchItem> + Send>>;

    async fn watch(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let updates = self.inner.watch(request).await?.into_inner();
        let mut stopping = self.stopping.clone();
        let stopped = async move {
            // An error means the sender is gone, which only happens when the server is.
            let _ = stopping.wait_for(|s| *s).await;
        };
        let last = futures::stream::once(async {
            Ok(HealthCheckResponse {
                status: PbStatus::NotServing as i32,
            })
        });
        Ok(Response::new(Box::pin(
            updates.take_until(stopped).chain(last),
        )))
    }
}
