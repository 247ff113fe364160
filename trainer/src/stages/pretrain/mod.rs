//! World-model pre-training (SPEC §1): the Llama-style backbone over the shared vocabulary with
//! the weighted next-token CE (language 1, vision λ1, action 1) + λ2 · the latent MSE between ẑ2
//! at the query token Q and the z2 target; the world model loaded from its checkpoints, its
//! evaluation (teacher-forced accuracy, imagined future frames) and the debug batch.

pub mod imagine;
pub mod loss;
#[cfg(test)]
mod tests;

use burn::tensor::Tensor;
use burn::tensor::backend::{AutodiffBackend, Backend};

use self::imagine::{ImaginedFrames, evaluate_world_model, imagine_future};
use self::loss::{BatchTensors, PretrainNorm, checkpointed_pretrain_gradients, pretrain_loss};
use super::{Cpu, Draw, EvalRequest, Evaluation, Objective, StageInputs, Start};
use crate::checkpoint::weights::{HfModelConfig, KeyMap, Missing, restore};
use crate::checkpoint::{self, CheckpointData};
use crate::config::{ActivationCheckpointing, CeNormalisation, JobConfig, PretrainConfig};
use crate::data::Progress;
use crate::data::batch::PretrainBatch;
use crate::data::pipeline::read_tokenizers;
use crate::data::sampler::Sampler;
use crate::data::shards::{Sample, TokenDataset};
use crate::data::split::{scenes_or_held_out, training_indices};
use crate::init::Init;
use crate::metrics::LossSums;
use crate::model::world_model::{WorldModel, WorldModelDims};
use crate::plan::{ModelShape, Tower};
use crate::storage::Storage;
use crate::tokenize::vocab::VocabLayout;
use crate::tokenize::vqgan::psnr;
use crate::{Error, Result};

/// The logged terms: the token-weighted CE, its per-modality means, the latent MSE.
pub const TERMS: &[&str] = &["ce", "ce_language", "ce_action", "ce_vision", "latent_mse"];

/// The pre-training objective of a job.
pub struct PretrainObjective {
    pub dims: WorldModelDims,
    pub layout: VocabLayout,
    pub seed: u64,
    pub lambda_vision: f64,
    pub lambda_latent: f64,
    /// Recompute each decoder layer in the backward (`train.activation_checkpointing`).
    pub checkpoint_layers: bool,
    /// The starting weights (`init.url`); random when `None`.
    pub init: Option<Init>,
    /// `Some(N)`: the paper's per-chunk CE means over N chunks (`loss.ce_normalisation`).
    pub ce_per_chunk: Option<usize>,
    /// What the sequences keep (`[pretrain]`: the ablation variants drop Q or future frames).
    pub parts: PretrainConfig,
}

impl PretrainObjective {
    pub fn new(inputs: &StageInputs<'_>) -> Result<Self> {
        let cfg = inputs.cfg;
        Ok(PretrainObjective {
            dims: WorldModelDims {
                model: cfg.model.clone(),
                vocab_size: inputs.layout.vocab_size() as usize,
                latent_dim: inputs.dataset.index.latent_dim(),
            },
            layout: inputs.layout,
            seed: cfg.job.seed,
            lambda_vision: cfg.loss.lambda_vision,
            lambda_latent: cfg.loss.lambda_latent,
            checkpoint_layers: cfg.train.activation_checkpointing == ActivationCheckpointing::Layer,
            init: Init::of(cfg)?,
            ce_per_chunk: (cfg.loss.ce_normalisation == CeNormalisation::PerChunk).then_some(cfg.data.chunks),
            parts: cfg.pretrain.clone(),
        })
    }
}

impl<B: AutodiffBackend> Objective<B> for PretrainObjective {
    type Model = WorldModel<B>;
    type Batch = PretrainBatch;
    type Norm = PretrainNorm;

    fn init_model(&self, device: &B::Device, start: Start) -> Result<WorldModel<B>> {
        let model = WorldModel::new(&self.dims, self.seed, device);
        match (&self.init, start) {
            (Some(init), Start::Fresh) => init.restore(model, &self.dims, &|_| false),
            _ => Ok(model),
        }
    }

    /// With a vocabulary map, the config also carries it (`hyworld_vocab_map`), so that an
    /// export can give the token rows back their source ids.
    fn model_config_json(&self) -> String {
        let config = HfModelConfig::from_dims(&self.dims);
        match self.init.as_ref().and_then(Init::record) {
            Some(map) => {
                let mut value = serde_json::to_value(&config).unwrap_or_default();
                value["hyworld_vocab_map"] = map;
                value.to_string()
            }
            None => config.to_json(),
        }
    }

    fn check_saved_config(&self, json: &str, url: &str) -> Result<()> {
        if HfModelConfig::from_json(json, url)? != HfModelConfig::from_dims(&self.dims) {
            return Err(Error::Invalid(format!("{url}: the checkpoint's model config differs from this job's")));
        }
        Ok(())
    }

    fn batch(&self, draw: &Draw<'_>) -> Result<PretrainBatch> {
        Ok(PretrainBatch::from_samples_with(draw.samples, &self.layout, self.lambda_vision, &self.parts))
    }

    fn norm(&self, batches: &[PretrainBatch]) -> PretrainNorm {
        let batches: Vec<&PretrainBatch> = batches.iter().collect();
        match self.ce_per_chunk {
            Some(chunks) => PretrainNorm::per_chunk(&batches, chunks),
            None => PretrainNorm::of(&batches),
        }
    }

    fn loss(
        &self,
        model: &WorldModel<B>,
        batch: &PretrainBatch,
        norm: &PretrainNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        let tensors = BatchTensors::<B>::new(batch, device);
        let out = pretrain_loss(model, batch, &tensors, norm, self.lambda_latent);
        let sums = out.sums();
        (out.loss, sums)
    }

    fn gradients(
        &self,
        model: &WorldModel<B>,
        batch: &PretrainBatch,
        norm: &PretrainNorm,
        device: &B::Device,
    ) -> (Vec<Tensor<B::InnerBackend, 1>>, LossSums) {
        if !self.checkpoint_layers {
            return super::one_graph_gradients(self, model, batch, norm, device);
        }
        let tensors = BatchTensors::<B>::new(batch, device);
        checkpointed_pretrain_gradients(model, batch, &tensors, norm, self.lambda_latent)
    }

    fn total(&self, sums: &LossSums) -> f64 {
        loss::total(sums, self.lambda_latent)
    }

    fn tokens(&self, batch: &PretrainBatch) -> usize {
        batch.real_tokens()
    }
}

/// How a pre-training run went: the last step's terms.
pub fn summary(last: &dyn Fn(&str) -> f64) -> String {
    format!(
        "ce_language {:.3}, ce_action {:.3}, ce_vision {:.3}, latent_mse {:.4}",
        last("ce_language"),
        last("ce_action"),
        last("ce_vision"),
        last("latent_mse")
    )
}

/// The world model as the memory plan sees it: one tower over `data.seq_len` tokens, logits
/// over the whole vocabulary at every token.
pub fn model_shape(cfg: &JobConfig) -> ModelShape {
    let dims = WorldModelDims {
        model: cfg.model.clone(),
        vocab_size: cfg.tokens.vocab_size() as usize,
        latent_dim: cfg.data.latent_dim(),
    };
    let s = cfg.data.seq_len;
    ModelShape {
        parameters: dims.parameter_count(),
        largest_parameter: dims.largest_parameter(),
        towers: vec![backbone_tower(cfg, s)],
        logits_vocab: dims.vocab_size,
        logits_tokens: s,
    }
}

/// The backbone of `cfg`'s model over `tokens` tokens per sample.
pub fn backbone_tower(cfg: &JobConfig, tokens: usize) -> Tower {
    let m = &cfg.model;
    Tower {
        name: "backbone",
        layers: m.num_hidden_layers,
        hidden: m.hidden_size,
        intermediate: m.intermediate_size,
        heads: m.num_attention_heads,
        kv_heads: m.num_key_value_heads,
        head_dim: m.head_dim(),
        tokens,
        keys: tokens,
        recomputed: true,
        kept_per_token: 0,
    }
}

/// The world model a pre-training checkpoint holds, and its dims.
pub fn model_from_checkpoint<B: Backend>(
    data: &CheckpointData,
    url: &str,
    device: &B::Device,
) -> Result<(WorldModel<B>, WorldModelDims)> {
    let dims = HfModelConfig::from_json(&data.model_config_json, url)?.dims();
    let (model, _) =
        restore(WorldModel::<B>::new(&dims, 0, device), &data.model, &KeyMap::identity(), Missing::Refuse, url)?;
    Ok((model, dims))
}

/// A pre-trained world model with the job and data it came from.
pub struct WorldModelRun {
    pub cfg: JobConfig,
    pub dataset: TokenDataset,
    pub layout: VocabLayout,
    pub model: WorldModel<Cpu>,
}

impl WorldModelRun {
    /// Load a pre-training checkpoint already read from `url`, with its stored job config
    /// (+ `overrides`) and its dataset.
    pub fn from_checkpoint(data: &CheckpointData, url: &str, overrides: &[String]) -> Result<Self> {
        let cfg = data.job_config(url, overrides)?;
        let (model, dims) = model_from_checkpoint::<Cpu>(data, url, &Default::default())?;
        let dataset = TokenDataset::open(Storage::open(&cfg.data.url)?)?;
        let layout = cfg.tokens.layout();
        if dims.vocab_size != layout.vocab_size() as usize || dims.latent_dim != dataset.index.latent_dim() {
            return Err(Error::Invalid(format!(
                "{url}: the model has vocab {} and dim(z2) {}, its dataset {} needs {} and {}",
                dims.vocab_size,
                dims.latent_dim,
                cfg.data.url,
                layout.vocab_size(),
                dataset.index.latent_dim()
            )));
        }
        Ok(WorldModelRun { cfg, dataset, layout, model })
    }

    /// The world model's greedy rollout of the future frames of dataset sample `index`.
    pub fn imagine(&self, index: usize) -> Result<ImaginedFrames> {
        if index >= self.dataset.len() {
            return Err(Error::Invalid(format!("--scene {index}: the dataset has {} samples", self.dataset.len())));
        }
        imagine_future(&self.model, &self.layout, self.dataset.get(index)?, &Default::default())
    }

    /// `scenes` when given (each checked against the dataset), else the held-out samples.
    pub fn scenes_or_held_out(&self, scenes: &[usize]) -> Result<Vec<usize>> {
        scenes_or_held_out(&self.cfg, &self.dataset, scenes)
    }
}

/// Open-loop rollouts cost one forward pass per generated token: this many scenes by default.
const IMAGINED_SCENES: usize = 8;

/// `hyworld eval` of a pre-training checkpoint: next-token accuracy per modality, the CE terms
/// and latent MSE on the held-out samples (or `--scene`s), and on the first of them the world
/// model's imagined future frames against the logged ones (token accuracy, PSNR of both
/// decoded), next to copying the current frame.
pub fn evaluate(data: &CheckpointData, url: &str, request: &EvalRequest, progress: Progress<'_>) -> Result<Evaluation> {
    let run = WorldModelRun::from_checkpoint(data, url, &request.overrides)?;
    let indices = run.scenes_or_held_out(&request.scenes)?;
    let samples = indices.iter().map(|&i| run.dataset.get(i)).collect::<Result<Vec<_>>>()?;
    let report = evaluate_world_model(
        &run.model,
        &run.layout,
        &samples.iter().collect::<Vec<_>>(),
        run.cfg.train.micro_batch,
        &Default::default(),
        &mut |d, t| progress("teacher-forced", d, t),
    );
    let (_, images) = read_tokenizers(run.dataset.storage())?;
    let (h, w) = (run.cfg.data.image_height, run.cfg.data.image_width);
    let rollout_scenes: Vec<usize> = if request.scenes.is_empty() {
        indices.iter().copied().take(IMAGINED_SCENES).collect()
    } else {
        indices.clone()
    };
    // The baseline in the same run: the current frame copied to every future one.
    let (mut model_hits, mut copy_hits, mut total) = (0usize, 0usize, 0usize);
    let (mut model_psnr, mut copy_psnr, mut frames) = (0.0f64, 0.0f64, 0usize);
    for (k, &i) in rollout_scenes.iter().enumerate() {
        let f = run.imagine(i)?;
        let current = &f.logged[f.first - 1];
        for (logged, imagined) in f.logged[f.first..].iter().zip(&f.imagined) {
            let hits = |guess: &[u32]| logged.iter().zip(guess).filter(|(a, b)| a == b).count();
            model_hits += hits(imagined);
            copy_hits += hits(current);
            total += logged.len();
            let truth = images.decode(logged, h, w);
            model_psnr += psnr(&truth, &images.decode(imagined, h, w));
            copy_psnr += psnr(&truth, &images.decode(current, h, w));
            frames += 1;
        }
        progress("imagine future frames", k + 1, rollout_scenes.len());
    }
    let summary = serde_json::json!({
        "checkpoint": url,
        "samples": report.samples,
        "next_token_accuracy": {
            "language": report.language.rate(),
            "vision": report.vision.rate(),
            "action": report.action.rate(),
        },
        "ce": { "language": report.ce_language, "vision": report.ce_vision, "action": report.ce_action },
        "latent_mse": report.latent_mse,
        "imagined": {
            "scenes": rollout_scenes.len(),
            "frames": frames,
            "token_accuracy": model_hits as f64 / total.max(1) as f64,
            "psnr_vs_logged_tokens_db": model_psnr / frames.max(1) as f64,
            "copy_current_frame": {
                "token_accuracy": copy_hits as f64 / total.max(1) as f64,
                "psnr_vs_logged_tokens_db": copy_psnr / frames.max(1) as f64,
            },
        },
    });
    Ok(Evaluation { table: Vec::new(), summary, per_scene: None })
}

/// The job's first global batch (the sampler's first draw from the training samples), as one
/// batch: what `hyworld debug dump-batch` writes for the independent reference.
pub fn first_global_batch(cfg: &JobConfig, dataset: &TokenDataset) -> Result<PretrainBatch> {
    let train_ids = training_indices(cfg, dataset)?;
    let indices: Vec<usize> = Sampler::new(train_ids.len(), cfg.job.seed)
        .next_indices(cfg.global_batch())
        .into_iter()
        .map(|i| train_ids[i])
        .collect();
    let samples = indices.iter().map(|&i| dataset.get(i)).collect::<Result<Vec<Sample>>>()?;
    let samples: Vec<&Sample> = samples.iter().collect();
    Ok(PretrainBatch::from_samples_with(&samples, &cfg.tokens.layout(), cfg.loss.lambda_vision, &cfg.pretrain))
}

/// The world model a checkpoint URL holds (for the debug contract's `eval-loss`).
pub fn load_world_model<B: Backend>(url: &str, device: &B::Device) -> Result<(WorldModel<B>, WorldModelDims)> {
    model_from_checkpoint(&checkpoint::load(url)?, url, device)
}
