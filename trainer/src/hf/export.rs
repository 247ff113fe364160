//! A pre-training checkpoint as a Hugging Face model directory: `config.json` that
//! `transformers.LlamaConfig` reads, the tensors in sharded safetensors with
//! `model.safetensors.index.json` (HF Llama names and layout, which our checkpoints already use),
//! the latent query and head under their own names (`latent_query`, `latent_head.*`, listed in
//! `config.json`'s `hyworld.extra_tensors`), and the language `tokenizer.json` if the data used
//! one.
//!
//! Token rows come in our vocabulary's order, or (`ExportVocab::Source`, for a run that started
//! from an HF model through a vocabulary map) in the source model's order: source id s keeps
//! its id and gets our row mapped from it (the mean of our rows if nothing was), and our ids
//! with no source id (specials, Q, the action range) follow at `source_vocab_size…` in our
//! order; `hyworld_vocab.json` lists where each of our ids went.

use serde_json::json;

use super::files::{CONFIG_FILE, TOKENIZER_FILE, write_shards};
use super::vocab::{VocabMap, mean_row};
use super::{VOCAB_TENSORS, config::ExportInfo, config::export_config};
use crate::checkpoint::weights::HfModelConfig;
use crate::config::{JobConfig, Stage};
use crate::data::pipeline::read_tokenizers;
use crate::model::params::HostTensor;
use crate::storage::Storage;
use crate::tensorfile::{NamedTensor, Values};
use crate::tokenize::vocab::{BOS, EOS};
use crate::{Error, Result};

/// Element type of the exported tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportDtype {
    F32,
    /// Rounded to nearest even.
    Bf16,
}

/// Order of the token rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportVocab {
    Ours,
    Source,
}

pub struct ExportOptions {
    pub max_shard_bytes: u64,
    pub dtype: ExportDtype,
    pub vocab: ExportVocab,
}

/// What an export wrote.
#[derive(Debug)]
pub struct ExportSummary {
    pub files: Vec<String>,
    pub tensors: usize,
    pub parameters: usize,
    pub vocab_size: usize,
    pub tokenizer: bool,
}

/// File listing where each of our token ids went in a source-ordered export.
pub const VOCAB_FILE: &str = "hyworld_vocab.json";

/// Export the checkpoint at `url` into `out`.
pub fn export_checkpoint(url: &str, out: &str, opts: &ExportOptions) -> Result<ExportSummary> {
    let saved = crate::checkpoint::load_model(url)?;
    let cfg = JobConfig::from_toml_str(&saved.config_toml, &format!("{url} (config.toml)"))?;
    let stage = saved.stage.unwrap_or(cfg.job.stage);
    if stage != Stage::Pretrain {
        return Err(Error::Invalid(format!(
            "{url} is a {stage:?} checkpoint; export writes pre-training checkpoints (the world model)"
        )));
    }
    let model_config = HfModelConfig::from_json(&saved.model_config_json, url)?;
    let recorded: serde_json::Value = serde_json::from_str(&saved.model_config_json).unwrap_or_default();
    let map = match recorded.get("hyworld_vocab_map") {
        Some(m) if !m.is_null() => Some(
            serde_json::from_value::<VocabMap>(m.clone())
                .map_err(|e| Error::format(url, format!("recorded vocabulary map: {e}")))?,
        ),
        _ => None,
    };
    let layout = cfg.tokens.layout();
    let mut tensors = saved.model;
    let (vocab_size, placement) = match (opts.vocab, &map) {
        (ExportVocab::Ours, _) => (model_config.vocab_size, None),
        (ExportVocab::Source, None) => {
            return Err(Error::Invalid(format!(
                "--vocab source: {url} records no vocabulary map (the run did not start from an HF model through init.vocab_map)"
            )));
        }
        (ExportVocab::Source, Some(map)) => {
            let ours = map.resolve(&layout, "the recorded vocabulary map")?;
            let placement = source_placement(&ours, map.source_vocab_size as usize);
            let size = map.source_vocab_size as usize + ours.iter().filter(|s| s.is_none()).count();
            for t in tensors.iter_mut().filter(|t| VOCAB_TENSORS.contains(&t.name.as_str())) {
                *t = place_rows(t, &placement, size);
            }
            (size, Some(placement))
        }
    };

    let extra: Vec<&str> = tensors
        .iter()
        .map(|t| t.name.as_str())
        .filter(|n| !n.starts_with("model.") && *n != "lm_head.weight")
        .collect();
    let parameters = tensors.iter().map(|t| t.data.len()).sum();
    let info = ExportInfo {
        vocab_size,
        max_position_embeddings: cfg.data.seq_len,
        bos_token_id: BOS,
        eos_token_id: EOS,
        torch_dtype: match opts.dtype {
            ExportDtype::F32 => "float32",
            ExportDtype::Bf16 => "bfloat16",
        },
        hyworld: json!({
            "latent_dim": model_config.latent_dim,
            "latent_hidden_size": model_config.latent_hidden_size,
            "vocab": layout,
            "vocab_order": if placement.is_some() { "source" } else { "ours" },
            "extra_tensors": extra,
            "checkpoint": url,
        }),
    };
    let out = Storage::open(out)?;
    let config = export_config(&model_config.dims().model, &info);
    out.put(CONFIG_FILE, serde_json::to_vec_pretty(&config).map_err(|e| Error::Invalid(e.to_string()))?)?;
    let count = tensors.len();
    let named: Vec<NamedTensor> = tensors.into_iter().map(|t| to_named(t, opts.dtype)).collect();
    let mut files = vec![CONFIG_FILE.to_string()];
    files.extend(write_shards(&out, named, opts.max_shard_bytes)?);
    if let Some(placement) = &placement {
        let body = json!({ "our_id_to_export_id": placement, "vocab_map": map });
        out.put(VOCAB_FILE, serde_json::to_vec_pretty(&body).map_err(|e| Error::Invalid(e.to_string()))?)?;
        files.push(VOCAB_FILE.to_string());
    }
    // The language tokenizer travels with the data it made.
    let tokenizer = match read_tokenizers(&Storage::open(&cfg.data.url)?) {
        Ok((t, _)) => t.hf_language,
        Err(e) => {
            tracing::warn!(data = %cfg.data.url, error = %e, "no tokenizer.json exported: the dataset's tokenizers cannot be read");
            None
        }
    };
    if let Some(json) = &tokenizer {
        out.put(TOKENIZER_FILE, json.as_bytes().to_vec())?;
        files.push(TOKENIZER_FILE.to_string());
    }
    Ok(ExportSummary { files, tensors: count, parameters, vocab_size, tokenizer: tokenizer.is_some() })
}

/// For each of our ids, its id in a source-ordered export.
fn source_placement(ours: &[Option<u32>], source_size: usize) -> Vec<u32> {
    let mut next = source_size as u32;
    ours.iter()
        .map(|s| {
            s.unwrap_or_else(|| {
                next += 1;
                next - 1
            })
        })
        .collect()
}

/// Rows of our [V_ours, d] tensor at their export ids; rows no id of ours lands on get the mean.
fn place_rows(t: &HostTensor, placement: &[u32], size: usize) -> HostTensor {
    let d = t.shape[1];
    let mean: Vec<f32> = mean_row(&t.data, d).into_iter().map(|m| m as f32).collect();
    let mut data: Vec<f32> = mean.iter().copied().cycle().take(size * d).collect();
    for (i, &p) in placement.iter().enumerate() {
        data[p as usize * d..(p as usize + 1) * d].copy_from_slice(&t.data[i * d..(i + 1) * d]);
    }
    HostTensor { name: t.name.clone(), shape: vec![size, d], data }
}

fn to_named(t: HostTensor, dtype: ExportDtype) -> NamedTensor {
    let values = match dtype {
        ExportDtype::F32 => Values::F32(t.data),
        ExportDtype::Bf16 => Values::BF16(t.data.iter().map(|&x| half::bf16::from_f32(x).to_bits()).collect()),
    };
    NamedTensor { name: t.name, shape: t.shape, values }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_order_keeps_source_ids_and_appends_our_new_ids() {
        // Ours: [new, src 3, src 0, new]; source has 4 ids.
        let placement = source_placement(&[None, Some(3), Some(0), None], 4);
        assert_eq!(placement, vec![4, 3, 0, 5]);
        let t = HostTensor { name: "x".into(), shape: vec![4, 1], data: vec![10.0, 20.0, 30.0, 40.0] };
        let placed = place_rows(&t, &placement, 6);
        // Source ids 1 and 2 were mapped to nothing: the mean row.
        assert_eq!(placed.data, vec![30.0, 25.0, 25.0, 20.0, 10.0, 40.0]);
    }
}
