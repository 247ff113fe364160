//! Per-layer activation checkpointing of the backbone (`train.activation_checkpointing =
//! "layer"`), in pre-training and co-fine-tuning: the forward runs the decoder layers without an autodiff graph and keeps only each
//! layer's input; the backward re-runs one layer at a time under autodiff, from its kept input
//! as a leaf, and backpropagates the gradient of its output through it. Activation memory is
//! then the layers' inputs plus one layer's graph, not every layer's graph.
//!
//! The parts are separate graphs differentiated one after another at the loop's level, not a
//! backward nested inside another (burn 0.21's autodiff client locks every graph while it
//! cleans one up, so a backward inside a custom node's backward deadlocks). Each part computes
//! exactly the operations of the whole graph, and the gradient handed to a part enters as
//! `Σ y ⊙ g`, whose gradient with respect to y is g exactly, so the gradients are the whole
//! graph's bit for bit (`stages::pretrain::tests`).

use burn::module::{AutodiffModule, Param};
use burn::optim::GradientsParams;
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Int, Tensor};

use super::layers::{RotaryHalf, causal_mask};
use super::params::{float_zeros, gradients_in_order_of_parts};
use super::vla::{BackboneContext, VlaModel};
use super::world_model::{LlamaModel, WorldModel, rows_at};

/// The gradients of `loss_of(hidden)` with respect to every parameter of `model` (walk order,
/// flattened, as [`super::params::gradients_in_order`] gives them), where `hidden` is the
/// model's final hidden states of `input_ids`, recomputing each layer in the backward; and what
/// `loss_of` returns beside the loss.
pub fn checkpointed_gradients<B: AutodiffBackend, T>(
    model: &WorldModel<B>,
    input_ids: Tensor<B, 2, Int>,
    query_mask: Tensor<B, 2>,
    loss_of: impl FnOnce(Tensor<B, 3>) -> (Tensor<B, 1>, T),
) -> (Vec<Tensor<B::InnerBackend, 1>>, T) {
    let stack = Stack {
        llama: &model.model,
        latent_query: &model.latent_query,
        rope_theta: model.rope_theta,
        head_dim: model.head_dim,
    };
    stack.gradients(model, input_ids, query_mask, false, |last, _no_kv| loss_of(model.model.norm.forward(last)))
}

/// The co-fine-tuning model's gradients with its backbone layers recomputed in the backward:
/// `loss_of` gets the backbone's context (ẑ2 from the final hidden state at Q, every layer's
/// keys/values) built from the kept layer outputs as leaves; the action expert, which attends
/// to those keys/values, keeps its graph (its tokens are few). What the expert's gradient
/// sends into a layer's keys/values enters that layer's recomputed backward as `Σ k ⊙ g_k`.
pub fn checkpointed_vla_gradients<B: AutodiffBackend, T>(
    model: &VlaModel<B>,
    input_ids: Tensor<B, 2, Int>,
    query_mask: Tensor<B, 2>,
    q_positions: Tensor<B, 1, Int>,
    lengths: Vec<usize>,
    loss_of: impl FnOnce(BackboneContext<B>) -> (Tensor<B, 1>, T),
) -> (Vec<Tensor<B::InnerBackend, 1>>, T) {
    let s = input_ids.dims()[1];
    let stack = Stack {
        llama: &model.model,
        latent_query: &model.latent_query,
        rope_theta: model.rope_theta,
        head_dim: model.head_dim,
    };
    stack.gradients(model, input_ids, query_mask, true, |last, kv| {
        let z_hat = model.latent_head.forward(rows_at(model.model.norm.forward(last), q_positions));
        loss_of(BackboneContext { z_hat, kv, lengths, seq_len: s })
    })
}

/// A decoder stack, its Q embedding and its RoPE, as both models hold them.
struct Stack<'a, B: AutodiffBackend> {
    llama: &'a LlamaModel<B>,
    latent_query: &'a Param<Tensor<B, 1>>,
    rope_theta: f64,
    head_dim: usize,
}

impl<B: AutodiffBackend> Stack<'_, B> {
    /// The gradients of every parameter of `module` (which holds the stack) of
    /// `loss_of(last layer's output, every layer's keys/values)`, each layer recomputed; the
    /// keys/values are kept (and handed over) only with `keep_kv`.
    fn gradients<M: AutodiffModule<B>, T>(
        &self,
        module: &M,
        input_ids: Tensor<B, 2, Int>,
        query_mask: Tensor<B, 2>,
        keep_kv: bool,
        loss_of: impl FnOnce(Tensor<B, 3>, Vec<(Tensor<B, 4>, Tensor<B, 4>)>) -> (Tensor<B, 1>, T),
    ) -> (Vec<Tensor<B::InnerBackend, 1>>, T) {
        let (s, device) = (input_ids.dims()[1], input_ids.device());
        // The first layer's input, in a graph of its own (the embedding and the latent query).
        let first = self.llama.input(input_ids, query_mask, self.latent_query);
        // The layers without a graph, keeping each one's input and keys/values.
        let rope = RotaryHalf::<B::InnerBackend>::sequential(s, self.head_dim, self.rope_theta, &device);
        let mask = causal_mask::<B::InnerBackend>(s, &device);
        let mut inputs = Vec::with_capacity(self.llama.layers.len());
        let mut kv = Vec::with_capacity(self.llama.layers.len());
        let mut x = first.clone().inner();
        for layer in &self.llama.layers {
            inputs.push(x.clone());
            let (out, k, v) = layer.valid().forward_kv(x, &rope, &mask);
            if keep_kv {
                kv.push((Tensor::<B, 4>::from_inner(k).require_grad(), Tensor::<B, 4>::from_inner(v).require_grad()));
            }
            x = out;
        }
        drop((rope, mask));
        // The loss, from the last layer's output and the keys/values as leaves.
        let last = Tensor::<B, 3>::from_inner(x).require_grad();
        let dims = last.dims();
        let (loss, extra) = loss_of(last.clone(), kv.clone());
        let grads = loss.backward();
        let mut g = last.grad(&grads).unwrap_or_else(|| float_zeros(dims, &device));
        // Only the keys/values something used have a gradient (none in pre-training).
        let mut kv_grads: Vec<_> = kv.iter().map(|(k, v)| (k.grad(&grads), v.grad(&grads))).collect();
        kv_grads.resize_with(self.llama.layers.len(), || (None, None));
        drop(kv);
        let mut parts = vec![GradientsParams::from_grads(grads, module)];
        // Back through the layers, one recomputed at a time.
        let rope = RotaryHalf::<B>::sequential(s, self.head_dim, self.rope_theta, &device);
        let mask = causal_mask::<B>(s, &device);
        for ((layer, x), (gk, gv)) in self.llama.layers.iter().zip(inputs).zip(kv_grads).rev() {
            let x = Tensor::<B, 3>::from_inner(x).require_grad();
            let (y, k, v) = layer.forward_kv(x.clone(), &rope, &mask);
            let mut seed = (y * Tensor::from_inner(g)).sum();
            if let Some(gk) = gk {
                seed = seed + (k * Tensor::from_inner(gk)).sum();
            }
            if let Some(gv) = gv {
                seed = seed + (v * Tensor::from_inner(gv)).sum();
            }
            let grads = seed.backward();
            g = x.grad(&grads).unwrap_or_else(|| float_zeros(dims, &device));
            parts.push(GradientsParams::from_grads(grads, layer));
        }
        let grads = (first * Tensor::from_inner(g)).sum().backward();
        parts.push(GradientsParams::from_grads(grads, module));
        (gradients_in_order_of_parts::<B, _>(module, &parts), extra)
    }
}
