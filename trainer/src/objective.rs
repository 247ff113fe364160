//! What a training stage contributes to the one training loop: its model, how samples become
//! batches, the global normaliser, and the loss. The loop (`train.rs`) does everything else —
//! sampling, gradient exchange, clipping, AdamW, checkpoints, metrics — the same way for every
//! stage, which is why the co-fine-tuning step runs under the distributed launcher unchanged.

use burn::module::AutodiffModule;
use burn::tensor::Tensor;
use burn::tensor::backend::AutodiffBackend;

use crate::checkpoint::weights::HfModelConfig;
use crate::data::batch::PretrainBatch;
use crate::data::shards::Sample;
use crate::model::world_model::{WorldModel, WorldModelDims};
use crate::step::{BatchTensors, LossNorm, LossSums, pretrain_loss};
use crate::tokenize::vocab::VocabLayout;
use crate::{Error, Result};

/// One training stage.
pub trait Objective<B: AutodiffBackend> {
    type Model: AutodiffModule<B>;
    type Batch;

    /// A freshly built model (a stage that starts from another stage's checkpoint loads it here).
    fn init_model(&self, device: &B::Device) -> Result<Self::Model>;
    /// The model config stored in checkpoints.
    fn model_config_json(&self) -> String;
    /// Refuse a checkpoint whose model config is not this job's.
    fn check_saved_config(&self, json: &str, url: &str) -> Result<()>;
    /// A micro-batch from samples (at dataset `indices`); `first_ordinal` is the first sample's
    /// position in the global sample stream (random draws per sample derive from it, so they do
    /// not depend on how the global batch is split over ranks and micro-batches); `step` is the
    /// 0-based optimizer step the batch is for (a loss that changes over training, as the `vae`
    /// stage's GAN term switching on, reads it).
    fn batch(&self, samples: &[&Sample], indices: &[usize], first_ordinal: u64, step: u64) -> Result<Self::Batch>;
    /// The denominators of this rank's micro-batches (summed over ranks by the loop).
    fn norm(&self, batches: &[Self::Batch]) -> LossNorm;
    /// Differentiable loss of one micro-batch under the global normaliser, and its sums.
    fn loss(
        &self,
        model: &Self::Model,
        batch: &Self::Batch,
        norm: LossNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums);
    /// λ of the latent MSE in the reported total.
    fn lambda_latent(&self) -> f64;
    /// Backbone tokens of a batch (for tokens/s).
    fn tokens(&self, batch: &Self::Batch) -> usize;
}

/// World-model pre-training (SPEC §1): weighted next-token CE + λ2 latent MSE.
pub struct PretrainObjective {
    pub dims: WorldModelDims,
    pub layout: VocabLayout,
    pub seed: u64,
    pub lambda_vision: f64,
    pub lambda_latent: f64,
}

impl<B: AutodiffBackend> Objective<B> for PretrainObjective {
    type Model = WorldModel<B>;
    type Batch = PretrainBatch;

    fn init_model(&self, device: &B::Device) -> Result<WorldModel<B>> {
        Ok(WorldModel::new(&self.dims, self.seed, device))
    }

    fn model_config_json(&self) -> String {
        HfModelConfig::from_dims(&self.dims).to_json()
    }

    fn check_saved_config(&self, json: &str, url: &str) -> Result<()> {
        if HfModelConfig::from_json(json, url)? != HfModelConfig::from_dims(&self.dims) {
            return Err(Error::Invalid(format!("{url}: the checkpoint's model config differs from this job's")));
        }
        Ok(())
    }

    fn batch(&self, samples: &[&Sample], _indices: &[usize], _first_ordinal: u64, _step: u64) -> Result<PretrainBatch> {
        Ok(PretrainBatch::from_samples(samples, &self.layout, self.lambda_vision))
    }

    fn norm(&self, batches: &[PretrainBatch]) -> LossNorm {
        LossNorm::of(&batches.iter().collect::<Vec<_>>())
    }

    fn loss(
        &self,
        model: &WorldModel<B>,
        batch: &PretrainBatch,
        norm: LossNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        let tensors = BatchTensors::<B>::new(batch, device);
        let out = pretrain_loss(model, batch, &tensors, norm, self.lambda_latent);
        let sums = out.sums();
        (out.loss, sums)
    }

    fn lambda_latent(&self) -> f64 {
        self.lambda_latent
    }

    fn tokens(&self, batch: &PretrainBatch) -> usize {
        batch.real_tokens()
    }
}
