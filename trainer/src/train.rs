//! The training loop, top to bottom: dataset → model → optimizer → (resume) → steps → checkpoints.
//!
//! One optimizer step: take the next global batch from the sampler, run forward/backward on each
//! micro-batch with the loss normalised over the whole global batch (so gradients simply add),
//! clip the summed gradient by its global norm, AdamW, log a metrics line, checkpoint when due.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use burn::tensor::backend::AutodiffBackend;
use serde::Serialize;

use crate::checkpoint::commit::{Committer, StorageCommitter};
use crate::checkpoint::weights::{HfModelConfig, KeyMap, match_weights};
use crate::checkpoint::{self, ShardData, TrainerState};
use crate::cofinetune::{CofinetuneObjective, ensure_anchors};
use crate::collective::{Collective, all_reduce_sum_bucketed};
use crate::config::{JobConfig, Stage};
use crate::control::RunControl;
use crate::data::pipeline::ensure_dataset;
use crate::data::sampler::Sampler;
use crate::data::shards::TokenDataset;
use crate::model::params::{
    ParamTable, assign_in_order, float_tensor, gradients_in_order, load_values, module_values, module_values_where,
    tensor_to_vec, to_disk_layout, values_in_order,
};
use crate::model::world_model::{WorldModel, WorldModelDims};
use crate::objective::{Objective, PretrainObjective};
use crate::optim::{AdamW, clip_coefficient, global_norm, learning_rate, moments_of_specs_to_disk};
use crate::rng::Rng;
use crate::step::{LossNorm, LossSums, LossTerms};
use crate::storage::Storage;
use crate::straggler::StragglerWatch;
use crate::tfevents::EventWriter;
use crate::tokenize::vocab::VocabLayout;
use crate::vae_stage::VaeObjective;
use crate::vq_stage::VqObjective;
use crate::{Error, Result};

/// The CPU training backend (burn-ndarray with autodiff).
pub type CpuBackend = burn::backend::Autodiff<burn::backend::NdArray<f32>>;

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
}

/// What the loop tells its caller (the CLI draws a progress bar from it).
pub trait TrainObserver {
    /// Data preparation progress.
    fn on_data_progress(&mut self, _stage: &str, _done: usize, _total: usize) {}
    /// Training is about to start at `start_step` of `total_steps`.
    fn on_start(&mut self, _info: &RunInfo) {}
    fn on_step(&mut self, _report: &StepReport) {}
    fn on_checkpoint(&mut self, _url: &str, _step: u64) {}
}

/// An observer that ignores everything.
pub struct Silent;
impl TrainObserver for Silent {}

/// Facts about the run, once set up.
#[derive(Clone, Debug, Serialize)]
pub struct RunInfo {
    pub job: String,
    pub start_step: u64,
    pub total_steps: u64,
    pub parameters: usize,
    pub dataset_samples: usize,
    pub global_batch: usize,
    pub metrics_path: PathBuf,
}

/// One completed optimizer step (one metrics JSONL line).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepReport {
    /// Steps completed, 1-based.
    pub step: u64,
    pub loss: f64,
    pub ce: f64,
    pub ce_language: f64,
    pub ce_action: f64,
    pub ce_vision: f64,
    pub latent_mse: f64,
    /// Co-fine-tuning's action loss (flow MSE or selection KL); 0 in pre-training.
    pub action_loss: f64,
    /// The `vq` stage's mean L1 reconstruction and codebook + β commitment terms.
    pub recon_loss: f64,
    pub quant_loss: f64,
    /// The `vae` stage's mean KL per sample and the generator's and the discriminator's hinge
    /// terms (unweighted).
    pub kl_loss: f64,
    pub gan_g_loss: f64,
    pub gan_d_loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub tokens_per_s: f64,
    pub step_ms: f64,
    /// Part of the step spent computing (everything but waiting in collectives).
    pub compute_ms: f64,
    /// Part of the step spent waiting for other ranks in collectives.
    pub collective_ms: f64,
    /// Samples consumed after this step.
    pub samples_seen: u64,
    /// Training pause for a checkpoint at this step (copy to host), 0 when none.
    pub checkpoint_pause_ms: f64,
    /// Upload rate of a checkpoint whose save finished during this step (this rank's share),
    /// 0 when none.
    pub checkpoint_upload_mb_per_s: f64,
    /// Bus bandwidth of this step's gradient all-reduce, GB/s (algbw·2(n−1)/n; waits included).
    pub allreduce_busbw_gbps: f64,
    /// Every rank's compute time of this step (forward and backward, before the gradient
    /// exchange), in rank order.
    pub rank_compute_ms: Vec<f64>,
    /// Every rank's compute time over the median rank's, averaged over `cluster.straggler_window`.
    pub straggler_scores: Vec<f64>,
}

impl StepReport {
    /// The TensorBoard tags and values of this step (the JSONL keys, grouped).
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut out: Vec<(String, f64)> = [
            ("loss/total", self.loss),
            ("loss/ce", self.ce),
            ("loss/ce_language", self.ce_language),
            ("loss/ce_action", self.ce_action),
            ("loss/ce_vision", self.ce_vision),
            ("loss/latent_mse", self.latent_mse),
            ("loss/action", self.action_loss),
            ("loss/recon", self.recon_loss),
            ("loss/quant", self.quant_loss),
            ("loss/kl", self.kl_loss),
            ("loss/gan_g", self.gan_g_loss),
            ("loss/gan_d", self.gan_d_loss),
            ("optim/lr", self.lr),
            ("optim/grad_norm", self.grad_norm),
            ("perf/tokens_per_s", self.tokens_per_s),
            ("perf/step_ms", self.step_ms),
            ("perf/compute_ms", self.compute_ms),
            ("perf/collective_ms", self.collective_ms),
            ("comm/allreduce_busbw_gbps", self.allreduce_busbw_gbps),
            ("checkpoint/pause_ms", self.checkpoint_pause_ms),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        if self.checkpoint_upload_mb_per_s > 0.0 {
            out.push(("checkpoint/upload_mb_per_s".into(), self.checkpoint_upload_mb_per_s));
        }
        for (r, (&t, &s)) in self.rank_compute_ms.iter().zip(&self.straggler_scores).enumerate() {
            out.push((format!("rank{r}/compute_ms"), t));
            out.push((format!("rank{r}/straggler_score"), s));
        }
        out
    }

    pub fn terms(&self) -> LossTerms {
        LossTerms {
            total: self.loss,
            ce: self.ce,
            ce_language: self.ce_language,
            ce_vision: self.ce_vision,
            ce_action: self.ce_action,
            latent_mse: self.latent_mse,
            action: self.action_loss,
            recon: self.recon_loss,
            quant: self.quant_loss,
            kl: self.kl_loss,
            gan_generator: self.gan_g_loss,
            gan_discriminator: self.gan_d_loss,
        }
    }
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps: Vec<StepReport>,
    pub last_checkpoint: Option<String>,
    pub metrics_path: PathBuf,
}

/// Train the pre-training stage on `device` as rank `collective.rank()` of a data-parallel
/// group (a [`crate::collective::Solo`] for single-process training). Rank 0 writes metrics and
/// checkpoints.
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
    // Data: rank 0 prepares it (synthesizing if allowed) while the others wait at the barrier.
    let dataset_storage = if rank == 0 {
        ensure_dataset(cfg, &mut |s, d, t| observer.on_data_progress(s, d, t))?
    } else {
        Storage::open(&cfg.data.url)?
    };
    collective.barrier()?;
    let dataset = TokenDataset::open(dataset_storage)?;
    let layout = check_dataset(cfg, &dataset)?;
    let train_ids = training_indices(cfg, &dataset)?;
    let world_dims = WorldModelDims {
        model: cfg.model.clone(),
        vocab_size: layout.vocab_size() as usize,
        latent_dim: dataset.index.latent_dim(),
    };
    match cfg.job.stage {
        Stage::Pretrain => {
            let objective = PretrainObjective {
                dims: world_dims,
                layout,
                seed: cfg.job.seed,
                lambda_vision: cfg.loss.lambda_vision,
                lambda_latent: cfg.loss.lambda_latent,
            };
            run::<B, _>(cfg, opts, device, collective, observer, &dataset, &train_ids, &objective)
        }
        Stage::Cofinetune => {
            if rank == 0 {
                ensure_anchors(cfg, &dataset, &mut |d, t| observer.on_data_progress("score anchors", d, t))?;
            }
            collective.barrier()?;
            let objective = CofinetuneObjective::new(cfg, &dataset, world_dims, &train_ids)?;
            run::<B, _>(cfg, opts, device, collective, observer, &dataset, &train_ids, &objective)
        }
        Stage::Vq => {
            let objective = VqObjective::new(cfg, &dataset, &train_ids)?;
            run::<B, _>(cfg, opts, device, collective, observer, &dataset, &train_ids, &objective)
        }
        Stage::Vae => {
            let objective = VaeObjective::new(cfg, &train_ids, &dataset)?;
            run::<B, _>(cfg, opts, device, collective, observer, &dataset, &train_ids, &objective)
        }
    }
}

/// The dataset indices training draws from: all but the samples of the last
/// `data.holdout_clips` clips.
pub fn training_indices(cfg: &JobConfig, dataset: &TokenDataset) -> Result<Vec<usize>> {
    split_holdout(cfg, dataset).map(|(train, _)| train)
}

/// (training, held-out) dataset indices by `data.holdout_clips`.
pub fn split_holdout(cfg: &JobConfig, dataset: &TokenDataset) -> Result<(Vec<usize>, Vec<usize>)> {
    let holdout = cfg.data.holdout_clips;
    if holdout == 0 {
        return Ok(((0..dataset.len()).collect(), Vec::new()));
    }
    let first_held = cfg.data.num_clips.saturating_sub(holdout) as u32;
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for i in 0..dataset.len() {
        let (clip, _) = dataset.get(i)?.origin.ok_or_else(|| {
            Error::config(
                "data.holdout_clips",
                format!(
                    "needs samples that know their clip, but {} predates that; re-tokenize",
                    dataset.storage().url()
                ),
            )
        })?;
        if clip >= first_held { held.push(i) } else { train.push(i) }
    }
    if train.is_empty() || held.is_empty() {
        return Err(Error::config(
            "data.holdout_clips",
            format!("({holdout}) leaves {} training and {} held-out samples", train.len(), held.len()),
        ));
    }
    Ok((train, held))
}

/// The loop itself, for one stage's objective.
#[allow(clippy::too_many_arguments)]
fn run<B: AutodiffBackend, O: Objective<B>>(
    cfg: &JobConfig,
    opts: &TrainOptions,
    device: &B::Device,
    collective: &mut dyn Collective,
    observer: &mut dyn TrainObserver,
    dataset: &TokenDataset,
    train_ids: &[usize],
    objective: &O,
) -> Result<TrainSummary> {
    let (rank, world) = (collective.rank(), collective.world_size());
    // Model and optimizer.
    let mut model = objective.init_model(device)?;
    let table = ParamTable::of(&model);
    let mut optim = AdamW::<B::InnerBackend>::new(&cfg.optim, &table, device);
    let mut sampler = Sampler::new(train_ids.len(), cfg.job.seed);
    let mut rng = Rng::derive(cfg.job.seed, "train", 0);
    let mut start_step = 0;

    // Resume.
    let ckpt_base = Storage::open_with(&cfg.checkpoint.url, &cfg.checkpoint.storage_options())?;
    if let Some(resume) = &opts.resume {
        let url = match resume {
            Resume::At(url) => url.clone(),
            Resume::Latest => checkpoint::latest(&ckpt_base, &cfg.job.name)?.ok_or_else(|| {
                Error::Invalid(format!(
                    "--resume latest: no checkpoint of job {} under {}",
                    cfg.job.name,
                    ckpt_base.url()
                ))
            })?,
        };
        let data = checkpoint::load(&url)?;
        objective.check_saved_config(&data.model_config_json, &url)?;
        let (values, _) = match_weights(&table, &data.model, &KeyMap::identity(), false, &url)?;
        let values: Vec<Vec<f32>> = values.into_iter().flatten().collect();
        model = load_values(model, values.clone());
        optim = AdamW::import(&cfg.optim, &table, &data.optimizer, data.optimizer_step, &url, device)?;
        // A bf16 model continues from the saved f32 master weights, not from their rounding.
        optim.set_master(values, device);
        let state = data.states.first().ok_or_else(|| Error::format(&url, "no rank state"))?;
        sampler = Sampler::at(train_ids.len(), cfg.job.seed, state.sampler_position);
        rng = Rng::from_state(state.rng);
        start_step = state.step;
        tracing::info!(checkpoint = %url, step = start_step, "resumed");
    }

    // Refuse up front what would fail at the first save: checkpoints of this job beyond the
    // start step belong to another (or a diverged) run and are never overwritten.
    let job_dir = ckpt_base.child(&cfg.job.name);
    if let Some(ahead) = job_dir.list_dirs("")?.into_iter().filter(|d| d.starts_with("step-")).find(|d| {
        d.trim_start_matches("step-").parse::<u64>().is_ok_and(|s| s > start_step)
            && job_dir.child(d).exists(checkpoint::MANIFEST).unwrap_or(false)
    }) {
        return Err(Error::Invalid(format!(
            "job {} already has checkpoint {ahead} under {} beyond the start step {start_step}; \
             resume from it (--resume latest), delete it, or choose another job.name",
            cfg.job.name,
            ckpt_base.url()
        )));
    }

    let metrics_path = PathBuf::from(&cfg.job.run_dir).join(&cfg.job.name).join("metrics.jsonl");
    let mut metrics = if rank == 0 { Some(MetricsWriter::open(&metrics_path, start_step)?) } else { None };
    observer.on_start(&RunInfo {
        job: cfg.job.name.clone(),
        start_step,
        total_steps: cfg.train.steps,
        parameters: table.numel(),
        dataset_samples: train_ids.len(),
        global_batch: cfg.global_batch(),
        metrics_path: metrics_path.clone(),
    });

    let mut reports = Vec::new();
    let mut last_checkpoint = None;
    let mut saver = checkpoint::AsyncCheckpointer::new(ckpt_base.clone());
    let committer: Arc<dyn Committer> = opts.committer.clone().unwrap_or_else(|| {
        Arc::new(StorageCommitter {
            base: ckpt_base.clone(),
            job: cfg.job.name.clone(),
            world_size: world,
            config_hash: cfg.hash(),
            keep_last: cfg.checkpoint.keep_last,
            timeout: std::time::Duration::from_secs_f64(2.0 * cfg.checkpoint.upload_timeout_s),
        })
    });
    // This rank's share of every checkpoint: the parameters (and their moments) it uploads.
    let sizes: Vec<usize> = table.specs.iter().map(|s| s.numel()).collect();
    let owned: Vec<bool> = checkpoint::shard_owners(&sizes, world).into_iter().map(|r| r == rank).collect();
    let my_specs: Vec<_> = table.specs.iter().zip(&owned).filter(|(_, o)| **o).map(|(s, _)| s.clone()).collect();
    let end_step = opts.stop_after.map_or(cfg.train.steps, |n| (start_step + n).min(cfg.train.steps));
    let control = opts.control.clone().unwrap_or_default();
    let mut stragglers = StragglerWatch::new(cfg.cluster.straggler_window, cfg.cluster.straggler_factor);
    for step in start_step..end_step {
        if let Some(reason) = control.aborted() {
            return Err(Error::Aborted(reason));
        }
        let started = Instant::now();
        let lr = learning_rate(&cfg.optim, step, cfg.train.steps);

        // The global batch; this rank takes its contiguous share, as micro-batches.
        let first_ordinal = sampler.position;
        let indices: Vec<usize> = sampler.next_indices(cfg.global_batch()).into_iter().map(|i| train_ids[i]).collect();
        let (share, micro) = (cfg.train.micro_batch * cfg.train.grad_accum, cfg.train.micro_batch);
        let mine = &indices[rank * share..(rank + 1) * share];
        let samples = mine.iter().map(|&i| dataset.get(i)).collect::<Result<Vec<_>>>()?;
        let batches = samples
            .chunks(micro)
            .zip(mine.chunks(micro))
            .enumerate()
            .map(|(j, (c, ids))| {
                let ordinal = first_ordinal + (rank * share + j * micro) as u64;
                objective.batch(&c.iter().collect::<Vec<_>>(), ids, ordinal, step)
            })
            .collect::<Result<Vec<_>>>()?;
        let mut norm = objective.norm(&batches);
        // Rank 0's stop/checkpoint requests ride along, so every rank acts on them at this step.
        let [mut stop_here, mut checkpoint_here] = control.take_flags(rank);
        if world > 1 {
            // Weight sums are multiples of λ1-steps, the counts integers, all far below 2^24:
            // exact in f32.
            let mut totals = [
                norm.weight_sum as f32,
                norm.latent_count as f32,
                norm.action_count as f32,
                norm.recon_count as f32,
                norm.quant_count as f32,
                stop_here,
                checkpoint_here,
            ];
            collective.all_reduce_sum(&mut totals)?;
            norm = LossNorm {
                weight_sum: totals[0] as f64,
                latent_count: totals[1] as f64,
                action_count: totals[2] as f64,
                recon_count: totals[3] as f64,
                quant_count: totals[4] as f64,
            };
            [stop_here, checkpoint_here] = [totals[5], totals[6]];
        }
        let (stop_here, checkpoint_here) = (stop_here > 0.0, checkpoint_here > 0.0);

        // Forward/backward per micro-batch; gradients add up.
        let mut sums = LossSums::default();
        let mut grads: Option<Vec<Tensor<B::InnerBackend, 1>>> = None;
        for batch in &batches {
            let (loss, batch_sums) = objective.loss(&model, batch, norm, device);
            sums.add(&batch_sums);
            let micro = gradients_in_order::<B, _>(&model, &GradientsParams::from_grads(loss.backward(), &model));
            grads = Some(match grads {
                None => micro,
                Some(acc) => acc.into_iter().zip(micro).map(|(a, g)| a + g).collect(),
            });
        }
        let mut grads = grads.unwrap_or_default();
        // Compute time so far, without the wait in the step's first collective (where a fast rank
        // waits for the slow one): that difference is what the straggler score looks at.
        let waited_before = collective.take_wait_seconds();
        let computed_s = (started.elapsed().as_secs_f64() - waited_before).max(0.0);
        let mut rank_compute_ms = vec![0.0; world];
        let mut busbw = 0.0;

        // Every rank's loss is normalised by the global totals, so the summed gradient is the
        // gradient of the whole global batch.
        if world > 1 {
            let exchange = Instant::now();
            grads = all_reduce_gradients::<B::InnerBackend>(collective, grads, cfg.cluster.bucket_elems(), device)?;
            let secs = exchange.elapsed().as_secs_f64().max(1e-9);
            busbw = (4 * table.numel()) as f64 * 2.0 * (world - 1) as f64 / world as f64 / secs / 1e9;
            // The loss sums, and every rank's compute time in its own slot.
            let mut flat: Vec<f32> = sums.to_vec().iter().map(|&x| x as f32).collect();
            let n_sums = flat.len();
            flat.extend((0..world).map(|r| if r == rank { (computed_s * 1e3) as f32 } else { 0.0 }));
            collective.all_reduce_sum(&mut flat)?;
            sums = LossSums::from_vec(&flat[..n_sums].iter().map(|&x| x as f64).collect::<Vec<_>>());
            rank_compute_ms = flat[n_sums..].iter().map(|&x| x as f64).collect();
        } else {
            rank_compute_ms[0] = computed_s * 1e3;
        }
        let collective_s = waited_before + collective.take_wait_seconds();
        let straggler_scores = stragglers.push(&rank_compute_ms);
        for r in stragglers.persistent() {
            tracing::warn!(
                rank = r,
                score = straggler_scores[r],
                factor = cfg.cluster.straggler_factor,
                window = cfg.cluster.straggler_window,
                "straggler: rank {r} has computed {:.2}× the median rank's time over the last {} steps",
                straggler_scores[r],
                cfg.cluster.straggler_window
            );
        }

        // Clip, update.
        let grad_norm = global_norm(&grads);
        let coef = clip_coefficient(grad_norm, cfg.optim.grad_clip);
        let grads = if coef < 1.0 { grads.into_iter().map(|g| g * coef).collect() } else { grads };
        let updated = optim.update(values_in_order::<B, _>(&model), grads, lr);
        model = assign_in_order::<B, _>(model, updated);

        // Report.
        let secs = started.elapsed().as_secs_f64();
        let tokens: usize = batches.iter().map(|b| objective.tokens(b)).sum();
        let terms = sums.terms(objective.lambda_latent());
        let report = StepReport {
            step: step + 1,
            loss: terms.total,
            ce: terms.ce,
            ce_language: terms.ce_language,
            ce_action: terms.ce_action,
            ce_vision: terms.ce_vision,
            latent_mse: terms.latent_mse,
            action_loss: terms.action,
            recon_loss: terms.recon,
            quant_loss: terms.quant,
            kl_loss: terms.kl,
            gan_g_loss: terms.gan_generator,
            gan_d_loss: terms.gan_discriminator,
            lr,
            grad_norm,
            tokens_per_s: (tokens * world) as f64 / secs.max(1e-9),
            step_ms: secs * 1e3,
            compute_ms: (secs - collective_s).max(0.0) * 1e3,
            collective_ms: collective_s * 1e3,
            samples_seen: sampler.position,
            checkpoint_pause_ms: 0.0,
            checkpoint_upload_mb_per_s: 0.0,
            allreduce_busbw_gbps: busbw,
            rank_compute_ms,
            straggler_scores,
        };
        if !report.loss.is_finite() {
            return Err(Error::Invalid(format!("loss became {} at step {}", report.loss, report.step)));
        }
        // Checkpoint: the pause is the copy to host memory; the upload goes on in the background.
        let done = step + 1;
        let periodic = cfg.checkpoint.every_steps > 0 && done % cfg.checkpoint.every_steps == 0;
        let mut report = report;
        if periodic || checkpoint_here || stop_here || done == end_step {
            // Every rank saves its share. Only the device → host copies of that share happen
            // here; names, file layout, upload and commit are done by the upload thread.
            let pause = Instant::now();
            let state = TrainerState {
                step: done,
                sampler_position: sampler.position,
                rng: rng.state(),
                rank,
                world_size: world,
                last_loss: Some(terms),
            };
            // A bf16 model's checkpoint holds its f32 master weights.
            let model_raw = optim.master_values_where(&owned).unwrap_or_else(|| module_values_where(&model, &owned));
            let moments_raw = optim.export_raw_where(&owned);
            let (specs, job, optimizer_step) = (my_specs.clone(), cfg.job.name.clone(), optim.step);
            let (model_config_json, config_toml) = (objective.model_config_json(), (rank == 0).then(|| cfg.to_toml()));
            let build = move || ShardData {
                job,
                rank,
                world,
                model: model_raw.into_iter().zip(&specs).map(|(v, s)| to_disk_layout(s, v)).collect(),
                model_config_json,
                optimizer: moments_of_specs_to_disk(&specs, moments_raw),
                optimizer_step,
                state,
                config_toml,
            };
            report.checkpoint_pause_ms = pause.elapsed().as_secs_f64() * 1e3;
            let previous = saver.submit_shard(done, build, committer.clone());
            for outcome in previous.into_iter().chain(if cfg.checkpoint.async_save { None } else { saver.wait() }) {
                if let Some(saved) = checkpoint_done(outcome, observer) {
                    report.checkpoint_upload_mb_per_s = saved.mb_per_s();
                    last_checkpoint = Some(saved.url);
                }
            }
        }
        if let Some(m) = metrics.as_mut() {
            m.write(&report)?;
        }
        observer.on_step(&report);
        reports.push(report);
        if stop_here {
            tracing::info!(step = done, "stopped on request");
            break;
        }
    }
    if let Some(outcome) = saver.wait()
        && let Some(saved) = checkpoint_done(outcome, observer)
    {
        if let Some(m) = metrics.as_mut() {
            m.scalars(saved.step, &[("checkpoint/upload_mb_per_s".into(), saved.mb_per_s())])?;
        }
        last_checkpoint = Some(saved.url);
    }
    Ok(TrainSummary { steps: reports, last_checkpoint, metrics_path })
}

/// Log a finished save; a failed upload fails that checkpoint, not the job.
fn checkpoint_done(
    outcome: Result<checkpoint::SaveReport>,
    observer: &mut dyn TrainObserver,
) -> Option<checkpoint::SaveReport> {
    match outcome {
        Ok(r) => {
            tracing::info!(
                checkpoint = %r.url,
                step = r.step,
                upload_s = r.upload_s,
                mb_per_s = r.mb_per_s(),
                deleted = r.deleted.len(),
                "checkpoint committed"
            );
            observer.on_checkpoint(&r.url, r.step);
            Some(r)
        }
        Err(e) => {
            tracing::error!(error = %e, "checkpoint failed (training goes on; the previous checkpoint stays the latest)");
            None
        }
    }
}

/// Sum gradients over the group in buckets, in parameter walk order (the same layout on every
/// rank), and write them back as per-parameter tensors. A cuda rank whose collective reduces
/// device buffers (`nccl`) sums them on the GPU instead, in one buffer.
fn all_reduce_gradients<B: burn::tensor::backend::Backend>(
    collective: &mut dyn Collective,
    grads: Vec<Tensor<B, 1>>,
    bucket_elems: usize,
    device: &B::Device,
) -> Result<Vec<Tensor<B, 1>>> {
    #[cfg(feature = "cuda")]
    let grads = match crate::collective::device::all_reduce_on_device(collective, grads)? {
        Ok(reduced) => return Ok(reduced),
        Err(grads) => grads,
    };
    let sizes: Vec<usize> = grads.iter().map(|g| g.dims()[0]).collect();
    let mut flat = Vec::with_capacity(sizes.iter().sum());
    for g in grads {
        flat.extend(tensor_to_vec(g));
    }
    all_reduce_sum_bucketed(collective, &mut flat, bucket_elems)?;
    let mut out = Vec::with_capacity(sizes.len());
    let mut offset = 0;
    for n in sizes {
        out.push(float_tensor(flat[offset..offset + n].to_vec(), [n], device));
        offset += n;
    }
    Ok(out)
}

/// The dataset must match the config's sequence length, latent shape and vocabulary.
fn check_dataset(cfg: &JobConfig, dataset: &TokenDataset) -> Result<VocabLayout> {
    let index = &dataset.index;
    let layout = VocabLayout::new(&cfg.tokens);
    let url = dataset.storage().url();
    if index.seq_len != cfg.data.seq_len {
        return Err(Error::config(
            "data.seq_len",
            format!("is {}, but {url} holds sequences of {} tokens", cfg.data.seq_len, index.seq_len),
        ));
    }
    if index.latent_shape != cfg.data.latent_shape() {
        return Err(Error::config(
            "data.latent_channels",
            format!(
                "and the image size give z2 shape {:?}, but {url} holds {:?}",
                cfg.data.latent_shape(),
                index.latent_shape
            ),
        ));
    }
    if index.vocab != layout {
        return Err(Error::config(
            "tokens",
            format!("describe vocabulary {layout:?}, but {url} was tokenized with {:?}", index.vocab),
        ));
    }
    Ok(layout)
}

/// Build the model a checkpoint holds (for evaluation and debugging).
pub fn model_from_checkpoint<B: burn::tensor::backend::Backend>(
    url: &str,
    device: &B::Device,
) -> Result<(WorldModel<B>, WorldModelDims)> {
    model_from_checkpoint_data(&checkpoint::load(url)?, url, device)
}

/// The same from a checkpoint already loaded from `url`.
pub fn model_from_checkpoint_data<B: burn::tensor::backend::Backend>(
    data: &checkpoint::CheckpointData,
    url: &str,
    device: &B::Device,
) -> Result<(WorldModel<B>, WorldModelDims)> {
    let dims = HfModelConfig::from_json(&data.model_config_json, url)?.dims();
    let model = WorldModel::<B>::new(&dims, 0, device);
    let table = ParamTable::of(&model);
    let (values, _) = match_weights(&table, &data.model, &KeyMap::identity(), false, url)?;
    let current = module_values(&model);
    let values = values.into_iter().zip(current).map(|(v, c)| v.unwrap_or(c)).collect();
    Ok((load_values(model, values), dims))
}

/// Appends one JSON object per step to `metrics.jsonl`, and the same numbers as TensorBoard
/// scalars to an event file next to it.
struct MetricsWriter {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    events: EventWriter,
}

impl MetricsWriter {
    /// Open for a run starting at `start_step`: a fresh run truncates, a resumed run keeps the
    /// lines up to `start_step` so the file stays one consistent curve.
    fn open(path: &PathBuf, start_step: u64) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let kept: Vec<String> = if start_step > 0 {
            std::fs::read_to_string(path)
                .unwrap_or_default()
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                        .is_some_and(|s| s <= start_step)
                })
                .map(str::to_string)
                .collect()
        } else {
            Vec::new()
        };
        let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let events = EventWriter::create(path.parent().unwrap_or(Path::new(".")))?;
        let mut w = MetricsWriter { file: std::io::BufWriter::new(file), path: path.clone(), events };
        for line in kept {
            writeln!(w.file, "{line}").map_err(|e| Error::io(&w.path, e))?;
        }
        Ok(w)
    }

    fn write(&mut self, report: &StepReport) -> Result<()> {
        let line = serde_json::to_string(report).map_err(|e| Error::Invalid(e.to_string()))?;
        writeln!(self.file, "{line}").map_err(|e| Error::io(&self.path, e))?;
        self.file.flush().map_err(|e| Error::io(&self.path, e))?;
        self.scalars(report.step, &report.scalars())
    }

    fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> Result<()> {
        self.events.scalars(step, values)?;
        self.events.flush()
    }
}

/// Single-process multi-worker mode: `cluster.world_size()` ranks as threads on the CPU backend,
/// joined by the `local` collective. Rank 0 runs on the calling thread and reports to `observer`.
/// [`train`] on the compute backend `cfg.cluster.backend` names: the CPU, or GPU
/// `device_index` of this host (`cuda`, in a build with the feature).
pub fn train_on_backend(
    cfg: &JobConfig,
    opts: &TrainOptions,
    device_index: usize,
    collective: &mut dyn Collective,
    observer: &mut dyn TrainObserver,
) -> Result<TrainSummary> {
    match cfg.cluster.backend {
        crate::config::Backend::Ndarray => train::<CpuBackend>(cfg, opts, &Default::default(), collective, observer),
        #[cfg(feature = "cuda")]
        crate::config::Backend::Cuda => {
            use burn::backend::{Autodiff, Cuda};
            let device = burn::backend::cuda::CudaDevice::new(device_index);
            match cfg.cluster.precision {
                crate::config::Precision::F32 => train::<Autodiff<Cuda>>(cfg, opts, &device, collective, observer),
                // The optimizer keeps f32 master weights and moments for this model (optim.rs).
                crate::config::Precision::Bf16 => {
                    train::<Autodiff<Cuda<burn::tensor::bf16, i32>>>(cfg, opts, &device, collective, observer)
                }
            }
        }
        #[cfg(not(feature = "cuda"))]
        crate::config::Backend::Cuda => {
            let _ = device_index;
            Err(Error::config("cluster.backend", "\"cuda\" needs a binary built with `--features cuda`"))
        }
    }
}

pub fn train_local_group(
    cfg: &JobConfig,
    opts: &TrainOptions,
    observer: &mut dyn TrainObserver,
) -> Result<TrainSummary> {
    let world = cfg.cluster.world_size();
    let mut group =
        crate::collective::local::LocalCollective::group(world, cfg.cluster.collective_timeout()).into_iter();
    let Some(mut first) = group.next() else {
        return Err(Error::config("cluster.workers_per_node", "must be positive"));
    };
    std::thread::scope(|scope| {
        let others: Vec<_> = group
            .map(|mut c| scope.spawn(move || train::<CpuBackend>(cfg, opts, &Default::default(), &mut c, &mut Silent)))
            .collect();
        let summary = train::<CpuBackend>(cfg, opts, &Default::default(), &mut first, observer);
        // A failed rank makes its neighbours fail too; report rank 0's error first if it has one.
        drop(first);
        let mut failure = None;
        for (i, h) in others.into_iter().enumerate() {
            match h.join() {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => failure = failure.or(Some(Error::Invalid(format!("rank {}: {e}", i + 1)))),
                Err(_) => failure = failure.or(Some(Error::Invalid(format!("rank {} panicked", i + 1)))),
            }
        }
        match (summary, failure) {
            (Ok(s), None) => Ok(s),
            (Err(e), _) => Err(e),
            (Ok(_), Some(e)) => Err(e),
        }
    })
}
