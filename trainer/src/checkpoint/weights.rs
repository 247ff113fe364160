//! Model weights in HF-named safetensors: the model config stored in the file's metadata, and
//! loading with a key map so Emu3/Llama-style files (and files saved by wrappers that add
//! prefixes such as `module.`) load into our parameter table.

use serde::{Deserialize, Serialize};

use burn::module::Module;
use burn::tensor::backend::Backend;

use crate::config::ModelConfig;
use crate::model::params::{HostTensor, ParamTable, from_disk_layout, load_values, module_values};
use crate::model::world_model::WorldModelDims;
use crate::{Error, Result};

/// The model config as stored under the `config` metadata key (HF Llama names).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HfModelConfig {
    pub architectures: Vec<String>,
    pub model_type: String,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub rope_theta: f64,
    pub rms_norm_eps: f64,
    pub hidden_act: String,
    pub tie_word_embeddings: bool,
    pub initializer_range: f64,
    /// dim(z2), the latent head's output.
    pub latent_dim: usize,
    pub latent_hidden_size: usize,
}

impl HfModelConfig {
    pub fn from_dims(dims: &WorldModelDims) -> Self {
        let m = &dims.model;
        HfModelConfig {
            architectures: vec!["HyWorldVLAWorldModel".into()],
            model_type: "llama".into(),
            hidden_size: m.hidden_size,
            num_hidden_layers: m.num_hidden_layers,
            num_attention_heads: m.num_attention_heads,
            num_key_value_heads: m.num_key_value_heads,
            intermediate_size: m.intermediate_size,
            vocab_size: dims.vocab_size,
            rope_theta: m.rope_theta,
            rms_norm_eps: m.rms_norm_eps,
            hidden_act: "silu".into(),
            tie_word_embeddings: false,
            initializer_range: m.initializer_range,
            latent_dim: dims.latent_dim,
            latent_hidden_size: m.latent_hidden_size,
        }
    }

    pub fn dims(&self) -> WorldModelDims {
        WorldModelDims {
            model: ModelConfig {
                hidden_size: self.hidden_size,
                num_hidden_layers: self.num_hidden_layers,
                num_attention_heads: self.num_attention_heads,
                num_key_value_heads: self.num_key_value_heads,
                intermediate_size: self.intermediate_size,
                rope_theta: self.rope_theta,
                rms_norm_eps: self.rms_norm_eps,
                latent_hidden_size: self.latent_hidden_size,
                initializer_range: self.initializer_range,
            },
            vocab_size: self.vocab_size,
            latent_dim: self.latent_dim,
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    pub fn from_json(text: &str, location: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::format(location, format!("model config metadata: {e}")))
    }
}

/// Prefix rewrites applied to file tensor names before matching our names.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KeyMap {
    /// (file prefix, our prefix), first match wins.
    pub rules: Vec<(String, String)>,
}

impl KeyMap {
    /// Our own files: names match exactly.
    pub fn identity() -> Self {
        KeyMap::default()
    }

    /// Emu3/Llama files, possibly saved through DDP/DeepSpeed/PEFT wrappers: the original
    /// Emu3 and Llama names (`model.layers.N.…`, `lm_head.weight`) are ours; transformers'
    /// native Emu3 nests the decoder (`model.text_model.…` since 4.50, `text_model.model.…`
    /// and `text_model.lm_head.…` before).
    pub fn emu3() -> Self {
        KeyMap {
            rules: vec![
                ("module.".into(), String::new()),
                ("base_model.model.".into(), String::new()),
                ("_orig_mod.".into(), String::new()),
                ("model.text_model.".into(), "model.".into()),
                ("text_model.model.".into(), "model.".into()),
                ("text_model.lm_head.".into(), "lm_head.".into()),
            ],
        }
    }

    /// Files whose tensors carry a prefix our names lack (a sub-module saved inside a larger
    /// model, say).
    pub fn strip(prefix: &str) -> Self {
        KeyMap { rules: vec![(prefix.to_string(), String::new())] }
    }

    /// Rewrite `name`: the first matching rule, again on the result (a wrapper's prefix over a
    /// nested decoder's), until none matches; at most one pass per rule.
    pub fn map(&self, name: &str) -> String {
        let mut name = name.to_string();
        for _ in 0..self.rules.len() {
            match self
                .rules
                .iter()
                .find_map(|(from, to)| name.strip_prefix(from.as_str()).map(|rest| format!("{to}{rest}")))
            {
                Some(next) => name = next,
                None => break,
            }
        }
        name
    }
}

/// What a weight load did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoadReport {
    /// Our parameters that got values from the file.
    pub applied: Vec<String>,
    /// Our parameters the file lacked (kept at their current values).
    pub missing: Vec<String>,
    /// File tensors that matched nothing.
    pub unused: Vec<String>,
}

/// Match file tensors to the table; returns burn-layout values per parameter (None = missing).
/// With `allow_missing = false` a missing parameter is an error naming it.
pub fn match_weights(
    table: &ParamTable,
    tensors: &[HostTensor],
    key_map: &KeyMap,
    allow_missing: bool,
    location: &str,
) -> Result<(Vec<Option<Vec<f32>>>, LoadReport)> {
    let mut by_name = std::collections::HashMap::new();
    for t in tensors {
        by_name.insert(key_map.map(&t.name), t);
    }
    let mut report = LoadReport::default();
    let mut values = Vec::with_capacity(table.len());
    for spec in &table.specs {
        match by_name.remove(spec.name.as_str()) {
            Some(t) => {
                values.push(Some(from_disk_layout(spec, t, location)?));
                report.applied.push(spec.name.clone());
            }
            None if allow_missing => {
                values.push(None);
                report.missing.push(spec.name.clone());
            }
            None => return Err(Error::format(location, format!("no tensor for parameter {}", spec.name))),
        }
    }
    report.unused = by_name.into_keys().collect();
    report.unused.sort();
    Ok((values, report))
}

/// What [`restore`] does with a parameter the tensors lack.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Missing {
    /// Fail, naming it.
    Refuse,
    /// Keep its current value (a model whose new parts start fresh).
    KeepCurrent,
}

/// Fill `model`'s parameters from file tensors (names through `keys`; file layout → burn's): the
/// one path every load of weights takes — resuming, evaluating, tokenizing, initialising one
/// stage from another's checkpoint.
pub fn restore<B: Backend, M: Module<B>>(
    model: M,
    tensors: &[HostTensor],
    keys: &KeyMap,
    missing: Missing,
    location: &str,
) -> Result<(M, LoadReport)> {
    let table = ParamTable::of(&model);
    let (values, report) = match_weights(&table, tensors, keys, missing == Missing::KeepCurrent, location)?;
    let values = if report.missing.is_empty() {
        values.into_iter().flatten().collect()
    } else {
        values.into_iter().zip(module_values(&model)).map(|(v, current)| v.unwrap_or(current)).collect()
    };
    Ok((load_values(model, values), report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn emu3_key_map_strips_wrapper_prefixes() {
        let k = KeyMap::emu3();
        assert_eq!(k.map("module.model.norm.weight"), "model.norm.weight");
        assert_eq!(k.map("base_model.model.lm_head.weight"), "lm_head.weight");
        assert_eq!(k.map("model.norm.weight"), "model.norm.weight");
        assert_eq!(k.map("module.model.text_model.layers.0.mlp.up_proj.weight"), "model.layers.0.mlp.up_proj.weight");
        assert_eq!(k.map("text_model.lm_head.weight"), "lm_head.weight");
        assert_eq!(k.map("model.vqmodel.encoder.conv_in.weight"), "model.vqmodel.encoder.conv_in.weight");
    }
}

#[cfg(test)]
mod load_tests {
    use super::*;
    use crate::model::params::{ParamTable, export_params, load_values, module_values};
    use crate::model::world_model::WorldModel;

    type B = burn::backend::NdArray<f32>;

    fn dims() -> WorldModelDims {
        WorldModelDims {
            model: ModelConfig {
                hidden_size: 8,
                num_hidden_layers: 1,
                intermediate_size: 12,
                ..ModelConfig::default()
            },
            vocab_size: 20,
            latent_dim: 3,
        }
    }

    #[test]
    fn an_emu3_style_file_loads_backbone_weights_and_keeps_the_latent_head() {
        // A wrapped Emu3/Llama checkpoint: `module.`-prefixed HF names, no latent parameters,
        // plus a tensor we do not have (rotary inv_freq buffers are common in such files).
        let device = Default::default();
        let source = WorldModel::<B>::new(&dims(), 1, &device);
        let table = ParamTable::of(&source);
        let mut file: Vec<HostTensor> = export_params(&source, &table)
            .into_iter()
            .filter(|t| !t.name.starts_with("latent"))
            .map(|mut t| {
                t.name = format!("module.{}", t.name);
                t
            })
            .collect();
        file.push(HostTensor { name: "module.model.rotary_emb.inv_freq".into(), shape: vec![1], data: vec![1.0] });

        let target = WorldModel::<B>::new(&dims(), 2, &device);
        assert!(match_weights(&table, &file, &KeyMap::emu3(), false, "emu3.safetensors").is_err());
        let (values, report) = match_weights(&table, &file, &KeyMap::emu3(), true, "emu3.safetensors").unwrap();
        assert_eq!(report.missing.len(), 5, "{:?}", report.missing);
        assert!(report.missing.iter().all(|n| n.starts_with("latent")));
        assert_eq!(report.unused, vec!["model.rotary_emb.inv_freq".to_string()]);
        let before = module_values(&target);
        let merged: Vec<Vec<f32>> = values.into_iter().zip(before.clone()).map(|(v, b)| v.unwrap_or(b)).collect();
        let loaded = module_values(&load_values(target, merged));
        let src = module_values(&source);
        for (i, spec) in table.specs.iter().enumerate() {
            let expect = if spec.name.starts_with("latent") { &before[i] } else { &src[i] };
            assert_eq!(&loaded[i], expect, "{}", spec.name);
        }
    }

    #[test]
    fn a_wrongly_shaped_tensor_is_refused_by_name() {
        let device = Default::default();
        let model = WorldModel::<B>::new(&dims(), 1, &device);
        let table = ParamTable::of(&model);
        let mut file = export_params(&model, &table);
        // k_proj is [kv·head_dim, d] = [4, 8]: the transposed layout must not pass.
        let k = table.index_of("model.layers.0.self_attn.k_proj.weight").unwrap();
        file[k].shape = vec![file[k].shape[1], file[k].shape[0]];
        let err = match match_weights(&table, &file, &KeyMap::identity(), false, "x.safetensors") {
            Ok(_) => panic!("a [8, 4] k_proj was accepted"),
            Err(e) => e.to_string(),
        };
        assert!(err.contains("x.safetensors") && err.contains(&table.specs[k].name), "{err}");
    }
}
