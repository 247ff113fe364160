//! The co-fine-tuning objective (SPEC §1, §3): host batches, the flow-matching and selection
//! losses (+ λ3 latent MSE), and loading the pre-trained backbone.
//!
//! Trajectories are 8 future poses at 2 Hz in the current ego frame. The flow head works on the
//! normalised SE(2) deltas (the q01/q99 normaliser of the dataset's tokenizers, so unit noise is
//! well scaled); predictions are denormalised and integrated into poses. The selection head
//! scores anchor poses directly.

use burn::tensor::activation::log_softmax;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Int, Tensor};

use super::anchors::{Anchors, SUBSCORES, anchors_location};
use crate::checkpoint::CheckpointData;
use crate::checkpoint::weights::{KeyMap, Missing, restore};
use crate::config::{ActionHead, ActivationCheckpointing, CofinetuneConfig, FlowTarget};
use crate::data::pipeline::read_tokenizers;
use crate::data::shards::{Sample, TokenDataset};
use crate::flow::{self, TauSampling};
use crate::init::Init;
use crate::metrics::LossSums;
use crate::model::action_expert::{anchor_encoding, selection_kl};
use crate::model::params::{float_tensor, int_tensor, tensor_to_vec};
use crate::model::recompute::checkpointed_vla_gradients;
use crate::model::vla::{BackboneContext, VlaDims, VlaModel};
use crate::model::world_model::WorldModelDims;
use crate::rng::Rng;
use crate::stages::{Denominators, Draw, Objective, StageInputs, Start, one_graph_gradients};
use crate::tokenize::actions::ActionNormalizer;
use crate::tokenize::vocab;
use crate::{Error, Result};

/// Periods of the τ embedding (openpi's `posemb_sincos`).
pub(super) const TAU_MIN_PERIOD: f64 = 4e-3;
pub(super) const TAU_MAX_PERIOD: f64 = 4.0;
/// Sub-scores are clamped here before their logs (DriveVLA-W0's eps).
const SCORE_FLOOR: f64 = 1e-6;

/// One micro-batch, row-major on the host.
#[derive(Clone, Debug)]
pub struct CofinetuneBatch {
    pub batch: usize,
    /// Longest history in the batch: the backbone runs over this many tokens.
    pub seq_len: usize,
    pub latent_dim: usize,
    /// [b, seq_len] `[bos] L1 V1 A1 L2 V2 Q`, right-padded.
    pub input_ids: Vec<i64>,
    pub lengths: Vec<usize>,
    pub q_positions: Vec<i64>,
    pub z2: Vec<f32>,
    /// [b, 3·H + 4]: normalised history deltas, one-hot command.
    pub state: Vec<f32>,
    /// [b, steps, 3] logged future poses (ego frame).
    pub gt_poses: Vec<f32>,
    /// Flow head: x_τ, u = ε − a [b, steps, 3] and the τ embeddings [b, d_e].
    pub x_tau: Vec<f32>,
    pub velocity: Vec<f32>,
    pub tau_emb: Vec<f32>,
    /// Selection head: log p_gt [b, K].
    pub target_log_p: Vec<f32>,
}

/// The co-fine-tuning objective of one job.
pub struct CofinetuneObjective {
    pub dims: VlaDims,
    pub cfg: CofinetuneConfig,
    pub seed: u64,
    pub normalizer: ActionNormalizer,
    /// Flow head with `flow_target = "poses"`: the standardisation of the target poses.
    pub pose_stats: Option<PoseStats>,
    /// Selection head: the anchors (with per-sample sub-scores) and their encoding [K, enc].
    pub anchors: Option<Anchors>,
    pub encoding: Vec<f32>,
    tau: TauSampling,
    /// The backbone's starting weights (`init.url`, or `cofinetune.init`).
    pub init: Option<Init>,
    /// Recompute each backbone layer in the backward (`train.activation_checkpointing`).
    pub checkpoint_layers: bool,
}

/// Mean and standard deviation of every (waypoint, coordinate) of the training samples' future
/// poses: the flow head's pose-space target is standardised by them.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl PoseStats {
    pub fn fit(dataset: &TokenDataset, indices: &[usize]) -> Result<Self> {
        let n = dataset.index.future_steps * 3;
        let (mut sum, mut sq) = (vec![0f64; n], vec![0f64; n]);
        for &i in indices {
            for (j, &v) in dataset.get(i)?.future_poses.iter().flatten().enumerate() {
                sum[j] += v as f64;
                sq[j] += (v as f64).powi(2);
            }
        }
        let count = indices.len().max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / count).collect();
        let std = sq.iter().zip(&mean).map(|(q, m)| ((q / count - m * m).max(0.0).sqrt().max(1e-3)) as f32).collect();
        Ok(PoseStats { mean: mean.into_iter().map(|m| m as f32).collect(), std })
    }

    pub fn normalize(&self, poses: &[f32]) -> Vec<f32> {
        poses.iter().zip(self.mean.iter().zip(&self.std)).map(|(p, (m, s))| (p - m) / s).collect()
    }

    pub fn denormalize(&self, values: &[f32]) -> Vec<f32> {
        values.iter().zip(self.mean.iter().zip(&self.std)).map(|(v, (m, s))| v * s + m).collect()
    }
}

impl CofinetuneObjective {
    /// Read what the stage needs from the dataset (and the anchors file for the selection head);
    /// the pose statistics come from the training samples.
    pub fn new(inputs: &StageInputs<'_>) -> Result<Self> {
        let (cfg, dataset, train_ids) = (inputs.cfg, inputs.dataset, inputs.train_ids);
        let world = WorldModelDims {
            model: cfg.model.clone(),
            vocab_size: inputs.layout.vocab_size() as usize,
            latent_dim: dataset.index.latent_dim(),
        };
        let c = &cfg.cofinetune;
        let (tokenizers, _) = read_tokenizers(dataset.storage())?;
        let index = &dataset.index;
        let anchors = if c.head == ActionHead::Selection {
            let (dir, name) = anchors_location(c)?;
            let location = dir.url_of(&name);
            let a = Anchors::from_safetensors(&dir.get(&name)?, &location)?;
            if a.steps != index.future_steps {
                return Err(Error::format(
                    &location,
                    format!("anchors have {} poses, samples {}", a.steps, index.future_steps),
                ));
            }
            if a.scored_samples() != dataset.len() {
                return Err(Error::format(
                    &location,
                    format!(
                        "holds sub-scores for {} samples, the dataset has {}; re-run `hyworld data anchors`",
                        a.scored_samples(),
                        dataset.len()
                    ),
                ));
            }
            Some(a)
        } else {
            None
        };
        let k = anchors.as_ref().map_or(0, |a| a.k);
        let dims = VlaDims::new(world, c, index.history_steps, index.future_steps, k);
        let encoding =
            anchors.as_ref().map_or(Vec::new(), |a| anchor_encoding(&a.poses, a.k, c.pe_frequencies, c.pe_scale));
        if c.plan_degree > index.future_steps {
            return Err(Error::config(
                "cofinetune.plan_degree",
                format!("{} is more than the {} waypoints can determine", c.plan_degree, index.future_steps),
            ));
        }
        let pose_stats = if c.head == ActionHead::Flow && c.flow_target == FlowTarget::Poses {
            Some(PoseStats::fit(dataset, train_ids)?)
        } else {
            None
        };
        Ok(CofinetuneObjective {
            dims,
            cfg: c.clone(),
            seed: cfg.job.seed,
            init: Init::of(cfg)?,
            checkpoint_layers: cfg.train.activation_checkpointing == ActivationCheckpointing::Layer,
            normalizer: tokenizers.normalizer,
            pose_stats,
            anchors,
            encoding,
            tau: c.tau_sampling(),
        })
    }

    /// The model state token's inputs of a sample.
    fn state_of(&self, s: &Sample) -> Vec<f32> {
        let mut v: Vec<f32> = s.history.iter().flat_map(|d| self.normalizer.normalize(*d)).collect();
        v.extend((0..4).map(|c| if c == s.command as usize { 1.0 } else { 0.0 }));
        v
    }

    /// log p_gt over the anchors for the sample at dataset index `i` with logged poses `gt`.
    fn target_log_p(&self, i: usize, gt: &[f32]) -> Result<Vec<f32>> {
        let anchors = self.anchors.as_ref().ok_or_else(|| Error::Invalid("selection head without anchors".into()))?;
        let scores =
            anchors.sample_scores(i).ok_or_else(|| Error::Invalid(format!("no anchor scores for sample {i}")))?;
        let sigma = self.cfg.imitation_sigma;
        let neg_dist: Vec<f64> = (0..anchors.k)
            .map(|a| {
                let d2: f64 = anchors.anchor(a).iter().zip(gt).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
                -d2.sqrt() / sigma
            })
            .collect();
        let imitation = log_softmax_host(&neg_dist);
        let n = SUBSCORES.len();
        let g: Vec<f64> = (0..anchors.k)
            .map(|a| {
                let s = |j: usize| scores[a * n + j] as f64;
                let (nc, dac, ttc, c, ep) = (s(0), s(1), s(2), s(3), s(4));
                self.cfg.imitation_weight * imitation[a]
                    + nc.max(SCORE_FLOOR).ln()
                    + dac.max(SCORE_FLOOR).ln()
                    + (5.0 * ttc + 2.0 * c + 5.0 * ep).max(SCORE_FLOOR).ln()
            })
            .collect();
        Ok(log_softmax_host(&g).into_iter().map(|x| x as f32).collect())
    }

    /// Build the stage's model, filling the backbone, latent query and latent head from the
    /// starting weights when set (a pre-training checkpoint, whose LM head is not used here, or
    /// an HF model directory); the expert and head keep their fresh weights.
    pub fn build_model<B: Backend>(&self, device: &B::Device) -> Result<VlaModel<B>> {
        let model = VlaModel::<B>::new(&self.dims, self.seed, device);
        let Some(init) = &self.init else {
            tracing::warn!("init.url is empty: the backbone starts from random weights, not a pre-trained model");
            return Ok(model);
        };
        let new_part =
            |name: &str| ["action_expert.", "flow_head.", "selection_head."].iter().any(|p| name.starts_with(p));
        init.restore(model, &self.dims.world, &new_part)
    }

    /// The anchors' encoding [K, enc] on the device.
    pub(super) fn encoding_tensor<B: Backend>(&self, device: &B::Device) -> Tensor<B, 2> {
        let k = self.dims.num_anchors.max(1);
        float_tensor(self.encoding.clone(), [k, self.encoding.len() / k], device)
    }

    fn is_selection(&self) -> bool {
        self.dims.head == ActionHead::Selection
    }
}

fn log_softmax_host(x: &[f64]) -> Vec<f64> {
    let max = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let lse = max + x.iter().map(|v| (v - max).exp()).sum::<f64>().ln();
    x.iter().map(|v| v - lse).collect()
}

/// Backbone input tensors of a batch.
pub(super) struct BackboneInputs<B: Backend> {
    input_ids: Tensor<B, 2, Int>,
    query_mask: Tensor<B, 2>,
    q_positions: Tensor<B, 1, Int>,
}

impl<B: Backend> BackboneInputs<B> {
    pub(super) fn new(batch: &CofinetuneBatch, device: &B::Device) -> Self {
        let (b, s) = (batch.batch, batch.seq_len);
        let qm = batch.input_ids.iter().map(|&id| if id as u32 == vocab::QUERY { 1.0 } else { 0.0 }).collect();
        BackboneInputs {
            input_ids: int_tensor(batch.input_ids.clone(), [b, s], device),
            query_mask: float_tensor(qm, [b, s], device),
            q_positions: int_tensor(batch.q_positions.clone(), [b], device),
        }
    }

    pub(super) fn run(self, model: &VlaModel<B>, batch: &CofinetuneBatch) -> BackboneContext<B> {
        model.backbone(self.input_ids, self.query_mask, self.q_positions, batch.lengths.clone())
    }
}

impl CofinetuneObjective {
    /// A batch; `indices` are the samples' dataset indices (for their anchor scores).
    pub fn make_batch(&self, samples: &[&Sample], indices: &[usize], first_ordinal: u64) -> Result<CofinetuneBatch> {
        let b = samples.len();
        let lengths: Vec<usize> = samples.iter().map(|s| s.q_pos + 1).collect();
        let seq_len = lengths.iter().copied().max().unwrap_or(1);
        let mut input_ids = Vec::with_capacity(b * seq_len);
        for s in samples {
            let history = &s.input_ids[..=s.q_pos];
            input_ids.extend(history.iter().map(|&x| x as i64));
            input_ids.extend(std::iter::repeat_n(vocab::PAD as i64, seq_len - history.len()));
        }
        let steps = self.dims.action_steps;
        let d_e = self.dims.expert.hidden_size;
        let mut batch = CofinetuneBatch {
            batch: b,
            seq_len,
            latent_dim: samples.first().map_or(0, |s| s.z2.len()),
            input_ids,
            q_positions: samples.iter().map(|s| s.q_pos as i64).collect(),
            lengths,
            z2: samples.iter().flat_map(|s| s.z2.iter().copied()).collect(),
            state: samples.iter().flat_map(|s| self.state_of(s)).collect(),
            gt_poses: samples.iter().flat_map(|s| s.future_poses.iter().flatten().copied()).collect(),
            x_tau: Vec::new(),
            velocity: Vec::new(),
            tau_emb: Vec::new(),
            target_log_p: Vec::new(),
        };
        for (j, s) in samples.iter().enumerate() {
            if s.future.len() != steps {
                return Err(Error::Invalid(format!("sample has {} future steps, the model {steps}", s.future.len())));
            }
            if self.is_selection() {
                let gt = &batch.gt_poses[j * steps * 3..(j + 1) * steps * 3];
                let target = self.target_log_p(indices[j], gt)?;
                batch.target_log_p.extend(target);
            } else {
                let actions: Vec<f32> = match &self.pose_stats {
                    Some(p) => p.normalize(&batch.gt_poses[j * steps * 3..(j + 1) * steps * 3]),
                    None => s.future.iter().flat_map(|d| self.normalizer.normalize(*d)).collect(),
                };
                let mut rng = Rng::derive(self.seed, "flow-noise", first_ordinal + j as u64);
                let tau = self.tau.sample(&mut rng);
                let noise: Vec<f32> = (0..actions.len()).map(|_| rng.normal() as f32).collect();
                batch.x_tau.extend(flow::noisy(&actions, &noise, tau as f32));
                batch.velocity.extend(flow::velocity_target(&actions, &noise));
                batch.tau_emb.extend(flow::sincos_embedding(tau, d_e, TAU_MIN_PERIOD, TAU_MAX_PERIOD));
            }
        }
        Ok(batch)
    }

    /// The loss of one micro-batch; see [`Objective::loss`].
    pub fn batch_loss<B: Backend>(
        &self,
        model: &VlaModel<B>,
        batch: &CofinetuneBatch,
        norm: &CofinetuneNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        let ctx = BackboneInputs::new(batch, device).run(model, batch);
        self.loss_of_context(model, batch, norm, ctx, device)
    }

    /// [`Self::batch_loss`] from the backbone's context (what the expert and the latent MSE see).
    fn loss_of_context<B: Backend>(
        &self,
        model: &VlaModel<B>,
        batch: &CofinetuneBatch,
        norm: &CofinetuneNorm,
        ctx: BackboneContext<B>,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        let (b, steps, d_e) = (batch.batch, self.dims.action_steps, self.dims.expert.hidden_size);
        let z2 = float_tensor::<B, 2>(batch.z2.clone(), [b, batch.latent_dim], device);
        let latent_sq = (ctx.z_hat.clone() - z2).powi_scalar(2).sum();
        let state = float_tensor::<B, 2>(batch.state.clone(), [b, self.dims.expert.state_dim], device);
        let (action, action_count) = if self.is_selection() {
            let k = self.dims.num_anchors;
            let encoding = self.encoding_tensor::<B>(device);
            let log_p = log_softmax(model.anchor_logits(&ctx, state, encoding), 1);
            let log_q = float_tensor::<B, 2>(batch.target_log_p.clone(), [b, k], device);
            (selection_kl(log_p, log_q, self.cfg.kl), b as f64)
        } else {
            let x_tau = float_tensor::<B, 3>(batch.x_tau.clone(), [b, steps, 3], device);
            let tau_emb = float_tensor::<B, 2>(batch.tau_emb.clone(), [b, d_e], device);
            let u = float_tensor::<B, 3>(batch.velocity.clone(), [b, steps, 3], device);
            let v_hat = model.velocity(&ctx, state, x_tau, tau_emb);
            ((v_hat - u).powi_scalar(2).sum(), (b * steps * 3) as f64)
        };
        let loss = action.clone() / norm.action_count.max(1e-12)
            + latent_sq.clone() * (self.cfg.lambda_latent / norm.latent_count.max(1.0));
        let v = tensor_to_vec(Tensor::cat(vec![action, latent_sq], 0));
        let sums = LossSums::new().mean("action_loss", v[0] as f64, action_count).mean(
            "latent_mse",
            v[1] as f64,
            (b * batch.latent_dim) as f64,
        );
        (loss, sums)
    }
}

/// Denominators of the co-fine-tuning loss over the global batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CofinetuneNorm {
    /// Waypoint values (flow head) or samples (selection head) the action loss averages over.
    pub action_count: f64,
    /// z2 values (samples × dim(z2)).
    pub latent_count: f64,
}

impl Denominators for CofinetuneNorm {
    fn to_vec(&self) -> Vec<f64> {
        vec![self.action_count, self.latent_count]
    }

    fn from_vec(v: &[f64]) -> Self {
        CofinetuneNorm { action_count: v[0], latent_count: v[1] }
    }
}

impl<B: AutodiffBackend> Objective<B> for CofinetuneObjective {
    type Model = VlaModel<B>;
    type Batch = CofinetuneBatch;
    type Norm = CofinetuneNorm;

    fn init_model(&self, device: &B::Device, start: Start) -> Result<VlaModel<B>> {
        match start {
            Start::Fresh => self.build_model(device),
            Start::Resume => Ok(VlaModel::<B>::new(&self.dims, self.seed, device)),
        }
    }

    fn model_config_json(&self) -> String {
        self.dims.to_json()
    }

    fn check_saved_config(&self, json: &str, url: &str) -> Result<()> {
        match VlaDims::from_json(json) {
            Some(d) if d == self.dims => Ok(()),
            Some(_) => {
                Err(Error::Invalid(format!("{url}: the checkpoint's co-fine-tuning model differs from this job's")))
            }
            None => Err(Error::Invalid(format!(
                "{url} is not a co-fine-tuning checkpoint; start from a pre-training checkpoint with --init, not --resume"
            ))),
        }
    }

    fn batch(&self, draw: &Draw<'_>) -> Result<CofinetuneBatch> {
        self.make_batch(draw.samples, draw.indices, draw.first_ordinal)
    }

    fn norm(&self, batches: &[CofinetuneBatch]) -> CofinetuneNorm {
        let per_sample = if self.is_selection() { 1 } else { self.dims.action_steps * 3 };
        CofinetuneNorm {
            action_count: batches.iter().map(|b| (b.batch * per_sample) as f64).sum(),
            latent_count: batches.iter().map(|b| (b.batch * b.latent_dim) as f64).sum(),
        }
    }

    fn loss(
        &self,
        model: &VlaModel<B>,
        batch: &CofinetuneBatch,
        norm: &CofinetuneNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        self.batch_loss(model, batch, norm, device)
    }

    fn gradients(
        &self,
        model: &VlaModel<B>,
        batch: &CofinetuneBatch,
        norm: &CofinetuneNorm,
        device: &B::Device,
    ) -> (Vec<Tensor<B::InnerBackend, 1>>, LossSums) {
        if !self.checkpoint_layers {
            return one_graph_gradients(self, model, batch, norm, device);
        }
        let inputs = BackboneInputs::<B>::new(batch, device);
        let (ids, qm, q) = (inputs.input_ids, inputs.query_mask, inputs.q_positions);
        checkpointed_vla_gradients(model, ids, qm, q, batch.lengths.clone(), |ctx| {
            self.loss_of_context(model, batch, norm, ctx, device)
        })
    }

    /// `action + λ3 · latent_mse`.
    fn total(&self, sums: &LossSums) -> f64 {
        self.cfg.lambda_latent * sums.mean_of("latent_mse") + sums.mean_of("action_loss")
    }

    fn tokens(&self, batch: &CofinetuneBatch) -> usize {
        batch.lengths.iter().sum()
    }
}

/// The co-fine-tuning model a loaded checkpoint (`url`, for errors) holds, and its dims.
pub fn model_from_checkpoint<B: Backend>(
    data: &CheckpointData,
    url: &str,
    device: &B::Device,
) -> Result<(VlaModel<B>, VlaDims)> {
    let dims = VlaDims::from_json(&data.model_config_json).ok_or_else(|| {
        Error::format(url, "not a co-fine-tuning checkpoint (its model config has no `cofinetune` entry)")
    })?;
    let (model, _) =
        restore(VlaModel::<B>::new(&dims, 0, device), &data.model, &KeyMap::identity(), Missing::Refuse, url)?;
    Ok((model, dims))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_standardisation_round_trips_and_the_log_softmax_is_normalised() {
        let stats = PoseStats { mean: vec![1.0, -2.0, 0.5], std: vec![2.0, 0.5, 1e-3] };
        let poses = [3.0f32, -1.0, 0.501];
        let z = stats.normalize(&poses);
        assert!((z[0] - 1.0).abs() < 1e-6 && (z[1] - 2.0).abs() < 1e-6 && (z[2] - 1.0).abs() < 1e-2);
        let back = stats.denormalize(&z);
        assert!(back.iter().zip(&poses).all(|(a, b)| (a - b).abs() < 1e-5));
        let l = log_softmax_host(&[1.0, 2.0, 3.0]);
        assert!((l.iter().map(|x| x.exp()).sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((l[2] - l[1] - 1.0).abs() < 1e-12);
    }
}
