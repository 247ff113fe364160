//! The co-fine-tuning model: the pre-trained backbone (without its LM head: the CE loss is off
//! in this stage), latent query and latent head, plus the action expert and its head.
//!
//! Parameter names keep the backbone's HF names (`model.layers.{i}…`, `latent_query`,
//! `latent_head.…`), so a pre-training checkpoint fills them as they are; the new parts are
//! `action_expert.…`, `flow_head.…` or `selection_head.…`.

use burn::module::{Module, Param};
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

use super::action_expert::{ActionExpert, ExpertDims, FlowHead, SelectionDims, SelectionHead, expert_mask};
use super::init::Initializer;
use super::world_model::{LatentHead, LlamaModel, WorldModel, WorldModelDims, attention_parameters, rows_at};
use crate::config::{ActionHead, CofinetuneConfig};

/// Everything the co-fine-tuning model is built from (stored in its checkpoints).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VlaDims {
    pub world: WorldModelDims,
    pub expert: ExpertDims,
    pub head: ActionHead,
    /// Future waypoints per trajectory (8 at 2 Hz over 4 s).
    pub action_steps: usize,
    /// Anchors of the selection head (0 for the flow head).
    pub num_anchors: usize,
    pub selection: Option<SelectionDims>,
}

impl VlaDims {
    /// From the job's co-fine-tuning section and the data-derived sizes.
    pub fn new(
        world: WorldModelDims,
        cfg: &CofinetuneConfig,
        history_steps: usize,
        action_steps: usize,
        num_anchors: usize,
    ) -> Self {
        let m = &world.model;
        let expert = ExpertDims {
            hidden_size: cfg.expert_hidden_size,
            intermediate_size: cfg.expert_intermediate_size,
            num_hidden_layers: m.num_hidden_layers,
            num_attention_heads: m.num_attention_heads,
            num_key_value_heads: m.num_key_value_heads,
            head_dim: m.head_dim(),
            rms_norm_eps: m.rms_norm_eps,
            state_dim: 3 * history_steps + 4,
            latent_dim: if cfg.latent_token { world.latent_dim } else { 0 },
        };
        let selection = (cfg.head == ActionHead::Selection).then_some(SelectionDims {
            queries: cfg.selection_queries,
            heads: cfg.selection_heads,
            encoder_layers: cfg.selection_encoder_layers,
            decoder_layers: cfg.selection_decoder_layers,
            encoding_dim: action_steps * 3 * 2 * cfg.pe_frequencies,
        });
        VlaDims {
            world,
            expert,
            head: cfg.head,
            action_steps,
            num_anchors: if cfg.head == ActionHead::Selection { num_anchors } else { 0 },
            selection,
        }
    }

    /// Tokens before the head's tokens in the expert (state, then ẑ2 if enabled).
    pub fn prefix_len(&self) -> usize {
        1 + usize::from(self.expert.latent_dim > 0)
    }

    /// The JSON stored as a checkpoint's model config.
    pub fn to_json(&self) -> String {
        serde_json::json!({ "architectures": ["HyWorldVLACofinetune"], "cofinetune": self }).to_string()
    }

    /// Read what [`VlaDims::to_json`] wrote; `None` when the JSON is another model's.
    pub fn from_json(text: &str) -> Option<Self> {
        let v: serde_json::Value = serde_json::from_str(text).ok()?;
        serde_json::from_value(v.get("cofinetune")?.clone()).ok()
    }
}

/// What the backbone pass leaves for the expert.
pub struct BackboneContext<B: Backend> {
    /// ẑ2 at Q [b, dim(z2)].
    pub z_hat: Tensor<B, 2>,
    /// Per layer keys/values [b, kv, S, hd].
    pub kv: Vec<(Tensor<B, 4>, Tensor<B, 4>)>,
    /// Real (non-pad) backbone tokens per row.
    pub lengths: Vec<usize>,
    pub seq_len: usize,
}

impl VlaDims {
    /// Parameters of the co-fine-tuning model (without building it): the backbone without its
    /// LM head, the expert tower and the head.
    pub fn parameter_count(&self) -> usize {
        let e = &self.expert;
        let d = e.hidden_size;
        let layer = attention_parameters(d, e.num_attention_heads, e.num_key_value_heads, e.head_dim)
            + 3 * d * e.intermediate_size
            + 2 * d;
        let tower = e.num_hidden_layers * layer
            + d
            + (e.state_dim * d + d + d * d + d)
            + if e.latent_dim > 0 { e.latent_dim * d + d } else { 0 };
        let head = match &self.selection {
            None => {
                (3 * d + d) + self.action_steps * d + (2 * d * d + d) + (d * d + d) + (2 * d * d + 2 * d) + (3 * d + 3)
            }
            Some(s) => {
                let block = |cross: bool| 4 * d * d + 6 * d * d + 2 * d + if cross { 4 * d * d + d } else { 0 };
                s.queries * d
                    + (s.encoding_dim * d + d + d * d + d)
                    + s.encoder_layers * block(false)
                    + s.decoder_layers * block(true)
                    + (d * d + d + d + 1)
            }
        };
        self.world.backbone_parameter_count() + tower + head
    }
}

/// Backbone + latent head + action expert + one head.
#[derive(Module, Debug)]
pub struct VlaModel<B: Backend> {
    pub model: LlamaModel<B>,
    pub latent_query: Param<Tensor<B, 1>>,
    pub latent_head: LatentHead<B>,
    pub action_expert: ActionExpert<B>,
    pub flow_head: Option<FlowHead<B>>,
    pub selection_head: Option<SelectionHead<B>>,
    pub(super) rope_theta: f64,
    pub(super) head_dim: usize,
}

impl<B: Backend> VlaModel<B> {
    /// Fresh weights: the backbone exactly as pre-training would initialise it from `seed`,
    /// the expert and head from their own stream.
    pub fn new(dims: &VlaDims, seed: u64, device: &B::Device) -> Self {
        let (model, _lm_head, latent_query, latent_head) = WorldModel::<B>::new(&dims.world, seed, device).into_parts();
        let mut init = Initializer::derived(seed, "init-action-expert", dims.world.model.initializer_range);
        let d = dims.expert.hidden_size;
        let action_expert = ActionExpert::new(&dims.expert, &mut init, device);
        let flow_head = (dims.head == ActionHead::Flow).then(|| FlowHead::new(d, dims.action_steps, &mut init, device));
        let selection_head =
            dims.selection.as_ref().map(|s| SelectionHead::new(d, s, dims.expert.rms_norm_eps, &mut init, device));
        VlaModel {
            model,
            latent_query,
            latent_head,
            action_expert,
            flow_head,
            selection_head,
            rope_theta: dims.world.model.rope_theta,
            head_dim: dims.world.model.head_dim(),
        }
    }

    /// The backbone over the history `[bos] L1 V1 A1 L2 V2 Q` (right-padded).
    pub fn backbone(
        &self,
        input_ids: Tensor<B, 2, Int>,
        query_mask: Tensor<B, 2>,
        q_positions: Tensor<B, 1, Int>,
        lengths: Vec<usize>,
    ) -> BackboneContext<B> {
        let seq_len = input_ids.dims()[1];
        let (hidden, kv) =
            self.model.forward(input_ids, query_mask, &self.latent_query, self.rope_theta, self.head_dim);
        let z_hat = self.latent_head.forward(rows_at(hidden, q_positions));
        BackboneContext { z_hat, kv, lengths, seq_len }
    }

    /// The expert's final states [b, A, d_e] for head tokens [b, A − prefix, d_e].
    /// state: [b, state_dim].
    pub fn expert_states(
        &self,
        ctx: &BackboneContext<B>,
        state: Tensor<B, 2>,
        head_tokens: Tensor<B, 3>,
    ) -> Tensor<B, 3> {
        let tokens = Tensor::cat(vec![self.action_expert.prefix(state, ctx.z_hat.clone()), head_tokens], 1);
        let a = tokens.dims()[1];
        let mask = expert_mask::<B>(&ctx.lengths, ctx.seq_len, a, &tokens.device());
        self.action_expert.forward(tokens, &ctx.kv, &mask)
    }

    /// Flow head: v̂ [b, steps, 3] at x_τ [b, steps, 3] with τ embeddings [b, d_e].
    pub fn velocity(
        &self,
        ctx: &BackboneContext<B>,
        state: Tensor<B, 2>,
        x_tau: Tensor<B, 3>,
        tau_emb: Tensor<B, 2>,
    ) -> Tensor<B, 3> {
        let head = self.flow_head.as_ref().expect("a flow-head model");
        let steps = x_tau.dims()[1];
        let states = self.expert_states(ctx, state, head.tokens(x_tau, tau_emb.clone()));
        let [b, a, d] = states.dims();
        head.velocity(states.slice([0..b, a - steps..a, 0..d]), tau_emb)
    }

    /// Selection head: one logit per anchor [b, K]; encoding: [K, enc].
    pub fn anchor_logits(&self, ctx: &BackboneContext<B>, state: Tensor<B, 2>, encoding: Tensor<B, 2>) -> Tensor<B, 2> {
        let head = self.selection_head.as_ref().expect("a selection-head model");
        let b = state.dims()[0];
        let states = self.expert_states(ctx, state, head.query_tokens(b));
        head.logits(encoding, states)
    }
}
