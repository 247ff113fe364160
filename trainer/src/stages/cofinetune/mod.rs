//! Co-fine-tuning (SPEC §1, §3, `docs/cofinetune.md`): the pre-trained backbone on the history
//! plus the pi0-style action expert, trained by flow matching or trajectory selection + λ3 ×
//! the latent MSE; the selection head's anchors, the policy's plans and their NAVSIM-style
//! evaluation.
//!
//! Trajectories are 8 future poses at 2 Hz in the current ego frame.

pub mod anchors;
pub mod eval;
pub mod objective;
pub mod policy;
pub mod predict;

pub use objective::CofinetuneObjective;

use self::eval::PLANNERS;
use self::policy::{Policy, SceneData};
use self::predict::{ScenePrediction, predict_scenes};
use super::{EvalRequest, Evaluation};
use crate::Result;
use crate::checkpoint::CheckpointData;
use crate::config::{ActionHead, JobConfig};
use crate::data::Progress;
use crate::data::pipeline::HISTORY_DELTAS;
use crate::model::vla::VlaDims;
use crate::model::world_model::WorldModelDims;
use crate::plan::{ModelShape, Tower};

/// The logged terms: the head's action loss (flow MSE or selection KL) and the latent MSE.
pub const TERMS: &[&str] = &["action_loss", "latent_mse"];

/// How a co-fine-tuning run went.
pub fn summary(cfg: &JobConfig, first: &dyn Fn(&str) -> f64, last: &dyn Fn(&str) -> f64) -> String {
    format!(
        "{:?} head: action loss {:.4} -> {:.4}, latent_mse {:.4}",
        cfg.cofinetune.head,
        first("action_loss"),
        last("action_loss"),
        last("latent_mse")
    )
}

/// The co-fine-tuning model as the memory plan sees it: the backbone over the history (at most
/// `data.seq_len` tokens: the plan takes that bound) and the expert over its prefix and head
/// tokens, attending to both; no LM head.
pub fn model_shape(cfg: &JobConfig) -> ModelShape {
    let world = WorldModelDims {
        model: cfg.model.clone(),
        vocab_size: cfg.tokens.vocab_size() as usize,
        latent_dim: cfg.data.latent_dim(),
    };
    let steps = (cfg.data.future_seconds * cfg.data.hz).round() as usize;
    let c = &cfg.cofinetune;
    let dims = VlaDims::new(world.clone(), c, HISTORY_DELTAS, steps, c.num_anchors);
    let s = cfg.data.seq_len;
    let head_tokens = if c.head == ActionHead::Selection { c.selection_queries } else { steps };
    let expert_tokens = dims.prefix_len() + head_tokens;
    let e = &dims.expert;
    let expert = Tower {
        name: "action expert",
        layers: e.num_hidden_layers,
        hidden: e.hidden_size,
        intermediate: e.intermediate_size,
        heads: e.num_attention_heads,
        kv_heads: e.num_key_value_heads,
        head_dim: e.head_dim,
        tokens: expert_tokens,
        keys: s + expert_tokens,
        recomputed: false,
        kept_per_token: 0,
    };
    // Checkpointed, the backbone keeps each layer's keys and values too: the expert reads them.
    let m = &cfg.model;
    let backbone =
        Tower { kept_per_token: 2 * m.num_key_value_heads * m.head_dim(), ..super::pretrain::backbone_tower(cfg, s) };
    ModelShape {
        parameters: dims.parameter_count(),
        largest_parameter: world.largest_parameter(),
        towers: vec![backbone, expert],
        logits_vocab: 0,
        logits_tokens: 0,
    }
}

/// `hyworld eval` of a co-fine-tuned policy: NC, DAC, TTC, C, EP and PDMS on the held-out
/// scenes (or `--scene`s), clean or corrupted, next to the three baselines.
pub fn evaluate(data: &CheckpointData, url: &str, request: &EvalRequest, progress: Progress<'_>) -> Result<Evaluation> {
    let policy = Policy::from_checkpoint(data, url, &request.overrides)?;
    let indices = policy.scenes_or_held_out(&request.scenes)?;
    let scenes = SceneData::of(&policy)?;
    let corruption = request.corrupt.as_deref().map(str::parse).transpose()?;
    let (scores, per_scene) =
        policy.evaluate(&scenes, &indices, corruption, &mut |d, t| progress("evaluate scenes", d, t))?;
    let corrupt = request.corrupt.as_deref();
    let mut table = vec![
        format!("{} scenes, corruption: {}", indices.len(), corrupt.unwrap_or("none")),
        format!("{:<18} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7}", "planner", "NC", "DAC", "TTC", "C", "EP", "PDMS"),
    ];
    for s in &scores {
        let m = &s.mean;
        table.push(format!(
            "{:<18} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>7.4}",
            s.planner, m.nc, m.dac, m.ttc, m.c, m.ep, m.pdms
        ));
    }
    debug_assert_eq!(scores.len(), PLANNERS.len());
    Ok(Evaluation {
        table,
        summary: serde_json::json!({ "checkpoint": url, "corruption": corrupt, "scores": scores }),
        per_scene: Some(serde_json::to_value(&per_scene).map_err(|e| crate::Error::Invalid(e.to_string()))?),
    })
}

/// `hyworld predict`: the plans of a co-fine-tuned checkpoint on its held-out scenes (or
/// `scenes`), and a JSON summary (mean ADE against the log, the constant-velocity baseline's).
pub fn predict_checkpoint(
    url: &str,
    scenes: &[usize],
    overrides: &[String],
) -> Result<(Vec<ScenePrediction>, serde_json::Value)> {
    let policy = Policy::load(url, overrides)?;
    let indices = policy.scenes_or_held_out(scenes)?;
    let predictions = predict_scenes(
        &policy.objective,
        &policy.model,
        &policy.dataset,
        &indices,
        policy.cfg.train.micro_batch,
        &Default::default(),
    )?;
    let n = predictions.len() as f64;
    let summary = serde_json::json!({
        "checkpoint": url,
        "head": format!("{:?}", policy.objective.dims.head).to_lowercase(),
        "scenes": predictions.len(),
        "ade_m": predictions.iter().map(|p| p.ade).sum::<f64>() / n,
        "ade_constant_velocity_m": predictions.iter().map(|p| p.ade_constant_velocity).sum::<f64>() / n,
        "first_trajectory": predictions.first().map(|p| &p.predicted),
    });
    Ok((predictions, summary))
}
