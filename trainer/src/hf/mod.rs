//! Hugging Face interop: reading an HF model directory (`config.json`, sharded safetensors with
//! `model.safetensors.index.json`, bf16/f16/f32) into our parameters, the vocabulary remap, and
//! writing a checkpoint back out as a directory `transformers` loads as a Llama model
//! (docs/hf.md). Everything goes through [`Storage`], so a directory may be a bucket prefix.

pub mod config;
pub mod export;
pub mod files;
pub mod vocab;

use std::collections::BTreeMap;

use crate::checkpoint::weights::KeyMap;
use crate::model::params::{HostTensor, ParamTable};
use crate::storage::Storage;
use crate::{Error, Result};

pub use config::HfConfig;
pub use files::{CONFIG_FILE, WeightFiles};
pub use vocab::VocabMap;

/// Our parameters whose rows are tokens (file layout [vocab, d]): remapped by a vocabulary map.
pub const VOCAB_TENSORS: [&str; 2] = ["model.embed_tokens.weight", "lm_head.weight"];

/// Whether `url` holds an HF model directory (a `config.json` and no checkpoint manifest).
pub fn is_model_dir(storage: &Storage) -> Result<bool> {
    Ok(storage.exists(CONFIG_FILE)? && !storage.exists(crate::checkpoint::MANIFEST)?)
}

/// An HF model directory opened: its config and its weight files' headers.
pub struct HfModelDir {
    pub config: HfConfig,
    pub files: WeightFiles,
    config_location: String,
}

/// The tensors of an HF directory that fill our parameters.
pub struct HfWeights {
    /// Under our names, in file layout; the vocabulary tensors still in the source's rows.
    pub tensors: Vec<HostTensor>,
    /// File tensors that fill nothing (never read).
    pub unused: Vec<String>,
}

impl HfModelDir {
    pub fn open(storage: &Storage) -> Result<Self> {
        let config_location = storage.url_of(CONFIG_FILE);
        let text =
            String::from_utf8(storage.get(CONFIG_FILE)?).map_err(|_| Error::format(&config_location, "not UTF-8"))?;
        let config = HfConfig::parse(&text, &config_location)?;
        Ok(HfModelDir { config, files: WeightFiles::open(storage)?, config_location })
    }

    pub fn config_location(&self) -> &str {
        &self.config_location
    }

    /// Read, one ranged read per tensor, the file tensors whose names (through `keys`) are
    /// parameters of `table`; every other tensor is left unread. Shapes are checked against the
    /// table here (the vocabulary tensors' rows after the remap, by the caller), naming the file
    /// and the tensor. With tied embeddings and no `lm_head.weight`, the head is the embedding.
    pub fn read_for(&self, table: &ParamTable, keys: &KeyMap) -> Result<HfWeights> {
        let mut ours: BTreeMap<String, String> = BTreeMap::new();
        let mut unused = Vec::new();
        for name in self.files.weight_map.keys() {
            let mapped = keys.map(name);
            if table.index_of(&mapped).is_some() {
                if let Some(other) = ours.insert(mapped.clone(), name.clone()) {
                    return Err(Error::format(
                        self.files.url(),
                        format!("`{other}` and `{name}` both map to parameter {mapped}"),
                    ));
                }
            } else {
                unused.push(name.clone());
            }
        }
        let mut tensors = Vec::with_capacity(ours.len());
        for spec in &table.specs {
            let Some(file_name) = ours.get(&spec.name) else { continue };
            let entry = self.files.entry(file_name).expect("mapped names come from the weight map");
            let want = spec.disk_shape();
            let vocab = VOCAB_TENSORS.contains(&spec.name.as_str());
            let shape_ok =
                if vocab { entry.shape.len() == 2 && entry.shape[1] == want[1] } else { entry.shape == want };
            if !shape_ok {
                return Err(Error::format(
                    self.files.location_of(file_name),
                    format!("tensor `{file_name}` has shape {:?}; parameter {} needs {want:?}", entry.shape, spec.name),
                ));
            }
            let mut t = self.files.read(file_name)?;
            t.name = spec.name.clone();
            tensors.push(t);
        }
        let has = |n: &str| tensors.iter().any(|t| t.name == n);
        if self.config.tie_word_embeddings && !has(VOCAB_TENSORS[1]) && table.index_of(VOCAB_TENSORS[1]).is_some() {
            if let Some(embed) = tensors.iter().find(|t| t.name == VOCAB_TENSORS[0]).cloned() {
                tensors.push(HostTensor { name: VOCAB_TENSORS[1].to_string(), ..embed });
            }
        }
        unused.sort();
        Ok(HfWeights { tensors, unused })
    }
}
