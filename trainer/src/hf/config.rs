//! `config.json` of a Llama-family HF model (Llama, Emu3, and our own exports): read with the
//! HF field names and checked field by field against the job's `[model]`, and written for an
//! export in the layout `transformers.LlamaConfig` reads.

use serde_json::{Value, json};

use crate::config::ModelConfig;
use crate::{Error, Result};

/// Architectures whose decoder is the Llama one we build (RMSNorm, SwiGLU, rotate-half RoPE,
/// GQA, no biases).
const LLAMA_FAMILY: &[&str] = &["llama", "emu3", "hyworld"];

/// The fields of `config.json` the backbone depends on.
#[derive(Clone, Debug, PartialEq)]
pub struct HfConfig {
    pub model_type: String,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub rope_theta: f64,
    pub rms_norm_eps: f64,
    pub tie_word_embeddings: bool,
}

impl HfConfig {
    /// Parse `text` (from `location`): refuses what our decoder does not compute (other
    /// activations, attention or MLP biases, RoPE scaling, a head_dim other than d / heads),
    /// naming the field.
    pub fn parse(text: &str, location: &str) -> Result<Self> {
        let v: Value = serde_json::from_str(text).map_err(|e| Error::format(location, format!("not JSON: {e}")))?;
        let field = |name: &str, what: &str| Error::format(location, format!("`{name}` {what}"));
        let count = |name: &str| -> Result<usize> {
            v[name].as_u64().map(|n| n as usize).ok_or_else(|| field(name, "is missing or not a count"))
        };
        let model_type = v["model_type"].as_str().unwrap_or_default().to_string();
        if !LLAMA_FAMILY.contains(&model_type.to_lowercase().as_str()) {
            return Err(field(
                "model_type",
                &format!("is {model_type:?}: only Llama-family decoders load ({})", LLAMA_FAMILY.join(", ")),
            ));
        }
        let hidden_size = count("hidden_size")?;
        let num_attention_heads = count("num_attention_heads")?;
        let num_key_value_heads =
            if v["num_key_value_heads"].is_null() { num_attention_heads } else { count("num_key_value_heads")? };
        let act = v["hidden_act"].as_str().unwrap_or("silu");
        if act != "silu" {
            return Err(field("hidden_act", &format!("is {act:?}; the MLP is SwiGLU (silu)")));
        }
        for bias in ["attention_bias", "mlp_bias"] {
            if v[bias].as_bool() == Some(true) {
                return Err(field(bias, "is true; the decoder has no biases"));
            }
        }
        // RoPE: transformers ≥ 5 nests it in `rope_parameters`; older files say `rope_theta`
        // and `rope_scaling` at the top.
        let rope = if v["rope_parameters"].is_object() { &v["rope_parameters"] } else { &v["rope_scaling"] };
        if let Some(kind) = rope["rope_type"].as_str().or(rope["type"].as_str())
            && kind != "default"
        {
            return Err(field("rope_scaling", &format!("is {kind:?}; only plain RoPE is computed")));
        }
        let rope_theta = v["rope_theta"].as_f64().or(v["rope_parameters"]["rope_theta"].as_f64()).unwrap_or(10000.0);
        if let Some(hd) = v["head_dim"].as_u64()
            && num_attention_heads > 0
            && hd as usize * num_attention_heads != hidden_size
        {
            return Err(field(
                "head_dim",
                &format!("is {hd}; the decoder's head dim is hidden_size / num_attention_heads"),
            ));
        }
        Ok(HfConfig {
            model_type,
            hidden_size,
            num_hidden_layers: count("num_hidden_layers")?,
            num_attention_heads,
            num_key_value_heads,
            intermediate_size: count("intermediate_size")?,
            vocab_size: count("vocab_size")?,
            rope_theta,
            rms_norm_eps: v["rms_norm_eps"].as_f64().unwrap_or(1e-6),
            tie_word_embeddings: v["tie_word_embeddings"].as_bool().unwrap_or(false),
        })
    }

    /// Refuse a model that is not the job's `[model]`, naming the first field that differs.
    pub fn check(&self, job: &ModelConfig, location: &str) -> Result<()> {
        let counts = [
            ("hidden_size", self.hidden_size, job.hidden_size),
            ("num_hidden_layers", self.num_hidden_layers, job.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads, job.num_attention_heads),
            ("num_key_value_heads", self.num_key_value_heads, job.num_key_value_heads),
            ("intermediate_size", self.intermediate_size, job.intermediate_size),
        ];
        for (name, theirs, ours) in counts {
            if theirs != ours {
                return Err(Error::format(location, format!("`{name}` is {theirs}, the job's model.{name} is {ours}")));
            }
        }
        for (name, theirs, ours) in
            [("rope_theta", self.rope_theta, job.rope_theta), ("rms_norm_eps", self.rms_norm_eps, job.rms_norm_eps)]
        {
            if (theirs - ours).abs() > 1e-9 * ours.abs().max(1e-30) {
                return Err(Error::format(location, format!("`{name}` is {theirs}, the job's model.{name} is {ours}")));
            }
        }
        Ok(())
    }
}

/// What an export's `config.json` says beyond the backbone's shape.
pub struct ExportInfo<'a> {
    pub vocab_size: usize,
    pub max_position_embeddings: usize,
    pub bos_token_id: u32,
    pub eos_token_id: u32,
    pub torch_dtype: &'a str,
    /// Our own fields (vocabulary ranges, the latent head, where the tensors of our extra parts
    /// are), under the key `hyworld`.
    pub hyworld: Value,
}

/// `config.json` of an exported backbone as `transformers.LlamaConfig` writes it (rope_theta at
/// the top, which transformers 4 and 5 both read).
pub fn export_config(m: &ModelConfig, info: &ExportInfo<'_>) -> Value {
    json!({
        "architectures": ["LlamaForCausalLM"],
        "model_type": "llama",
        "hidden_size": m.hidden_size,
        "num_hidden_layers": m.num_hidden_layers,
        "num_attention_heads": m.num_attention_heads,
        "num_key_value_heads": m.num_key_value_heads,
        "head_dim": m.hidden_size / m.num_attention_heads.max(1),
        "intermediate_size": m.intermediate_size,
        "hidden_act": "silu",
        "rms_norm_eps": m.rms_norm_eps,
        "rope_theta": m.rope_theta,
        "rope_scaling": null,
        "attention_bias": false,
        "mlp_bias": false,
        "tie_word_embeddings": false,
        "initializer_range": m.initializer_range,
        "vocab_size": info.vocab_size,
        "max_position_embeddings": info.max_position_embeddings,
        "bos_token_id": info.bos_token_id,
        "eos_token_id": info.eos_token_id,
        "torch_dtype": info.torch_dtype,
        "hyworld": info.hyworld,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job() -> ModelConfig {
        ModelConfig {
            hidden_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            intermediate_size: 176,
            rope_theta: 10000.0,
            rms_norm_eps: 1e-5,
            ..ModelConfig::default()
        }
    }

    #[test]
    fn an_export_reads_back_and_matches_and_a_different_field_is_named() {
        let info = ExportInfo {
            vocab_size: 368,
            max_position_embeddings: 256,
            bos_token_id: 1,
            eos_token_id: 2,
            torch_dtype: "float32",
            hyworld: json!({}),
        };
        let text = export_config(&job(), &info).to_string();
        let c = HfConfig::parse(&text, "config.json").unwrap();
        assert_eq!(c.vocab_size, 368);
        c.check(&job(), "config.json").unwrap();
        let other = ModelConfig { intermediate_size: 100, ..job() };
        let e = c.check(&other, "dir/config.json").unwrap_err().to_string();
        assert!(
            e.contains("dir/config.json") && e.contains("`intermediate_size` is 176") && e.contains("is 100"),
            "{e}"
        );
    }

    #[test]
    fn transformers_5_rope_parameters_and_emu3_names_are_read_and_unsupported_parts_refused() {
        let emu3 = r#"{"model_type": "Emu3", "hidden_size": 64, "num_hidden_layers": 2, "num_attention_heads": 4,
            "num_key_value_heads": 2, "intermediate_size": 176, "vocab_size": 500, "rms_norm_eps": 1e-5,
            "rope_parameters": {"rope_theta": 1000000.0, "rope_type": "default"}, "rope_scaling": null}"#;
        let c = HfConfig::parse(emu3, "c").unwrap();
        assert_eq!((c.rope_theta, c.vocab_size, c.tie_word_embeddings), (1e6, 500, false));
        let e = c.check(&job(), "c").unwrap_err().to_string();
        assert!(e.contains("rope_theta"), "{e}");
        for (bad, field) in [
            (emu3.replace("\"Emu3\"", "\"qwen2\""), "model_type"),
            (emu3.replace("\"rope_type\": \"default\"", "\"rope_type\": \"yarn\""), "rope_scaling"),
            (emu3.replace("\"vocab_size\": 500,", "\"vocab_size\": 500, \"attention_bias\": true,"), "attention_bias"),
            (emu3.replace("\"vocab_size\": 500,", "\"vocab_size\": 500, \"hidden_act\": \"gelu\","), "hidden_act"),
            (emu3.replace("\"vocab_size\": 500,", ""), "vocab_size"),
        ] {
            let e = HfConfig::parse(&bad, "c").unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }
}
