//! A co-fine-tuned policy loaded for inference: its checkpoint's model on the CPU, with the job
//! config it stored, its dataset, the objective rebuilt from them (anchors, pose statistics),
//! and what rebuilding its scenes needs (raw clips, the dataset's tokenizers and video VAE).

use super::eval::{EvalInputs, PlannerScore, SceneEval, evaluate};
use super::objective::{CofinetuneObjective, model_from_checkpoint};
use crate::checkpoint::{self, CheckpointData};
use crate::config::JobConfig;
use crate::data::pipeline::{Tokenizers, read_latent_encoder, read_tokenizers};
use crate::data::raw::read_raw;
use crate::data::shards::TokenDataset;
use crate::data::split::{scenes_or_held_out, training_indices};
use crate::model::vla::VlaModel;
use crate::sim::clip::Clip;
use crate::sim::corrupt::Corruption;
use crate::stages::{Cpu, StageInputs};
use crate::storage::Storage;
use crate::tokenize::frames::FrameTokenizer;
use crate::tokenize::latent_encoder::VideoLatentEncoder;
use crate::{Error, Result};

/// A co-fine-tuned policy with the job and data it came from.
pub struct Policy {
    pub cfg: JobConfig,
    pub dataset: TokenDataset,
    pub objective: CofinetuneObjective,
    pub model: VlaModel<Cpu>,
}

impl Policy {
    /// Load a co-fine-tuning checkpoint, its stored config (+ `overrides`) and its dataset.
    pub fn load(url: &str, overrides: &[String]) -> Result<Policy> {
        Policy::from_checkpoint(&checkpoint::load(url)?, url, overrides)
    }

    /// The same from a checkpoint already loaded from `url`.
    pub fn from_checkpoint(data: &CheckpointData, url: &str, overrides: &[String]) -> Result<Policy> {
        let mut cfg = data.job_config(url, overrides)?;
        let (model, dims) = model_from_checkpoint::<Cpu>(data, url, &Default::default())?;
        let dataset = TokenDataset::open(Storage::open(&cfg.data.url)?)?;
        // The weights are the checkpoint's: the backbone is not read again from `--init`.
        cfg.cofinetune.init.clear();
        cfg.init.url.clear();
        cfg.init.vocab_map.clear();
        let train_ids = training_indices(&cfg, &dataset)?;
        let inputs = StageInputs { cfg: &cfg, dataset: &dataset, train_ids: &train_ids, layout: cfg.tokens.layout() };
        let objective = CofinetuneObjective::new(&inputs)?;
        if objective.dims != dims {
            return Err(Error::Invalid(format!(
                "{url}: the model it holds does not match its own config (dataset or anchors changed?)"
            )));
        }
        Ok(Policy { cfg, dataset, objective, model })
    }

    /// `scenes` when given (each checked against the dataset), else the held-out samples.
    pub fn scenes_or_held_out(&self, scenes: &[usize]) -> Result<Vec<usize>> {
        scenes_or_held_out(&self.cfg, &self.dataset, scenes)
    }

    /// Score the policy and the baselines on the samples at `indices`, the scenes rebuilt from
    /// `scenes` (corrupted by `corruption` when given).
    pub fn evaluate(
        &self,
        scenes: &SceneData,
        indices: &[usize],
        corruption: Option<Corruption>,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(Vec<PlannerScore>, Vec<SceneEval>)> {
        let inputs = EvalInputs {
            cfg: &self.cfg,
            dataset: &self.dataset,
            clips: &scenes.clips,
            tokenizers: &scenes.tokenizers,
            images: &scenes.images,
            latent: scenes.latent.as_ref(),
            corruption,
        };
        evaluate(&inputs, &self.objective, &self.model, indices, &Default::default(), progress)
    }
}

/// What rebuilding a policy's scenes needs: raw clips and the dataset's tokenizers.
pub struct SceneData {
    pub clips: Vec<Clip>,
    pub tokenizers: Tokenizers,
    pub images: FrameTokenizer,
    pub latent: Option<VideoLatentEncoder>,
}

impl SceneData {
    /// Read them from where the policy's job config says.
    pub fn of(policy: &Policy) -> Result<SceneData> {
        let clips = read_raw(&Storage::open(&policy.cfg.data.raw_url)?, &mut |_, _, _| {})?;
        let (tokenizers, images) = read_tokenizers(policy.dataset.storage())?;
        let latent = read_latent_encoder(policy.dataset.storage())?;
        Ok(SceneData { clips, tokenizers, images, latent })
    }
}
