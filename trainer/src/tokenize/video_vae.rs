//! The video VAE of the `vae` stage (SPEC §3, after VideoVAE+ `AutoencoderKL2plus1D_1dcnn`):
//! it supplies the latent target z2 ∈ R^{c′ × T/4 × H/8 × W/8} that the world model predicts
//! at Q.
//!
//! * Spatial encoder (2+1D): 3D convolutions with kernel (1,3,3), each followed by a
//!   zero-initialised residual temporal conv (3,1,1); GroupNorm + SiLU; three stride-(1,2,2)
//!   downsamples (8× spatial, full temporal length) → 2c′ moments of z1 ∈ R^{c′ × T × H/8 × W/8}.
//! * Temporal encoder: 3D ResNet blocks with kernel (3,3,3) and two stride-(2,1,1) convs
//!   (4× temporal) → 2c′ moments of the z2 posterior, on which the KL is taken.
//! * Decoder: the mirror image — temporal up 4× (nearest + conv) to z1, then spatial up 8×.
//! * Text guidance: in every block, cross-attention from visual patch tokens (one per spatial
//!   location and frame, LayerNorm'd, as queries) to text embeddings (keys and values), with pad
//!   positions masked; the output projection starts at zero, so every block starts as the
//!   identity. The text is the scene's command words and the clip's description, through the
//!   project's word tokenizer into a learned embedding table (+ learned positions) inside the
//!   VAE: Flan-T5 (the paper's text encoder) cannot be downloaded here.
//! * [`PatchDiscriminator`]: a 3-layer 3D PatchGAN (stride-2 convs, LeakyReLU 0.2) for the
//!   hinge GAN term.
//!
//! Differences from VideoVAE+ (kept small on purpose, the tiny config must train on a CPU): one
//! res-block per level, no mid-block self-attention, zero (not replicate) temporal padding,
//! `channels`·[1, 2, 2] widths. Weights are drawn from the job seed on the host like every other
//! module, so the same seed gives the same VAE on every backend.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv3d, Conv3dConfig};
use burn::nn::{Embedding, GroupNorm, GroupNormConfig, LayerNorm, LayerNormConfig, Linear, PaddingConfig3d};
use burn::tensor::activation::{leaky_relu, silu, softmax};
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

use crate::model::init::Initializer;
use crate::model::params::{float_tensor, float_zeros, int_tensor};

/// Text id of padding (word ids are the word tokenizer's ids + 1).
pub const TEXT_PAD: u32 = 0;
/// log σ² of both posteriors is clamped to this range (as SD's DiagonalGaussian).
const LOGVAR_RANGE: (f32, f32) = (-30.0, 20.0);
/// Logit written at masked (pad) text positions before the softmax.
const MASKED_LOGIT: f32 = -1.0e9;

/// Sizes of the VAE.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VideoVaeDims {
    /// Width c of the spatial encoder's first level (levels are c·[1, 2, 2]).
    pub channels: usize,
    /// Width of the temporal encoder and decoder.
    pub temporal_channels: usize,
    /// c′: channels of z1 and z2.
    pub latent_channels: usize,
    /// Width of the text embeddings (keys and values of the cross-attention).
    pub text_dim: usize,
    /// Heads of every cross-attention.
    pub text_heads: usize,
    /// Rows of the text embedding table (pad + the word vocabulary).
    pub text_vocab: usize,
    /// Text positions (longer texts are cut).
    pub text_len: usize,
    /// Width of the discriminator's first layer (then ×2, ×4).
    pub disc_channels: usize,
}

impl VideoVaeDims {
    fn widths(&self) -> [usize; 3] {
        [self.channels, 2 * self.channels, 2 * self.channels]
    }
}

/// GroupNorm groups: the largest of 8, 4, 2, 1 that divides `c`.
fn groups(c: usize) -> usize {
    [8, 4, 2, 1].into_iter().find(|g| c % g == 0).unwrap_or(1)
}

fn group_norm<B: Backend>(c: usize, device: &B::Device) -> GroupNorm<B> {
    GroupNormConfig::new(groups(c), c).init(device)
}

/// A conv with weights N(0, gain²/fan_in) from `init` (zero when `gain` is 0), padding k/2.
fn conv<B: Backend>(
    init: &mut Initializer,
    c_in: usize,
    c_out: usize,
    k: [usize; 3],
    stride: [usize; 3],
    gain: f64,
    device: &B::Device,
) -> Conv3d<B> {
    let mut c = Conv3dConfig::new([c_in, c_out], k)
        .with_stride(stride)
        .with_padding(PaddingConfig3d::Explicit(k[0] / 2, k[1] / 2, k[2] / 2))
        .init::<B>(device);
    let n = c_out * c_in * k.iter().product::<usize>();
    let std = gain * (1.0 / (c_in * k.iter().product::<usize>()) as f64).sqrt();
    let w = if gain == 0.0 { vec![0.0; n] } else { init.normal_std(n, std) };
    c.weight = Param::from_tensor(float_tensor(w, [c_out, c_in, k[0], k[1], k[2]], device));
    c.bias = Some(Param::from_tensor(float_zeros([c_out], device)));
    c
}

/// A linear layer N(0, gain²/d_in) (zero when `gain` is 0), bias zero.
fn linear<B: Backend>(init: &mut Initializer, d_in: usize, d_out: usize, gain: f64, device: &B::Device) -> Linear<B> {
    let w =
        if gain == 0.0 { vec![0.0; d_in * d_out] } else { init.normal_std(d_in * d_out, gain / (d_in as f64).sqrt()) };
    Linear {
        weight: Param::from_tensor(float_tensor(w, [d_in, d_out], device)),
        bias: Some(Param::from_tensor(float_zeros([d_out], device))),
    }
}

const SPATIAL: [usize; 3] = [1, 3, 3];
const FULL: [usize; 3] = [3, 3, 3];
const ONE: [usize; 3] = [1, 1, 1];

/// Nearest up-sampling of x [b, c, t, h, w] by `factor` (t, h, w), in two steps of at most 5
/// dims (burn-ndarray stops at 6).
fn upsample<B: Backend>(x: Tensor<B, 5>, factor: [usize; 3]) -> Tensor<B, 5> {
    let [b, c, t, h, w] = x.dims();
    let [ft, fh, fw] = factor;
    let x = if ft == 1 {
        x
    } else {
        x.reshape([b * c, t, 1, h * w]).expand([b * c, t, ft, h * w]).reshape([b, c, t * ft, h, w])
    };
    if fh == 1 && fw == 1 {
        return x;
    }
    let t = t * ft;
    x.reshape([b * c * t, h, 1, w, 1]).expand([b * c * t, h, fh, w, fw]).reshape([b, c, t, h * fh, w * fw])
}

/// Zero padding of `before` and `after` positions along `dim`.
fn pad_dim<B: Backend>(x: Tensor<B, 5>, dim: usize, before: usize, after: usize) -> Tensor<B, 5> {
    if before == 0 && after == 0 {
        return x;
    }
    let mut parts = Vec::with_capacity(3);
    let zeros = |n: usize| {
        let mut shape = x.dims();
        shape[dim] = n;
        Tensor::<B, 5>::zeros(shape, &x.device())
    };
    if before > 0 {
        parts.push(zeros(before));
    }
    let tail = (after > 0).then(|| zeros(after));
    parts.push(x);
    parts.extend(tail);
    Tensor::cat(parts, dim)
}

/// Elements `start, start + stride, …` (`count` of them) along `dim`, stride 1 or 2 — without
/// stepped slicing (whose backward burn 0.21 lacks): a stride-2 dim is split into (L/2, 2) and
/// one phase is taken.
fn take<B: Backend>(x: Tensor<B, 5>, dim: usize, start: usize, count: usize, stride: usize) -> Tensor<B, 5> {
    let dims = x.dims();
    let full = |d: [usize; 5]| d.map(|n| 0..n);
    if stride == 1 {
        let mut r = full(dims);
        r[dim] = start..start + count;
        return x.slice(r);
    }
    assert_eq!(stride, 2, "strides 1 and 2 only");
    let x = if dims[dim] % 2 == 1 { pad_dim(x, dim, 0, 1) } else { x };
    let dims = x.dims();
    let mut split = [0usize; 6];
    let mut ranges: [std::ops::Range<usize>; 6] = std::array::from_fn(|_| 0..0);
    for i in 0..6 {
        let (n, r) = match i.cmp(&dim) {
            std::cmp::Ordering::Less => (dims[i], 0..dims[i]),
            std::cmp::Ordering::Equal => (dims[dim] / 2, start / 2..start / 2 + count),
            std::cmp::Ordering::Greater if i == dim + 1 => (2, start % 2..start % 2 + 1),
            std::cmp::Ordering::Greater => (dims[i - 1], 0..dims[i - 1]),
        };
        split[i] = n;
        ranges[i] = r;
    }
    let mut out = dims;
    out[dim] = count;
    x.reshape(split).slice(ranges).reshape(out)
}

/// The im2col matrix of x [b, c_in, t, h, w] for a kernel `k` with `stride` (1 or 2) and zero
/// `pad`: [b, c_in·kt·kh·kw, t′·h′·w′] (rows c_in-major, then kernel offsets), and (t′, h′, w′).
pub fn im2col<B: Backend>(
    x: Tensor<B, 5>,
    k: [usize; 3],
    stride: [usize; 3],
    pad: [usize; 3],
) -> (Tensor<B, 3>, [usize; 3]) {
    let mut x = x;
    for d in 0..3 {
        x = pad_dim(x, d + 2, pad[d], pad[d]);
    }
    let [b, c_in, tp, hp, wp] = x.dims();
    let s = stride;
    let out = [(tp - k[0]) / s[0] + 1, (hp - k[1]) / s[1] + 1, (wp - k[2]) / s[2] + 1];
    let p = out.iter().product::<usize>();
    let mut cols = Vec::with_capacity(k.iter().product());
    for dt in 0..k[0] {
        let xt = take(x.clone(), 2, dt, out[0], s[0]);
        for dy in 0..k[1] {
            let xy = take(xt.clone(), 3, dy, out[1], s[1]);
            for dx in 0..k[2] {
                cols.push(take(xy.clone(), 4, dx, out[2], s[2]).reshape([b, c_in, 1, p]));
            }
        }
    }
    let n = k.iter().product::<usize>();
    let cols = if n == 1 { cols.remove(0) } else { Tensor::cat(cols, 2) }.reshape([b, c_in * n, p]);
    (cols, out)
}

/// Explicit padding of a conv built by this module.
pub fn conv_padding<B: Backend>(conv: &Conv3d<B>) -> [usize; 3] {
    match conv.padding {
        PaddingConfig3d::Explicit(a, b, c) => [a, b, c],
        _ => [0, 0, 0],
    }
}

/// A 3D convolution as im2col + one matmul (burn-ndarray's direct conv3d loops, and their
/// backward above all, are far slower at these sizes). Same weights and semantics as
/// `Conv3d::forward` with explicit padding and strides 1 or 2.
fn conv3d<B: Backend>(conv: &Conv3d<B>, x: Tensor<B, 5>) -> Tensor<B, 5> {
    // x: [b, c_in, t, h, w]; weight: [c_out, c_in, kt, kh, kw]
    let weight = conv.weight.val();
    let [c_out, c_in, kt, kh, kw] = weight.dims();
    let b = x.dims()[0];
    let (cols, out) = im2col(x, [kt, kh, kw], conv.stride, conv_padding(conv));
    let n = kt * kh * kw;
    let w = weight.reshape([1, c_out, c_in * n]).expand([b, c_out, c_in * n]);
    let mut y = w.matmul(cols); // [b, c_out, p]
    if let Some(bias) = &conv.bias {
        y = y + bias.val().reshape([1, c_out, 1]);
    }
    y.reshape([b, c_out, out[0], out[1], out[2]])
}

/// A residual block: GroupNorm → SiLU → conv, twice. Spatial blocks (2+1D) use (1,3,3) convs,
/// each followed by a zero-initialised residual temporal conv (3,1,1); temporal-stage blocks
/// use full (3,3,3) convs.
#[derive(Module, Debug)]
pub struct ResBlock<B: Backend> {
    pub norm1: GroupNorm<B>,
    pub conv1: Conv3d<B>,
    pub temporal1: Option<Conv3d<B>>,
    pub norm2: GroupNorm<B>,
    pub conv2: Conv3d<B>,
    pub temporal2: Option<Conv3d<B>>,
    /// 1×1×1 projection when the width changes.
    pub skip: Option<Conv3d<B>>,
}

impl<B: Backend> ResBlock<B> {
    fn new(init: &mut Initializer, c_in: usize, c_out: usize, spatial: bool, device: &B::Device) -> Self {
        let k = if spatial { SPATIAL } else { FULL };
        let temporal = |init: &mut Initializer| spatial.then(|| conv(init, c_out, c_out, [3, 1, 1], ONE, 0.0, device));
        ResBlock {
            norm1: group_norm(c_in, device),
            conv1: conv(init, c_in, c_out, k, ONE, 1.0, device),
            temporal1: temporal(init),
            norm2: group_norm(c_out, device),
            conv2: conv(init, c_out, c_out, k, ONE, 1.0, device),
            temporal2: temporal(init),
            skip: (c_in != c_out).then(|| conv(init, c_in, c_out, ONE, ONE, 1.0, device)),
        }
    }

    pub fn forward(&self, x: Tensor<B, 5>) -> Tensor<B, 5> {
        // x: [b, c_in, t, h, w]
        let mut h = conv3d(&self.conv1, silu(self.norm1.forward(x.clone())));
        if let Some(t) = &self.temporal1 {
            h = h.clone() + conv3d(t, h);
        }
        h = conv3d(&self.conv2, silu(self.norm2.forward(h)));
        if let Some(t) = &self.temporal2 {
            h = h.clone() + conv3d(t, h);
        }
        let skip = match &self.skip {
            Some(s) => conv3d(s, x),
            None => x,
        };
        skip + h
    }
}

/// Text embeddings and their pad mask, shared by every cross-attention of one forward pass.
#[derive(Clone, Debug)]
pub struct TextContext<B: Backend> {
    /// [b, L, text_dim]
    pub embeddings: Tensor<B, 3>,
    /// [b, 1, 1, L]: 0 at words, a large negative logit at pad positions.
    pub mask_bias: Tensor<B, 4>,
}

/// Cross-attention from visual patch tokens (queries) to the text (keys and values), added back
/// residually; the zero-initialised output projection makes it start as the identity.
#[derive(Module, Debug)]
pub struct TextCrossAttention<B: Backend> {
    pub norm: LayerNorm<B>,
    pub to_q: Linear<B>,
    pub to_k: Linear<B>,
    pub to_v: Linear<B>,
    pub to_out: Linear<B>,
    heads: usize,
}

impl<B: Backend> TextCrossAttention<B> {
    fn new(init: &mut Initializer, c: usize, dims: &VideoVaeDims, device: &B::Device) -> Self {
        let inner = dims.text_dim;
        TextCrossAttention {
            norm: LayerNormConfig::new(c).init(device),
            to_q: linear(init, c, inner, 1.0, device),
            to_k: linear(init, dims.text_dim, inner, 1.0, device),
            to_v: linear(init, dims.text_dim, inner, 1.0, device),
            to_out: linear(init, inner, c, 0.0, device),
            heads: dims.text_heads,
        }
    }

    pub fn forward(&self, x: Tensor<B, 5>, text: &TextContext<B>) -> Tensor<B, 5> {
        // x: [b, c, t, h, w] → tokens [b, n = t·h·w, c]; text: [b, L, d]
        let [b, c, t, h, w] = x.dims();
        let n = t * h * w;
        let tokens = x.clone().permute([0, 2, 3, 4, 1]).reshape([b, n, c]);
        let l = text.embeddings.dims()[1];
        let inner = self.to_q.weight.dims()[1];
        let hd = inner / self.heads;
        let split = |y: Tensor<B, 3>, len: usize| y.reshape([b, len, self.heads, hd]).swap_dims(1, 2);
        let q = split(self.to_q.forward(self.norm.forward(tokens)), n); // [b, heads, n, hd]
        let k = split(self.to_k.forward(text.embeddings.clone()), l); // [b, heads, L, hd]
        let v = split(self.to_v.forward(text.embeddings.clone()), l);
        let scores = q.matmul(k.swap_dims(2, 3)) / (hd as f64).sqrt() + text.mask_bias.clone(); // [b, heads, n, L]
        let out = softmax(scores, 3).matmul(v).swap_dims(1, 2).reshape([b, n, inner]);
        let out = self.to_out.forward(out).reshape([b, t, h, w, c]).permute([0, 4, 1, 2, 3]);
        x + out
    }
}

/// Word ids → embeddings (+ learned positions).
#[derive(Module, Debug)]
pub struct TextEncoder<B: Backend> {
    pub embed_tokens: Embedding<B>,
    /// [text_len, text_dim]
    pub positions: Param<Tensor<B, 2>>,
}

/// A spatial (2+1D) encoder level or the temporal encoder's stages: block, text, resample.
#[derive(Module, Debug)]
pub struct Level<B: Backend> {
    pub block: ResBlock<B>,
    pub text: TextCrossAttention<B>,
    pub resample: Conv3d<B>,
}

/// Video → z1 moments (8× spatial down).
#[derive(Module, Debug)]
pub struct SpatialEncoder<B: Backend> {
    pub conv_in: Conv3d<B>,
    pub levels: Vec<Level<B>>,
    pub mid: ResBlock<B>,
    pub mid_text: TextCrossAttention<B>,
    pub norm_out: GroupNorm<B>,
    pub conv_out: Conv3d<B>,
}

/// z1 → z2 moments (4× temporal down).
#[derive(Module, Debug)]
pub struct TemporalEncoder<B: Backend> {
    pub conv_in: Conv3d<B>,
    pub levels: Vec<Level<B>>,
    pub norm_out: GroupNorm<B>,
    pub conv_out: Conv3d<B>,
}

/// z2 → z1 (4× temporal up).
#[derive(Module, Debug)]
pub struct TemporalDecoder<B: Backend> {
    pub conv_in: Conv3d<B>,
    pub levels: Vec<Level<B>>,
    pub norm_out: GroupNorm<B>,
    pub conv_out: Conv3d<B>,
}

/// z1 → video (8× spatial up).
#[derive(Module, Debug)]
pub struct SpatialDecoder<B: Backend> {
    pub conv_in: Conv3d<B>,
    pub mid: ResBlock<B>,
    pub mid_text: TextCrossAttention<B>,
    pub levels: Vec<Level<B>>,
    pub norm_out: GroupNorm<B>,
    pub conv_out: Conv3d<B>,
}

/// The VAE (the discriminator is a separate module, [`PatchDiscriminator`]).
#[derive(Module, Debug)]
pub struct VideoVae<B: Backend> {
    pub text_encoder: TextEncoder<B>,
    pub spatial_encoder: SpatialEncoder<B>,
    pub temporal_encoder: TemporalEncoder<B>,
    pub temporal_decoder: TemporalDecoder<B>,
    pub spatial_decoder: SpatialDecoder<B>,
}

/// A diagonal Gaussian posterior: mean and log σ², each [b, c′, t, h, w].
#[derive(Clone, Debug)]
pub struct Posterior<B: Backend> {
    pub mean: Tensor<B, 5>,
    pub logvar: Tensor<B, 5>,
}

impl<B: Backend> Posterior<B> {
    fn from_moments(moments: Tensor<B, 5>) -> Self {
        let [b, c2, t, h, w] = moments.dims();
        let c = c2 / 2;
        let mean = moments.clone().slice([0..b, 0..c, 0..t, 0..h, 0..w]);
        let logvar = moments.slice([0..b, c..c2, 0..t, 0..h, 0..w]).clamp(LOGVAR_RANGE.0, LOGVAR_RANGE.1);
        Posterior { mean, logvar }
    }

    /// μ + σ ε (reparameterised); `noise` [same shape] is ε.
    pub fn sample(&self, noise: Tensor<B, 5>) -> Tensor<B, 5> {
        self.mean.clone() + (self.logvar.clone() * 0.5).exp() * noise
    }

    /// KL(q ‖ N(0, I)) = ½ Σ (μ² + σ² − 1 − log σ²), per sample [b].
    pub fn kl(&self) -> Tensor<B, 1> {
        let b = self.mean.dims()[0];
        let per = self.mean.clone().powi_scalar(2) + self.logvar.clone().exp() - 1.0 - self.logvar.clone();
        per.reshape([b as i32, -1]).sum_dim(1).reshape([b]) * 0.5
    }
}

/// One training forward pass.
pub struct VaeOutput<B: Backend> {
    /// Reconstruction [b, 3, T, H, W].
    pub reconstruction: Tensor<B, 5>,
    /// The z2 posterior [b, c′, T/4, H/8, W/8].
    pub posterior: Posterior<B>,
    /// The input of the decoder's last conv (`spatial_decoder.conv_out`) [b, c, T, H, W]: what
    /// the adaptive GAN weight needs.
    pub last_features: Tensor<B, 5>,
}

impl<B: Backend> VideoVae<B> {
    pub fn new(dims: &VideoVaeDims, seed: u64, device: &B::Device) -> Self {
        let mut init = Initializer::derived(seed, "init-video-vae", 1.0);
        let init = &mut init;
        let [w0, w1, w2] = dims.widths();
        let (c_lat, ct) = (dims.latent_channels, dims.temporal_channels);
        let text = |init: &mut Initializer, c: usize| TextCrossAttention::new(init, c, dims, device);
        let text_encoder = TextEncoder {
            embed_tokens: Embedding {
                weight: Param::from_tensor(float_tensor(
                    init.normal_std(dims.text_vocab * dims.text_dim, 1.0),
                    [dims.text_vocab, dims.text_dim],
                    device,
                )),
            },
            positions: Param::from_tensor(float_tensor(
                init.normal_std(dims.text_len * dims.text_dim, 0.1),
                [dims.text_len, dims.text_dim],
                device,
            )),
        };
        let down = [1, 2, 2];
        let spatial_encoder = SpatialEncoder {
            conv_in: conv(init, 3, w0, SPATIAL, ONE, 1.0, device),
            levels: [(w0, w0), (w0, w1), (w1, w2)]
                .into_iter()
                .map(|(a, b)| Level {
                    block: ResBlock::new(init, a, b, true, device),
                    text: text(init, b),
                    resample: conv(init, b, b, SPATIAL, down, 1.0, device),
                })
                .collect(),
            mid: ResBlock::new(init, w2, w2, true, device),
            mid_text: text(init, w2),
            norm_out: group_norm(w2, device),
            conv_out: conv(init, w2, 2 * c_lat, SPATIAL, ONE, 1.0, device),
        };
        let temporal_level = |init: &mut Initializer| Level {
            block: ResBlock::new(init, ct, ct, false, device),
            text: text(init, ct),
            // The conv after the nearest ×2 up-sampling in time.
            resample: conv(init, ct, ct, FULL, ONE, 1.0, device),
        };
        let temporal_encoder = TemporalEncoder {
            conv_in: conv(init, c_lat, ct, FULL, ONE, 1.0, device),
            levels: (0..2)
                .map(|_| Level {
                    // Down-sample first (stride 2 in time), then the block at the new length.
                    resample: conv(init, ct, ct, FULL, [2, 1, 1], 1.0, device),
                    block: ResBlock::new(init, ct, ct, false, device),
                    text: text(init, ct),
                })
                .collect(),
            norm_out: group_norm(ct, device),
            conv_out: conv(init, ct, 2 * c_lat, FULL, ONE, 1.0, device),
        };
        let temporal_decoder = TemporalDecoder {
            conv_in: conv(init, c_lat, ct, FULL, ONE, 1.0, device),
            levels: (0..2).map(|_| temporal_level(init)).collect(),
            norm_out: group_norm(ct, device),
            conv_out: conv(init, ct, c_lat, FULL, ONE, 1.0, device),
        };
        let spatial_decoder = SpatialDecoder {
            conv_in: conv(init, c_lat, w2, SPATIAL, ONE, 1.0, device),
            mid: ResBlock::new(init, w2, w2, true, device),
            mid_text: text(init, w2),
            levels: [(w2, w2), (w2, w1), (w1, w0)]
                .into_iter()
                .map(|(a, b)| Level {
                    block: ResBlock::new(init, a, b, true, device),
                    text: text(init, b),
                    resample: conv(init, b, b, SPATIAL, ONE, 1.0, device),
                })
                .collect(),
            norm_out: group_norm(w0, device),
            conv_out: conv(init, w0, 3, SPATIAL, ONE, 1.0, device),
        };
        VideoVae { text_encoder, spatial_encoder, temporal_encoder, temporal_decoder, spatial_decoder }
    }

    /// Text ids [b, L] (pad = [`TEXT_PAD`]) → the context every block attends to.
    pub fn text_context(&self, ids: Tensor<B, 2, Int>) -> TextContext<B> {
        let [b, l] = ids.dims();
        let pad = ids.clone().equal_elem(TEXT_PAD as i64).float(); // [b, L]
        let positions = self.text_encoder.positions.val().slice([0..l]).unsqueeze::<3>(); // [1, L, d]
        let embeddings = self.text_encoder.embed_tokens.forward(ids) + positions;
        TextContext { embeddings, mask_bias: (pad * MASKED_LOGIT).reshape([b, 1, 1, l]) }
    }

    /// The z1 posterior of video x [b, 3, T, H, W] in [-1, 1].
    pub fn encode_spatial(&self, x: Tensor<B, 5>, text: &TextContext<B>) -> Posterior<B> {
        let e = &self.spatial_encoder;
        let mut h = conv3d(&e.conv_in, x);
        for level in &e.levels {
            h = conv3d(&level.resample, level.text.forward(level.block.forward(h), text));
        }
        h = e.mid_text.forward(e.mid.forward(h), text);
        Posterior::from_moments(conv3d(&e.conv_out, silu(e.norm_out.forward(h))))
    }

    /// The z2 posterior of z1 [b, c′, T, h, w].
    pub fn encode_temporal(&self, z1: Tensor<B, 5>, text: &TextContext<B>) -> Posterior<B> {
        let e = &self.temporal_encoder;
        let mut h = conv3d(&e.conv_in, z1);
        for level in &e.levels {
            h = level.text.forward(level.block.forward(conv3d(&level.resample, h)), text);
        }
        Posterior::from_moments(conv3d(&e.conv_out, silu(e.norm_out.forward(h))))
    }

    /// Video [b, 3, T, H, W] from z2 [b, c′, T/4, H/8, W/8].
    pub fn decode(&self, z2: Tensor<B, 5>, text: &TextContext<B>) -> Tensor<B, 5> {
        self.decode_with_features(z2, text).0
    }

    /// The video and the input of the last conv.
    fn decode_with_features(&self, z2: Tensor<B, 5>, text: &TextContext<B>) -> (Tensor<B, 5>, Tensor<B, 5>) {
        let d = &self.temporal_decoder;
        let mut h = conv3d(&d.conv_in, z2);
        for level in &d.levels {
            h = level.text.forward(level.block.forward(h), text);
            h = conv3d(&level.resample, upsample(h, [2, 1, 1]));
        }
        let z1 = conv3d(&d.conv_out, silu(d.norm_out.forward(h)));
        let d = &self.spatial_decoder;
        let mut h = d.mid_text.forward(d.mid.forward(conv3d(&d.conv_in, z1)), text);
        for level in &d.levels {
            h = level.text.forward(level.block.forward(h), text);
            h = conv3d(&level.resample, upsample(h, [1, 2, 2]));
        }
        let features = silu(d.norm_out.forward(h));
        (conv3d(&d.conv_out, features.clone()), features)
    }

    /// Training pass: z1 and z2 are sampled with the given noise (ε₁ [b, c′, T, h, w],
    /// ε₂ [b, c′, T/4, h, w]), or taken at their means when `noise` is `None`.
    pub fn forward(
        &self,
        x: Tensor<B, 5>,
        text: &TextContext<B>,
        noise: Option<(Tensor<B, 5>, Tensor<B, 5>)>,
    ) -> VaeOutput<B> {
        let q1 = self.encode_spatial(x, text);
        let (z1, n2) = match noise {
            Some((n1, n2)) => (q1.sample(n1), Some(n2)),
            None => (q1.mean, None),
        };
        let posterior = self.encode_temporal(z1, text);
        let z2 = match n2 {
            Some(n2) => posterior.sample(n2),
            None => posterior.mean.clone(),
        };
        let (reconstruction, last_features) = self.decode_with_features(z2, text);
        VaeOutput { reconstruction, posterior, last_features }
    }

    /// z2 for the world model: the posterior mean [b, c′, T/4, H/8, W/8] (z1 at its mean too).
    pub fn latent(&self, x: Tensor<B, 5>, text: &TextContext<B>) -> Tensor<B, 5> {
        let q1 = self.encode_spatial(x, text);
        self.encode_temporal(q1.mean, text).mean
    }
}

/// 3-layer 3D PatchGAN: three stride-2 convs (kernel (3,4,4)) with LeakyReLU 0.2, then a
/// stride-1 conv to one logit per patch.
#[derive(Module, Debug)]
pub struct PatchDiscriminator<B: Backend> {
    pub layers: Vec<Conv3d<B>>,
    pub conv_out: Conv3d<B>,
}

impl<B: Backend> PatchDiscriminator<B> {
    pub fn new(dims: &VideoVaeDims, seed: u64, device: &B::Device) -> Self {
        let mut init = Initializer::derived(seed, "init-patch-discriminator", 1.0);
        let d = dims.disc_channels;
        let widths = [(3, d), (d, 2 * d), (2 * d, 4 * d)];
        let layers = widths
            .into_iter()
            .map(|(a, b)| {
                let mut c = Conv3dConfig::new([a, b], [3, 4, 4])
                    .with_stride([2, 2, 2])
                    .with_padding(PaddingConfig3d::Explicit(1, 1, 1))
                    .init::<B>(device);
                let n = b * a * 48;
                c.weight = Param::from_tensor(float_tensor(
                    init.normal_std(n, (2.0 / (a * 48) as f64).sqrt()),
                    [b, a, 3, 4, 4],
                    device,
                ));
                c.bias = Some(Param::from_tensor(float_zeros([b], device)));
                c
            })
            .collect();
        PatchDiscriminator { layers, conv_out: conv(&mut init, 4 * d, 1, FULL, ONE, 1.0, device) }
    }

    /// Logits [b, 1, t′, h′, w′] of video x [b, 3, T, H, W].
    pub fn forward(&self, x: Tensor<B, 5>) -> Tensor<B, 5> {
        let mut h = x;
        for layer in &self.layers {
            h = leaky_relu(conv3d(layer, h), 0.2);
        }
        conv3d(&self.conv_out, h)
    }
}

/// Hinge loss of the discriminator: mean relu(1 − D(x)) + mean relu(1 + D(x̂)), halved (as
/// taming's `hinge_d_loss`).
pub fn hinge_discriminator_loss<B: Backend>(real: Tensor<B, 5>, fake: Tensor<B, 5>) -> Tensor<B, 1> {
    let r = (real.neg() + 1.0).clamp_min(0.0).mean();
    let f = (fake + 1.0).clamp_min(0.0).mean();
    (r + f) * 0.5
}

/// Word-id texts as a padded id tensor [b, text_len] (ids + 1; cut at `text_len`).
pub fn text_tensor<B: Backend>(texts: &[Vec<u32>], text_len: usize, device: &B::Device) -> Tensor<B, 2, Int> {
    let mut v = vec![TEXT_PAD as i64; texts.len() * text_len];
    for (i, t) in texts.iter().enumerate() {
        for (j, &id) in t.iter().take(text_len).enumerate() {
            v[i * text_len + j] = id as i64 + 1;
        }
    }
    int_tensor(v, [texts.len(), text_len], device)
}

/// Clips of `frames` RGB frames each (`height × width × 3` bytes per frame) as a batch
/// [b, 3, T, H, W] in [-1, 1].
pub fn videos_to_tensor<B: Backend>(
    videos: &[Vec<&[u8]>],
    height: usize,
    width: usize,
    device: &B::Device,
) -> Tensor<B, 5> {
    let t = videos.first().map_or(0, Vec::len);
    let mut v = Vec::with_capacity(videos.len() * 3 * t * height * width);
    for video in videos {
        for c in 0..3 {
            for f in video {
                for p in 0..height * width {
                    v.push(f[p * 3 + c] as f32 / 127.5 - 1.0);
                }
            }
        }
    }
    float_tensor(v, [videos.len(), 3, t, height, width], device)
}

/// A batch [b, 3, T, H, W] in [-1, 1] back to RGB bytes, per video per frame.
pub fn tensor_to_videos<B: Backend>(x: Tensor<B, 5>) -> Vec<Vec<Vec<u8>>> {
    let [b, _, t, h, w] = x.dims();
    let v = crate::model::params::tensor_to_vec(x);
    (0..b)
        .map(|i| {
            (0..t)
                .map(|f| {
                    let mut frame = vec![0u8; h * w * 3];
                    for c in 0..3 {
                        let base = ((i * 3 + c) * t + f) * h * w;
                        for p in 0..h * w {
                            frame[p * 3 + c] = ((v[base + p] + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8;
                        }
                    }
                    frame
                })
                .collect()
        })
        .collect()
}

/// A VAE small enough for unit tests, with a text table of `text_vocab` words and `text_len`
/// text positions.
#[cfg(test)]
pub(crate) fn tiny_dims(text_vocab: usize, text_len: usize) -> VideoVaeDims {
    VideoVaeDims {
        channels: 4,
        temporal_channels: 8,
        latent_channels: 4,
        text_dim: 8,
        text_heads: 2,
        text_vocab,
        text_len,
        disc_channels: 4,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::params::tensor_to_vec;
    use burn::backend::{Autodiff, NdArray};
    use burn::optim::GradientsParams;

    type Cpu = NdArray<f32>;
    type Ad = Autodiff<Cpu>;

    fn dims() -> VideoVaeDims {
        tiny_dims(10, 6)
    }

    fn noise_video<B: Backend>(shape: [usize; 5], seed: u64, device: &B::Device) -> Tensor<B, 5> {
        let mut rng = crate::rng::Rng::new(seed);
        let n = shape.iter().product();
        float_tensor((0..n).map(|_| rng.uniform() as f32 * 2.0 - 1.0).collect(), shape, device)
    }

    fn text<B: Backend>(m: &VideoVae<B>, b: usize, device: &B::Device) -> TextContext<B> {
        let texts: Vec<Vec<u32>> = (0..b).map(|i| vec![1, 2 + i as u32 % 5, 3]).collect();
        m.text_context(text_tensor(&texts, 6, device))
    }

    #[test]
    fn the_latent_is_c_by_t_over_4_by_h_over_8_by_w_over_8_and_the_decoder_restores_the_video_shape() {
        let device = Default::default();
        let m = VideoVae::<Cpu>::new(&dims(), 1, &device);
        for (b, t, h, w) in [(2, 8, 32, 64), (1, 4, 16, 24)] {
            let x = noise_video::<Cpu>([b, 3, t, h, w], 2, &device);
            let ctx = text(&m, b, &device);
            let z2 = m.latent(x.clone(), &ctx);
            assert_eq!(z2.dims(), [b, 4, t / 4, h / 8, w / 8]);
            let out = m.forward(x, &ctx, None);
            assert_eq!(out.reconstruction.dims(), [b, 3, t, h, w]);
            assert_eq!(out.posterior.logvar.dims(), [b, 4, t / 4, h / 8, w / 8]);
        }
    }

    #[test]
    fn kl_is_the_closed_form_on_hand_set_moments() {
        let device = Default::default();
        let (mu, logvar): (Vec<f32>, Vec<f32>) =
            (0..2 * 3).map(|i| (0.3 * i as f32 - 0.7, -1.0 + 0.4 * i as f32)).unzip();
        let p = Posterior::<Cpu> {
            mean: float_tensor(mu.clone(), [2, 3, 1, 1, 1], &device),
            logvar: float_tensor(logvar.clone(), [2, 3, 1, 1, 1], &device),
        };
        let kl = tensor_to_vec(p.kl());
        for s in 0..2 {
            let expected: f64 = (0..3)
                .map(|j| {
                    let (m, lv) = (mu[s * 3 + j] as f64, logvar[s * 3 + j] as f64);
                    0.5 * (m * m + lv.exp() - 1.0 - lv)
                })
                .sum();
            assert!((kl[s] as f64 - expected).abs() < 1e-5, "sample {s}: {} vs {expected}", kl[s]);
        }
        // N(0, I) itself has KL 0.
        let zero = Posterior::<Cpu> {
            mean: float_zeros([1, 2, 1, 1, 1], &device),
            logvar: float_zeros([1, 2, 1, 1, 1], &device),
        };
        assert_eq!(tensor_to_vec(zero.kl()), vec![0.0]);
    }

    #[test]
    fn the_generator_term_through_the_no_grad_copy_leaves_the_discriminator_alone_and_the_d_loss_trains_it() {
        let device = Default::default();
        let d = dims();
        let vae = VideoVae::<Ad>::new(&d, 3, &device);
        let disc = PatchDiscriminator::<Ad>::new(&d, 3, &device);
        let x = noise_video::<Ad>([1, 3, 8, 32, 64], 4, &device);
        let ctx = text(&vae, 1, &device);
        let x_hat = vae.forward(x.clone(), &ctx, None).reconstruction;
        // Generator: −mean D(x̂) through a frozen copy.
        let g = disc.clone().no_grad().forward(x_hat.clone()).mean().neg();
        let grads = g.backward();
        let params = GradientsParams::from_grads(grads, &vae);
        let dec = params.get::<Cpu, 5>(vae.spatial_decoder.conv_out.weight.id).expect("the decoder gets a gradient");
        assert!(tensor_to_vec(dec).iter().any(|v| v.abs() > 0.0));
        let grads = disc.clone().no_grad().forward(x_hat.clone()).mean().neg().backward();
        let params = GradientsParams::from_grads(grads, &disc);
        assert!(params.get::<Cpu, 5>(disc.layers[0].weight.id).is_none(), "D must not train on the generator term");
        // Discriminator: hinge on real and detached fake trains D and not the VAE.
        let loss = hinge_discriminator_loss(disc.forward(x), disc.forward(x_hat.detach()));
        let grads = loss.backward();
        let d_params = GradientsParams::from_grads(grads, &disc);
        let g0 = d_params.get::<Cpu, 5>(disc.layers[0].weight.id).expect("D gets a gradient");
        assert!(tensor_to_vec(g0).iter().any(|v| v.abs() > 0.0));
    }

    #[test]
    fn the_d_loss_gives_the_vae_no_gradient() {
        let device = Default::default();
        let d = dims();
        let vae = VideoVae::<Ad>::new(&d, 5, &device);
        let disc = PatchDiscriminator::<Ad>::new(&d, 5, &device);
        let x = noise_video::<Ad>([1, 3, 8, 16, 16], 6, &device);
        let ctx = text(&vae, 1, &device);
        let x_hat = vae.forward(x.clone(), &ctx, None).reconstruction;
        let grads = hinge_discriminator_loss(disc.forward(x), disc.forward(x_hat.detach())).backward();
        let params = GradientsParams::from_grads(grads, &vae);
        assert!(params.get::<Cpu, 5>(vae.spatial_decoder.conv_out.weight.id).is_none());
    }

    #[test]
    fn gradients_match_finite_differences_on_a_few_parameters() {
        // f64 would be nicer; f32 with a loose tolerance still catches a wrong backward.
        let device = Default::default();
        let d = dims();
        let vae = VideoVae::<Ad>::new(&d, 7, &device);
        let x = noise_video::<Ad>([1, 3, 4, 16, 16], 8, &device);
        let ids = text_tensor::<Ad>(&[vec![1, 4]], 6, &device);
        let loss_of = |m: &VideoVae<Ad>| {
            let ctx = m.text_context(ids.clone());
            let out = m.forward(x.clone(), &ctx, None);
            (out.reconstruction - x.clone()).powi_scalar(2).mean() + out.posterior.kl().sum() * 1e-3
        };
        let grads = loss_of(&vae).backward();
        let params = GradientsParams::from_grads(grads, &vae);
        let weight = &vae.spatial_decoder.conv_out.weight;
        let g = tensor_to_vec(params.get::<Cpu, 5>(weight.id).unwrap());
        let base = tensor_to_vec(weight.val());
        let shape = weight.dims();
        for &i in &[0usize, 17, 40] {
            let eps = 1e-2f32;
            let with = |delta: f32| {
                let mut v = base.clone();
                v[i] += delta;
                let mut m = vae.clone();
                m.spatial_decoder.conv_out.weight = Param::from_tensor(float_tensor(v, shape, &device));
                tensor_to_vec(loss_of(&m))[0] as f64
            };
            let fd = (with(eps) - with(-eps)) / (2.0 * eps as f64);
            assert!((fd - g[i] as f64).abs() < 1e-3 + 0.05 * fd.abs(), "param {i}: fd {fd} vs grad {}", g[i]);
        }
    }

    #[test]
    fn the_im2col_conv_equals_burns_conv3d() {
        let device = Default::default();
        let mut init = Initializer::new(1, 1.0);
        for (k, stride, shape) in [
            (SPATIAL, ONE, [2, 3, 4, 6, 10]),
            (SPATIAL, [1, 2, 2], [1, 3, 3, 8, 6]),
            (FULL, [2, 1, 1], [2, 2, 8, 3, 4]),
            ([3, 4, 4], [2, 2, 2], [1, 3, 8, 8, 12]),
            ([3, 1, 1], ONE, [1, 2, 5, 2, 3]),
        ] {
            let mut c = conv::<Cpu>(&mut init, shape[1], 4, k, stride, 1.0, &device);
            c.bias = Some(Param::from_tensor(float_tensor(vec![0.1, -0.2, 0.3, 0.0], [4], &device)));
            if k == [3, 4, 4] {
                c.padding = PaddingConfig3d::Explicit(1, 1, 1);
            }
            let x = noise_video::<Cpu>(shape, 9, &device);
            let (a, b) = (conv3d(&c, x.clone()), c.forward(x));
            assert_eq!(a.dims(), b.dims(), "{k:?} {stride:?}");
            let diff = tensor_to_vec((a - b).abs().max());
            assert!(diff[0] < 1e-4, "{k:?} {stride:?}: {diff:?}");
        }
    }

    #[test]
    fn nearest_upsampling_repeats_values() {
        let device = Default::default();
        let x = float_tensor::<Cpu, 5>(vec![1.0, 2.0, 3.0, 4.0], [1, 1, 2, 1, 2], &device);
        let t = tensor_to_vec(upsample(x.clone(), [2, 1, 1]));
        assert_eq!(t, vec![1.0, 2.0, 1.0, 2.0, 3.0, 4.0, 3.0, 4.0]);
        let s = upsample(x, [1, 2, 2]);
        assert_eq!(s.dims(), [1, 1, 2, 2, 4]);
        assert_eq!(tensor_to_vec(s)[..8].to_vec(), vec![1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0]);
    }

    #[test]
    fn videos_round_trip_through_tensors() {
        let device = Default::default();
        let frames: Vec<Vec<u8>> =
            (0..4).map(|f| (0..8 * 16 * 3).map(|i| ((i * 7 + f * 13) % 256) as u8).collect()).collect();
        let video: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
        let x = videos_to_tensor::<Cpu>(&[video], 8, 16, &device);
        assert_eq!(x.dims(), [1, 3, 4, 8, 16]);
        assert_eq!(tensor_to_videos(x)[0], frames);
    }
}
