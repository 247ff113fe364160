//! Per-layer activation checkpointing of the world model (`train.activation_checkpointing =
//! "layer"`): the forward runs the decoder layers without an autodiff graph and keeps only each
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

use burn::module::AutodiffModule;
use burn::optim::GradientsParams;
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Int, Tensor};

use super::params::gradients_in_order_of_parts;
use super::world_model::WorldModel;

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
    let [_, s] = input_ids.dims();
    let device = input_ids.device();
    let llama = &model.model;
    // The first layer's input, in a graph of its own (the embedding and the latent query).
    let first = llama.input(input_ids, query_mask, &model.latent_query);
    // The layers without a graph, keeping each one's input.
    let (rope, mask) = model.layer_context::<B::InnerBackend>(s, &device);
    let mut inputs = Vec::with_capacity(llama.layers.len());
    let mut x = first.clone().inner();
    for layer in &llama.layers {
        inputs.push(x.clone());
        x = layer.valid().forward(x, &rope, &mask);
    }
    drop((rope, mask));
    // The final norm and the loss, from the last layer's output as a leaf.
    let last = Tensor::<B, 3>::from_inner(x).require_grad();
    let dims = last.dims();
    let (loss, extra) = loss_of(llama.norm.forward(last.clone()));
    let grads = loss.backward();
    let leaf_grad =
        |x: &Tensor<B, 3>, grads: &B::Gradients| x.grad(grads).unwrap_or_else(|| Tensor::zeros(dims, &device));
    let mut g = leaf_grad(&last, &grads);
    let mut parts = vec![GradientsParams::from_grads(grads, model)];
    // Back through the layers, one recomputed at a time.
    let (rope, mask) = model.layer_context::<B>(s, &device);
    for (layer, x) in llama.layers.iter().zip(inputs).rev() {
        let x = Tensor::<B, 3>::from_inner(x).require_grad();
        let y = layer.forward(x.clone(), &rope, &mask);
        let grads = (y * Tensor::from_inner(g)).sum().backward();
        g = leaf_grad(&x, &grads);
        parts.push(GradientsParams::from_grads(grads, layer));
    }
    let grads = (first * Tensor::from_inner(g)).sum().backward();
    parts.push(GradientsParams::from_grads(grads, model));
    (gradients_in_order_of_parts::<B, _>(model, &parts), extra)
}
