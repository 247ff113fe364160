//! A job's starting weights (`init.url`): the model tensors of a checkpoint of ours, or a
//! Hugging Face model directory read tensor by tensor, with its config checked against the
//! job's `[model]` and its token rows remapped onto our vocabulary (`init.vocab_map`).
//! Pre-training and co-fine-tuning both start here; each keeps what its model has.

use crate::checkpoint::weights::{HfModelConfig, KeyMap, Missing, restore};
use crate::config::JobConfig;
use crate::hf::vocab::remap_rows;
use crate::hf::{HfModelDir, VOCAB_TENSORS, VocabMap};
use crate::model::params::{HostTensor, ParamTable};
use crate::model::world_model::WorldModelDims;
use crate::rng::Rng;
use crate::storage::{Storage, get_url};
use crate::{Error, Result};

/// Where the weights came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// A checkpoint of ours (its backbone checked against the job's).
    Checkpoint,
    /// An HF model directory.
    HfDir,
}

/// The tensors (our names, file layout) a model is filled from.
pub struct StartingWeights {
    pub source: Source,
    pub tensors: Vec<HostTensor>,
    /// File tensors that fill nothing.
    pub unused: Vec<String>,
}

/// The job's vocabulary map (`init.vocab_map`), if it names one.
pub fn vocab_map(cfg: &JobConfig) -> Result<Option<VocabMap>> {
    let path = &cfg.init.vocab_map;
    if path.is_empty() {
        return Ok(None);
    }
    let bytes = get_url(path).map_err(|e| Error::config("init.vocab_map", format!("cannot read {path}: {e}")))?;
    let text = String::from_utf8(bytes).map_err(|_| Error::format(path, "not UTF-8"))?;
    VocabMap::parse(&text, path).map(Some)
}

/// Read the weights at `url` for the parameters of `table` (a model of backbone `world`).
/// A checkpoint of ours must be a pre-training one of this backbone; an HF directory's
/// `config.json` must match `[model]` field for field, and its vocabulary must be ours or be
/// mapped onto ours by `map`.
pub fn starting_weights(
    cfg: &JobConfig,
    url: &str,
    world: &WorldModelDims,
    table: &ParamTable,
    map: Option<&VocabMap>,
) -> Result<StartingWeights> {
    let storage = Storage::open(url)?;
    if !crate::hf::is_model_dir(&storage)? {
        if !storage.exists(crate::checkpoint::MANIFEST)? {
            return Err(Error::format(
                url,
                "neither a checkpoint (no MANIFEST.json) nor a Hugging Face model directory (no config.json)",
            ));
        }
        if map.is_some() {
            return Err(Error::config("init.vocab_map", format!("is for HF model directories; {url} is a checkpoint")));
        }
        let saved = crate::checkpoint::load_model(url)?;
        let (tensors, model_config) = (saved.model, HfModelConfig::from_json(&saved.model_config_json, url)?);
        if model_config.dims() != *world {
            return Err(Error::Invalid(format!(
                "--init {url}: its backbone ({} layers, d {}, vocab {}, dim(z2) {}) is not this job's ({} layers, d {}, vocab {}, dim(z2) {})",
                model_config.num_hidden_layers,
                model_config.hidden_size,
                model_config.vocab_size,
                model_config.latent_dim,
                world.model.num_hidden_layers,
                world.model.hidden_size,
                world.vocab_size,
                world.latent_dim
            )));
        }
        return Ok(StartingWeights { source: Source::Checkpoint, tensors, unused: Vec::new() });
    }

    let dir = HfModelDir::open(&storage)?;
    dir.config.check(&world.model, dir.config_location())?;
    let layout = cfg.tokens.layout();
    let identity;
    let map = match map {
        Some(m) => m,
        None if dir.config.vocab_size == layout.vocab_size() as usize => {
            identity = VocabMap::identity(&layout);
            &identity
        }
        None => {
            return Err(Error::format(
                dir.config_location(),
                format!(
                    "`vocab_size` is {}, our vocabulary has {} ids: give init.vocab_map (docs/hf.md)",
                    dir.config.vocab_size,
                    layout.vocab_size()
                ),
            ));
        }
    };
    if map.source_vocab_size as usize != dir.config.vocab_size {
        return Err(Error::config(
            "init.vocab_map",
            format!(
                "says source_vocab_size {}, {} says {}",
                map.source_vocab_size,
                dir.config_location(),
                dir.config.vocab_size
            ),
        ));
    }
    let ours = map.resolve(&layout, &cfg.init.vocab_map)?;
    let mut weights = dir.read_for(table, &KeyMap::emu3())?;
    // New rows (specials, Q, actions the source lacks) start near the source's typical row; the
    // noise is seeded by the job so every rank builds the same model.
    let mut rng = Rng::derive(cfg.job.seed, "init-vocab-rows", 0);
    for t in weights.tensors.iter_mut().filter(|t| VOCAB_TENSORS.contains(&t.name.as_str())) {
        let location = dir.files.location_of(&t.name);
        *t = remap_rows(t, &ours, cfg.model.initializer_range, &mut rng, &location)?;
    }
    Ok(StartingWeights { source: Source::HfDir, tensors: weights.tensors, unused: weights.unused })
}

/// A job's `init.url` with its vocabulary map read: what a stage's `init_model` fills its
/// model from.
pub struct Init {
    cfg: JobConfig,
    pub url: String,
    pub map: Option<VocabMap>,
}

/// Parameters an HF directory may lack (an Emu3 or Llama model has no latent head): they keep
/// their fresh values.
fn hf_may_lack(name: &str) -> bool {
    name == "latent_query" || name.starts_with("latent_head.")
}

impl Init {
    /// `None` when the job starts from random weights.
    pub fn of(cfg: &JobConfig) -> Result<Option<Self>> {
        let url = cfg.init_url();
        if url.is_empty() {
            return Ok(None);
        }
        Ok(Some(Init { cfg: cfg.clone(), url: url.to_string(), map: vocab_map(cfg)? }))
    }

    /// Fill `model` (backbone `world`) from the weights; parameters for which `fresh` is true
    /// may be absent and keep their values, any other absent one is an error naming it.
    pub fn restore<B: burn::tensor::backend::Backend, M: burn::module::Module<B>>(
        &self,
        model: M,
        world: &WorldModelDims,
        fresh: &dyn Fn(&str) -> bool,
    ) -> Result<M> {
        let table = ParamTable::of(&model);
        let weights = starting_weights(&self.cfg, &self.url, world, &table, self.map.as_ref())?;
        let (model, report) = restore(model, &weights.tensors, &KeyMap::identity(), Missing::KeepCurrent, &self.url)?;
        let hf = weights.source == Source::HfDir;
        if let Some(missing) = report.missing.iter().find(|n| !fresh(n) && !(hf && hf_may_lack(n))) {
            return Err(Error::format(&self.url, format!("no tensor for parameter {missing}")));
        }
        tracing::info!(
            init = %self.url,
            source = if hf { "hf" } else { "checkpoint" },
            loaded = report.applied.len(),
            initialised = ?report.missing,
            unused = report.unused.len() + weights.unused.len(),
            "starting weights loaded"
        );
        Ok(model)
    }

    /// What a checkpoint records of the start: the vocabulary map (so an export can give the
    /// rows back their source ids).
    pub fn record(&self) -> Option<serde_json::Value> {
        self.map.as_ref().map(|m| serde_json::json!(m))
    }
}
