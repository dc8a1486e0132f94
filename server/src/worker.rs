//! The model thread: one std thread owns every call into the model. A queue feeds it; jobs join
//! the running set between denoising steps (continuous batching at step granularity); each
//! request gets its result on its own oneshot channel. Between steps the thread drops jobs whose
//! caller went away (cancellation) and fails jobs past their deadline, so neither uses model time.
//!
//! The running set holds up to [`RUNNING_BATCHES`] steps' worth of rows, and each step runs the
//! next `max_batch_rows` of them, round-robin. So a job larger than one step, or a batch full of
//! long jobs, delays a newcomer by a few steps rather than by its whole run (no head-of-line
//! blocking), while the running set stays small enough that an overload still queues in order.

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use models::pose_space::{
    JobOutput, JobRequest, ModelError, PoseJob, PoseSpace, PreparedPoseRig, SamplerSpec,
};
use models::rig::Rig;
use tokio::sync::{oneshot, watch};

use crate::metrics::Metrics;

/// Why a job produced no output.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The deadline passed before the job finished.
    #[error("deadline exceeded after {done} of {total} steps")]
    DeadlineExceeded {
        /// Steps run.
        done: usize,
        /// Steps needed.
        total: usize,
    },
    /// The model rejected or failed the job.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The model panicked; the batch was failed and the thread goes on.
    #[error("model panicked: {0}")]
    Panicked(String),
    /// The model thread has stopped (shutdown or a failed start).
    #[error("the model worker is not running")]
    Stopped,
}

/// What the model thread did for one job.
#[derive(Debug)]
pub struct JobDone {
    /// The model's output.
    pub output: JobOutput,
    /// Time spent queued before the job joined a batch.
    pub queued: Duration,
    /// Time from joining a batch to finishing.
    pub inference: Duration,
}

/// Steps' worth of rows (`max_batch_rows` each) the running set holds; a job counts at most
/// one step's rows, since it takes one slot of a round however large it is.
pub const RUNNING_BATCHES: usize = 4;

/// Worker tuning.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// Most rows per model step; a job larger than this takes a step of its own.
    pub max_batch_rows: usize,
    /// Warmup sample: poses.
    pub warmup_count: usize,
    /// Warmup sample: DDIM steps.
    pub warmup_steps: usize,
}

/// The model thread's lifecycle, published for health reporting.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WorkerState {
    /// Running the warmup sample.
    WarmingUp,
    /// Serving.
    Ready,
    /// The warmup (or the thread) failed; the message says why.
    Failed(String),
    /// The thread has exited.
    Stopped,
}

enum Msg {
    Prepare {
        rig: Arc<Rig>,
        reply: oneshot::Sender<Result<Arc<PreparedPoseRig>, WorkerError>>,
    },
    Job(Submitted),
    /// Fail whatever is left and exit (after the server has drained).
    Stop,
}

struct Submitted {
    rig: Arc<PreparedPoseRig>,
    request: JobRequest,
    deadline: Instant,
    enqueued: Instant,
    reply: oneshot::Sender<Result<JobDone, WorkerError>>,
}

struct Queued {
    job: PoseJob,
    total_steps: usize,
    deadline: Instant,
    enqueued: Instant,
    reply: oneshot::Sender<Result<JobDone, WorkerError>>,
}

struct Running {
    queued: Queued,
    admitted: Instant,
}

/// The async side's handle to the model thread; cheap to clone.
#[derive(Clone)]
pub struct Worker {
    tx: mpsc::Sender<Msg>,
    state: watch::Receiver<WorkerState>,
}

impl Worker {
    /// Starts the model thread with a loaded model. It runs the warmup sample first, then
    /// serves until every [`Worker`] handle is dropped and the queue is drained.
    pub fn spawn(
        space: Arc<PoseSpace>,
        config: WorkerConfig,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Worker, JoinHandle<()>)> {
        let (tx, rx) = mpsc::channel();
        let (state_tx, state_rx) = watch::channel(WorkerState::WarmingUp);
        let join = std::thread::Builder::new()
            .name("vips-model".into())
            .spawn(move || {
                let mut thread = ModelThread {
                    space,
                    config,
                    metrics,
                    rx,
                    queue: VecDeque::new(),
                    running: Vec::new(),
                    stopping: false,
                };
                match thread.warmup() {
                    Ok(elapsed) => {
                        tracing::info!(elapsed_ms = elapsed.as_millis() as u64, "warmup done");
                        let _ = state_tx.send(WorkerState::Ready);
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "warmup failed");
                        let _ = state_tx.send(WorkerState::Failed(e.to_string()));
                    }
                }
                thread.run();
                let _ = state_tx.send(WorkerState::Stopped);
            })?;
        Ok((
            Worker {
                tx,
                state: state_rx,
            },
            join,
        ))
    }

    /// Asks the model thread to exit once it has read everything queued before this call;
    /// jobs still queued or running then get [`WorkerError::Stopped`]. For after the server has
    /// drained: a connection that outlives the drain (an endless stream) cannot keep the
    /// thread alive.
    pub fn stop(&self) {
        let _ = self.tx.send(Msg::Stop);
    }

    /// Watches the thread's lifecycle.
    pub fn state(&self) -> watch::Receiver<WorkerState> {
        self.state.clone()
    }

    /// Computes the model's per-rig cache (features, conditioning) on the model thread.
    pub async fn prepare(&self, rig: Arc<Rig>) -> Result<Arc<PreparedPoseRig>, WorkerError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Msg::Prepare { rig, reply })
            .map_err(|_| WorkerError::Stopped)?;
        rx.await.map_err(|_| WorkerError::Stopped)?
    }

    /// Queues a job and waits for its output. Dropping the returned future cancels the job: the
    /// model thread notices between steps and drops it from the batch.
    pub async fn run(
        &self,
        rig: Arc<PreparedPoseRig>,
        request: JobRequest,
        deadline: Instant,
    ) -> Result<JobDone, WorkerError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Msg::Job(Submitted {
                rig,
                request,
                deadline,
                enqueued: Instant::now(),
                reply,
            }))
            .map_err(|_| WorkerError::Stopped)?;
        rx.await.map_err(|_| WorkerError::Stopped)?
    }
}

struct ModelThread {
    space: Arc<PoseSpace>,
    config: WorkerConfig,
    metrics: Arc<Metrics>,
    rx: mpsc::Receiver<Msg>,
    /// Created jobs waiting for batch room, in arrival order.
    queue: VecDeque<Queued>,
    /// The batch being denoised.
    running: Vec<Running>,
    /// A stop was requested.
    stopping: bool,
}

impl ModelThread {
    /// One real sample through the model on a procedural rig.
    fn warmup(&mut self) -> Result<Duration, WorkerError> {
        let start = Instant::now();
        let rig = Arc::new(
            models::rig::procedural::build(models::rig::procedural::Creature::Biped, 0).rig,
        );
        let prepared = guarded(|| self.space.prepare(rig))?;
        let mut job = guarded(|| {
            self.space.new_job(
                &prepared,
                JobRequest::Sample {
                    count: self.config.warmup_count.max(1),
                    seed: 0,
                    sampler: SamplerSpec::Ddim {
                        steps: self.config.warmup_steps.max(1),
                        eta: 0.0,
                        plan_shift: 1.0,
                    },
                    // The default, so that warm-up also runs the guided path.
                    bone_guidance: models::pose_space::DEFAULT_BONE_GUIDANCE,
                },
            )
        })?;
        while !job.is_done() {
            guarded(|| self.space.step(&mut [&mut job]))?;
        }
        match guarded(|| self.space.finish(job))? {
            JobOutput::Poses { poses } if !poses.is_empty() => Ok(start.elapsed()),
            other => Err(WorkerError::Model(ModelError::Internal(format!(
                "warmup sample returned no poses: {other:?}"
            )))),
        }
    }

    fn run(&mut self) {
        let mut open = true;
        loop {
            if self.running.is_empty() && self.queue.is_empty() {
                if !open {
                    break;
                }
                // Idle: block until work arrives or every sender is gone.
                match self.rx.recv() {
                    Ok(msg) => self.intake(msg),
                    Err(_) => break,
                }
            }
            // Everything that arrived since the last step joins now.
            loop {
                match self.rx.try_recv() {
                    Ok(msg) => self.intake(msg),
                    Err(mpsc::TryRecvError::Empty) => break,
                    Err(mpsc::TryRecvError::Disconnected) => {
                        open = false;
                        break;
                    }
                }
            }
            if self.stopping {
                self.fail_all();
                break;
            }
            self.reap();
            self.admit();
            if self.running.is_empty() {
                continue;
            }
            self.step();
            self.finish();
        }
    }

    fn intake(&mut self, msg: Msg) {
        match msg {
            Msg::Prepare { rig, reply } => {
                let result = guarded(|| self.space.prepare(rig));
                let _ = reply.send(result);
            }
            Msg::Stop => self.stopping = true,
            Msg::Job(s) => {
                if s.reply.is_closed() {
                    self.metrics.cancelled.inc();
                    return;
                }
                match guarded(|| self.space.new_job(&s.rig, s.request)) {
                    Ok(job) => {
                        let total_steps = job.steps_left();
                        self.queue.push_back(Queued {
                            job,
                            total_steps,
                            deadline: s.deadline,
                            enqueued: s.enqueued,
                            reply: s.reply,
                        });
                    }
                    Err(e) => {
                        let _ = s.reply.send(Err(e));
                    }
                }
            }
        }
        self.metrics.queue_depth.set(self.queue.len() as i64);
    }

    /// Answers every queued and running job with [`WorkerError::Stopped`].
    fn fail_all(&mut self) {
        let running = self.running.drain(..).map(|r| r.queued);
        for q in self.queue.drain(..).chain(running) {
            let _ = q.reply.send(Err(WorkerError::Stopped));
        }
        self.metrics.queue_depth.set(0);
    }

    /// Drops cancelled jobs and fails expired ones, queued or running.
    fn reap(&mut self) {
        let now = Instant::now();
        let metrics = &self.metrics;
        let keep = |q: &mut Option<Queued>| -> bool {
            let Some(job) = q.as_ref() else { return false };
            if job.reply.is_closed() {
                metrics.cancelled.inc();
                return false;
            }
            if now >= job.deadline {
                metrics.deadline_exceeded.inc();
                if let Some(job) = q.take() {
                    let done = job.total_steps.saturating_sub(job.job.steps_left());
                    let _ = job.reply.send(Err(WorkerError::DeadlineExceeded {
                        done,
                        total: job.total_steps,
                    }));
                }
                return false;
            }
            true
        };
        self.queue = std::mem::take(&mut self.queue)
            .into_iter()
            .filter_map(|q| {
                let mut q = Some(q);
                if keep(&mut q) { q } else { None }
            })
            .collect();
        self.running = std::mem::take(&mut self.running)
            .into_iter()
            .filter_map(|r| {
                let admitted = r.admitted;
                let mut q = Some(r.queued);
                if keep(&mut q) {
                    q.map(|queued| Running { queued, admitted })
                } else {
                    None
                }
            })
            .collect();
    }

    /// The rows a job counts towards the running set's bound: one step's at most.
    fn slot_rows(&self, job: &PoseJob) -> usize {
        job.rows().min(self.config.max_batch_rows)
    }

    /// Moves queued jobs into the running set, in order, while they fit its bound
    /// ([`RUNNING_BATCHES`] steps' worth of rows).
    fn admit(&mut self) {
        let bound = RUNNING_BATCHES * self.config.max_batch_rows;
        let mut rows: usize = self
            .running
            .iter()
            .map(|r| self.slot_rows(&r.queued.job))
            .sum();
        while let Some(next) = self.queue.front() {
            let r = self.slot_rows(&next.job);
            if !self.running.is_empty() && rows + r > bound {
                break;
            }
            let Some(q) = self.queue.pop_front() else {
                break;
            };
            let now = Instant::now();
            self.metrics
                .queue_seconds
                .observe(now.duration_since(q.enqueued).as_secs_f64());
            rows += r;
            self.running.push(Running {
                queued: q,
                admitted: now,
            });
        }
        self.metrics.queue_depth.set(self.queue.len() as i64);
    }

    /// How many jobs from the front of the running set the next step takes: as many as fit
    /// `max_batch_rows`, and at least one.
    fn turn(&self) -> (usize, usize) {
        let (mut jobs, mut rows) = (0, 0);
        for r in &self.running {
            let n = r.queued.job.rows();
            if jobs > 0 && rows + n > self.config.max_batch_rows {
                break;
            }
            jobs += 1;
            rows += n;
        }
        (jobs, rows)
    }

    /// Steps the jobs of this turn, then moves them to the back so the others go next.
    fn step(&mut self) {
        let (taken, rows) = self.turn();
        self.metrics.batch_rows.observe(rows as f64);
        self.metrics.batch_jobs.observe(taken as f64);
        let start = Instant::now();
        let result = {
            let space = &self.space;
            let mut jobs: Vec<&mut PoseJob> = self.running[..taken]
                .iter_mut()
                .map(|r| &mut r.queued.job)
                .collect();
            guarded(|| space.step(&mut jobs))
        };
        self.metrics
            .step_seconds
            .observe(start.elapsed().as_secs_f64());
        if let Err(e) = result {
            // A failed step leaves every job in the batch in an unknown state: fail them all.
            tracing::error!(error = %e, jobs = taken, "model step failed");
            let msg = e.to_string();
            for r in self.running.drain(..taken) {
                let _ = r
                    .queued
                    .reply
                    .send(Err(WorkerError::Model(ModelError::Internal(msg.clone()))));
            }
            return;
        }
        self.running.rotate_left(taken);
    }

    fn finish(&mut self) {
        let (done, running): (Vec<_>, Vec<_>) = std::mem::take(&mut self.running)
            .into_iter()
            .partition(|r| r.queued.job.is_done());
        self.running = running;
        for r in done {
            let now = Instant::now();
            let inference = now.duration_since(r.admitted);
            self.metrics
                .inference_seconds
                .observe(inference.as_secs_f64());
            let queued = r.admitted.duration_since(r.queued.enqueued);
            let Queued { job, reply, .. } = r.queued;
            let space = &self.space;
            let result = guarded(|| space.finish(job)).map(|output| JobDone {
                output,
                queued,
                inference,
            });
            let _ = reply.send(result);
        }
    }
}

/// Runs a model call, turning a panic into an error so one bad batch cannot kill the thread.
fn guarded<T>(f: impl FnOnce() -> Result<T, ModelError>) -> Result<T, WorkerError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(WorkerError::Model),
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            tracing::error!(panic = %msg, "model call panicked");
            Err(WorkerError::Panicked(msg))
        }
    }
}
