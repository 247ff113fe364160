//! The learned image tokenizer of the `vq` stage (VQGAN-style, SPEC §2): a conv encoder that
//! down-samples 8× (three stride-2 stages), nearest-code quantization against a learned codebook
//! with the straight-through estimator, and a conv decoder that up-samples back.
//!
//! Loss (VQ-VAE): L1 reconstruction + ‖sg(z) − q‖² (moves the codes) + β ‖z − sg(q)‖²
//! (commits the encoder) + an entropy penalty that keeps the codebook in use. Weights are drawn from the job seed on the host like every other
//! module, so the same seed gives the same tokenizer on every backend.

use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

use crate::model::init::Initializer;
use crate::model::params::{float_tensor, float_zeros};
use crate::{Error, Result};

/// Sizes of the tokenizer.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VqganDims {
    /// Feature channels of every conv stage.
    pub channels: usize,
    /// Dimension of a code.
    pub code_dim: usize,
    /// Codebook size (the visual vocabulary).
    pub codebook: usize,
}

/// The tokenizer's config as its checkpoints and files store it.
pub fn config_json(dims: &VqganDims) -> String {
    serde_json::json!({ "architectures": ["HyWorldVQGAN"], "vqgan": dims }).to_string()
}

/// Read what [`config_json`] wrote (`location` names it in errors).
pub fn config_from_json(json: &str, location: &str) -> Result<VqganDims> {
    let v: serde_json::Value = serde_json::from_str(json).map_err(|e| Error::format(location, e.to_string()))?;
    serde_json::from_value(v.get("vqgan").cloned().unwrap_or_default())
        .map_err(|_| Error::format(location, "not a VQ tokenizer (its model config has no `vqgan` entry)"))
}

/// A conv with weights N(0, 1/fan_in) from `init` (burn's own initializer would draw from the
/// backend's RNG).
fn conv<B: Backend>(
    init: &mut Initializer,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    device: &B::Device,
) -> Conv2d<B> {
    let pad = k / 2;
    let mut c = Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .init::<B>(device);
    let std = (1.0 / (c_in * k * k) as f64).sqrt();
    c.weight =
        Param::from_tensor(float_tensor(init.normal_std(c_out * c_in * k * k, std), [c_out, c_in, k, k], device));
    c.bias = Some(Param::from_tensor(float_zeros([c_out], device)));
    c
}

/// A stride-2 transposed conv (kernel 4, padding 1): exactly doubles height and width.
fn up<B: Backend>(init: &mut Initializer, c_in: usize, c_out: usize, device: &B::Device) -> ConvTranspose2d<B> {
    let mut c =
        ConvTranspose2dConfig::new([c_in, c_out], [4, 4]).with_stride([2, 2]).with_padding([1, 1]).init::<B>(device);
    let std = (1.0 / (c_in * 4) as f64).sqrt();
    c.weight = Param::from_tensor(float_tensor(init.normal_std(c_in * c_out * 16, std), [c_in, c_out, 4, 4], device));
    c.bias = Some(Param::from_tensor(float_zeros([c_out], device)));
    c
}

/// x / ‖x‖ along `dim` (with a floor, so a zero vector stays finite).
fn l2_normalize<B: Backend, const D: usize>(x: Tensor<B, D>, dim: usize) -> Tensor<B, D> {
    let norm = (x.clone().powi_scalar(2).sum_dim(dim) + 1e-12).sqrt();
    x / norm
}

fn silu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    x.clone() / (x.neg().exp() + 1.0)
}

/// Encoder, codebook, decoder.
#[derive(Module, Debug)]
pub struct Vqgan<B: Backend> {
    pub conv_in: Conv2d<B>,
    /// Three stride-2 stages: H × W → H/8 × W/8.
    pub down: Vec<Conv2d<B>>,
    pub to_code: Conv2d<B>,
    /// [K, code_dim].
    pub codebook: Param<Tensor<B, 2>>,
    pub from_code: Conv2d<B>,
    pub up: Vec<ConvTranspose2d<B>>,
    pub conv_out: Conv2d<B>,
}

/// One quantized batch.
pub struct Quantized<B: Backend> {
    /// Encoder output z [b, D, h, w].
    pub z: Tensor<B, 4>,
    /// The chosen codes q [b, D, h, w] (differentiable w.r.t. the codebook).
    pub q: Tensor<B, 4>,
    /// Code index of every position [b, h·w], row-major.
    pub codes: Tensor<B, 2, Int>,
    /// Squared distances of every position to every code [b·h·w, K].
    pub distances: Tensor<B, 2>,
}

impl<B: Backend> Quantized<B> {
    /// The entropy penalty that keeps codes in use (MaskGIT/MAGVIT-style): with soft
    /// assignments p = softmax(−d / temperature), mean per-position entropy (low: confident)
    /// minus the entropy of the batch's mean assignment (high: many codes used).
    pub fn entropy_penalty(&self, temperature: f64) -> Tensor<B, 1> {
        let log_p = burn::tensor::activation::log_softmax(self.distances.clone().neg() / temperature, 1);
        let p = log_p.clone().exp();
        let per_position = (p.clone() * log_p).sum_dim(1).neg().mean();
        let mean_p = p.mean_dim(0);
        let batch = (mean_p.clone() * (mean_p + 1e-10).log()).sum().neg();
        per_position - batch
    }
}

impl<B: Backend> Vqgan<B> {
    pub fn new(dims: &VqganDims, seed: u64, device: &B::Device) -> Self {
        let mut init = Initializer::derived(seed, "init-vqgan", 1.0);
        let c = dims.channels;
        Vqgan {
            conv_in: conv(&mut init, 3, c, 3, 1, device),
            down: (0..3).map(|_| conv(&mut init, c, c, 3, 2, device)).collect(),
            to_code: conv(&mut init, c, dims.code_dim, 1, 1, device),
            codebook: Param::from_tensor(float_tensor(
                init.normal_std(dims.codebook * dims.code_dim, 1.0),
                [dims.codebook, dims.code_dim],
                device,
            )),
            from_code: conv(&mut init, dims.code_dim, c, 1, 1, device),
            up: (0..3).map(|_| up(&mut init, c, c, device)).collect(),
            conv_out: conv(&mut init, c, 3, 3, 1, device),
        }
    }

    /// z [b, D, H/8, W/8] of images x [b, 3, H, W] in [-1, 1].
    pub fn encode(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let mut h = silu(self.conv_in.forward(x));
        for d in &self.down {
            h = silu(d.forward(h));
        }
        self.to_code.forward(h)
    }

    /// Nearest codes of z by cosine similarity: z and the codes are l2-normalised first (as
    /// ViT-VQGAN), which keeps many more codes in use than a plain L2 lookup — on the tiny
    /// world the plain lookup left 12 of 64 codes alive. The returned z and q are the
    /// normalised vectors, which the losses and the decoder work on.
    pub fn quantize(&self, z: Tensor<B, 4>) -> Quantized<B> {
        let [b, d, h, w] = z.dims();
        let z = l2_normalize(z, 1);
        let flat = z.clone().permute([0, 2, 3, 1]).reshape([b * h * w, d]); // [N, D]
        let book = l2_normalize(self.codebook.val(), 1); // [K, D]
        let dist = flat.clone().powi_scalar(2).sum_dim(1) - flat.matmul(book.clone().transpose()) * 2.0
            + book.clone().powi_scalar(2).sum_dim(1).transpose(); // [N, K]
        let idx = dist.clone().argmin(1).reshape([b * h * w]); // [N]
        let q = book.select(0, idx.clone()).reshape([b, h, w, d]).permute([0, 3, 1, 2]);
        Quantized { z, q, codes: idx.reshape([b, h * w]), distances: dist }
    }

    /// Images [b, 3, H, W] from (straight-through) codes [b, D, h, w].
    pub fn decode(&self, zq: Tensor<B, 4>) -> Tensor<B, 4> {
        let mut h = silu(self.from_code.forward(zq));
        for u in &self.up {
            h = silu(u.forward(h));
        }
        self.conv_out.forward(h)
    }

    /// Reconstruction through the straight-through estimator: forward uses q, backward passes
    /// the decoder's gradient to z unchanged.
    pub fn reconstruct(&self, quantized: &Quantized<B>) -> Tensor<B, 4> {
        let (z, q) = (quantized.z.clone(), quantized.q.clone());
        self.decode(z.clone() + (q - z).detach())
    }

    /// The codes of images (inference).
    pub fn tokenize(&self, x: Tensor<B, 4>) -> Tensor<B, 2, Int> {
        self.quantize(self.encode(x)).codes
    }

    /// Images decoded from code indices [b, h·w] at latent size (h, w).
    pub fn decode_codes(&self, codes: Tensor<B, 2, Int>, h: usize, w: usize) -> Tensor<B, 4> {
        let [b, n] = codes.dims();
        let book = l2_normalize(self.codebook.val(), 1);
        let d = book.dims()[1];
        let q = book.select(0, codes.reshape([b * n])).reshape([b, h, w, d]).permute([0, 3, 1, 2]);
        self.decode(q)
    }
}

/// Frames (RGB bytes, `height × width × 3` each) as a batch [b, 3, H, W] in [-1, 1].
pub fn frames_to_tensor<B: Backend>(frames: &[&[u8]], height: usize, width: usize, device: &B::Device) -> Tensor<B, 4> {
    let mut v = Vec::with_capacity(frames.len() * 3 * height * width);
    for f in frames {
        for c in 0..3 {
            for p in 0..height * width {
                v.push(f[p * 3 + c] as f32 / 127.5 - 1.0);
            }
        }
    }
    float_tensor(v, [frames.len(), 3, height, width], device)
}

/// A batch [b, 3, H, W] in [-1, 1] back to RGB bytes per frame.
pub fn tensor_to_frames<B: Backend>(x: Tensor<B, 4>) -> Vec<Vec<u8>> {
    let [b, _, h, w] = x.dims();
    let v = crate::model::params::tensor_to_vec(x);
    (0..b)
        .map(|i| {
            let mut f = vec![0u8; h * w * 3];
            for c in 0..3 {
                for p in 0..h * w {
                    f[p * 3 + c] = ((v[((i * 3 + c) * h * w) + p] + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8;
                }
            }
            f
        })
        .collect()
}

/// What [`psnr`] gives identical images: finite, so that means over frames stay numbers (JSON
/// has no infinity; an exact frame printed `null`). Above any real 8-bit error: one unit of
/// error in one value of a 32 × 64 × 3 frame is 96.7 dB.
pub const PSNR_CAP_DB: f64 = 100.0;

/// Peak signal-to-noise ratio (dB) of reconstructions against originals (8-bit), at most
/// [`PSNR_CAP_DB`].
pub fn psnr(original: &[u8], reconstructed: &[u8]) -> f64 {
    let mse = original.iter().zip(reconstructed).map(|(&a, &b)| (a as f64 - b as f64).powi(2)).sum::<f64>()
        / original.len().max(1) as f64;
    if mse == 0.0 { PSNR_CAP_DB } else { (10.0 * (255.0f64 * 255.0 / mse).log10()).min(PSNR_CAP_DB) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::{Autodiff, NdArray};
    use burn::optim::GradientsParams;

    type Ad = Autodiff<NdArray<f32>>;

    fn dims() -> VqganDims {
        VqganDims { channels: 8, code_dim: 4, codebook: 16 }
    }

    #[test]
    fn shapes_are_8x_down_and_back() {
        let device = Default::default();
        let m = Vqgan::<NdArray<f32>>::new(&dims(), 1, &device);
        let x = Tensor::<NdArray<f32>, 4>::zeros([2, 3, 32, 64], &device);
        let z = m.encode(x);
        assert_eq!(z.dims(), [2, 4, 4, 8]);
        let qz = m.quantize(z);
        assert_eq!(qz.codes.dims(), [2, 32]);
        assert_eq!(m.reconstruct(&qz).dims(), [2, 3, 32, 64]);
    }

    #[test]
    fn quantization_picks_the_nearest_normalised_code_and_the_straight_through_gradient_reaches_the_encoder() {
        let device = Default::default();
        let m = Vqgan::<Ad>::new(&dims(), 2, &device);
        let mut rng = crate::rng::Rng::new(3);
        let x = float_tensor::<Ad, 4>(
            (0..3 * 32 * 64).map(|_| rng.uniform() as f32 * 2.0 - 1.0).collect(),
            [1, 3, 32, 64],
            &device,
        );
        let qz = m.quantize(m.encode(x));
        // Nearest code, checked on the host.
        let z: Vec<f32> = crate::model::params::tensor_to_vec(qz.z.clone().permute([0, 2, 3, 1]).reshape([32, 4]));
        let raw = crate::model::params::tensor_to_vec(m.codebook.val());
        let book: Vec<f32> = raw
            .chunks(4)
            .flat_map(|c| {
                let n = c.iter().map(|x| x * x).sum::<f32>().sqrt();
                c.iter().map(move |x| x / n).collect::<Vec<_>>()
            })
            .collect();
        let codes: Vec<i64> = qz.codes.clone().into_data().convert::<i64>().to_vec().unwrap();
        for (p, &c) in codes.iter().enumerate() {
            let d = |k: usize| (0..4).map(|j| (z[p * 4 + j] - book[k * 4 + j]).powi(2)).sum::<f32>();
            let best = (0..16).map(d).fold(f32::INFINITY, f32::min);
            assert!(d(c as usize) <= best + 1e-5, "position {p}: code {c}");
        }
        // Straight through: the reconstruction loss reaches the encoder only through
        // z + sg(q − z); decoding q itself gives the encoder no gradient (argmin is flat).
        let grads = m.reconstruct(&qz).powi_scalar(2).mean().backward();
        let params = GradientsParams::from_grads(grads, &m);
        let encoder = params.get::<NdArray<f32>, 4>(m.to_code.weight.id).expect("the encoder gets a gradient");
        assert!(crate::model::params::tensor_to_vec(encoder).iter().any(|g| g.abs() > 0.0));
        // The codebook gets none from the reconstruction (only from its own loss term).
        assert!(params.get::<NdArray<f32>, 2>(m.codebook.id).is_none());
        let grads = m.decode(qz.q.clone()).powi_scalar(2).mean().backward();
        let params = GradientsParams::from_grads(grads, &m);
        let encoder = params.get::<NdArray<f32>, 4>(m.to_code.weight.id);
        assert!(encoder.is_none_or(|g| crate::model::params::tensor_to_vec(g).iter().all(|x| *x == 0.0)));
    }

    #[test]
    fn psnr_of_a_known_error() {
        let a = vec![100u8; 300];
        let b = vec![110u8; 300];
        assert!((psnr(&a, &b) - 10.0 * (65025.0f64 / 100.0).log10()).abs() < 1e-9);
        assert_eq!(psnr(&a, &a), PSNR_CAP_DB, "identical images give a finite figure");
    }
}
