//! Building blocks of the Llama-style backbone: RMSNorm, rotate-half RoPE, grouped-query
//! attention, the SwiGLU MLP and one decoder block.
//!
//! Field names are the HF Llama names so that parameter paths (`self_attn.q_proj.weight`, …)
//! come out of a module walk exactly as HF checkpoints spell them.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::backend::Backend;
use burn::tensor::{Bool, Tensor};

use super::init::Initializer;
use super::kernels::{self, matmul, softmax};
use super::params::{float_tensor, float_zeros};

/// Value written into masked attention logits before the softmax.
const MASKED_LOGIT: f32 = -1.0e9;

/// Root-mean-square norm: `x / sqrt(mean(x²) + eps) * weight`.
#[derive(Module, Debug)]
pub struct RmsNorm<B: Backend> {
    pub weight: Param<Tensor<B, 1>>,
    eps: f64,
}

impl<B: Backend> RmsNorm<B> {
    pub fn new(dim: usize, eps: f64, device: &B::Device) -> Self {
        RmsNorm { weight: Param::from_tensor(float_zeros::<B, 1>([dim], device) + 1.0), eps }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        // x: [..., dim]
        kernels::rms_norm(x, self.weight.val(), self.eps)
    }
}

/// Rotary position embedding in the HF "rotate half" convention (what Llama/Emu3 weights
/// expect): dims `i` and `i + head_dim/2` form a pair. burn's own RoPE pairs interleaved dims,
/// which would silently scramble HF checkpoints, hence this implementation.
#[derive(Clone, Debug)]
pub struct RotaryHalf<B: Backend> {
    cos: Tensor<B, 4>,
    sin: Tensor<B, 4>,
}

impl<B: Backend> RotaryHalf<B> {
    /// Tables for `positions` (one per sequence slot, shared by the batch).
    pub fn new(positions: &[usize], head_dim: usize, theta: f64, device: &B::Device) -> Self {
        let half = head_dim / 2;
        let mut cos = Vec::with_capacity(positions.len() * head_dim);
        let mut sin = Vec::with_capacity(positions.len() * head_dim);
        for &p in positions {
            // cos/sin repeat over the two halves: [f_0 … f_{half−1}, f_0 … f_{half−1}].
            for _ in 0..2 {
                for i in 0..half {
                    let inv_freq = theta.powf(-(2.0 * i as f64) / head_dim as f64);
                    let angle = p as f64 * inv_freq;
                    cos.push(angle.cos() as f32);
                    sin.push(angle.sin() as f32);
                }
            }
        }
        let shape = [1, 1, positions.len(), head_dim];
        RotaryHalf { cos: float_tensor(cos, shape, device), sin: float_tensor(sin, shape, device) }
    }

    /// Tables for positions `0..len`.
    pub fn sequential(len: usize, head_dim: usize, theta: f64, device: &B::Device) -> Self {
        let positions: Vec<usize> = (0..len).collect();
        Self::new(&positions, head_dim, theta, device)
    }

    /// x: [batch, heads, seq, head_dim]
    pub fn apply(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        kernels::rotate_half(x, &self.cos, &self.sin)
    }
}

/// `linear` applied to every token of x: [b, s, d_in] → [b, s, d_out], as one 2-D matmul.
///
/// burn's `Linear` on a 3-D input is a batched matmul against the broadcast weight, whose
/// backward computes the weight gradient per batch element ([b, d_in, d_out]) and then sums
/// over b; flattening the tokens gives one [d_in, b·s] × [b·s, d_out] product instead.
pub fn token_linear<B: Backend>(linear: &Linear<B>, x: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, s, d] = x.dims();
    let y = kernels::linear(linear, x.reshape([b * s, d]));
    let out = y.dims()[1];
    y.reshape([b, s, out])
}

/// Causal mask for `len` positions: `true` where a query must not see a key (the future).
pub fn causal_mask<B: Backend>(len: usize, device: &B::Device) -> Tensor<B, 2, Bool> {
    // burn's tril_mask is true strictly above the diagonal, i.e. exactly the blocked entries.
    Tensor::<B, 2, Bool>::tril_mask([len, len], 0, device)
}

/// Multi-head self-attention with grouped key/value heads.
#[derive(Module, Debug)]
pub struct Attention<B: Backend> {
    pub q_proj: Linear<B>,
    pub k_proj: Linear<B>,
    pub v_proj: Linear<B>,
    pub o_proj: Linear<B>,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl<B: Backend> Attention<B> {
    pub fn new(d: usize, heads: usize, kv_heads: usize, init: &mut Initializer, device: &B::Device) -> Self {
        Self::with_head_dim(d, heads, kv_heads, d / heads, init, device)
    }

    /// Heads of `head_dim` over a residual stream of width `d` (the action expert shares the
    /// backbone's heads and head_dim at its own width).
    pub fn with_head_dim(
        d: usize,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        init: &mut Initializer,
        device: &B::Device,
    ) -> Self {
        Attention {
            q_proj: init.linear(d, heads * head_dim, false, device),
            k_proj: init.linear(d, kv_heads * head_dim, false, device),
            v_proj: init.linear(d, kv_heads * head_dim, false, device),
            o_proj: init.linear(heads * head_dim, d, false, device),
            num_heads: heads,
            num_kv_heads: kv_heads,
            head_dim,
        }
    }

    /// Queries [b, h, s, hd] of x: [b, s, d], rotated when `rope` is given.
    pub fn queries(&self, x: Tensor<B, 3>, rope: Option<&RotaryHalf<B>>) -> Tensor<B, 4> {
        let [b, s, _] = x.dims();
        let q = token_linear(&self.q_proj, x).reshape([b, s, self.num_heads, self.head_dim]).swap_dims(1, 2);
        match rope {
            Some(r) => r.apply(q),
            None => q,
        }
    }

    /// Keys and values [b, kv, s, hd] of x: [b, s, d] (keys rotated when `rope` is given),
    /// before the grouped heads are repeated.
    pub fn keys_values(&self, x: Tensor<B, 3>, rope: Option<&RotaryHalf<B>>) -> (Tensor<B, 4>, Tensor<B, 4>) {
        let [b, s, _] = x.dims();
        let (kv, hd) = (self.num_kv_heads, self.head_dim);
        let k = token_linear(&self.k_proj, x.clone()).reshape([b, s, kv, hd]).swap_dims(1, 2);
        let v = token_linear(&self.v_proj, x).reshape([b, s, kv, hd]).swap_dims(1, 2);
        match rope {
            Some(r) => (r.apply(k), v),
            None => (k, v),
        }
    }

    /// Attention of `q` over grouped `k`/`v`, projected back: [b, h, sq, hd] → [b, sq, d].
    /// mask: [b or 1, sq, sk], true = blocked.
    pub fn attend_out(
        &self,
        q: Tensor<B, 4>,
        k: Tensor<B, 4>,
        v: Tensor<B, 4>,
        mask: &Tensor<B, 3, Bool>,
    ) -> Tensor<B, 3> {
        let [b, h, sq, hd] = q.dims();
        let groups = self.num_heads / self.num_kv_heads;
        // [b, h, sq, hd]: the flash kernels where `HYWORLD_ATTENTION` chose them (cuda only; they
        // read the grouped k/v in place), else the explicit form over repeated heads.
        let out = match kernels::flash_attention(q, k, v, mask) {
            Ok(out) => out,
            Err((q, k, v)) => attend(q, repeat_kv(k, groups), repeat_kv(v, groups), mask),
        };
        token_linear(&self.o_proj, out.swap_dims(1, 2).reshape([b, sq, h * hd]))
    }

    /// Self-attention of x: [batch, seq, d]; mask: [seq, seq], true = blocked. Also returns
    /// this layer's keys and values (rotated, grouped) for towers that attend to them.
    pub fn forward_kv(
        &self,
        x: Tensor<B, 3>,
        rope: &RotaryHalf<B>,
        mask: &Tensor<B, 2, Bool>,
    ) -> (Tensor<B, 3>, Tensor<B, 4>, Tensor<B, 4>) {
        let q = self.queries(x.clone(), Some(rope));
        let (k, v) = self.keys_values(x, Some(rope));
        (self.attend_out(q, k.clone(), v.clone(), &mask.clone().unsqueeze::<3>()), k, v)
    }

    /// Self-attention of x: [batch, seq, d]; mask: [seq, seq], true = blocked.
    pub fn forward(&self, x: Tensor<B, 3>, rope: &RotaryHalf<B>, mask: &Tensor<B, 2, Bool>) -> Tensor<B, 3> {
        self.forward_kv(x, rope, mask).0
    }
}

/// Scaled dot-product attention; q: [b, h, sq, hd], k/v: [b, h, sk, hd], mask: [b or 1, sq, sk].
///
/// burn 0.21 has no fused attention backward, so this is the explicit form. The scale goes on
/// q (hd× fewer elements than the scores), and the mask is added as a constant bias rather than
/// filled in: the backward of an add passes the gradient through, where `mask_fill` costs one
/// more pass over the b × h × sq × sk scores. A masked logit is the score plus a large negative
/// constant, whose exp is exactly zero, so a masked key still contributes exactly nothing
/// (changing a later token leaves earlier outputs bit-identical).
pub fn attend<B: Backend>(
    q: Tensor<B, 4>,
    k: Tensor<B, 4>,
    v: Tensor<B, 4>,
    mask: &Tensor<B, 3, Bool>,
) -> Tensor<B, 4> {
    let hd = q.dims()[3];
    let scale = 1.0 / (hd as f64).sqrt();
    // `Bool::float` takes the device's default float type (process-global), not q's.
    let bias = mask.clone().float();
    let bias = if bias.dtype() == q.dtype() { bias } else { bias.cast(q.dtype()) };
    let bias = bias.mul_scalar(MASKED_LOGIT).unsqueeze_dim::<4>(1); // [b or 1, 1, sq, sk]
    let scores = matmul(q * scale, k.swap_dims(2, 3)) + bias; // [b, h, sq, sk]
    matmul(softmax(scores), v)
}

/// Repeat each key/value head `groups` times: [b, kv, s, hd] → [b, kv·groups, s, hd].
pub fn repeat_kv<B: Backend>(x: Tensor<B, 4>, groups: usize) -> Tensor<B, 4> {
    if groups == 1 {
        return x;
    }
    let [b, kv, s, hd] = x.dims();
    x.unsqueeze_dim::<5>(2).expand([b, kv, groups, s, hd]).reshape([b, kv * groups, s, hd])
}

/// SwiGLU feed-forward: `down(silu(gate(x)) * up(x))`.
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    pub gate_proj: Linear<B>,
    pub up_proj: Linear<B>,
    pub down_proj: Linear<B>,
}

impl<B: Backend> Mlp<B> {
    pub fn new(d: usize, inner: usize, init: &mut Initializer, device: &B::Device) -> Self {
        Mlp {
            gate_proj: init.linear(d, inner, false, device),
            up_proj: init.linear(d, inner, false, device),
            down_proj: init.linear(inner, d, false, device),
        }
    }

    pub fn forward(&self, x: Tensor<B, 3>) -> Tensor<B, 3> {
        let gate = token_linear(&self.gate_proj, x.clone());
        token_linear(&self.down_proj, kernels::swiglu(gate, token_linear(&self.up_proj, x)))
    }
}

/// One pre-norm decoder block.
#[derive(Module, Debug)]
pub struct DecoderLayer<B: Backend> {
    pub self_attn: Attention<B>,
    pub mlp: Mlp<B>,
    pub input_layernorm: RmsNorm<B>,
    pub post_attention_layernorm: RmsNorm<B>,
}

impl<B: Backend> DecoderLayer<B> {
    pub fn forward(&self, x: Tensor<B, 3>, rope: &RotaryHalf<B>, mask: &Tensor<B, 2, Bool>) -> Tensor<B, 3> {
        self.forward_kv(x, rope, mask).0
    }

    /// The block's output and its attention keys/values ([b, kv, s, hd], keys rotated).
    pub fn forward_kv(
        &self,
        x: Tensor<B, 3>,
        rope: &RotaryHalf<B>,
        mask: &Tensor<B, 2, Bool>,
    ) -> (Tensor<B, 3>, Tensor<B, 4>, Tensor<B, 4>) {
        // x: [batch, seq, d]
        let (attn, k, v) = self.self_attn.forward_kv(self.input_layernorm.forward(x.clone()), rope, mask);
        let x = x + attn;
        (x.clone() + self.mlp.forward(self.post_attention_layernorm.forward(x)), k, v)
    }
}
