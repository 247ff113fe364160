//! The action expert of co-fine-tuning (pi0-style joint attention) and its two heads.
//!
//! The expert is its own decoder tower with the backbone's depth, heads and head_dim at its own
//! width d_e. In layer i its queries attend over `[backbone K/V of layer i ; its own K/V]`:
//! every non-pad backbone column and every expert column. Backbone rows never see expert
//! columns, so the backbone pass does not depend on the expert at all; it runs first and hands
//! its per-layer keys/values over (what a joint attention over the concatenated sequence with
//! the block mask computes, and what lets inference run only the expert per Euler step).
//! No RoPE on expert tokens.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::{Bool, Tensor};

use super::init::Initializer;
use super::layers::{Attention, DecoderLayer, Mlp, RmsNorm};
use super::params::{float_tensor, float_zeros};
use crate::config::SelectionKl;

/// Two linear layers with an activation between them.
#[derive(Module, Debug)]
pub struct TwoLayer<B: Backend> {
    pub fc1: Linear<B>,
    pub fc2: Linear<B>,
}

impl<B: Backend> TwoLayer<B> {
    pub fn new(d_in: usize, hidden: usize, d_out: usize, init: &mut Initializer, device: &B::Device) -> Self {
        TwoLayer { fc1: init.linear(d_in, hidden, true, device), fc2: init.linear(hidden, d_out, true, device) }
    }

    pub fn forward_silu<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        let h = self.fc1.forward(x);
        self.fc2.forward(h.clone() / (h.neg().exp() + 1.0))
    }

    pub fn forward_relu<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        self.fc2.forward(relu(self.fc1.forward(x)))
    }
}

/// Sizes of the expert tower.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExpertDims {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub rms_norm_eps: f64,
    /// Inputs of the state token: history deltas (3 each) + one-hot command (4).
    pub state_dim: usize,
    /// dim(z2), when ẑ2 enters as a token; 0 = no latent token (the ablation).
    pub latent_dim: usize,
}

/// The expert tower: state token (+ ẑ token) + head tokens through per-layer joint attention.
#[derive(Module, Debug)]
pub struct ActionExpert<B: Backend> {
    pub layers: Vec<DecoderLayer<B>>,
    pub norm: RmsNorm<B>,
    /// `[history deltas ; one-hot command]` → the state token.
    pub state_in: TwoLayer<B>,
    /// ẑ2 → the latent token (absent in the ablation).
    pub latent_in: Option<Linear<B>>,
}

impl<B: Backend> ActionExpert<B> {
    pub fn new(dims: &ExpertDims, init: &mut Initializer, device: &B::Device) -> Self {
        let d = dims.hidden_size;
        let layers = (0..dims.num_hidden_layers)
            .map(|_| DecoderLayer {
                self_attn: Attention::with_head_dim(
                    d,
                    dims.num_attention_heads,
                    dims.num_key_value_heads,
                    dims.head_dim,
                    init,
                    device,
                ),
                mlp: Mlp::new(d, dims.intermediate_size, init, device),
                input_layernorm: RmsNorm::new(d, dims.rms_norm_eps, device),
                post_attention_layernorm: RmsNorm::new(d, dims.rms_norm_eps, device),
            })
            .collect();
        ActionExpert {
            layers,
            norm: RmsNorm::new(d, dims.rms_norm_eps, device),
            state_in: TwoLayer::new(dims.state_dim, d, d, init, device),
            latent_in: (dims.latent_dim > 0).then(|| init.linear(dims.latent_dim, d, true, device)),
        }
    }

    /// The prefix tokens [b, 1 or 2, d_e]: the state token, then the ẑ2 token if enabled.
    /// state: [b, state_dim]; z_hat: [b, dim(z2)].
    pub fn prefix(&self, state: Tensor<B, 2>, z_hat: Tensor<B, 2>) -> Tensor<B, 3> {
        let s = self.state_in.forward_silu(state).unsqueeze_dim::<3>(1);
        match &self.latent_in {
            Some(l) => Tensor::cat(vec![s, l.forward(z_hat).unsqueeze_dim::<3>(1)], 1),
            None => s,
        }
    }

    /// Run the tower over `tokens` [b, A, d_e] with the backbone's per-layer keys/values
    /// ([b, kv, S, hd] each); `mask` [b, A, S + A] is true where an expert row must not look
    /// (the backbone's pad columns). Returns the final-normed states [b, A, d_e].
    pub fn forward(
        &self,
        tokens: Tensor<B, 3>,
        backbone_kv: &[(Tensor<B, 4>, Tensor<B, 4>)],
        mask: &Tensor<B, 3, Bool>,
    ) -> Tensor<B, 3> {
        let mut x = tokens;
        for (layer, (kb, vb)) in self.layers.iter().zip(backbone_kv) {
            let h = layer.input_layernorm.forward(x.clone());
            let q = layer.self_attn.queries(h.clone(), None);
            let (ke, ve) = layer.self_attn.keys_values(h, None);
            let k = Tensor::cat(vec![kb.clone(), ke], 2);
            let v = Tensor::cat(vec![vb.clone(), ve], 2);
            x = x.clone() + layer.self_attn.attend_out(q, k, v, mask);
            x = x.clone() + layer.mlp.forward(layer.post_attention_layernorm.forward(x));
        }
        self.norm.forward(x)
    }
}

/// The expert-row mask [b, A, S + A]: true at backbone columns at or beyond each row's length.
pub fn expert_mask<B: Backend>(
    lengths: &[usize],
    backbone_len: usize,
    expert_len: usize,
    device: &B::Device,
) -> Tensor<B, 3, Bool> {
    let total = backbone_len + expert_len;
    let mut blocked = Vec::with_capacity(lengths.len() * expert_len * total);
    for &len in lengths {
        for _ in 0..expert_len {
            blocked.extend((0..total).map(|c| c < backbone_len && c >= len));
        }
    }
    let shape = [lengths.len(), expert_len, total];
    Tensor::<B, 3, Bool>::from_data(burn::tensor::TensorData::new(blocked, shape), device)
}

/// Layer norm without affine parameters (the adaLN output layer's), eps 1e-6.
fn plain_layer_norm<B: Backend>(x: Tensor<B, 3>) -> Tensor<B, 3> {
    let mean = x.clone().mean_dim(2);
    let centered = x - mean;
    let var = centered.clone().powi_scalar(2).mean_dim(2);
    centered / (var + 1e-6).sqrt()
}

/// Flow-matching head: noisy waypoint tokens in, velocity out (DriveVLA-W0's ActionProjector
/// and adaLN FinalLayer).
#[derive(Module, Debug)]
pub struct FlowHead<B: Backend> {
    /// x_τ waypoint (3) → d_e.
    pub action_in: Linear<B>,
    /// Learned position of each waypoint token [steps, d_e].
    pub positions: Param<Tensor<B, 2>>,
    /// [token ; τ embedding] (2 d_e) → d_e, then SiLU, then `time_out`.
    pub time_mix: Linear<B>,
    pub time_out: Linear<B>,
    /// SiLU(τ embedding) → (shift, scale) of the output layer norm.
    pub ada_ln: Linear<B>,
    /// d_e → 3, zero-initialised (the first prediction is v̂ = 0).
    pub out: Linear<B>,
}

impl<B: Backend> FlowHead<B> {
    pub fn new(d: usize, steps: usize, init: &mut Initializer, device: &B::Device) -> Self {
        FlowHead {
            action_in: init.linear(3, d, true, device),
            positions: init.param([steps, d], device),
            time_mix: init.linear(2 * d, d, true, device),
            time_out: init.linear(d, d, true, device),
            ada_ln: init.linear(d, 2 * d, true, device),
            out: Linear {
                weight: Param::from_tensor(float_zeros([d, 3], device)),
                bias: Some(Param::from_tensor(float_zeros([3], device))),
            },
        }
    }

    /// Expert tokens of the noisy trajectory. x_tau: [b, steps, 3]; tau_emb: [b, d_e].
    pub fn tokens(&self, x_tau: Tensor<B, 3>, tau_emb: Tensor<B, 2>) -> Tensor<B, 3> {
        let [b, steps, _] = x_tau.dims();
        let d = tau_emb.dims()[1];
        let o1 = self.action_in.forward(x_tau) + self.positions.val().unsqueeze::<3>();
        let tau = tau_emb.unsqueeze_dim::<3>(1).expand([b, steps, d]);
        let o2 = self.time_mix.forward(Tensor::cat(vec![o1, tau], 2));
        self.time_out.forward(o2.clone() / (o2.neg().exp() + 1.0))
    }

    /// v̂ [b, steps, 3] from the expert's states at the waypoint tokens [b, steps, d_e].
    pub fn velocity(&self, states: Tensor<B, 3>, tau_emb: Tensor<B, 2>) -> Tensor<B, 3> {
        let d = tau_emb.dims()[1];
        let cond = self.ada_ln.forward(tau_emb.clone() / (tau_emb.neg().exp() + 1.0)).unsqueeze_dim::<3>(1);
        let [b, _, _] = cond.dims();
        let shift = cond.clone().slice([0..b, 0..1, 0..d]);
        let scale = cond.slice([0..b, 0..1, d..2 * d]);
        self.out.forward(plain_layer_norm(states) * (scale + 1.0) + shift)
    }
}

/// A pre-norm transformer block over anchor tokens: self-attention, optional cross-attention
/// to the expert's states, SwiGLU MLP.
#[derive(Module, Debug)]
pub struct AnchorBlock<B: Backend> {
    pub self_attn: Attention<B>,
    pub cross_attn: Option<Attention<B>>,
    pub mlp: Mlp<B>,
    pub self_norm: RmsNorm<B>,
    pub cross_norm: Option<RmsNorm<B>>,
    pub mlp_norm: RmsNorm<B>,
}

impl<B: Backend> AnchorBlock<B> {
    fn new(d: usize, heads: usize, cross: bool, eps: f64, init: &mut Initializer, device: &B::Device) -> Self {
        AnchorBlock {
            self_attn: Attention::new(d, heads, heads, init, device),
            cross_attn: cross.then(|| Attention::new(d, heads, heads, init, device)),
            mlp: Mlp::new(d, 2 * d, init, device),
            self_norm: RmsNorm::new(d, eps, device),
            cross_norm: cross.then(|| RmsNorm::new(d, eps, device)),
            mlp_norm: RmsNorm::new(d, eps, device),
        }
    }

    /// x: [b, K, d]; memory: [b, M, d] (used by a decoder block).
    fn forward(&self, x: Tensor<B, 3>, memory: Option<&Tensor<B, 3>>) -> Tensor<B, 3> {
        let k = x.dims()[1];
        let device = x.device();
        let h = self.self_norm.forward(x.clone());
        let (kk, vv) = self.self_attn.keys_values(h.clone(), None);
        let q = self.self_attn.queries(h, None);
        let open = no_mask::<B>(k, k, &device);
        let mut x = x + self.self_attn.attend_out(q, kk, vv, &open);
        if let (Some(attn), Some(norm), Some(mem)) = (&self.cross_attn, &self.cross_norm, memory) {
            let q = attn.queries(norm.forward(x.clone()), None);
            let (km, vm) = attn.keys_values(mem.clone(), None);
            let open = no_mask::<B>(k, mem.dims()[1], &device);
            x = x.clone() + attn.attend_out(q, km, vm, &open);
        }
        x.clone() + self.mlp.forward(self.mlp_norm.forward(x))
    }
}

fn no_mask<B: Backend>(rows: usize, cols: usize, device: &B::Device) -> Tensor<B, 3, Bool> {
    Tensor::<B, 3, Bool>::from_data(burn::tensor::TensorData::new(vec![false; rows * cols], [1, rows, cols]), device)
}

/// NeRF-style encoding of anchor coordinates: per value x = pose / `scale`,
/// `[sin(2^l π x), cos(2^l π x)]`, l = 0 … L−1 → `[K, steps·3·2L]` (host-side; the anchors are
/// data, not parameters). On raw metres (`scale` 1) even the lowest frequency has a 2 m period,
/// and every period divides 2 m: two anchors whose coordinates differ by whole multiples of 2 m
/// get the same code. NeRF scales its inputs into [-1, 1] first, where the lowest (sin, cos)
/// pair is one-to-one.
pub fn anchor_encoding(poses: &[f32], k: usize, frequencies: usize, scale: f64) -> Vec<f32> {
    let per = poses.len() / k.max(1);
    let mut out = Vec::with_capacity(k * per * 2 * frequencies);
    for anchor in poses.chunks(per) {
        for &pose in anchor {
            let x = pose as f64 / scale;
            for l in 0..frequencies {
                let a = (2f64.powi(l as i32) * std::f64::consts::PI * x) as f32;
                out.push(a.sin());
            }
            for l in 0..frequencies {
                let a = (2f64.powi(l as i32) * std::f64::consts::PI * x) as f32;
                out.push(a.cos());
            }
        }
    }
    out
}

/// Selection head (Hydra-MDP style): learnable query tokens in the expert, anchors encoded by
/// PE → MLP → encoder, a decoder reading the expert's final states, one logit per anchor.
#[derive(Module, Debug)]
pub struct SelectionHead<B: Backend> {
    /// Query tokens fed to the expert [M, d_e].
    pub queries: Param<Tensor<B, 2>>,
    pub anchor_in: TwoLayer<B>,
    pub encoder: Vec<AnchorBlock<B>>,
    pub decoder: Vec<AnchorBlock<B>>,
    pub score: TwoLayer<B>,
}

/// Sizes of the selection head.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SelectionDims {
    pub queries: usize,
    pub heads: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    /// Width of the anchor encoding (steps · 3 · 2L).
    pub encoding_dim: usize,
}

impl<B: Backend> SelectionHead<B> {
    pub fn new(d: usize, dims: &SelectionDims, eps: f64, init: &mut Initializer, device: &B::Device) -> Self {
        // Query tokens ~ N(0, 1/d_e), as DriveVLA-W0's Q-Former.
        let queries = Param::from_tensor(float_tensor(
            init.normal_std(dims.queries * d, 1.0 / (d as f64).sqrt()),
            [dims.queries, d],
            device,
        ));
        SelectionHead {
            queries,
            anchor_in: TwoLayer::new(dims.encoding_dim, d, d, init, device),
            encoder: (0..dims.encoder_layers)
                .map(|_| AnchorBlock::new(d, dims.heads, false, eps, init, device))
                .collect(),
            decoder: (0..dims.decoder_layers)
                .map(|_| AnchorBlock::new(d, dims.heads, true, eps, init, device))
                .collect(),
            score: TwoLayer::new(d, d, 1, init, device),
        }
    }

    /// The query tokens for a batch of `b`: [b, M, d_e].
    pub fn query_tokens(&self, b: usize) -> Tensor<B, 3> {
        let [m, d] = self.queries.val().dims();
        self.queries.val().unsqueeze::<3>().expand([b, m, d])
    }

    /// One logit per anchor [b, K]. encoding: [K, enc] (from [`anchor_encoding`]);
    /// memory: the expert's final states [b, A, d_e].
    pub fn logits(&self, encoding: Tensor<B, 2>, memory: Tensor<B, 3>) -> Tensor<B, 2> {
        let [b, _, d] = memory.dims();
        // The encoder sees only the anchors: once for the batch.
        let mut x = self.anchor_in.forward_relu(encoding).unsqueeze::<3>();
        for block in &self.encoder {
            x = block.forward(x, None);
        }
        let k = x.dims()[1];
        let mut x = x.expand([b, k, d]);
        for block in &self.decoder {
            x = block.forward(x, Some(&memory));
        }
        self.score.forward_relu(x).reshape([b, k])
    }
}

/// Σ over rows of KL(p ‖ q) (or the symmetric ½[KL(q ‖ p) + KL(p ‖ q)]) from log-probabilities
/// [b, K]: p the prediction, q the target.
pub fn selection_kl<B: Backend>(log_p: Tensor<B, 2>, log_q: Tensor<B, 2>, kind: SelectionKl) -> Tensor<B, 1> {
    let pred_gt = (log_p.clone().exp() * (log_p.clone() - log_q.clone())).sum();
    match kind {
        SelectionKl::PredGt => pred_gt,
        SelectionKl::Symmetric => (pred_gt + (log_q.clone().exp() * (log_q - log_p)).sum()) * 0.5,
    }
}

#[cfg(test)]
mod tests {
    use super::anchor_encoding;

    #[test]
    fn raw_metre_anchor_encoding_aliases_whole_multiples_of_two_metres_and_scaling_separates_them() {
        // Two one-pose "anchors" (x, y, heading) whose x differs by 6 m.
        let poses = [10.0f32, 1.5, 0.1, 16.0, 1.5, 0.1];
        let raw = anchor_encoding(&poses, 2, 10, 1.0);
        let (a, b) = raw.split_at(raw.len() / 2);
        // (The angles reach 2⁹π·16 ≈ 2.6e4 rad, rounded to f32 before the sine: ~1e-3 apart.)
        assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 2e-3), "raw metres: {a:?} vs {b:?}");
        let scaled = anchor_encoding(&poses, 2, 10, 64.0);
        let (a, b) = scaled.split_at(scaled.len() / 2);
        assert!(a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max) > 0.1, "{a:?} vs {b:?}");
        // Scaling is a change of units: 64 m at scale 64 encodes as 1 m at scale 1.
        assert_eq!(anchor_encoding(&[64.0], 1, 3, 64.0), anchor_encoding(&[1.0], 1, 3, 1.0));
    }
}
