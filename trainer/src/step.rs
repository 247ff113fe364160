//! The fused pre-training objective: weighted next-token CE over language, vision and action
//! targets plus λ2 · MSE between ẑ2 (latent head at Q) and the z2 target.
//!
//! CE uses PyTorch's weighted-mean semantics, Σ w·ce / Σ w over labelled targets (as
//! DriveVLA-W0). The normaliser is passed in ([`LossNorm`]) and is the total over the *global*
//! batch, so the gradients of micro-batches (and of data-parallel ranks) simply add up to the
//! gradient of the whole batch.

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

use crate::data::batch::PretrainBatch;
use crate::model::kernels::token_cross_entropy;
use crate::model::params::{float_tensor, int_tensor, tensor_to_vec, widen};
use crate::model::world_model::WorldModel;
use crate::tokenize::vocab::Modality;

/// Denominators of the loss over the whole global batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossNorm {
    /// Σ w over all labelled targets of the global batch.
    pub weight_sum: f64,
    /// Number of z2 values in the global batch (samples × latent_dim).
    pub latent_count: f64,
    /// What the action loss is averaged over in the global batch (co-fine-tuning: waypoint
    /// values for the flow head, samples for the selection head; 0 in pre-training).
    pub action_count: f64,
    /// The `vq` stage: pixel values reconstructed, and code values quantized (the `vae` stage:
    /// pixel values of the videos reconstructed).
    pub recon_count: f64,
    pub quant_count: f64,
}

impl LossNorm {
    /// The normaliser of exactly these batches (single process, all micro-batches of a step).
    pub fn of(batches: &[&PretrainBatch]) -> Self {
        LossNorm {
            weight_sum: batches.iter().map(|b| b.weight_sum()).sum(),
            latent_count: batches.iter().map(|b| (b.batch * b.latent_dim) as f64).sum(),
            ..LossNorm::default()
        }
    }
}

/// Sums a micro-batch contributes, aggregated over micro-batches and ranks before reporting.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossSums {
    pub weighted_ce: f64,
    pub weight: f64,
    pub ce_language: f64,
    pub n_language: f64,
    pub ce_vision: f64,
    pub n_vision: f64,
    pub ce_action: f64,
    pub n_action: f64,
    pub latent_sq: f64,
    pub latent_count: f64,
    /// Co-fine-tuning's action loss summed (flow: Σ (v̂ − u)²; selection: Σ KL per sample).
    pub action: f64,
    pub action_count: f64,
    /// The `vq` stage: Σ |x̂ − x| and Σ codebook + β commitment terms (the `vae` stage: Σ |x̂ − x|).
    pub recon: f64,
    pub recon_count: f64,
    pub quant: f64,
    pub quant_count: f64,
    /// The `vae` stage: Σ KL(q(z2) ‖ N(0, I)) per sample over samples.
    pub kl: f64,
    pub kl_count: f64,
    /// The `vae` stage: the generator's and the discriminator's hinge terms, each a mean over
    /// patch logits, summed weighted by the samples of the micro-batch (0 before the GAN starts).
    pub gan_generator: f64,
    pub gan_discriminator: f64,
    pub gan_count: f64,
    /// The `vae` stage: λ_KL · KL + λ_GAN · generator + discriminator as they enter the loss
    /// (already normalised over the global batch, so the sum over micro-batches and ranks is
    /// their share of the total).
    pub weighted_kl_gan: f64,
}

impl LossSums {
    pub fn add(&mut self, o: &LossSums) {
        self.weighted_ce += o.weighted_ce;
        self.weight += o.weight;
        self.ce_language += o.ce_language;
        self.n_language += o.n_language;
        self.ce_vision += o.ce_vision;
        self.n_vision += o.n_vision;
        self.ce_action += o.ce_action;
        self.n_action += o.n_action;
        self.latent_sq += o.latent_sq;
        self.latent_count += o.latent_count;
        self.action += o.action;
        self.action_count += o.action_count;
        self.recon += o.recon;
        self.recon_count += o.recon_count;
        self.quant += o.quant;
        self.quant_count += o.quant_count;
        self.kl += o.kl;
        self.kl_count += o.kl_count;
        self.gan_generator += o.gan_generator;
        self.gan_discriminator += o.gan_discriminator;
        self.gan_count += o.gan_count;
        self.weighted_kl_gan += o.weighted_kl_gan;
    }

    /// From [`LossSums::to_vec`]'s layout.
    pub fn from_vec(v: &[f64]) -> Self {
        let at = |i: usize| v.get(i).copied().unwrap_or(0.0);
        LossSums {
            weighted_ce: at(0),
            weight: at(1),
            ce_language: at(2),
            n_language: at(3),
            ce_vision: at(4),
            n_vision: at(5),
            ce_action: at(6),
            n_action: at(7),
            latent_sq: at(8),
            latent_count: at(9),
            action: at(10),
            action_count: at(11),
            recon: at(12),
            recon_count: at(13),
            quant: at(14),
            quant_count: at(15),
            kl: at(16),
            kl_count: at(17),
            gan_generator: at(18),
            gan_discriminator: at(19),
            gan_count: at(20),
            weighted_kl_gan: at(21),
        }
    }

    /// As a flat vector (for exchanging between ranks).
    pub fn to_vec(&self) -> Vec<f64> {
        vec![
            self.weighted_ce,
            self.weight,
            self.ce_language,
            self.n_language,
            self.ce_vision,
            self.n_vision,
            self.ce_action,
            self.n_action,
            self.latent_sq,
            self.latent_count,
            self.action,
            self.action_count,
            self.recon,
            self.recon_count,
            self.quant,
            self.quant_count,
            self.kl,
            self.kl_count,
            self.gan_generator,
            self.gan_discriminator,
            self.gan_count,
            self.weighted_kl_gan,
        ]
    }

    /// The reported terms.
    pub fn terms(&self, lambda_latent: f64) -> LossTerms {
        let div = |a: f64, b: f64| if b > 0.0 { a / b } else { 0.0 };
        let ce = div(self.weighted_ce, self.weight);
        let latent_mse = div(self.latent_sq, self.latent_count);
        let action = div(self.action, self.action_count);
        let (recon, quant) = (div(self.recon, self.recon_count), div(self.quant, self.quant_count));
        LossTerms {
            total: ce + lambda_latent * latent_mse + action + recon + quant + self.weighted_kl_gan,
            ce,
            ce_language: div(self.ce_language, self.n_language),
            ce_vision: div(self.ce_vision, self.n_vision),
            ce_action: div(self.ce_action, self.n_action),
            latent_mse,
            action,
            recon,
            quant,
            kl: div(self.kl, self.kl_count),
            gan_generator: div(self.gan_generator, self.gan_count),
            gan_discriminator: div(self.gan_discriminator, self.gan_count),
        }
    }
}

/// Loss terms as logged: `total = ce + λ · latent_mse + action + recon + quant` (+ the `vae`
/// stage's λ_KL · kl + λ_GAN · gan_generator + gan_discriminator); the per-modality CEs are
/// plain means over that modality's targets. Each stage fills its own terms (pre-training CE
/// and latent, co-fine-tuning action and latent, `vq` recon and quant, `vae` recon, kl, gan).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossTerms {
    pub total: f64,
    pub ce: f64,
    pub ce_language: f64,
    pub ce_vision: f64,
    pub ce_action: f64,
    pub latent_mse: f64,
    /// Co-fine-tuning's action loss: the flow MSE or the selection KL.
    #[serde(default)]
    pub action: f64,
    /// The `vq` stage: mean |x̂ − x| and mean (codebook + β commitment).
    #[serde(default)]
    pub recon: f64,
    #[serde(default)]
    pub quant: f64,
    /// The `vae` stage: mean KL per sample (unweighted), and the generator's and the
    /// discriminator's hinge terms (unweighted; 0 before `vae.gan_start_step`).
    #[serde(default)]
    pub kl: f64,
    #[serde(default)]
    pub gan_generator: f64,
    #[serde(default)]
    pub gan_discriminator: f64,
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
    counts: LossSums,
}

impl<B: Backend> PretrainLoss<B> {
    /// Read the sums back (one device → host transfer).
    pub fn sums(&self) -> LossSums {
        let v = tensor_to_vec(self.sums.clone());
        LossSums {
            weighted_ce: v[0] as f64,
            ce_language: v[1] as f64,
            ce_vision: v[2] as f64,
            ce_action: v[3] as f64,
            latent_sq: v[4] as f64,
            ..self.counts
        }
    }
}

/// The pre-training objective of one micro-batch.
pub fn pretrain_loss<B: Backend>(
    model: &WorldModel<B>,
    host: &PretrainBatch,
    batch: &BatchTensors<B>,
    norm: LossNorm,
    lambda_latent: f64,
) -> PretrainLoss<B> {
    let hidden = model.hidden_states(batch.input_ids.clone(), batch.query_mask.clone()); // [b, s, d]
    let ce = token_cross_entropy(model.logits(hidden.clone()), batch.targets.clone()); // [b, s]
    let z_hat = model.latent(hidden, batch.q_positions.clone()); // [b, Z]
    // The loss and its sums are reduced in f32 on a bf16 model (`widen`; no-ops otherwise).
    let sq = (widen(z_hat) - widen(batch.z2.clone())).powi_scalar(2).sum();
    let mask = |m: &Tensor<B, 2>| widen(m.clone());

    let weighted = (ce.clone() * mask(&batch.weights)).sum();
    let loss =
        weighted.clone() / norm.weight_sum.max(1e-12) + sq.clone() * (lambda_latent / norm.latent_count.max(1.0));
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
    let counts = LossSums {
        weight: host.weight_sum(),
        n_language: count(Modality::Language),
        n_vision: count(Modality::Vision),
        n_action: count(Modality::Action),
        latent_count: (host.batch * host.latent_dim) as f64,
        ..LossSums::default()
    };
    PretrainLoss { loss, sums, counts }
}

/// Loss terms of one batch without gradients (evaluation, the debug contract).
pub fn evaluate_batch<B: Backend>(
    model: &WorldModel<B>,
    batch: &PretrainBatch,
    lambda_latent: f64,
    device: &B::Device,
) -> LossTerms {
    let tensors = BatchTensors::<B>::new(batch, device);
    let norm = LossNorm::of(&[batch]);
    pretrain_loss(model, batch, &tensors, norm, lambda_latent).sums().terms(lambda_latent)
}
