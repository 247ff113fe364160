//! The loop's checkpoints: resume a [`TrainState`] from one, refuse to start where a save would
//! overwrite another run's, save this rank's share when due (the pause is the copy to host
//! memory; names, file layout, upload and commit happen on the upload thread), and wait for the
//! last upload at the end.

use std::sync::Arc;

use burn::tensor::backend::AutodiffBackend;

use super::report::{MetricsLog, StepReport, TrainObserver};
use super::step::{Requests, TrainState};
use super::{LOG_TARGET, Resume};
use crate::checkpoint::commit::{Committer, StorageCommitter};
use crate::checkpoint::weights::{KeyMap, match_weights};
use crate::checkpoint::{self, AsyncCheckpointer, SaveReport, ShardData, TrainerState};
use crate::config::JobConfig;
use crate::metrics::loss_values;
use crate::model::params::{ParamSpec, load_values, module_values_where, to_disk_layout};
use crate::optim::{AdamW, moments_of_specs_to_disk};
use crate::rng::Rng;
use crate::stages::Objective;
use crate::storage::Storage;
use crate::{Error, Result};

/// One rank's checkpointing of a run.
pub struct Checkpointer {
    cfg: JobConfig,
    base: Storage,
    rank: usize,
    world: usize,
    saver: AsyncCheckpointer,
    committer: Arc<dyn Committer>,
    /// Which parameters (walk order) this rank saves, and their specs.
    owned: Vec<bool>,
    my_specs: Vec<ParamSpec>,
    last: Option<String>,
}

impl Checkpointer {
    /// For rank `rank` of `world`; `committer` commits once every rank uploaded its share
    /// (default: rank 0, through the store).
    pub fn new(
        cfg: &JobConfig,
        committer: Option<Arc<dyn Committer>>,
        rank: usize,
        world: usize,
        specs: &[ParamSpec],
    ) -> Result<Self> {
        let base = Storage::open_with(&cfg.checkpoint.url, &cfg.checkpoint.storage_options())?;
        let committer = committer.unwrap_or_else(|| {
            Arc::new(StorageCommitter {
                base: base.clone(),
                job: cfg.job.name.clone(),
                world_size: world,
                config_hash: cfg.hash(),
                stage: cfg.job.stage,
                keep_last: cfg.checkpoint.keep_last,
                timeout: std::time::Duration::from_secs_f64(2.0 * cfg.checkpoint.upload_timeout_s),
            })
        });
        // This rank's share of every checkpoint: the parameters (and their moments) it uploads.
        let sizes: Vec<usize> = specs.iter().map(|s| s.numel()).collect();
        let owned: Vec<bool> = checkpoint::shard_owners(&sizes, world).into_iter().map(|r| r == rank).collect();
        let my_specs = specs.iter().zip(&owned).filter(|(_, o)| **o).map(|(s, _)| s.clone()).collect();
        Ok(Checkpointer {
            cfg: cfg.clone(),
            saver: AsyncCheckpointer::new(base.clone()),
            base,
            rank,
            world,
            committer,
            owned,
            my_specs,
            last: None,
        })
    }

    /// Continue `state` from the checkpoint `resume` names: weights, moments (and f32 master
    /// weights), step, sampler position and RNG, bit for bit.
    pub fn resume<B: AutodiffBackend, O: Objective<B>>(
        &self,
        resume: &Resume,
        objective: &O,
        state: TrainState<B, O::Model>,
        device: &B::Device,
    ) -> Result<TrainState<B, O::Model>> {
        let cfg = &self.cfg;
        let url = match resume {
            Resume::At(url) => url.clone(),
            Resume::Latest => checkpoint::latest(&self.base, &cfg.job.name)?.ok_or_else(|| {
                Error::Invalid(format!(
                    "--resume latest: no checkpoint of job {} under {}",
                    cfg.job.name,
                    self.base.url()
                ))
            })?,
        };
        let data = checkpoint::load(&url)?;
        objective.check_saved_config(&data.model_config_json, &url)?;
        let (values, _) = match_weights(&state.table, &data.model, &KeyMap::identity(), false, &url)?;
        let values: Vec<Vec<f32>> = values.into_iter().flatten().collect();
        let model = load_values(state.model, values.clone());
        let mut optim = AdamW::import(&cfg.optim, &state.table, &data.optimizer, data.optimizer_step, &url, device)?;
        // A bf16 model continues from the saved f32 master weights, not from their rounding.
        optim.set_master(values, device);
        let saved = data.states.first().ok_or_else(|| Error::format(&url, "no rank state"))?;
        tracing::info!(target: LOG_TARGET, checkpoint = %url, step = saved.step, "resumed");
        Ok(TrainState {
            model,
            table: state.table,
            optim,
            sampler: state.sampler.moved_to(saved.sampler_position),
            rng: Rng::from_state(saved.rng),
            step: saved.step,
        })
    }

    /// Refuse up front what would fail at the first save: checkpoints of this job beyond the
    /// start step belong to another (or a diverged) run and are never overwritten.
    pub fn refuse_checkpoints_ahead(&self, start_step: u64) -> Result<()> {
        let job_dir = self.base.child(&self.cfg.job.name);
        if let Some(ahead) = job_dir.list_dirs("")?.into_iter().filter(|d| d.starts_with("step-")).find(|d| {
            d.trim_start_matches("step-").parse::<u64>().is_ok_and(|s| s > start_step)
                && job_dir.child(d).exists(checkpoint::MANIFEST).unwrap_or(false)
        }) {
            return Err(Error::Invalid(format!(
                "job {} already has checkpoint {ahead} under {} beyond the start step {start_step}; \
                 resume from it (--resume latest), delete it, or choose another job.name",
                self.cfg.job.name,
                self.base.url()
            )));
        }
        Ok(())
    }

    /// Whether the step just completed (`done` of this invocation's `end_step`) is saved.
    pub fn due(&self, done: u64, end_step: u64, requests: Requests) -> bool {
        let every = self.cfg.checkpoint.every_steps;
        (every > 0 && done % every == 0) || requests.checkpoint || requests.stop || done == end_step
    }

    /// Save this rank's share of `state` (after the step `report` describes), filling the
    /// report's pause and, when a previous upload finished, its upload rate.
    pub fn save<B: AutodiffBackend, O: Objective<B>>(
        &mut self,
        state: &TrainState<B, O::Model>,
        objective: &O,
        report: &mut StepReport,
        observer: &mut dyn TrainObserver,
    ) {
        let pause = std::time::Instant::now();
        let (rank, world) = (self.rank, self.world);
        let trainer_state = TrainerState {
            step: state.step,
            sampler_position: state.sampler.position,
            rng: state.rng.state(),
            rank,
            world_size: world,
            last_loss: Some(loss_values(report.loss, &report.terms)),
        };
        // A bf16 model's checkpoint holds its f32 master weights.
        let model_raw = state
            .optim
            .master_values_where(&self.owned)
            .unwrap_or_else(|| module_values_where(&state.model, &self.owned));
        let moments_raw = state.optim.export_raw_where(&self.owned);
        let (specs, job, optimizer_step) = (self.my_specs.clone(), self.cfg.job.name.clone(), state.optim.step);
        let (model_config_json, config_toml) = (objective.model_config_json(), (rank == 0).then(|| self.cfg.to_toml()));
        let build = move || ShardData {
            job,
            rank,
            world,
            model: model_raw.into_iter().zip(&specs).map(|(v, s)| to_disk_layout(s, v)).collect(),
            model_config_json,
            optimizer: moments_of_specs_to_disk(&specs, moments_raw),
            optimizer_step,
            state: trainer_state,
            config_toml,
        };
        report.checkpoint_pause_ms = pause.elapsed().as_secs_f64() * 1e3;
        let previous = self.saver.submit_shard(state.step, build, self.committer.clone());
        let waited = if self.cfg.checkpoint.async_save { None } else { self.saver.wait() };
        for outcome in previous.into_iter().chain(waited) {
            if let Some(saved) = self.done(outcome, observer) {
                report.checkpoint_upload_mb_per_s = saved.mb_per_s();
            }
        }
    }

    /// Wait for the upload in flight; returns the last committed checkpoint of this run.
    pub fn finish(
        &mut self,
        observer: &mut dyn TrainObserver,
        metrics: Option<&mut MetricsLog>,
    ) -> Result<Option<String>> {
        if let Some(outcome) = self.saver.wait()
            && let Some(saved) = self.done(outcome, observer)
            && let Some(m) = metrics
        {
            m.scalars(saved.step, &[("checkpoint/upload_mb_per_s".into(), saved.mb_per_s())])?;
        }
        Ok(self.last.clone())
    }

    /// Log a finished save; a failed upload fails that checkpoint, not the job.
    fn done(&mut self, outcome: Result<SaveReport>, observer: &mut dyn TrainObserver) -> Option<SaveReport> {
        match outcome {
            Ok(r) => {
                tracing::info!(
                    target: LOG_TARGET,
                    checkpoint = %r.url,
                    step = r.step,
                    upload_s = r.upload_s,
                    mb_per_s = r.mb_per_s(),
                    deleted = r.deleted.len(),
                    "checkpoint committed"
                );
                observer.on_checkpoint(&r.url, r.step);
                self.last = Some(r.url.clone());
                Some(r)
            }
            Err(e) => {
                tracing::error!(target: LOG_TARGET, error = %e, "checkpoint failed (training goes on; the previous checkpoint stays the latest)");
                None
            }
        }
    }
}
