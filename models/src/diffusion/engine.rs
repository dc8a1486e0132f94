//! Step-level engine for continuous batching.
//!
//! A [`Job`] is one request: a rig, some rows (poses), a plan of [`Move`]s and one RNG per
//! row. [`step_jobs`] advances every unfinished job by one move with ONE batched forward
//! over all their rows, whatever their rigs, sizes and timesteps. A server can add and
//! remove jobs between calls; a job's result does not depend on its batch companions
//! beyond float rounding in differently shaped matrix products.
//!
//! Guided jobs need the gradient of the energy at the current state. Through the network
//! ([`GradientPath::Network`]), [`step_jobs`] runs its own differentiable forward over all
//! such rows (rows are independent, so the gradient of the summed energy gives every row its
//! own gradient); at the input ([`GradientPath::Input`]) it needs no forward. Then the guided
//! rows join the shared forward with their guided inputs P̂ᵗ.
//!
//! Reproducibility: noise comes from one ChaCha8 stream per row (seed, stream = row index),
//! never from the device RNG, so the same seed, rig and plan give bit-identical results
//! when run in the same batch arrangement.

use std::borrow::Cow;
use std::sync::Arc;

use candle_core::{DType, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::DiffusionError;
use super::guidance::{GradientPath, Guidance, GuidedRow, batch_energy};
use super::schedule::Schedule;
use super::step::{Coeffs, Move, ddim_moves, ddpm_moves, invert_moves};
use crate::net::{Denoiser, Ops, PreparedRig};

/// Token budget of one forward slice inside [`step_jobs`] (see `predict`).
pub const FORWARD_TOKENS: usize = 2048;

/// Largest number of rows one job may hold.
pub const MAX_ROWS: usize = 4096;

/// A sampler plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampler {
    /// Ancestral DDPM over all T steps.
    Ddpm,
    /// DDIM with `steps` ∈ 1..=T steps, stochasticity `eta` ∈ [0, 1] and the plan spacing
    /// `shift` ([`Schedule::plan_shifted`]; 1 = even spacing).
    Ddim {
        /// Number of steps.
        steps: usize,
        /// η (0 = deterministic).
        eta: f32,
        /// Plan shift (1 = [`Schedule::plan`]; below 1 = finer steps near the clean end).
        shift: f32,
    },
}

impl Sampler {
    /// Deterministic DDIM (η 0) on the even plan: the decoder that pairs with DDIM inversion
    /// ([`JobKind::Invert`] uses the same plan reversed), so a round trip stays exact.
    pub fn even_ddim(steps: usize) -> Sampler {
        Sampler::Ddim {
            steps,
            eta: 0.0,
            shift: 1.0,
        }
    }

    /// The plan of this sampler.
    pub fn moves(&self, schedule: &Schedule) -> Result<Vec<Move>, DiffusionError> {
        match *self {
            Sampler::Ddpm => Ok(ddpm_moves(schedule)),
            Sampler::Ddim { steps, eta, shift } => ddim_moves(schedule, steps, eta, shift),
        }
    }
}

/// What a job computes.
#[derive(Clone, Debug, PartialEq)]
pub enum JobKind {
    /// Sample poses (from seeded noise or a given start noise).
    Sample(Sampler),
    /// DDIM-invert given poses (the job's `start`) to noise with `steps` steps.
    Invert {
        /// Number of steps (1..=T).
        steps: usize,
    },
    /// Sample under energy guidance.
    Guided {
        /// The underlying sampler.
        sampler: Sampler,
        /// The energy and its step control.
        guidance: Guidance,
    },
}

/// The request-level parameters of a job.
#[derive(Clone, Debug, PartialEq)]
pub struct JobSpec {
    /// What to compute.
    pub kind: JobKind,
    /// Number of rows (poses).
    pub rows: usize,
    /// Seed of the per-row noise streams.
    pub seed: u64,
    /// Start state, `rows × n × 3` row-major: the noise x_T for sampling (drawn from the
    /// seed when `None`), the clean poses x0 for inversion (required).
    pub start: Option<Vec<f32>>,
}

/// One request in flight.
#[derive(Debug)]
pub struct Job {
    rig: Arc<PreparedRig>,
    rows: usize,
    x: Vec<f32>,
    moves: Vec<Move>,
    coeffs: Vec<Coeffs>,
    cursor: usize,
    rngs: Vec<ChaCha8Rng>,
    guidance: Option<Guidance>,
    /// The network's x̂0 of the last move (`rows × n × 3`), kept when the model reads it
    /// (self-conditioning) or the next move is guided on the [`GradientPath::Input`] path,
    /// whose clip measures the unguided update with it.
    last_x0: Option<Vec<f32>>,
}

impl Job {
    /// Validates `spec` against the rig and schedule and builds the job.
    pub fn new(
        rig: Arc<PreparedRig>,
        spec: JobSpec,
        schedule: &Schedule,
    ) -> Result<Self, DiffusionError> {
        let n = rig.len();
        if spec.rows == 0 || spec.rows > MAX_ROWS {
            return Err(DiffusionError::Input {
                field: "rows",
                msg: format!("{} is not in 1..={MAX_ROWS}", spec.rows),
            });
        }
        let (moves, guidance) = match spec.kind {
            JobKind::Sample(s) => (s.moves(schedule)?, None),
            JobKind::Invert { steps } => (invert_moves(schedule, steps)?, None),
            JobKind::Guided { sampler, guidance } => {
                guidance.validate(rig.rest())?;
                (sampler.moves(schedule)?, Some(guidance))
            }
        };
        let coeffs = moves
            .iter()
            .map(|m| m.coeffs(schedule))
            .collect::<Result<_, _>>()?;
        let mut rngs: Vec<ChaCha8Rng> = (0..spec.rows)
            .map(|r| {
                let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
                rng.set_stream(r as u64);
                rng
            })
            .collect();
        let len = spec.rows * n * 3;
        let inverting = moves.iter().any(|m| matches!(m, Move::Invert { .. }));
        let x = match spec.start {
            Some(x) => {
                if x.len() != len {
                    return Err(DiffusionError::Input {
                        field: "start",
                        msg: format!("has {} values, rows × nodes × 3 = {len}", x.len()),
                    });
                }
                if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                    return Err(DiffusionError::Input {
                        field: "start",
                        msg: format!("value {i} is not finite"),
                    });
                }
                x
            }
            None if inverting => {
                return Err(DiffusionError::Input {
                    field: "start",
                    msg: "inversion needs the poses to invert".into(),
                });
            }
            None => {
                let mut x = Vec::with_capacity(len);
                for rng in &mut rngs {
                    x.extend((0..n * 3).map(|_| -> f32 { StandardNormal.sample(rng) }));
                }
                x
            }
        };
        Ok(Self {
            rig,
            rows: spec.rows,
            x,
            moves,
            coeffs,
            cursor: 0,
            rngs,
            guidance,
            last_x0: None,
        })
    }

    /// Whether every move has run.
    pub fn is_done(&self) -> bool {
        self.cursor >= self.moves.len()
    }

    /// The result (`rows × n × 3`: poses x0, or noise for inversion) once done.
    pub fn output(&self) -> Option<&[f32]> {
        self.is_done().then_some(self.x.as_slice())
    }

    /// Takes the result out of a finished job.
    pub fn into_output(self) -> Option<Vec<f32>> {
        self.is_done().then_some(self.x)
    }

    /// The current state (`rows × n × 3`).
    pub fn state(&self) -> &[f32] {
        &self.x
    }

    /// Moves already run.
    pub fn steps_done(&self) -> usize {
        self.cursor
    }

    /// Moves in the plan.
    pub fn steps_total(&self) -> usize {
        self.moves.len()
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The rig.
    pub fn rig(&self) -> &Arc<PreparedRig> {
        &self.rig
    }

    /// Whether this job's current move runs under guidance (it has guidance, and the move is
    /// within the guidance's `last_moves`).
    fn guided_now(&self) -> bool {
        match &self.guidance {
            Some(g) if !self.is_done() => g
                .last_moves
                .is_none_or(|k| self.cursor + k >= self.moves.len()),
            _ => false,
        }
    }

    /// The guidance of a job in the guided batch (an error names the broken plan otherwise).
    fn guided_spec(&self) -> Result<&Guidance, DiffusionError> {
        self.guidance
            .as_ref()
            .ok_or_else(|| DiffusionError::Plan("unguided job in the guided batch".into()))
    }

    /// Whether this job's guidance takes the input path ([`GradientPath::Input`]).
    fn guides_at_input(&self) -> bool {
        self.guidance
            .as_ref()
            .is_some_and(|g| g.gradient == GradientPath::Input)
    }

    /// The current move, for a job that is not done.
    fn current_move(&self) -> Result<(Move, Coeffs), DiffusionError> {
        self.current()
            .ok_or_else(|| DiffusionError::Plan("job has no move".into()))
    }

    fn current(&self) -> Option<(Move, Coeffs)> {
        Some((
            *self.moves.get(self.cursor)?,
            *self.coeffs.get(self.cursor)?,
        ))
    }
}

/// Advances every unfinished job in `jobs` by one move: one differentiable forward over all
/// guided rows (if any), then one batched forward over all rows. `schedule` must be the
/// model's own.
pub fn step_jobs(
    model: &Denoiser,
    schedule: &Schedule,
    jobs: &mut [&mut Job],
) -> Result<(), DiffusionError> {
    if schedule != model.schedule().as_ref() {
        return Err(DiffusionError::Input {
            field: "schedule",
            msg: "is not the schedule the model was built for".into(),
        });
    }
    let self_cond = model.config().self_condition;
    let active: Vec<usize> = (0..jobs.len()).filter(|&i| !jobs[i].is_done()).collect();
    if active.is_empty() {
        return Ok(());
    }
    let guided: Vec<usize> = active
        .iter()
        .copied()
        .filter(|&i| jobs[i].guided_now())
        .collect();
    let guided_inputs = if guided.is_empty() {
        Vec::new()
    } else {
        guide(model, schedule, jobs, &guided)?
    };

    // The shared forward: guided rows use their guided input P̂ᵗ.
    let mut inputs: Vec<&[f32]> = Vec::with_capacity(active.len());
    for &i in &active {
        match guided.iter().position(|&g| g == i) {
            Some(k) => inputs.push(&guided_inputs[k]),
            None => inputs.push(&jobs[i].x),
        }
    }
    let batch_jobs: Vec<&Job> = active.iter().map(|&i| &*jobs[i]).collect();
    let (x0, jmax) = predict(model, &batch_jobs, &inputs, model.ops())?;
    drop(batch_jobs);

    let mut row0 = 0;
    for &i in &active {
        let job = &mut *jobs[i];
        let n = job.rig.len();
        let (_, c) = job.current_move()?;
        for r in 0..job.rows {
            let mut imputed;
            let mut pred = &x0[(row0 + r) * jmax * 3..][..n * 3];
            if let Some(g) = job.guidance.as_ref().filter(|g| g.impute) {
                imputed = pred.to_vec();
                g.impute_into(&mut imputed);
                pred = &imputed;
            }
            let x = &mut job.x[r * n * 3..(r + 1) * n * 3];
            let rng = &mut job.rngs[r];
            for (xv, &p) in x.iter_mut().zip(pred) {
                let mut v = c.x0 * p + c.x * *xv;
                if c.noise > 0.0 {
                    let z: f32 = StandardNormal.sample(rng);
                    v += c.noise * z;
                }
                *xv = v;
            }
        }
        let first = row0;
        row0 += job.rows;
        job.cursor += 1;
        // A self-conditioning model reads this move's x̂0 on the next, and an input-path
        // guided move measures its clip with it: keep it only for those.
        if self_cond || (job.guides_at_input() && job.guided_now()) {
            let mut kept = job.last_x0.take().unwrap_or_default();
            kept.clear();
            for r in 0..job.rows {
                kept.extend_from_slice(&x0[(first + r) * jmax * 3..][..n * 3]);
            }
            job.last_x0 = Some(kept);
        }
    }
    Ok(())
}

/// One forward over the rows of `jobs` with the given per-job inputs (`rows × n × 3`
/// each). Returns the predictions flattened as `[B, Jmax, 3]` and Jmax.
///
/// Large batches run as consecutive slices of at most [`FORWARD_TOKENS`] tokens: rows are
/// independent, so this changes nothing but keeps each slice's activations in cache (the
/// FFN hidden layer of 128 poses × 50 joints is 26 MB).
fn predict(
    model: &Denoiser,
    jobs: &[&Job],
    inputs: &[&[f32]],
    ops: Ops,
) -> Result<(Vec<f32>, usize), DiffusionError> {
    let Batch {
        x,
        t,
        rows,
        jmax,
        prev,
    } = assemble(model, jobs, inputs)?;
    let per = (FORWARD_TOKENS / jmax).max(1);
    if rows.len() <= per {
        let out = model.forward_with(&rows, &x, &t, prev.as_ref(), ops)?;
        return Ok((out.flatten_all()?.to_vec1()?, jmax));
    }
    let mut all = Vec::with_capacity(rows.len() * jmax * 3);
    for start in (0..rows.len()).step_by(per) {
        let len = per.min(rows.len() - start);
        let prev = prev.as_ref().map(|p| p.narrow(0, start, len)).transpose()?;
        let out = model.forward_with(
            &rows[start..start + len],
            &x.narrow(0, start, len)?,
            &t.narrow(0, start, len)?,
            prev.as_ref(),
            ops,
        )?;
        all.extend(out.flatten_all()?.to_vec1::<f32>()?);
    }
    Ok((all, jmax))
}

/// The forward inputs of some jobs' rows, padded to the largest rig.
struct Batch<'a> {
    /// `[B, Jmax, 3]` states.
    x: Tensor,
    /// `[B]` model timesteps.
    t: Tensor,
    /// The rig of every row.
    rows: Vec<&'a PreparedRig>,
    jmax: usize,
    /// `[B, Jmax, 3]` last x̂0 of every row (zeros where a job has none yet), for a
    /// self-conditioning model once any job has one.
    prev: Option<Tensor>,
}

fn assemble<'a>(
    model: &Denoiser,
    jobs: &[&'a Job],
    inputs: &[&[f32]],
) -> Result<Batch<'a>, DiffusionError> {
    let device = jobs
        .first()
        .map(|j| j.rig.device())
        .ok_or_else(|| DiffusionError::Plan("empty batch".into()))?;
    let jmax = jobs.iter().map(|j| j.rig.len()).max().unwrap_or(1);
    let b: usize = jobs.iter().map(|j| j.rows).sum();
    let mut x = vec![0f32; b * jmax * 3];
    let self_cond = model.config().self_condition && jobs.iter().any(|j| j.last_x0.is_some());
    let mut prev = vec![0f32; if self_cond { b * jmax * 3 } else { 0 }];
    let mut t = Vec::with_capacity(b);
    let mut rows = Vec::with_capacity(b);
    let mut row = 0;
    for (job, input) in jobs.iter().zip(inputs) {
        let n = job.rig.len();
        let (m, _) = job.current_move()?;
        for r in 0..job.rows {
            x[row * jmax * 3..][..n * 3].copy_from_slice(&input[r * n * 3..(r + 1) * n * 3]);
            if let Some(last) = job.last_x0.as_ref().filter(|_| self_cond) {
                prev[row * jmax * 3..][..n * 3].copy_from_slice(&last[r * n * 3..(r + 1) * n * 3]);
            }
            t.push(m.model_t() as f32);
            rows.push(job.rig.as_ref());
            row += 1;
        }
    }
    let x = Tensor::from_vec(x, (b, jmax, 3), device)?;
    let t = Tensor::from_vec(t, b, device)?;
    let prev = self_cond
        .then(|| Tensor::from_vec(prev, (b, jmax, 3), device))
        .transpose()?;
    Ok(Batch {
        x,
        t,
        rows,
        jmax,
        prev,
    })
}

/// Token budget of one differentiable slice of a guided step. The backward keeps every
/// intermediate activation and its gradient alive, about 130 KB per token at the shipped size
/// (a 256-pose guided batch of a 22-node rig peaked at 700 MB in one piece). Rows are
/// independent and the energy is a sum over rows, so slices give the same gradient. Each
/// slice runs on one thread ([`crate::net::on_one_thread`]): products this small lose more to
/// cross-core hand-offs than they gain (an edit of one 22-node pose took 177 ms on two
/// threads, 140 ms on one; 256 guided poses of it, one DDIM-25 sample, 1.58 s in one
/// two-thread piece, 1.23 s in one-thread slices, and 1.47 s with two slices at a time on
/// the two cores).
const GUIDE_TOKENS: usize = 384;

/// candle runs an element-wise op of at least this many elements on its own barrier pool of
/// `CANDLE_NUM_THREADS` threads (`PAR_ELEMWISE_MIN` in candle-core 0.11's CPU backend), which
/// a one-thread rayon pool does not contain; its spin-waits cost more than the split saves on
/// a guided slice. Slices stay below it.
const CANDLE_PAR_ELEMENTS: usize = 64 * 1024;

/// Rows per differentiable slice of a guided step on rigs of `jmax` nodes: at most
/// [`GUIDE_TOKENS`] tokens, and small enough that the widest activation (FFN hidden, the
/// q/k/v projection, or the attention logits) stays under [`CANDLE_PAR_ELEMENTS`].
fn guide_slice_rows(model: &Denoiser, jmax: usize) -> usize {
    let c = model.config();
    let widest_per_row = jmax * c.ffn.max(3 * c.d_model).max(c.heads * jmax);
    (GUIDE_TOKENS / jmax)
        .min((CANDLE_PAR_ELEMENTS - 1) / widest_per_row.max(1))
        .max(1)
}

/// The network's x̂0 at `x` and the gradient of the guidance energy through it, both
/// flattened `[B, Jmax, 3]`.
fn energy_gradient(
    model: &Denoiser,
    rows: &[&PreparedRig],
    x: &Tensor,
    t: &Tensor,
    prev: Option<&Tensor>,
    grow: &[GuidedRow],
    jmax: usize,
) -> Result<(Vec<f32>, Vec<f32>), DiffusionError> {
    let var = Var::from_tensor(x)?;
    let x0 = model.forward_with(rows, var.as_tensor(), t, prev, Ops::Differentiable)?;
    let energy = batch_energy(&x0, grow, jmax, x.device())?;
    let grads = energy.backward()?;
    let grad: Vec<f32> = match grads.get(var.as_tensor()) {
        Some(g) => g.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
        None => vec![0.0; x.elem_count()],
    };
    Ok((x0.detach().flatten_all()?.to_vec1()?, grad))
}

/// Per guided job, `rows × n × 3` each: the x̂0 that the clip measures the unguided update
/// with, and the guidance displacement before the clip (−s·∇E through the network, or the
/// input's bone projection).
/// The x̂0 is borrowed from the job on the input path.
type Estimate<'a> = (Cow<'a, [f32]>, Vec<f32>);

/// [`Estimate`]s through the network for `gjobs`: one differentiable forward and backward
/// over all their rows, in slices.
fn network_estimates<'a>(
    model: &Denoiser,
    gjobs: &[&Job],
) -> Result<Vec<Estimate<'a>>, DiffusionError> {
    let inputs: Vec<&[f32]> = gjobs.iter().map(|j| j.x.as_slice()).collect();
    let Batch {
        x,
        t,
        rows,
        jmax,
        prev,
    } = assemble(model, gjobs, &inputs)?;
    let mut grow = Vec::with_capacity(rows.len());
    for job in gjobs {
        let guidance = job.guided_spec()?;
        for _ in 0..job.rows {
            grow.push(GuidedRow {
                guidance,
                rest: job.rig.rest(),
            });
        }
    }
    let per = guide_slice_rows(model, jmax);
    let (mut x0, mut grad) = (Vec::with_capacity(x.elem_count()), Vec::new());
    for start in (0..rows.len()).step_by(per) {
        let len = per.min(rows.len() - start);
        let (xs, ts) = (x.narrow(0, start, len)?, t.narrow(0, start, len)?);
        let ps = prev.as_ref().map(|p| p.narrow(0, start, len)).transpose()?;
        let (rs, gs) = (&rows[start..start + len], &grow[start..start + len]);
        let (x0s, grads) = crate::net::on_one_thread(|| {
            energy_gradient(model, rs, &xs, &ts, ps.as_ref(), gs, jmax)
        })?;
        x0.extend(x0s);
        grad.extend(grads);
    }
    // From the padded [B, Jmax, 3] layout back to each job's own rows × n × 3.
    let mut out = Vec::with_capacity(gjobs.len());
    let mut row0 = 0;
    for job in gjobs {
        let n = job.rig.len();
        let scale = job.guidance.as_ref().map_or(0.0, |g| g.scale);
        let (mut jx, mut jg) = (Vec::with_capacity(job.rows * n * 3), Vec::new());
        for r in 0..job.rows {
            let base = (row0 + r) * jmax * 3;
            jx.extend_from_slice(&x0[base..base + n * 3]);
            jg.extend(grad[base..base + n * 3].iter().map(|g| -scale * g));
        }
        row0 += job.rows;
        out.push((Cow::Owned(jx), jg));
    }
    Ok(out)
}

/// The [`Estimate`] at the input for `job` ([`GradientPath::Input`]): the last move's x̂0,
/// and the bone projection of the pose x / √ᾱₜ scaled back by √ᾱₜ. `None` before the job's
/// first move, when there is no x̂0 yet.
fn input_estimate<'a>(
    schedule: &Schedule,
    job: &'a Job,
) -> Result<Option<Estimate<'a>>, DiffusionError> {
    let Some(last_x0) = &job.last_x0 else {
        return Ok(None);
    };
    let (mv, _) = job.current_move()?;
    let guidance = job.guided_spec()?;
    let scale = schedule.alpha_bar(Some(mv.model_t()))?.sqrt() as f32;
    let n = job.rig.len();
    let mut disp = vec![0f32; job.x.len()];
    if let Some(bones) = &guidance.bones {
        for r in 0..job.rows {
            let span = r * n * 3..(r + 1) * n * 3;
            let at: Vec<f32> = job.x[span.clone()].iter().map(|v| v / scale).collect();
            let d = bones.projection(&at, job.rig.rest(), guidance.scale);
            for (o, v) in disp[span].iter_mut().zip(d) {
                *o = v * scale;
            }
        }
    }
    Ok(Some((Cow::Borrowed(last_x0.as_slice()), disp)))
}

/// The guided inputs P̂ᵗ of the jobs `guided` (indices into `jobs`), one vector each.
fn guide(
    model: &Denoiser,
    schedule: &Schedule,
    jobs: &[&mut Job],
    guided: &[usize],
) -> Result<Vec<Vec<f32>>, DiffusionError> {
    let gjobs: Vec<&Job> = guided.iter().map(|&i| &*jobs[i]).collect();
    let mut estimates: Vec<Option<Estimate>> = Vec::with_capacity(gjobs.len());
    for job in &gjobs {
        estimates.push(if job.guides_at_input() {
            input_estimate(schedule, job)?
        } else {
            None
        });
    }
    // The rest (and input-path jobs on their first move) go through the network together.
    let net_jobs: Vec<&Job> = gjobs
        .iter()
        .zip(&estimates)
        .filter(|(_, e)| e.is_none())
        .map(|(j, _)| *j)
        .collect();
    if !net_jobs.is_empty() {
        let mut net = network_estimates(model, &net_jobs)?.into_iter();
        for e in estimates.iter_mut().filter(|e| e.is_none()) {
            *e = net.next();
        }
    }
    let estimates: Vec<Estimate> = estimates
        .into_iter()
        .map(|e| e.ok_or_else(|| DiffusionError::Plan("missing a guidance estimate".into())))
        .collect::<Result<_, _>>()?;

    let mut out = Vec::with_capacity(gjobs.len());
    for (job, (x0, grad)) in gjobs.iter().zip(&estimates) {
        let n = job.rig.len();
        let (_, c) = job.current_move()?;
        let g = job.guided_spec()?;
        let mut xhat = job.x.clone();
        for r in 0..job.rows {
            let span = r * n * 3..(r + 1) * n * 3;
            let xs = &job.x[span.clone()];
            let (pred, gr) = (&x0[span.clone()], &grad[span.clone()]);
            // Unguided update norm (mean part) and guidance displacement norm.
            let step2: f32 = xs
                .iter()
                .zip(pred)
                .map(|(&xv, &p)| (c.x0 * p + (c.x - 1.0) * xv).powi(2))
                .sum();
            let disp = gr.iter().map(|v| v * v).sum::<f32>().sqrt();
            let limit = g.max_ratio * step2.sqrt();
            let k = if disp > limit && disp > 0.0 {
                limit / disp
            } else {
                1.0
            };
            for (o, &dv) in xhat[span].iter_mut().zip(gr) {
                *o += k * dv;
            }
        }
        out.push(xhat);
    }
    Ok(out)
}
