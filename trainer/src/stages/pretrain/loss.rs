//! The fused pre-training loss: weighted next-token CE over language, vision and action
//! targets plus λ2 · MSE between ẑ2 (latent head at Q) and the z2 target.
//!
//! CE uses PyTorch's weighted-mean semantics, Σ w·ce / Σ w over labelled targets (as
//! DriveVLA-W0), or (`loss.ce_normalisation = "per_chunk"`) the paper's sum over chunks j and
//! modalities m of λ_m × the mean CE of chunk j's m-targets. The normaliser is passed in
//! ([`PretrainNorm`]) and is the total over the *global* batch, so the gradients of
//! micro-batches (and of data-parallel ranks) simply add up to the gradient of the whole batch.

use std::collections::BTreeMap;

use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Int, Tensor};

use crate::data::batch::PretrainBatch;
use crate::metrics::{LossSums, loss_values};
use crate::model::kernels::token_cross_entropy;
use crate::model::params::{float_tensor, int_tensor, tensor_to_vec, widen};
use crate::model::recompute::checkpointed_gradients;
use crate::model::world_model::WorldModel;
use crate::stages::Denominators;
use crate::tokenize::vocab::{self, Modality};

/// Denominators of the pre-training loss over the whole global batch.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PretrainNorm {
    /// Σ w over all labelled targets of the global batch.
    pub weight_sum: f64,
    /// Number of z2 values in the global batch (samples × latent_dim).
    pub latent_count: f64,
    /// Per-chunk normalisation only (empty otherwise): the targets of every (chunk j, modality
    /// m) at `3 j + m` (language, vision, action), then the samples of the global batch.
    pub groups: Vec<f64>,
}

impl PretrainNorm {
    /// The normaliser of exactly these batches (single process, all micro-batches of a step).
    pub fn of(batches: &[&PretrainBatch]) -> Self {
        PretrainNorm {
            weight_sum: batches.iter().map(|b| b.weight_sum()).sum(),
            latent_count: batches.iter().map(|b| (b.batch * b.latent_dim) as f64).sum(),
            groups: Vec::new(),
        }
    }

    /// The per-chunk normaliser of these batches, sequences of `chunks` chunks.
    pub fn per_chunk(batches: &[&PretrainBatch], chunks: usize) -> Self {
        let mut groups = vec![0.0; 3 * chunks + 1];
        for b in batches {
            for (g, _) in target_groups(b, chunks).into_iter().flatten() {
                groups[g] += 1.0;
            }
            groups[3 * chunks] += b.batch as f64;
        }
        PretrainNorm { groups, ..PretrainNorm::of(batches) }
    }

    fn chunks(&self) -> usize {
        self.groups.len().saturating_sub(1) / 3
    }
}

/// Every target's (chunk, modality) group `3 j + m` and its weight, `None` where there is no
/// target. A target's chunk is the number of `[eoa]` tokens before it (a chunk's own `[eoa]`
/// target belongs to it), capped at `chunks − 1`.
pub fn target_groups(batch: &PretrainBatch, chunks: usize) -> Vec<Option<(usize, f32)>> {
    let s = batch.seq_len;
    let mut out = vec![None; batch.batch * s];
    for row in 0..batch.batch {
        let mut chunk = 0;
        for i in 0..s {
            // The target at i is input_ids[i + 1]: the [eoa] tokens up to i precede it.
            if batch.input_ids[row * s + i] as u32 == vocab::EOA {
                chunk += 1;
            }
            let slot = match batch.target_modality[row * s + i] {
                m if m == Modality::Language as u8 => 0,
                m if m == Modality::Vision as u8 => 1,
                m if m == Modality::Action as u8 => 2,
                _ => continue,
            };
            out[row * s + i] = Some((3 * chunk.min(chunks.max(1) - 1) + slot, batch.loss_weights[row * s + i]));
        }
    }
    out
}

impl Denominators for PretrainNorm {
    fn to_vec(&self) -> Vec<f64> {
        [vec![self.weight_sum, self.latent_count], self.groups.clone()].concat()
    }

    fn from_vec(v: &[f64]) -> Self {
        PretrainNorm { weight_sum: v[0], latent_count: v[1], groups: v[2..].to_vec() }
    }
}

/// A host batch moved to the device.
pub struct BatchTensors<B: Backend> {
    pub input_ids: Tensor<B, 2, Int>,
    pub query_mask: Tensor<B, 2>,
    /// Labels with ignored targets replaced by 0 (their weight is 0).
    pub targets: Tensor<B, 2, Int>,
    pub weights: Tensor<B, 2>,
    pub language_mask: Tensor<B, 2>,
    pub vision_mask: Tensor<B, 2>,
    pub action_mask: Tensor<B, 2>,
    pub q_positions: Tensor<B, 1, Int>,
    pub z2: Tensor<B, 2>,
}

impl<B: Backend> BatchTensors<B> {
    pub fn new(batch: &PretrainBatch, device: &B::Device) -> Self {
        let (b, s) = (batch.batch, batch.seq_len);
        let ints = |v: Vec<i64>, shape: [usize; 2]| int_tensor::<B, 2>(v, shape, device);
        let floats = |v: Vec<f32>| float_tensor::<B, 2>(v, [b, s], device);
        let mask_of =
            |m: Modality| floats(batch.target_modality.iter().map(|&x| if x == m as u8 { 1.0 } else { 0.0 }).collect());
        let query_mask = floats(
            batch
                .input_ids
                .iter()
                .map(|&id| if id as u32 == crate::tokenize::vocab::QUERY { 1.0 } else { 0.0 })
                .collect(),
        );
        BatchTensors {
            input_ids: ints(batch.input_ids.iter().map(|&x| x as i64).collect(), [b, s]),
            query_mask,
            targets: ints(batch.labels.iter().map(|&x| x.max(0) as i64).collect(), [b, s]),
            weights: floats(batch.loss_weights.clone()),
            language_mask: mask_of(Modality::Language),
            vision_mask: mask_of(Modality::Vision),
            action_mask: mask_of(Modality::Action),
            q_positions: int_tensor(batch.q_positions.iter().map(|&x| x as i64).collect(), [b], device),
            z2: float_tensor(batch.z2.clone(), [b, batch.latent_dim], device),
        }
    }
}

/// Loss of one micro-batch under the global normaliser, and the sums it contributes.
pub struct PretrainLoss<B: Backend> {
    /// Differentiable scalar: Σ w·ce / W + λ2 · Σ(ẑ2 − z2)² / N_z.
    pub loss: Tensor<B, 1>,
    /// [Σ w·ce, Σ ce·lang, Σ ce·vision, Σ ce·action, Σ (ẑ2 − z2)²], still on the device.
    sums: Tensor<B, 1>,
    /// [Σ w (per chunk: the micro-batch's share of the samples), targets of each modality
    /// (language, vision, action), z2 values].
    counts: [f64; 5],
}

impl<B: Backend> PretrainLoss<B> {
    /// The named terms (one device → host transfer), in [`super::TERMS`] order.
    pub fn sums(&self) -> LossSums {
        let v: Vec<f64> = tensor_to_vec(self.sums.clone()).into_iter().map(f64::from).collect();
        let [weight, n_language, n_vision, n_action, latent] = self.counts;
        LossSums::new()
            .mean("ce", v[0], weight)
            .mean("ce_language", v[1], n_language)
            .mean("ce_action", v[3], n_action)
            .mean("ce_vision", v[2], n_vision)
            .mean("latent_mse", v[4], latent)
    }
}

/// The pre-training objective of one micro-batch.
pub fn pretrain_loss<B: Backend>(
    model: &WorldModel<B>,
    host: &PretrainBatch,
    batch: &BatchTensors<B>,
    norm: &PretrainNorm,
    lambda_latent: f64,
) -> PretrainLoss<B> {
    let hidden = model.hidden_states(batch.input_ids.clone(), batch.query_mask.clone()); // [b, s, d]
    pretrain_loss_of_hidden(model, hidden, host, batch, norm, lambda_latent)
}

/// [`pretrain_loss`] from the backbone's final hidden states [b, s, d] (what the heads see).
pub fn pretrain_loss_of_hidden<B: Backend>(
    model: &WorldModel<B>,
    hidden: Tensor<B, 3>,
    host: &PretrainBatch,
    batch: &BatchTensors<B>,
    norm: &PretrainNorm,
    lambda_latent: f64,
) -> PretrainLoss<B> {
    let ce = token_cross_entropy(model.logits(hidden.clone()), batch.targets.clone()); // [b, s]
    // The loss and its sums are reduced in f32 on a bf16 model (`widen`; no-ops otherwise).
    // λ2 = 0 (the pure world-action model has no Q at all): no latent head, nothing logged.
    let latent_on = lambda_latent != 0.0;
    let sq = if latent_on {
        let z_hat = model.latent(hidden, batch.q_positions.clone()); // [b, Z]
        (widen(z_hat) - widen(batch.z2.clone())).powi_scalar(2).sum()
    } else {
        widen(batch.z2.clone()).sum() * 0.0
    };
    let mask = |m: &Tensor<B, 2>| widen(m.clone());

    // Token mode: Σ w·ce / Σ w. Per chunk: each target weighs λ_m / (its group's global count),
    // so Σ w·ce is already the sum of the groups' means, and this micro-batch's share of the
    // logged value is its share of the samples.
    let (weighted, divisor, ce_count) = if norm.groups.is_empty() {
        ((ce.clone() * mask(&batch.weights)).sum(), norm.weight_sum.max(1e-12), host.weight_sum())
    } else {
        let chunks = norm.chunks();
        let w: Vec<f32> = target_groups(host, chunks)
            .into_iter()
            .map(|t| t.map_or(0.0, |(g, w)| w / norm.groups[g].max(1.0) as f32))
            .collect();
        let w = float_tensor::<B, 2>(w, [host.batch, host.seq_len], &ce.device());
        ((ce.clone() * mask(&w)).sum(), 1.0, host.batch as f64 / norm.groups[3 * chunks].max(1.0))
    };
    let loss = weighted.clone() / divisor + sq.clone() * (lambda_latent / norm.latent_count.max(1.0));
    let sums = Tensor::cat(
        vec![
            weighted,
            (ce.clone() * mask(&batch.language_mask)).sum(),
            (ce.clone() * mask(&batch.vision_mask)).sum(),
            (ce * mask(&batch.action_mask)).sum(),
            sq,
        ],
        0,
    );
    let count = |m: Modality| host.target_modality.iter().filter(|&&x| x == m as u8).count() as f64;
    let counts = [
        ce_count,
        count(Modality::Language),
        count(Modality::Vision),
        count(Modality::Action),
        if latent_on { (host.batch * host.latent_dim) as f64 } else { 0.0 },
    ];
    PretrainLoss { loss, sums, counts }
}

/// Every parameter's gradient of [`pretrain_loss`] (walk order) and its terms, with each decoder
/// layer recomputed in the backward (`model::recompute`): the one-graph gradients bit for bit.
pub fn checkpointed_pretrain_gradients<B: AutodiffBackend>(
    model: &WorldModel<B>,
    host: &PretrainBatch,
    batch: &BatchTensors<B>,
    norm: &PretrainNorm,
    lambda_latent: f64,
) -> (Vec<Tensor<B::InnerBackend, 1>>, LossSums) {
    let (ids, query_mask) = (batch.input_ids.clone(), batch.query_mask.clone());
    checkpointed_gradients(model, ids, query_mask, |hidden| {
        let out = pretrain_loss_of_hidden(model, hidden, host, batch, norm, lambda_latent);
        let sums = out.sums();
        (out.loss, sums)
    })
}

/// The loss of one batch without gradients, as logged (evaluation, the debug contract): `loss`
/// (the total) and every term by name.
pub fn evaluate_batch<B: Backend>(
    model: &WorldModel<B>,
    batch: &PretrainBatch,
    lambda_latent: f64,
    device: &B::Device,
) -> BTreeMap<String, f64> {
    let tensors = BatchTensors::<B>::new(batch, device);
    let norm = PretrainNorm::of(&[batch]);
    let sums = pretrain_loss(model, batch, &tensors, &norm, lambda_latent).sums();
    loss_values(total(&sums, lambda_latent), &sums.logged())
}

/// `ce + λ2 · latent_mse`.
pub fn total(sums: &LossSums, lambda_latent: f64) -> f64 {
    sums.mean_of("ce") + lambda_latent * sums.mean_of("latent_mse")
}
