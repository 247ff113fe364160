//! The HyWorldVLA world model: a Llama-style causal backbone over the shared L/V/A vocabulary,
//! an untied LM head, the learnable latent query Q and the latent head that predicts ẑ2.
//!
//! Parameter paths equal HF Llama names (`model.layers.{i}.self_attn.q_proj.weight`, …) plus
//! `latent_query` and `latent_head.fc{1,2}.{weight,bias}`.

use burn::module::{Module, Param};
use burn::nn::{Embedding, Linear};
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

use super::init::Initializer;
use super::kernels;
use super::layers::{Attention, DecoderLayer, Mlp, RmsNorm, RotaryHalf, causal_mask, token_linear};
use crate::config::ModelConfig;

/// Sizes the model is built from (the model config plus the data-derived dimensions).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorldModelDims {
    pub model: ModelConfig,
    pub vocab_size: usize,
    pub latent_dim: usize,
}

impl WorldModelDims {
    /// Parameters of the world model (without building it): the embedding, the layers, the final
    /// norm, the LM head, the latent query and the latent head.
    pub fn parameter_count(&self) -> usize {
        self.backbone_parameter_count() + self.model.hidden_size * self.vocab_size
    }

    /// [`WorldModelDims::parameter_count`] without the LM head (what co-fine-tuning keeps).
    pub fn backbone_parameter_count(&self) -> usize {
        let m = &self.model;
        let (d, hd, lh) = (m.hidden_size, m.head_dim(), m.latent_hidden_size);
        let layer = attention_parameters(d, m.num_attention_heads, m.num_key_value_heads, hd)
            + 3 * d * m.intermediate_size
            + 2 * d;
        self.vocab_size * d
            + m.num_hidden_layers * layer
            + d
            + d
            + (d * lh + lh)
            + (lh * self.latent_dim + self.latent_dim)
    }

    /// The largest parameter: the embedding or the LM head (V × d), else a layer's MLP matrix.
    pub fn largest_parameter(&self) -> usize {
        let m = &self.model;
        (self.vocab_size * m.hidden_size).max(m.hidden_size * m.intermediate_size)
    }
}

/// Weights of one attention block (no biases): q and o of `heads`, k and v of `kv_heads`.
pub fn attention_parameters(d: usize, heads: usize, kv_heads: usize, head_dim: usize) -> usize {
    2 * d * heads * head_dim + 2 * d * kv_heads * head_dim
}

/// The decoder stack (HF's `model.` prefix).
#[derive(Module, Debug)]
pub struct LlamaModel<B: Backend> {
    pub embed_tokens: Embedding<B>,
    pub layers: Vec<DecoderLayer<B>>,
    pub norm: RmsNorm<B>,
}

impl<B: Backend> LlamaModel<B> {
    /// The first layer's input [b, s, d]: the token embeddings, with `latent_query` at the Q
    /// positions (query_mask 1.0).
    pub fn input(
        &self,
        input_ids: Tensor<B, 2, Int>,
        query_mask: Tensor<B, 2>,
        latent_query: &Param<Tensor<B, 1>>,
    ) -> Tensor<B, 3> {
        let embedded = kernels::embedding(&self.embed_tokens, input_ids); // [b, s, d]
        let qm = query_mask.unsqueeze_dim::<3>(2); // [b, s, 1]
        let query = latent_query.val().unsqueeze::<3>(); // [1, 1, d]
        embedded * (qm.clone().neg() + 1.0) + qm * query
    }

    /// Final hidden states [b, s, d] and every layer's keys/values ([b, kv, s, hd], keys
    /// rotated) of a causal pass; Q positions (query_mask 1.0) take `latent_query` as input.
    pub fn forward(
        &self,
        input_ids: Tensor<B, 2, Int>,
        query_mask: Tensor<B, 2>,
        latent_query: &Param<Tensor<B, 1>>,
        rope_theta: f64,
        head_dim: usize,
    ) -> (Tensor<B, 3>, Vec<(Tensor<B, 4>, Tensor<B, 4>)>) {
        let [_, s] = input_ids.dims();
        let device = input_ids.device();
        let mut x = self.input(input_ids, query_mask, latent_query);
        let rope = RotaryHalf::sequential(s, head_dim, rope_theta, &device);
        let mask = causal_mask::<B>(s, &device);
        let mut kv = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (out, k, v) = layer.forward_kv(x, &rope, &mask);
            x = out;
            kv.push((k, v));
        }
        (self.norm.forward(x), kv)
    }
}

/// Rows `positions[i]` of every batch element: hidden [b, s, d] → [b, d].
pub fn rows_at<B: Backend>(hidden: Tensor<B, 3>, positions: Tensor<B, 1, Int>) -> Tensor<B, 2> {
    let [b, s, d] = hidden.dims();
    let device = hidden.device();
    let offsets = Tensor::<B, 1, Int>::arange(0..b as i64, &device) * s as i64;
    hidden.reshape([b * s, d]).select(0, offsets + positions)
}

/// MLP d → hidden → dim(z2) with exact (erf) GELU.
#[derive(Module, Debug)]
pub struct LatentHead<B: Backend> {
    pub fc1: Linear<B>,
    pub fc2: Linear<B>,
}

impl<B: Backend> LatentHead<B> {
    pub fn forward(&self, h: Tensor<B, 2>) -> Tensor<B, 2> {
        self.fc2.forward(gelu(self.fc1.forward(h)))
    }
}

/// Exact GELU, x·Φ(x) = x·(1 + erf(x/√2))/2, composed from `erf` so its backward is exact
/// too (burn 0.21's fused `gelu` backward is off by ~1e-3 relative on an f64 backend).
fn gelu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    x.clone() * ((x / std::f64::consts::SQRT_2).erf() + 1.0) * 0.5
}

/// Backbone + LM head + latent query + latent head.
#[derive(Module, Debug)]
pub struct WorldModel<B: Backend> {
    pub model: LlamaModel<B>,
    pub lm_head: Linear<B>,
    pub latent_query: Param<Tensor<B, 1>>,
    pub latent_head: LatentHead<B>,
    pub(super) rope_theta: f64,
    pub(super) head_dim: usize,
}

impl<B: Backend> WorldModel<B> {
    /// A freshly initialised model; the same `seed` gives the same weights on every backend.
    pub fn new(dims: &WorldModelDims, seed: u64, device: &B::Device) -> Self {
        let c = &dims.model;
        let d = c.hidden_size;
        let mut init = Initializer::new(seed, c.initializer_range);
        let embed_tokens = init.embedding(dims.vocab_size, d, device);
        let layers = (0..c.num_hidden_layers)
            .map(|_| DecoderLayer {
                self_attn: Attention::new(d, c.num_attention_heads, c.num_key_value_heads, &mut init, device),
                mlp: Mlp::new(d, c.intermediate_size, &mut init, device),
                input_layernorm: RmsNorm::new(d, c.rms_norm_eps, device),
                post_attention_layernorm: RmsNorm::new(d, c.rms_norm_eps, device),
            })
            .collect();
        let norm = RmsNorm::new(d, c.rms_norm_eps, device);
        let lm_head = init.linear(d, dims.vocab_size, false, device);
        let latent_query = init.param([d], device);
        let latent_head = LatentHead {
            fc1: init.linear(d, c.latent_hidden_size, true, device),
            fc2: init.linear(c.latent_hidden_size, dims.latent_dim, true, device),
        };
        WorldModel {
            model: LlamaModel { embed_tokens, layers, norm },
            lm_head,
            latent_query,
            latent_head,
            rope_theta: c.rope_theta,
            head_dim: c.head_dim(),
        }
    }

    /// Final hidden states (after the last RMSNorm), causal attention.
    ///
    /// input_ids: [batch, seq]; query_mask: [batch, seq], 1.0 where the token is Q (its input
    /// embedding is replaced by `latent_query`), else 0.0. Returns [batch, seq, d].
    pub fn hidden_states(&self, input_ids: Tensor<B, 2, Int>, query_mask: Tensor<B, 2>) -> Tensor<B, 3> {
        self.model.forward(input_ids, query_mask, &self.latent_query, self.rope_theta, self.head_dim).0
    }

    /// Next-token logits: [batch, seq, d] → [batch, seq, vocab].
    pub fn logits(&self, hidden: Tensor<B, 3>) -> Tensor<B, 3> {
        token_linear(&self.lm_head, hidden)
    }

    /// ẑ2 from the hidden state at Q. hidden: [batch, seq, d]; q_positions: [batch].
    pub fn latent(&self, hidden: Tensor<B, 3>, q_positions: Tensor<B, 1, Int>) -> Tensor<B, 2> {
        self.latent_head.forward(rows_at(hidden, q_positions))
    }

    /// Split into its parts (co-fine-tuning keeps all but the LM head).
    pub fn into_parts(self) -> (LlamaModel<B>, Linear<B>, Param<Tensor<B, 1>>, LatentHead<B>) {
        (self.model, self.lm_head, self.latent_query, self.latent_head)
    }
}
