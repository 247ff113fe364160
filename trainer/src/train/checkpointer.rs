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
use crate::collective::ddp::Piece;
use crate::config::{JobConfig, RESUME_MAY_CHANGE, field_matches};
use crate::metrics::loss_values;
use crate::model::params::{
    HostTensor, ParamSpec, ParamTable, float_dtype, from_disk_layout, load_values, module_values_where, to_disk_layout,
};
use crate::optim::{AdamW, Optimizer, PieceState, moments_of_specs_to_disk};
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
    /// Why the newest save failed, until a later one commits: a run must not end on it.
    newest_failure: Option<String>,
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
            newest_failure: None,
        })
    }

    /// Continue `state` from the checkpoint `resume` names: weights, moments (and f32 master
    /// weights), step, sampler position and RNG, bit for bit.
    pub fn resume<B: AutodiffBackend, O: Objective<B>>(
        &self,
        resume: &Resume,
        allow_changes: &[String],
        objective: &O,
        state: TrainState<B, O::Model>,
        device: &B::Device,
    ) -> Result<TrainState<B, O::Model>> {
        let cfg = &self.cfg;
        let (url, data) = {
            // A sharded optimizer reads only the optimizer files that hold some of its slice.
            let wanted = match &state.optim {
                Optimizer::Sharded(optim) => Some(optimizer_wanted(&state.table, optim.pieces())),
                Optimizer::Replicated(_) => None,
            };
            let wanted = wanted.as_ref().map(|f| f as checkpoint::OptimizerWanted<'_>);
            match resume {
                Resume::At(url) => (url.clone(), checkpoint::load_with(url, wanted)?),
                Resume::Latest => {
                    checkpoint::load_latest_with(&self.base, &cfg.job.name, wanted)?.ok_or_else(|| {
                        Error::Invalid(format!(
                            "--resume latest: no checkpoint of job {} under {}",
                            cfg.job.name,
                            self.base.url()
                        ))
                    })?
                }
            }
        };
        // A checkpoint of another stage or model is named as such first (the stage says why),
        // then any config change the run was not told to accept.
        objective.check_saved_config(&data.model_config_json, &url)?;
        let saved_cfg = data.job_config(&url, &[])?;
        let mut changed = cfg.changed_fields(&saved_cfg);
        // How the global batch splits over ranks and micro-batches may change with the world;
        // its size may not (unless allowed as `train.global_batch`).
        changed.retain(|f| f != "train.micro_batch" && f != "train.grad_accum");
        if cfg.global_batch() != saved_cfg.global_batch() {
            changed.push("train.global_batch".to_string());
        }
        let changed: Vec<String> = changed
            .into_iter()
            .filter(|f| {
                !RESUME_MAY_CHANGE
                    .iter()
                    .copied()
                    .chain(allow_changes.iter().map(String::as_str))
                    .any(|p| field_matches(f, p))
            })
            .collect();
        if !changed.is_empty() {
            return Err(Error::Invalid(format!(
                "--resume {url}: this config differs from the checkpoint's in {}; a resumed run would not continue \
                 its curve. Resume with --allow-change FIELD (a field or a section, repeatable) for each change you mean",
                changed.join(", ")
            )));
        }
        let (values, _) = match_weights(&state.table, &data.model, &KeyMap::identity(), false, &url)?;
        let values: Vec<Vec<f32>> = values.into_iter().flatten().collect();
        let model = load_values(state.model, values.clone());
        // The moments (and f32 masters) as this run lays them out, whichever layout saved them:
        // a resume may change the world size and the ZeRO stage.
        let mut source = OptimizerSource::new(&state.table, &data.optimizer, values, &url)?;
        let optim = match state.optim {
            Optimizer::Replicated(_) => {
                let moments = (0..state.table.len())
                    .map(|p| Ok((source.whole("exp_avg", p)?, source.whole("exp_avg_sq", p)?)))
                    .collect::<Result<Vec<_>>>()?;
                let mut optim = AdamW::from_moments(&cfg.optim, &state.table, moments, data.optimizer_step, device);
                // A bf16 model continues from the saved f32 master weights, not from their rounding.
                optim.set_master(
                    (0..state.table.len()).map(|p| source.whole("master", p)).collect::<Result<_>>()?,
                    device,
                );
                Optimizer::Replicated(optim)
            }
            Optimizer::Sharded(mut optim) => {
                optim.import(data.optimizer_step, &mut |kind, piece| source.piece(kind, piece).map(Some), device)?;
                Optimizer::Sharded(optim)
            }
        };
        let saved = data.states.first().ok_or_else(|| Error::format(&url, "no rank state"))?;
        tracing::info!(target: LOG_TARGET, checkpoint = %url, step = saved.step, "resumed");
        Ok(TrainState {
            model,
            table: state.table,
            layout: state.layout,
            optim,
            sampler: state.sampler.moved_to(saved.sampler_position),
            rng: Rng::from_state(saved.rng),
            step: saved.step,
        })
    }

    /// Refuse up front what would fail at the first save: checkpoints of this job beyond the
    /// start step belong to another (or a diverged) run and are never overwritten. One whose
    /// manifest does not verify is no checkpoint (`--resume latest` passed over it): it is named,
    /// and rank 0 sets its manifest aside (`MANIFEST.json.corrupt-<unix time>`, kept for a look)
    /// so that this run's save of that step can commit there.
    pub fn refuse_checkpoints_ahead(&self, start_step: u64) -> Result<()> {
        let job_dir = self.base.child(&self.cfg.job.name);
        let ahead = job_dir.list_dirs("")?.into_iter().filter(|d| {
            d.starts_with("step-") && d.trim_start_matches("step-").parse::<u64>().is_ok_and(|s| s > start_step)
        });
        for name in ahead {
            let dir = job_dir.child(&name);
            if !dir.exists(checkpoint::MANIFEST).unwrap_or(false) {
                continue;
            }
            let why = match checkpoint::verify(&dir) {
                Ok(_) => {
                    return Err(Error::Invalid(format!(
                        "job {} already has checkpoint {name} under {} beyond the start step {start_step}; \
                         resume from it (--resume latest), delete it, or choose another job.name",
                        self.cfg.job.name,
                        self.base.url()
                    )));
                }
                Err(e) => e,
            };
            tracing::warn!(target: LOG_TARGET, checkpoint = %dir.url(), error = %why, "a checkpoint beyond the start step does not verify; it is passed over");
            if self.rank == 0 {
                let stamp =
                    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
                let aside = format!("{}.corrupt-{stamp}", checkpoint::MANIFEST);
                dir.put(&aside, dir.get(checkpoint::MANIFEST)?)?;
                dir.delete(checkpoint::MANIFEST)?;
                tracing::warn!(target: LOG_TARGET, checkpoint = %dir.url(), manifest = %dir.url_of(&aside), "its manifest is set aside");
            }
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
        // The rank's share of the model: whole parameters (a bf16 model's checkpoint holds its f32
        // master weights), and the optimizer state it holds — whole parameters' moments, or the
        // pieces of its slice (with their masters for a half-precision model).
        let specs = self.my_specs.clone();
        let (model_raw, optimizer) = match &state.optim {
            Optimizer::Replicated(optim) => {
                let model = optim
                    .master_values_where(&self.owned)
                    .unwrap_or_else(|| module_values_where(&state.model, &self.owned));
                (model, Saved::Whole(optim.export_raw_where(&self.owned)))
            }
            Optimizer::Sharded(optim) => {
                let half = float_dtype::<B::InnerBackend>() != burn::tensor::DType::F32;
                (module_values_where(&state.model, &self.owned), Saved::Pieces(optim.export_pieces(half)))
            }
        };
        let names: Vec<String> = state.table.specs.iter().map(|s| s.name.clone()).collect();
        let (job, optimizer_step) = (self.cfg.job.name.clone(), state.optim.step());
        let (model_config_json, config_toml) = (objective.model_config_json(), (rank == 0).then(|| self.cfg.to_toml()));
        let build = move || ShardData {
            job,
            rank,
            world,
            model: model_raw.into_iter().zip(&specs).map(|(v, s)| to_disk_layout(s, v)).collect(),
            model_config_json,
            optimizer: match optimizer {
                Saved::Whole(moments) => moments_of_specs_to_disk(&specs, moments),
                Saved::Pieces(pieces) => pieces_to_tensors(&names, pieces),
            },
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

    /// Wait for the upload in flight; returns the last committed checkpoint of this run. Fails
    /// when the newest save failed: the steps since the last committed checkpoint would be
    /// lost, and a run that ends with rc 0 says they are not.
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
        if let Some(why) = &self.newest_failure {
            return Err(Error::Invalid(format!(
                "the final checkpoint failed ({why}); the steps after {} are not saved",
                self.last
                    .as_deref()
                    .map_or("the start".to_string(), |url| format!("the last committed checkpoint {url}"))
            )));
        }
        Ok(self.last.clone())
    }

    /// Log a finished save; a failed upload fails that checkpoint, not the job (unless it is the
    /// last one: see [`Checkpointer::finish`]).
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
                self.newest_failure = None;
                Some(r)
            }
            Err(e) => {
                tracing::error!(target: LOG_TARGET, error = %e, "checkpoint failed (training goes on; the previous checkpoint stays the latest)");
                self.newest_failure = Some(e.to_string());
                None
            }
        }
    }
}

/// What a rank saves of its optimizer.
enum Saved {
    /// Moments of whole parameters (burn layout, the rank's parameters in walk order).
    Whole(Vec<(Vec<f32>, Vec<f32>)>),
    /// The pieces of its slice.
    Pieces(Vec<PieceState>),
}

/// A piece's tensors in a checkpoint: `<kind>.<parameter>@<first element>`, one dimension, the
/// parameter's burn layout (elements of a sharded slice are contiguous there, not in the file
/// layout of a transposed weight).
fn piece_name(kind: &str, param: &str, start: usize) -> String {
    format!("{kind}.{param}@{start}")
}

fn pieces_to_tensors(names: &[String], pieces: Vec<PieceState>) -> Vec<HostTensor> {
    let mut out = Vec::with_capacity(3 * pieces.len());
    for p in pieces {
        let (name, start) = (&names[p.piece.param], p.piece.within.start);
        let mut push = |kind: &str, data: Vec<f32>| {
            out.push(HostTensor { name: piece_name(kind, name, start), shape: vec![data.len()], data })
        };
        push("exp_avg", p.exp_avg);
        push("exp_avg_sq", p.exp_avg_sq);
        if let Some(master) = p.master {
            push("master", master);
        }
    }
    out
}

/// Whether an optimizer tensor of a checkpoint (`kind.<param>` whole, or `kind.<param>@<first
/// element>` a piece; `numel` elements) overlaps one of `pieces` (a sharded optimizer's slice).
/// A name that is not a parameter's is read, so that the loader never passes over what it
/// cannot place.
pub fn optimizer_wanted<'a>(table: &'a ParamTable, pieces: &'a [Piece]) -> impl Fn(&str, usize) -> bool + 'a {
    move |tensor: &str, numel: usize| {
        let Some((_, name, first)) = split_optimizer_name(tensor) else { return true };
        let (Some(p), Ok(first)) = (table.index_of(name), first.map_or(Ok(0), str::parse::<usize>)) else {
            return true;
        };
        let held = first..first + numel;
        pieces.iter().any(|piece| piece.param == p && piece.within.start < held.end && held.start < piece.within.end)
    }
}

/// An optimizer tensor's name as (kind, parameter, first element when it is a piece):
/// `exp_avg.<param>` or `exp_avg.<param>@<first>`; `None` without a kind.
fn split_optimizer_name(tensor: &str) -> Option<(&str, &str, Option<&str>)> {
    let (kind, rest) = tensor.split_once('.')?;
    Some(match rest.rsplit_once('@') {
        Some((name, first)) => (kind, name, Some(first)),
        None => (kind, rest, None),
    })
}

/// A checkpoint's optimizer state (and masters) by parameter, in burn layout, whatever layout
/// saved it: whole parameters' moments in file layout (`exp_avg.<name>`), pieces of sharded
/// slices (`exp_avg.<name>@<start>`), masters as pieces or, without them, the model values.
struct OptimizerSource<'a> {
    table: &'a ParamTable,
    location: &'a str,
    /// (kind, parameter) → its saved segments `(first element, values)`.
    segments: std::collections::HashMap<(String, usize), Vec<(usize, Vec<f32>)>>,
    /// The checkpoint's model values (walk order, burn layout): masters where none are saved.
    model: Vec<Vec<f32>>,
}

impl<'a> OptimizerSource<'a> {
    fn new(table: &'a ParamTable, tensors: &[HostTensor], model: Vec<Vec<f32>>, location: &'a str) -> Result<Self> {
        let mut segments: std::collections::HashMap<(String, usize), Vec<(usize, Vec<f32>)>> = Default::default();
        for t in tensors {
            let Some((kind, name, start)) = split_optimizer_name(&t.name) else { continue };
            let start = start
                .map(|s| s.parse::<usize>())
                .transpose()
                .map_err(|_| Error::format(location, format!("tensor {}: bad piece offset", t.name)))?;
            let Some(p) = table.index_of(name) else { continue };
            let (first, values) = match start {
                Some(s) => (s, t.data.clone()),
                None => {
                    let mut renamed = t.clone();
                    renamed.name = name.to_string();
                    (0, from_disk_layout(&table.specs[p], &renamed, location)?)
                }
            };
            segments.entry((kind.to_string(), p)).or_default().push((first, values));
        }
        for list in segments.values_mut() {
            list.sort_by_key(|(s, _)| *s);
        }
        Ok(OptimizerSource { table, location, segments, model })
    }

    /// Parameter `p`'s `kind` values over `range`.
    fn range(&mut self, kind: &str, p: usize, range: std::ops::Range<usize>) -> Result<Vec<f32>> {
        let Some(list) = self.segments.get(&(kind.to_string(), p)) else {
            if kind == "master" {
                return Ok(self.model[p][range].to_vec());
            }
            let name = &self.table.specs[p].name;
            return Err(Error::format(self.location, format!("optimizer state has no tensor {kind}.{name}")));
        };
        let mut out = vec![0.0f32; range.len()];
        let mut covered = 0;
        for (first, values) in list {
            let (a, b) = ((*first).max(range.start), (first + values.len()).min(range.end));
            if a < b {
                out[a - range.start..b - range.start].copy_from_slice(&values[a - first..b - first]);
                covered += b - a;
            }
        }
        if covered != range.len() {
            let name = &self.table.specs[p].name;
            return Err(Error::format(
                self.location,
                format!("optimizer state covers {covered} of elements {range:?} of {kind}.{name}"),
            ));
        }
        Ok(out)
    }

    fn whole(&mut self, kind: &str, p: usize) -> Result<Vec<f32>> {
        let n = self.table.specs[p].numel();
        self.range(kind, p, 0..n)
    }

    fn piece(&mut self, kind: &str, piece: &Piece) -> Result<Vec<f32>> {
        self.range(kind, piece.param, piece.within.clone())
    }
}
