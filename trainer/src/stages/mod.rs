//! The training stages and their registry. A stage contributes its model, how samples become
//! batches, the denominators of its loss over the global batch, the loss with its named terms,
//! and how its checkpoints are evaluated; the loop (`train/`) does everything else — sampling,
//! gradient exchange, clipping, AdamW, checkpoints, metrics — the same way for every stage,
//! which is why every stage runs under the distributed launcher unchanged.
//!
//! - [`pretrain`]: the world model, weighted next-token CE + λ2 latent MSE (SPEC §1).
//! - [`cofinetune`]: the backbone + action expert, flow matching or trajectory selection +
//!   λ3 latent MSE; the policy's prediction and NAVSIM-style evaluation.
//! - [`vq`]: the learned image tokenizer.
//! - [`vae`]: the video VAE whose posterior mean is z2.
//!
//! A stage is one module here plus its arms in the functions of this file (and its
//! `config::Stage` variant): the compiler's exhaustive matches list every place.

pub mod cofinetune;
pub mod pretrain;
pub mod vae;
pub mod vq;

use burn::module::AutodiffModule;
use burn::tensor::Tensor;
use burn::tensor::backend::AutodiffBackend;

use crate::Result;
use crate::checkpoint::CheckpointData;
use crate::config::{JobConfig, Stage};
use crate::data::Progress;
use crate::data::shards::{Sample, TokenDataset};
use crate::metrics::LossSums;
use crate::model::params::backward_in_order;
use crate::plan::ModelShape;
use crate::tokenize::vocab::VocabLayout;

/// Evaluation and prediction run on the CPU backend.
pub type Cpu = burn::backend::NdArray<f32>;

/// One training stage, as the loop runs it.
pub trait Objective<B: AutodiffBackend> {
    type Model: AutodiffModule<B>;
    type Batch;
    type Norm: Denominators;

    /// A freshly built model (a stage that starts from other weights, `init.url`, loads them
    /// here — only for [`Start::Fresh`]: a resumed run's weights come from its checkpoint next).
    fn init_model(&self, device: &B::Device, start: Start) -> Result<Self::Model>;
    /// The model config stored in checkpoints.
    fn model_config_json(&self) -> String;
    /// Refuse a checkpoint whose model config is not this job's.
    fn check_saved_config(&self, json: &str, url: &str) -> Result<()>;
    /// A micro-batch from the samples the loop drew.
    fn batch(&self, draw: &Draw<'_>) -> Result<Self::Batch>;
    /// The denominators of this rank's micro-batches (summed over ranks by the loop).
    fn norm(&self, batches: &[Self::Batch]) -> Self::Norm;
    /// Differentiable loss of one micro-batch under the global denominators, and its named terms.
    fn loss(
        &self,
        model: &Self::Model,
        batch: &Self::Batch,
        norm: &Self::Norm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums);
    /// Every parameter's gradient of one micro-batch's loss (walk order, flattened) and its
    /// named terms: by default the backward of [`Objective::loss`]'s one graph; a stage may
    /// recompute parts of it instead (`train.activation_checkpointing`).
    fn gradients(
        &self,
        model: &Self::Model,
        batch: &Self::Batch,
        norm: &Self::Norm,
        device: &B::Device,
    ) -> (Vec<Tensor<B::InnerBackend, 1>>, LossSums) {
        one_graph_gradients(self, model, batch, norm, device)
    }
    /// The logged total of a step's terms (summed over micro-batches and ranks).
    fn total(&self, sums: &LossSums) -> f64;
    /// Backbone tokens (or latent positions) of a batch, for tokens/s.
    fn tokens(&self, batch: &Self::Batch) -> usize;
}

/// Whether a run starts fresh or resumes a checkpoint (which then overwrites every weight).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    Fresh,
    Resume,
}

/// The denominators of a stage's loss over the whole global batch (target counts, weight sums,
/// pixel counts). The loop sums them over ranks as f32: every one is a count or a multiple of a
/// λ-step far below 2^24, so the sum is exact in any order.
pub trait Denominators: Sized {
    fn to_vec(&self) -> Vec<f64>;
    /// From [`Denominators::to_vec`]'s layout.
    fn from_vec(values: &[f64]) -> Self;
}

/// The samples of one micro-batch as the loop drew them.
pub struct Draw<'a> {
    pub samples: &'a [&'a Sample],
    /// Their dataset indices.
    pub indices: &'a [usize],
    /// The first sample's position in the global sample stream: random draws per sample derive
    /// from it, so they do not depend on how the global batch is split over ranks and
    /// micro-batches.
    pub first_ordinal: u64,
    /// The 0-based optimizer step the batch is for (a loss that changes over training, as the
    /// `vae` stage's GAN term switching on, reads it).
    pub step: u64,
}

/// What a stage is built from.
pub struct StageInputs<'a> {
    pub cfg: &'a JobConfig,
    pub dataset: &'a TokenDataset,
    /// The dataset indices training draws from.
    pub train_ids: &'a [usize],
    pub layout: VocabLayout,
}

/// What to do with the stage's objective once it is built (a callback generic over the
/// objective's type, which a closure cannot be).
pub trait WithObjective<B: AutodiffBackend> {
    type Output;
    fn run<O: Objective<B>>(self, objective: O) -> Result<Self::Output>;
}

/// Build the job's stage and hand it to `then`.
pub fn build<B: AutodiffBackend, W: WithObjective<B>>(inputs: &StageInputs<'_>, then: W) -> Result<W::Output> {
    match inputs.cfg.job.stage {
        Stage::Pretrain => then.run(pretrain::PretrainObjective::new(inputs)?),
        Stage::Cofinetune => then.run(cofinetune::CofinetuneObjective::new(inputs)?),
        Stage::Vq => then.run(vq::VqObjective::new(inputs)?),
        Stage::Vae => then.run(vae::VaeObjective::new(inputs)?),
    }
}

/// Make what the stage reads from storage besides the dataset (one rank does this while the
/// others wait): the selection head's scored anchors.
pub fn prepare(inputs: &StageInputs<'_>, progress: Progress<'_>) -> Result<()> {
    match inputs.cfg.job.stage {
        Stage::Cofinetune => {
            cofinetune::anchors::ensure_anchors(inputs.cfg, inputs.dataset, &mut |d, t| progress("score anchors", d, t))
        }
        Stage::Pretrain | Stage::Vq | Stage::Vae => Ok(()),
    }
}

/// The stage's logged loss terms, in metrics order.
fn terms_of(stage: Stage) -> &'static [&'static str] {
    match stage {
        Stage::Pretrain => pretrain::TERMS,
        Stage::Cofinetune => cofinetune::TERMS,
        Stage::Vq => vq::TERMS,
        Stage::Vae => vae::TERMS,
    }
}

/// [`Objective::gradients`] by the backward of [`Objective::loss`]'s one graph (the default,
/// and what a recomputing stage does with checkpointing off).
pub fn one_graph_gradients<B: AutodiffBackend, O: Objective<B> + ?Sized>(
    objective: &O,
    model: &O::Model,
    batch: &O::Batch,
    norm: &O::Norm,
    device: &B::Device,
) -> (Vec<Tensor<B::InnerBackend, 1>>, LossSums) {
    let (loss, sums) = objective.loss(model, batch, norm, device);
    (backward_in_order::<B, _>(model, loss), sums)
}

/// Every stage's loss terms, each once, in registry order: the keys every metrics line carries
/// (0 for another stage's terms), so `metrics.jsonl` and the TensorBoard tags have one schema
/// whatever the run's stage, as they always had.
pub fn logged_terms() -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for stage in [Stage::Pretrain, Stage::Cofinetune, Stage::Vq, Stage::Vae] {
        for &term in terms_of(stage) {
            if !out.contains(&term) {
                out.push(term);
            }
        }
    }
    out
}

/// The terms that say how a run of the job's stage went, from its first and last step's
/// values (by metrics key; `loss` is the total).
pub fn run_summary(cfg: &JobConfig, first: &dyn Fn(&str) -> f64, last: &dyn Fn(&str) -> f64) -> String {
    match cfg.job.stage {
        Stage::Pretrain => pretrain::summary(last),
        Stage::Cofinetune => cofinetune::summary(cfg, first, last),
        Stage::Vq => vq::summary(first, last),
        Stage::Vae => vae::summary(first, last),
    }
}

/// The shape of the job's model as the memory plan needs it (`None`: the stage's models are
/// small convolutional tokenizers the plan does not cover).
pub fn model_shape(cfg: &JobConfig) -> Option<ModelShape> {
    match cfg.job.stage {
        Stage::Pretrain => Some(pretrain::model_shape(cfg)),
        Stage::Cofinetune => Some(cofinetune::model_shape(cfg)),
        Stage::Vq | Stage::Vae => None,
    }
}

/// What `hyworld eval` asks of a checkpoint.
#[derive(Clone, Debug, Default)]
pub struct EvalRequest {
    /// Dataset samples to evaluate on (empty: the held-out clips' samples).
    pub scenes: Vec<usize>,
    /// An image corruption of robustness evaluation (`fog`, `rain`, `dark`, `blur`).
    pub corrupt: Option<String>,
    /// `--set` overrides of the checkpoint's stored job config.
    pub overrides: Vec<String>,
}

/// A checkpoint's evaluation, ready to print.
#[derive(Clone, Debug)]
pub struct Evaluation {
    /// Human-readable lines (a table), printed before the JSON.
    pub table: Vec<String>,
    /// The figures, as one JSON object.
    pub summary: serde_json::Value,
    /// Per-scene results (`--out`), where the stage has them.
    pub per_scene: Option<serde_json::Value>,
}

/// Evaluate a loaded checkpoint (`url` names it) by the stage that wrote it.
pub fn evaluate(data: &CheckpointData, url: &str, request: &EvalRequest, progress: Progress<'_>) -> Result<Evaluation> {
    match data.stage(url)? {
        Stage::Pretrain => pretrain::evaluate(data, url, request, progress),
        Stage::Cofinetune => cofinetune::evaluate(data, url, request, progress),
        Stage::Vq => vq::evaluate(data, url, request),
        Stage::Vae => vae::evaluate(data, url, request, progress),
    }
}
