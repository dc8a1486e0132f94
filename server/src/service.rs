//! The `vips.v1.PoseSpace` gRPC service: admission, deadlines, rig lookup, the model job and
//! output rendering, with metrics for every call.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::Stream;
use models::net::ModelMeta;
use models::pose_space::{JobOutput, JobRequest};
use models::rig::Rig;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tonic::{Request, Response, Status};

use crate::convert;
use crate::edge::{self, ServiceError};
use crate::metrics::Metrics;
use crate::output::{self, PoseOutputs};
use crate::proto as pb;
use crate::request::{Defaults, Limits, OutputSpec, RigSource, UploadSource};
use crate::store::{RigStore, Source, StoredRig, check_rig};
use crate::worker::{Worker, WorkerState};

/// Everything the handlers share.
pub struct AppState {
    /// The rig store.
    pub store: RigStore,
    /// The model thread.
    pub worker: Worker,
    /// Edge limits.
    pub limits: Limits,
    /// Request defaults.
    pub defaults: Defaults,
    /// The loaded model's description.
    pub meta: ModelMeta,
    /// Metrics.
    pub metrics: Arc<Metrics>,
    /// The global admission limit.
    pub admission: Arc<Semaphore>,
}

/// The service implementation.
#[derive(Clone)]
pub struct PoseSpaceService {
    state: Arc<AppState>,
}

impl PoseSpaceService {
    /// Wraps the shared state.
    pub fn new(state: Arc<AppState>) -> PoseSpaceService {
        PoseSpaceService { state }
    }
}

/// An admission permit that keeps the in-flight gauge in step.
struct Admitted {
    _permit: OwnedSemaphorePermit,
    metrics: Arc<Metrics>,
}

impl Drop for Admitted {
    fn drop(&mut self) {
        self.metrics.in_flight.dec();
    }
}

/// Records a call's outcome once; a call dropped before it finished (the client cancelled)
/// counts as CANCELLED.
struct CallRecord {
    rpc: &'static str,
    start: Instant,
    metrics: Arc<Metrics>,
    done: bool,
}

impl CallRecord {
    fn finish(&mut self, code: tonic::Code) {
        if self.done {
            return;
        }
        self.done = true;
        let m = &self.metrics;
        m.requests
            .with_label_values(&[self.rpc, edge::code_name(code)])
            .inc();
        m.request_seconds
            .with_label_values(&[self.rpc])
            .observe(self.start.elapsed().as_secs_f64());
    }
}

impl Drop for CallRecord {
    fn drop(&mut self) {
        self.finish(tonic::Code::Cancelled);
    }
}

impl PoseSpaceService {
    fn record(&self, rpc: &'static str) -> CallRecord {
        CallRecord {
            rpc,
            start: Instant::now(),
            metrics: self.state.metrics.clone(),
            done: false,
        }
    }

    fn admit(&self) -> Result<Admitted, ServiceError> {
        match self.state.worker.state().borrow().clone() {
            WorkerState::Failed(why) => return Err(ServiceError::NotReady(why)),
            WorkerState::Stopped => {
                return Err(ServiceError::NotReady("the model thread stopped".into()));
            }
            WorkerState::WarmingUp | WorkerState::Ready => {}
        }
        let permit = self
            .state
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| {
                self.state.metrics.rejected.inc();
                ServiceError::Overloaded(self.state.limits.max_in_flight)
            })?;
        self.state.metrics.in_flight.inc();
        Ok(Admitted {
            _permit: permit,
            metrics: self.state.metrics.clone(),
        })
    }

    /// Runs a unary handler body under admission, the deadline and metrics.
    async fn unary<T, Fut>(
        &self,
        rpc: &'static str,
        metadata: &tonic::metadata::MetadataMap,
        body: impl FnOnce(Instant) -> Fut,
    ) -> Result<Response<T>, Status>
    where
        Fut: Future<Output = Result<T, ServiceError>>,
    {
        let mut record = self.record(rpc);
        let result = async {
            let _admitted = self.admit()?;
            let deadline = edge::deadline(metadata, self.state.limits.max_deadline, record.start);
            match tokio::time::timeout_at(deadline.into(), body(deadline)).await {
                Ok(r) => r,
                Err(_) => Err(ServiceError::DeadlineExceeded),
            }
        }
        .await;
        let result = result.map(Response::new).map_err(Status::from);
        record.finish(
            result
                .as_ref()
                .map_or_else(Status::code, |_| tonic::Code::Ok),
        );
        if let Err(s) = &result {
            log_error(rpc, s);
        }
        result
    }

    async fn resolve(&self, rig: &RigSource) -> Result<Arc<StoredRig>, ServiceError> {
        Ok(match rig {
            RigSource::Id(id) => self.state.store.get("rig.rig_id", id).await?.0,
            RigSource::Glb(bytes) => {
                self.state
                    .store
                    .put_glb("rig.glb", bytes.clone(), "")
                    .await?
            }
        })
    }

    async fn job(
        &self,
        stored: &StoredRig,
        request: JobRequest,
        deadline: Instant,
    ) -> Result<JobOutput, ServiceError> {
        Ok(self
            .state
            .worker
            .run(stored.prepared.clone(), request, deadline)
            .await?
            .output)
    }
}

fn log_error(rpc: &str, s: &Status) {
    match s.code() {
        tonic::Code::Internal | tonic::Code::Unavailable | tonic::Code::Unknown => {
            tracing::error!(rpc, code = ?s.code(), message = s.message(), "request failed")
        }
        _ => tracing::debug!(rpc, code = ?s.code(), message = s.message(), "request refused"),
    }
}

/// Renders poses on a blocking thread (kinematics, skinning and export are CPU work that must
/// not stall the async runtime or the model thread).
async fn render(
    rig: Arc<Rig>,
    poses: Vec<Vec<glam::Vec3>>,
    spec: OutputSpec,
    clip: &'static str,
) -> Result<PoseOutputs, ServiceError> {
    tokio::task::spawn_blocking(move || output::render(&rig, poses, &spec, clip))
        .await
        .map_err(|e| ServiceError::Internal(format!("render task: {e}")))?
        .map_err(ServiceError::from)
}

fn unexpected(what: &str, got: &JobOutput) -> ServiceError {
    let kind = match got {
        JobOutput::Poses { .. } => "poses",
        JobOutput::Latents { .. } => "latents",
        JobOutput::Edited { .. } => "edited poses",
    };
    ServiceError::Internal(format!("the model returned {kind} for a {what} job"))
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::SampleChunk, Status>> + Send>>;

#[tonic::async_trait]
impl pb::pose_space_server::PoseSpace for PoseSpaceService {
    async fn upload_rig(
        &self,
        request: Request<pb::UploadRigRequest>,
    ) -> Result<Response<pb::RigInfo>, Status> {
        let (metadata, _, msg) = request.into_parts();
        self.unary("UploadRig", &metadata, |_| async move {
            let st = &self.state;
            let v = convert::upload(msg, &st.limits)?;
            let stored = match v.source {
                UploadSource::Glb(bytes) => st.store.put_glb("glb", bytes, &v.name).await?,
                UploadSource::Structured(rig) => {
                    check_rig("structured", &rig, &st.limits)?;
                    st.store.put(*rig, Source::Structured).await?
                }
            };
            Ok(convert::rig_info(&stored.id, &stored.rig))
        })
        .await
    }

    async fn sample(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<pb::SampleResponse>, Status> {
        let (metadata, _, msg) = request.into_parts();
        self.unary("Sample", &metadata, |deadline| async move {
            let st = &self.state;
            let v = convert::sample(msg, &st.limits, &st.defaults, false)?;
            let stored = self.resolve(&v.rig).await?;
            v.output.check(&stored.rig, v.count, &st.limits)?;
            let poses = match self.job(&stored, v.job(v.count, v.seed), deadline).await? {
                JobOutput::Poses { poses } => poses,
                other => return Err(unexpected("sample", &other)),
            };
            let out = render(stored.rig.clone(), poses, v.output.clone(), "sample").await?;
            Ok(pb::SampleResponse {
                rig_id: stored.id.clone(),
                poses: Some(convert::pose_set(out)),
            })
        })
        .await
    }

    type SampleStreamStream = ChunkStream;

    async fn sample_stream(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<Self::SampleStreamStream>, Status> {
        let (metadata, _, msg) = request.into_parts();
        let mut record = self.record("SampleStream");
        // Validation, admission and the rig lookup answer before the stream starts.
        let setup = async {
            let admitted = self.admit()?;
            let st = &self.state;
            let deadline = edge::deadline(&metadata, st.limits.max_deadline, record.start);
            let v = convert::sample(msg, &st.limits, &st.defaults, true)?;
            let stored = self.resolve(&v.rig).await?;
            v.output
                .check(&stored.rig, v.chunk_size.min(v.count), &st.limits)?;
            Ok::<_, ServiceError>((admitted, deadline, v, stored))
        };
        let (admitted, deadline, v, stored) = match setup.await {
            Ok(s) => s,
            Err(e) => {
                let s = Status::from(e);
                record.finish(s.code());
                log_error("SampleStream", &s);
                return Err(s);
            }
        };
        let (tx, rx) = mpsc::channel::<Result<pb::SampleChunk, Status>>(2);
        let svc = self.clone();
        tokio::spawn(async move {
            let _admitted = admitted;
            let mut code = tonic::Code::Ok;
            let mut offset = 0usize;
            let mut index = 0u64;
            while offset < v.count {
                let n = v.chunk_size.min(v.count - offset);
                let work = async {
                    let poses = match svc
                        .job(&stored, v.job(n, v.seed.wrapping_add(index)), deadline)
                        .await?
                    {
                        JobOutput::Poses { poses } => poses,
                        other => return Err(unexpected("sample", &other)),
                    };
                    let out = render(stored.rig.clone(), poses, v.output.clone(), "sample").await?;
                    Ok(pb::SampleChunk {
                        rig_id: stored.id.clone(),
                        offset: offset as u32,
                        poses: Some(convert::pose_set(out)),
                    })
                };
                // If the client goes away, dropping `work` takes the job off the model thread.
                let result = tokio::select! {
                    _ = tx.closed() => { code = tonic::Code::Cancelled; break; }
                    r = tokio::time::timeout_at(deadline.into(), work) => r.unwrap_or(Err(ServiceError::DeadlineExceeded)),
                };
                match result {
                    Ok(chunk) => {
                        if tx.send(Ok(chunk)).await.is_err() {
                            code = tonic::Code::Cancelled;
                            break;
                        }
                    }
                    Err(e) => {
                        let s = Status::from(e);
                        code = s.code();
                        log_error("SampleStream", &s);
                        let _ = tx.send(Err(s)).await;
                        break;
                    }
                }
                offset += n;
                index += 1;
            }
            record.finish(code);
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn invert(
        &self,
        request: Request<pb::InvertRequest>,
    ) -> Result<Response<pb::InvertResponse>, Status> {
        let (metadata, _, msg) = request.into_parts();
        self.unary("Invert", &metadata, |deadline| async move {
            let st = &self.state;
            let v = convert::invert(msg, &st.limits, &st.defaults)?;
            let stored = self.resolve(&v.rig).await?;
            let job = v.bind(&stored.rig)?;
            match self.job(&stored, job, deadline).await? {
                JobOutput::Latents {
                    latents,
                    reconstruction_error,
                } => Ok(pb::InvertResponse {
                    rig_id: stored.id.clone(),
                    latents: convert::latents(latents),
                    reconstruction_error,
                }),
                other => Err(unexpected("invert", &other)),
            }
        })
        .await
    }

    async fn project_edit(
        &self,
        request: Request<pb::ProjectEditRequest>,
    ) -> Result<Response<pb::ProjectEditResponse>, Status> {
        let (metadata, _, msg) = request.into_parts();
        self.unary("ProjectEdit", &metadata, |deadline| async move {
            let st = &self.state;
            let v = convert::edit(msg, &st.limits, &st.defaults)?;
            let stored = self.resolve(&v.rig).await?;
            let job = v.bind(&stored.rig)?;
            v.output.check(&stored.rig, v.count, &st.limits)?;
            let (poses, residuals) = match self.job(&stored, job, deadline).await? {
                JobOutput::Edited { poses, residuals } => (poses, residuals),
                other => return Err(unexpected("edit", &other)),
            };
            let out = render(stored.rig.clone(), poses, v.output.clone(), "edit").await?;
            Ok(pb::ProjectEditResponse {
                rig_id: stored.id.clone(),
                poses: Some(convert::pose_set(out)),
                residuals: convert::residuals(residuals),
            })
        })
        .await
    }

    async fn interpolate(
        &self,
        request: Request<pb::InterpolateRequest>,
    ) -> Result<Response<pb::InterpolateResponse>, Status> {
        let (metadata, _, msg) = request.into_parts();
        self.unary("Interpolate", &metadata, |deadline| async move {
            let st = &self.state;
            let v = convert::interpolate(msg, &st.limits, &st.defaults)?;
            let stored = self.resolve(&v.rig).await?;
            let job = v.bind(&stored.rig)?;
            v.output.check(&stored.rig, v.frames, &st.limits)?;
            let poses = match self.job(&stored, job, deadline).await? {
                JobOutput::Poses { poses } => poses,
                other => return Err(unexpected("interpolate", &other)),
            };
            let out = render(stored.rig.clone(), poses, v.output.clone(), "interpolate").await?;
            Ok(pb::InterpolateResponse {
                rig_id: stored.id.clone(),
                poses: Some(convert::pose_set(out)),
            })
        })
        .await
    }

    async fn get_info(
        &self,
        _request: Request<pb::GetInfoRequest>,
    ) -> Result<Response<pb::ServiceInfo>, Status> {
        let mut record = self.record("GetInfo");
        let st = &self.state;
        record.finish(tonic::Code::Ok);
        Ok(Response::new(convert::service_info(
            &st.meta,
            &st.limits,
            &st.defaults,
        )))
    }
}
