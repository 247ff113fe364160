//! One optimizer step of one rank: draw its share of the global batch as micro-batches, agree
//! on the loss denominators (and on outside requests) with the other ranks, forward/backward
//! each micro-batch under the global denominators so gradients simply add, exchange gradients
//! and loss terms, clip by the global norm, AdamW — and say what happened in a [`StepReport`].

use std::time::Instant;

use burn::tensor::Tensor;
use burn::tensor::backend::AutodiffBackend;

use super::LOG_TARGET;
use super::report::StepReport;
use crate::collective::Collective;
use crate::collective::ddp::{
    FlatLayout, Reduced, ReducedGradients, all_gather_parameters, all_reduce_busbw_gbps, exchange_gradients,
};
use crate::config::JobConfig;
use crate::control::RunControl;
use crate::data::sampler::Sampler;
use crate::data::shards::TokenDataset;
use crate::metrics::LossSums;
use crate::model::params::{ParamTable, assign_in_order, values_in_order};
use crate::optim::{AdamW, Optimizer, ShardedAdamW, clip_coefficient, global_norm, learning_rate};
use crate::rng::Rng;
use crate::stages::{Denominators, Draw, Objective, Start};
use crate::straggler::StragglerWatch;
use crate::{Error, Result};

/// What one rank carries from step to step (and what a checkpoint holds of it).
pub struct TrainState<B: AutodiffBackend, M> {
    pub model: M,
    pub table: ParamTable,
    /// The flat parameter space: buckets of the gradient exchange and each rank's slice.
    pub layout: FlatLayout,
    pub optim: Optimizer<B::InnerBackend>,
    pub sampler: Sampler,
    /// The rank's random stream (saved and restored with checkpoints).
    pub rng: Rng,
    /// Optimizer steps completed.
    pub step: u64,
}

impl<B: AutodiffBackend, M: burn::module::AutodiffModule<B>> TrainState<B, M> {
    /// A fresh run of rank `rank` of `world`: the stage's new model (its starting weights read
    /// only when `start` is fresh), fresh moments (of the rank's slice when `cluster.zero_stage`
    /// shards them), the sampler at the start.
    pub fn fresh<O: Objective<B, Model = M>>(
        objective: &O,
        cfg: &JobConfig,
        (rank, world): (usize, usize),
        samples: usize,
        start: Start,
        device: &B::Device,
    ) -> Result<Self> {
        let model = objective.init_model(device, start)?;
        let table = ParamTable::of(&model);
        let sizes: Vec<usize> = table.specs.iter().map(|s| s.numel()).collect();
        let layout = FlatLayout::new(&sizes, cfg.cluster.bucket_elems(), world);
        let optim = match cfg.cluster.zero_stage {
            0 => Optimizer::Replicated(AdamW::<B::InnerBackend>::new(&cfg.optim, &table, device)),
            _ => Optimizer::Sharded(ShardedAdamW::new(&cfg.optim, &table, &layout, rank, device)),
        };
        Ok(TrainState {
            model,
            table,
            layout,
            optim,
            sampler: Sampler::new(samples, cfg.job.seed),
            rng: Rng::derive(cfg.job.seed, "train", 0),
            step: 0,
        })
    }
}

/// What a step reads besides the state.
pub struct StepInputs<'a, B: AutodiffBackend> {
    pub cfg: &'a JobConfig,
    pub dataset: &'a TokenDataset,
    /// The dataset indices training draws from.
    pub train_ids: &'a [usize],
    pub device: &'a B::Device,
    pub control: &'a RunControl,
}

/// Requests from outside (rank 0's) that every rank acts on at this step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Requests {
    pub stop: bool,
    pub checkpoint: bool,
}

/// Run step `state.step` (0-based) of `objective`; returns the state after it (the model is
/// moved through the update, never copied), its report and the requests every rank agreed on.
pub fn train_step<B: AutodiffBackend, O: Objective<B>>(
    mut state: TrainState<B, O::Model>,
    objective: &O,
    inputs: &StepInputs<'_, B>,
    collective: &mut dyn Collective,
    stragglers: &mut StragglerWatch,
) -> Result<(TrainState<B, O::Model>, StepReport, Requests)> {
    let (cfg, device, step) = (inputs.cfg, inputs.device, state.step);
    let (rank, world) = (collective.rank(), collective.world_size());
    let started = Instant::now();
    let lr = learning_rate(&cfg.optim, step, cfg.train.steps);

    let batches = draw_micro_batches(&mut state, objective, inputs, rank)?;
    let (norm, requests) = agree_on_norm(objective.norm(&batches), inputs.control.take_flags(rank), collective)?;

    // Forward/backward per micro-batch; gradients add up.
    let mut sums = LossSums::new();
    let mut grads: Option<Vec<Tensor<B::InnerBackend, 1>>> = None;
    for batch in &batches {
        let (micro, batch_sums) = objective.gradients(&state.model, batch, &norm, device);
        sums.add(&batch_sums);
        grads = Some(match grads {
            None => micro,
            Some(acc) => acc.into_iter().zip(micro).map(|(a, g)| a + g).collect(),
        });
    }
    let grads = grads.unwrap_or_default();
    // Compute time so far, without the wait in the step's first collective (where a fast rank
    // waits for the slow one): that difference is what the straggler score looks at.
    let waited_before = collective.take_wait_seconds();
    let computed_s = (started.elapsed().as_secs_f64() - waited_before).max(0.0);
    let mut rank_compute_ms = vec![computed_s * 1e3];
    let mut busbw = 0.0;
    let zero_stage = cfg.cluster.zero_stage;
    let reduced = if world > 1 || zero_stage > 0 {
        let exchange = Instant::now();
        let reduced = exchange_gradients(collective, &state.layout, zero_stage, grads, device)?;
        if world > 1 {
            busbw = all_reduce_busbw_gbps(4 * state.table.numel(), world, exchange.elapsed().as_secs_f64());
            (sums, rank_compute_ms) = exchange_terms(&sums, computed_s, collective)?;
        }
        reduced
    } else {
        ReducedGradients { values: Reduced::Full(grads), rank_squares: None }
    };
    let straggler_scores = stragglers.push(&rank_compute_ms);
    warn_of_stragglers(stragglers, &straggler_scores, cfg);

    // Clip, update.
    let grad_norm = match (reduced.squared_norm(), &reduced.values) {
        (Some(squares), _) => squares.sqrt(),
        (None, Reduced::Full(grads)) => global_norm(grads),
        (None, Reduced::Shard(_)) => return Err(Error::Invalid("a sharded exchange gave no gradient norm".into())),
    };
    let coef = clip_coefficient(grad_norm, cfg.optim.grad_clip);
    let updated = match (reduced.values, &mut state.optim) {
        (Reduced::Full(grads), Optimizer::Replicated(optim)) => {
            optim.update(values_in_order::<B, _>(&state.model), grads, coef, lr)
        }
        (Reduced::Shard(grads), Optimizer::Sharded(optim)) => {
            let mine = optim.update(&values_in_order::<B, _>(&state.model), &grads, coef, lr, device);
            drop(grads);
            all_gather_parameters(collective, &state.layout, mine, device)?
        }
        _ => return Err(Error::Invalid("the gradient exchange and the optimizer disagree about sharding".into())),
    };
    state.model = assign_in_order::<B, _>(state.model, updated);
    state.step += 1;
    let collective_s = waited_before + collective.take_wait_seconds();

    let secs = started.elapsed().as_secs_f64();
    let tokens: usize = batches.iter().map(|b| objective.tokens(b)).sum();
    let report = StepReport {
        step: state.step,
        loss: objective.total(&sums),
        terms: sums.logged(),
        lr,
        grad_norm,
        tokens_per_s: (tokens * world) as f64 / secs.max(1e-9),
        step_ms: secs * 1e3,
        compute_ms: (secs - collective_s).max(0.0) * 1e3,
        collective_ms: collective_s * 1e3,
        samples_seen: state.sampler.position,
        checkpoint_pause_ms: 0.0,
        checkpoint_upload_mb_per_s: 0.0,
        allreduce_busbw_gbps: busbw,
        rank_compute_ms,
        straggler_scores,
    };
    if !report.loss.is_finite() {
        return Err(Error::Invalid(format!("loss became {} at step {}", report.loss, report.step)));
    }
    Ok((state, report, requests))
}

/// The global batch's next draw; this rank takes its contiguous share, as micro-batches.
fn draw_micro_batches<B: AutodiffBackend, O: Objective<B>>(
    state: &mut TrainState<B, O::Model>,
    objective: &O,
    inputs: &StepInputs<'_, B>,
    rank: usize,
) -> Result<Vec<O::Batch>> {
    let cfg = inputs.cfg;
    let first_ordinal = state.sampler.position;
    let indices: Vec<usize> =
        state.sampler.next_indices(cfg.global_batch()).into_iter().map(|i| inputs.train_ids[i]).collect();
    let (share, micro) = (cfg.train.micro_batch * cfg.train.grad_accum, cfg.train.micro_batch);
    let mine = &indices[rank * share..(rank + 1) * share];
    let samples = mine.iter().map(|&i| inputs.dataset.get(i)).collect::<Result<Vec<_>>>()?;
    samples
        .chunks(micro)
        .zip(mine.chunks(micro))
        .enumerate()
        .map(|(j, (chunk, ids))| {
            let refs: Vec<_> = chunk.iter().collect();
            let draw = Draw {
                samples: &refs,
                indices: ids,
                first_ordinal: first_ordinal + (rank * share + j * micro) as u64,
                step: state.step,
            };
            objective.batch(&draw)
        })
        .collect()
}

/// Sum the denominators over ranks, and rank 0's stop/checkpoint requests with them, so every
/// rank acts on those at this step.
fn agree_on_norm<N: Denominators>(
    norm: N,
    [stop, checkpoint]: [f32; 2],
    collective: &mut dyn Collective,
) -> Result<(N, Requests)> {
    if collective.world_size() == 1 {
        return Ok((norm, Requests { stop: stop > 0.0, checkpoint: checkpoint > 0.0 }));
    }
    let mut totals: Vec<f32> = norm.to_vec().iter().map(|&x| x as f32).collect();
    let n = totals.len();
    totals.extend([stop, checkpoint]);
    collective.all_reduce_sum(&mut totals)?;
    let norm = N::from_vec(&totals[..n].iter().map(|&x| x as f64).collect::<Vec<_>>());
    Ok((norm, Requests { stop: totals[n] > 0.0, checkpoint: totals[n + 1] > 0.0 }))
}

/// Sum the loss terms over ranks, and gather every rank's compute time (each in its own slot).
fn exchange_terms(sums: &LossSums, computed_s: f64, collective: &mut dyn Collective) -> Result<(LossSums, Vec<f64>)> {
    let (rank, world) = (collective.rank(), collective.world_size());
    let mut flat: Vec<f32> = sums.to_vec().iter().map(|&x| x as f32).collect();
    let n = flat.len();
    flat.extend((0..world).map(|r| if r == rank { (computed_s * 1e3) as f32 } else { 0.0 }));
    collective.all_reduce_sum(&mut flat)?;
    let reduced = sums.with_values(&flat[..n].iter().map(|&x| x as f64).collect::<Vec<_>>());
    Ok((reduced, flat[n..].iter().map(|&x| x as f64).collect()))
}

fn warn_of_stragglers(stragglers: &mut StragglerWatch, scores: &[f64], cfg: &JobConfig) {
    for r in stragglers.persistent() {
        tracing::warn!(
            target: LOG_TARGET,
            rank = r,
            score = scores[r],
            factor = cfg.cluster.straggler_factor,
            window = cfg.cluster.straggler_window,
            "straggler: rank {r} has computed {:.2}× the median rank's time over the last {} steps",
            scores[r],
            cfg.cluster.straggler_window
        );
    }
}
