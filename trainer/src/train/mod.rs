//! The training loop, top to bottom: data → the job's stage → state (resumed from a checkpoint
//! if asked) → steps → checkpoints, for one rank of a data-parallel group.
//!
//! Components, each in its own file: [`step`] (one optimizer step: micro-batches, gradient
//! exchange, clipping, AdamW), [`checkpointer`] (resume, saves, the last upload), [`report`]
//! (step reports, `metrics.jsonl`, TensorBoard), [`launch`] (which backend, threads for local
//! multi-rank runs). What differs between stages lives in [`crate::stages`].

pub mod checkpointer;
pub mod launch;
pub mod report;
pub mod step;

use std::path::PathBuf;
use std::sync::Arc;

use burn::tensor::backend::AutodiffBackend;

use self::checkpointer::Checkpointer;
pub use self::launch::{CpuBackend, train_local_group, train_on_backend};
use self::report::MetricsLog;
pub use self::report::{RunInfo, Silent, StepReport, TrainObserver};
use self::step::{StepInputs, TrainState, train_step};
use crate::checkpoint::commit::Committer;
use crate::collective::Collective;
use crate::config::{Backend, CollectiveBackend, JobConfig};
use crate::control::RunControl;
use crate::data::pipeline::ensure_dataset;
use crate::data::shards::TokenDataset;
use crate::data::split::{check_dataset, training_indices};
use crate::plan;
use crate::stages::{self, Objective, StageInputs, Start, WithObjective};
use crate::storage::Storage;
use crate::straggler::StragglerWatch;
use crate::{Error, Result};

/// The target of the loop's log lines, whichever of its files writes them: what log filters
/// (`RUST_LOG=trainer::train=…`) and log readers have always matched.
const LOG_TARGET: &str = "trainer::train";

/// Where to resume from.
#[derive(Clone, Debug, PartialEq)]
pub enum Resume {
    /// The newest valid checkpoint of this job under `checkpoint.url`.
    Latest,
    /// A checkpoint directory URL or path.
    At(String),
}

/// Options of one `train` invocation beyond the config.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    pub resume: Option<Resume>,
    /// Stop after this many steps in this invocation (the schedule still targets
    /// `train.steps`); used to interrupt a run and resume it.
    pub stop_after: Option<u64>,
    /// Stop, checkpoint or abort from outside (the worker's heartbeat thread).
    pub control: Option<Arc<RunControl>>,
    /// Who commits checkpoints once every rank uploaded its share (default: rank 0, through
    /// the store; under a coordinator, the coordinator).
    pub committer: Option<Arc<dyn Committer>>,
    /// Config fields (or sections) a resume may change beyond `config::RESUME_MAY_CHANGE`
    /// (`--allow-change`); any other difference from the checkpoint's config is refused.
    pub allow_changes: Vec<String>,
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps: Vec<StepReport>,
    pub last_checkpoint: Option<String>,
    pub metrics_path: PathBuf,
}

/// Train the job's stage on `device` as rank `collective.rank()` of a data-parallel group (a
/// [`crate::collective::Solo`] for single-process training). Rank 0 prepares the data and
/// writes metrics; every rank saves its share of each checkpoint.
pub fn train<B: AutodiffBackend>(
    cfg: &JobConfig,
    opts: &TrainOptions,
    device: &B::Device,
    collective: &mut dyn Collective,
    observer: &mut dyn TrainObserver,
) -> Result<TrainSummary> {
    let (rank, world) = (collective.rank(), collective.world_size());
    if world != cfg.cluster.world_size() {
        return Err(Error::config(
            "cluster.workers_per_node",
            format!("× cluster.nodes = {} but the collective has {world} ranks", cfg.cluster.world_size()),
        ));
    }
    // A CPU job that cannot fit this machine's memory is refused before anything is made.
    if cfg.cluster.backend == Backend::Ndarray
        && let (Some(shape), Some(available)) = (stages::model_shape(cfg), plan::host_memory_available())
    {
        let ranks_here = if cfg.cluster.collective == CollectiveBackend::Local { world } else { 1 };
        plan::check_host_fits(
            &plan::plan(cfg, &shape, plan::PlanKernels::burn(plan::AttentionKind::Explicit)),
            ranks_here,
            available,
        )?;
    }
    // Data, then what the stage needs besides it: rank 0 makes them while the others wait.
    let storage = if rank == 0 {
        ensure_dataset(cfg, &mut |s, d, t| observer.on_data_progress(s, d, t))?
    } else {
        Storage::open(&cfg.data.url)?
    };
    collective.barrier()?;
    let dataset = TokenDataset::open(storage)?;
    let layout = check_dataset(cfg, &dataset)?;
    let train_ids = training_indices(cfg, &dataset)?;
    let inputs = StageInputs { cfg, dataset: &dataset, train_ids: &train_ids, layout };
    if rank == 0 {
        stages::prepare(&inputs, &mut |s, d, t| observer.on_data_progress(s, d, t))?;
    }
    collective.barrier()?;
    stages::build::<B, _>(&inputs, Loop { opts, device, collective, observer, inputs: &inputs })
}

/// The loop, waiting for the stage's objective.
struct Loop<'a, B: AutodiffBackend> {
    opts: &'a TrainOptions,
    device: &'a B::Device,
    collective: &'a mut dyn Collective,
    observer: &'a mut dyn TrainObserver,
    inputs: &'a StageInputs<'a>,
}

impl<B: AutodiffBackend> WithObjective<B> for Loop<'_, B> {
    type Output = TrainSummary;

    fn run<O: Objective<B>>(self, objective: O) -> Result<TrainSummary> {
        let Loop { opts, device, collective, observer, inputs } = self;
        let cfg = inputs.cfg;
        let (rank, world) = (collective.rank(), collective.world_size());
        let start = if opts.resume.is_some() { Start::Resume } else { Start::Fresh };
        let mut state = TrainState::fresh(&objective, cfg, (rank, world), inputs.train_ids.len(), start, device)?;
        let mut checkpointer = Checkpointer::new(cfg, opts.committer.clone(), rank, world, &state.table.specs)?;
        if let Some(resume) = &opts.resume {
            state = checkpointer.resume(resume, &opts.allow_changes, &objective, state, device)?;
        }
        checkpointer.refuse_checkpoints_ahead(state.step)?;
        let start_step = state.step;
        let metrics_path = PathBuf::from(&cfg.job.run_dir).join(&cfg.job.name).join("metrics.jsonl");
        let mut metrics = if rank == 0 { Some(MetricsLog::open(&metrics_path, start_step)?) } else { None };
        observer.on_start(&RunInfo {
            job: cfg.job.name.clone(),
            start_step,
            total_steps: cfg.train.steps,
            parameters: state.table.numel(),
            dataset_samples: inputs.train_ids.len(),
            global_batch: cfg.global_batch(),
            metrics_path: metrics_path.clone(),
        });

        let end_step = opts.stop_after.map_or(cfg.train.steps, |n| (start_step + n).min(cfg.train.steps));
        let control = opts.control.clone().unwrap_or_default();
        let step_inputs =
            StepInputs { cfg, dataset: inputs.dataset, train_ids: inputs.train_ids, device, control: &control };
        let mut stragglers = StragglerWatch::new(cfg.cluster.straggler_window, cfg.cluster.straggler_factor);
        let mut reports = Vec::new();
        while state.step < end_step {
            if let Some(reason) = control.aborted() {
                return Err(Error::Aborted(reason));
            }
            let (next, mut report, requests) =
                train_step(state, &objective, &step_inputs, collective, &mut stragglers)?;
            state = next;
            if checkpointer.due(state.step, end_step, requests) {
                checkpointer.save(&state, &objective, &mut report, observer);
            }
            if let Some(m) = metrics.as_mut() {
                m.write(&report)?;
            }
            observer.on_step(&report);
            reports.push(report);
            if requests.stop {
                tracing::info!(target: LOG_TARGET, step = state.step, "stopped on request");
                break;
            }
        }
        let last_checkpoint = checkpointer.finish(observer, metrics.as_mut())?;
        Ok(TrainSummary { steps: reports, last_checkpoint, metrics_path })
    }
}
