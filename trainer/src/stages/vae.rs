//! The `vae` stage: trains the video VAE (`tokenize/video_vae.rs`) that supplies z2, through the
//! same loop, sampler, gradient exchange and checkpoints as the other stages. A training sample
//! is the `data.latent_frames` future frames of a dataset sample (frames k+1 … k+T of its clip,
//! the frames the interim z2 encodes) with the scene text (the command at k + the clip's
//! description); `data.holdout_clips` holds clips out here too.
//!
//! Loss of a global batch (SPEC §1, VideoVAE+ weighting):
//! `[Σ|x̂ − x| + λ_KL Σ KL(q(z2) ‖ N(0,I))] / pixels + [λ_GAN·w·G + D]` once
//! `step ≥ vae.gan_start_step`, with the generator term `G = −mean D(x̂)`, VideoVAE+'s adaptive
//! weight w (last-layer gradient norms, [`adaptive_gan_weight`]) and the discriminator's
//! hinge loss `D = ½[mean relu(1 − D(x)) + mean relu(1 + D(sg(x̂)))]`. Both parts go through the
//! loop's one backward and one AdamW: G is computed through a copy of the discriminator whose
//! parameters do not require gradients (so G trains only the VAE), and D on the detached
//! reconstruction (so D trains only the discriminator). Not reproduced from VideoVAE+: LPIPS
//! (no pretrained VGG here), the learned output log-variance, and the separate Adam(β 0.5, 0.9)
//! optimisers — both parts share the job's AdamW; w is computed per micro-batch (per rank). Before the GAN starts the discriminator gets zero gradients, so AdamW only decays it.
//!
//! Posterior noise (z1 and z2 are sampled in training) comes from the job seed and the sample's
//! position in the global sample stream, so runs and resumed runs are bit-identical.

use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::backend::{AutodiffBackend, Backend};

use super::{Denominators, Draw, EvalRequest, Evaluation, Objective, StageInputs, Start};
use crate::checkpoint::CheckpointData;
use crate::data::Progress;
use crate::data::raw::read_raw;
use crate::data::shards::{Sample, TokenDataset};
use crate::data::split::split_holdout;
use crate::metrics::LossSums;
use crate::model::params::{float_tensor, tensor_to_vec};
use crate::rng::Rng;
use crate::sim::clip::{COMMAND_TEXTS, Clip};
use crate::storage::Storage;
use crate::tokenize::latent_encoder::{VideoLatentEncoder, config_from_json, config_json};
use crate::tokenize::video_vae::{
    PatchDiscriminator, VideoVae, VideoVaeDims, conv_padding, hinge_discriminator_loss, im2col, text_tensor,
    videos_to_tensor,
};
use crate::tokenize::vqgan::psnr;
use crate::tokenize::words::WordTokenizer;
use crate::{Error, Result};

/// The logged terms: mean L1 reconstruction, mean KL per sample, and the generator's and the
/// discriminator's hinge terms (unweighted; 0 before `vae.gan_start_step`).
pub const TERMS: &[&str] = &["recon_loss", "kl_loss", "gan_g_loss", "gan_d_loss"];

/// The trained modules: the VAE and its discriminator (one optimizer updates both).
#[derive(Module, Debug)]
pub struct VaeModel<B: Backend> {
    pub vae: VideoVae<B>,
    pub discriminator: PatchDiscriminator<B>,
}

impl<B: Backend> VaeModel<B> {
    pub fn new(dims: &VideoVaeDims, seed: u64, device: &B::Device) -> Self {
        VaeModel { vae: VideoVae::new(dims, seed, device), discriminator: PatchDiscriminator::new(dims, seed, device) }
    }
}

/// One micro-batch of future clips.
pub struct VideoBatch {
    /// Per sample, its T frames (`height × width × 3` bytes each) back to back.
    pub videos: Vec<Vec<u8>>,
    pub texts: Vec<Vec<u32>>,
    /// ε of z1 [n, c′, T, h, w] and of z2 [n, c′, T/4, h, w], row-major.
    pub noise_z1: Vec<f32>,
    pub noise_z2: Vec<f32>,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// Whether the GAN terms are on at this step.
    pub gan: bool,
}

impl VideoBatch {
    fn pixels_per_sample(&self) -> usize {
        3 * self.frames * self.height * self.width
    }
}

/// The VAE-training objective.
pub struct VaeObjective {
    pub dims: VideoVaeDims,
    pub words: WordTokenizer,
    pub lambda_kl: f64,
    pub lambda_gan: f64,
    pub gan_start_step: u64,
    pub seed: u64,
    frames: usize,
    clips: Vec<Clip>,
}

impl VaeObjective {
    pub fn new(inputs: &StageInputs<'_>) -> Result<Self> {
        let cfg = inputs.cfg;
        let clips = read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
        // The text vocabulary: the command texts and the training clips' descriptions.
        let training = clips.len().saturating_sub(cfg.data.holdout_clips);
        let words = WordTokenizer::fit(
            COMMAND_TEXTS.iter().copied().chain(clips[..training].iter().map(|c| c.description.as_str())),
        );
        let v = &cfg.vae;
        Ok(VaeObjective {
            dims: VideoVaeDims {
                channels: v.channels,
                temporal_channels: v.temporal_channels,
                latent_channels: cfg.data.latent_channels,
                text_dim: v.text_dim,
                text_heads: v.text_heads,
                text_vocab: words.vocab_size() as usize + 1,
                text_len: v.text_tokens,
                disc_channels: v.disc_channels,
            },
            words,
            lambda_kl: v.lambda_kl,
            lambda_gan: v.lambda_gan,
            gan_start_step: v.gan_start_step,
            seed: cfg.job.seed,
            frames: cfg.data.latent_frames,
            clips,
        })
    }

    fn clip(&self, s: &Sample) -> Result<(&Clip, usize)> {
        let (ci, k) = s.origin.ok_or_else(|| {
            Error::Invalid("the vae stage needs shards that record each sample's clip; re-tokenize".into())
        })?;
        let c = self.clips.get(ci as usize).ok_or_else(|| Error::Invalid(format!("no raw clip {ci}")))?;
        if k as usize + self.frames >= c.num_frames() {
            return Err(Error::Invalid(format!("clip {ci} has no {} frames after frame {k}", self.frames)));
        }
        Ok((c, k as usize))
    }
}

/// Denominators of the `vae` loss over the global batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VaeNorm {
    /// Pixel values of the videos reconstructed.
    pub pixels: f64,
}

impl Denominators for VaeNorm {
    fn to_vec(&self) -> Vec<f64> {
        vec![self.pixels]
    }

    fn from_vec(v: &[f64]) -> Self {
        VaeNorm { pixels: v[0] }
    }
}

impl<B: AutodiffBackend> Objective<B> for VaeObjective {
    type Model = VaeModel<B>;
    type Batch = VideoBatch;
    type Norm = VaeNorm;

    fn init_model(&self, device: &B::Device, _start: Start) -> Result<VaeModel<B>> {
        Ok(VaeModel::new(&self.dims, self.seed, device))
    }

    fn model_config_json(&self) -> String {
        config_json(&self.dims, &self.words)
    }

    fn check_saved_config(&self, json: &str, url: &str) -> Result<()> {
        match config_from_json(json, url) {
            Ok((d, w)) if d == self.dims && w == self.words => Ok(()),
            _ => Err(Error::Invalid(format!(
                "{url}: not a video VAE checkpoint of this job's shape and text vocabulary"
            ))),
        }
    }

    fn batch(&self, draw: &Draw<'_>) -> Result<VideoBatch> {
        let (samples, first_ordinal) = (draw.samples, draw.first_ordinal);
        let (mut videos, mut texts) = (Vec::new(), Vec::new());
        let (mut noise_z1, mut noise_z2) = (Vec::new(), Vec::new());
        let (h, w) = (self.clips[0].height, self.clips[0].width);
        let c = self.dims.latent_channels;
        let z1 = c * self.frames * (h / 8) * (w / 8);
        for (j, s) in samples.iter().enumerate() {
            let (clip, k) = self.clip(s)?;
            videos.push((k + 1..=k + self.frames).flat_map(|f| clip.frame(f).iter().copied()).collect());
            texts.push(self.words.encode(&clip.scene_text(k)));
            let mut rng = Rng::derive(self.seed, "vae-posterior", first_ordinal + j as u64);
            noise_z1.extend((0..z1).map(|_| rng.normal() as f32));
            noise_z2.extend((0..z1 / 4).map(|_| rng.normal() as f32));
        }
        Ok(VideoBatch {
            videos,
            texts,
            noise_z1,
            noise_z2,
            frames: self.frames,
            height: h,
            width: w,
            gan: draw.step >= self.gan_start_step,
        })
    }

    fn norm(&self, batches: &[VideoBatch]) -> VaeNorm {
        let pixels: usize = batches.iter().map(|b| b.videos.len() * b.pixels_per_sample()).sum();
        VaeNorm { pixels: pixels as f64 }
    }

    fn loss(
        &self,
        model: &VaeModel<B>,
        batch: &VideoBatch,
        norm: &VaeNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        // x: [n, 3, T, H, W]; z1 noise [n, c′, T, h, w]; z2 noise [n, c′, T/4, h, w]
        let n = batch.videos.len();
        let (t, hh, ww) = (batch.frames, batch.height, batch.width);
        let frame = hh * ww * 3;
        let videos: Vec<Vec<&[u8]>> = batch.videos.iter().map(|v| v.chunks(frame).collect()).collect();
        let x = videos_to_tensor::<B>(&videos, hh, ww, device);
        let c = self.dims.latent_channels;
        let noise = (
            float_tensor(batch.noise_z1.clone(), [n, c, t, hh / 8, ww / 8], device),
            float_tensor(batch.noise_z2.clone(), [n, c, t / 4, hh / 8, ww / 8], device),
        );
        let text = model.vae.text_context(text_tensor(&batch.texts, self.dims.text_len, device));
        let out = model.vae.forward(x.clone(), &text, Some(noise));
        let recon = (out.reconstruction.clone() - x.clone()).abs().sum();
        let kl = out.posterior.kl().sum();
        let pixels = norm.pixels.max(1.0);
        // This micro-batch's share of the global batch's samples (GAN terms are means per sample).
        let share = n as f64 * batch.pixels_per_sample() as f64 / pixels;
        let mut loss = (recon.clone() + kl.clone() * self.lambda_kl) / pixels;
        let mut parts = vec![recon, kl];
        let mut d_weight = 0.0;
        if batch.gan {
            let frozen = model.discriminator.clone().no_grad();
            d_weight = adaptive_gan_weight(model, &frozen, &out.reconstruction, &x, &out.last_features, pixels, share);
            let generator = frozen.forward(out.reconstruction.clone()).mean().neg();
            let discriminator = hinge_discriminator_loss(
                model.discriminator.forward(x),
                model.discriminator.forward(out.reconstruction.detach()),
            );
            loss = loss + (generator.clone() * (self.lambda_gan * d_weight) + discriminator.clone()) * share;
            parts.extend([generator, discriminator]);
        }
        let v: Vec<f64> = tensor_to_vec(Tensor::cat(parts, 0)).into_iter().map(f64::from).collect();
        let (g, d) = if batch.gan { (v[2], v[3]) } else { (0.0, 0.0) };
        let gan_count = if batch.gan { n as f64 } else { 0.0 };
        // The GAN terms are means per sample, summed weighted by the samples of the micro-batch.
        let sums = LossSums::new()
            .mean("recon_loss", v[0], (n * batch.pixels_per_sample()) as f64)
            .mean("kl_loss", v[1], n as f64)
            .mean("gan_g_loss", g * n as f64, gan_count)
            .mean("gan_d_loss", d * n as f64, gan_count)
            .share("weighted_kl_gan", self.lambda_kl * v[1] / pixels + (self.lambda_gan * d_weight * g + d) * share);
        (loss, sums)
    }

    /// `recon + λ_KL · KL + λ_GAN · w · G + D`, the last three as they entered the loss.
    fn total(&self, sums: &LossSums) -> f64 {
        sums.mean_of("recon_loss") + sums.sum_of("weighted_kl_gan")
    }

    fn tokens(&self, batch: &VideoBatch) -> usize {
        batch.videos.len() * batch.frames * (batch.height / 8) * (batch.width / 8)
    }
}

/// VideoVAE+'s adaptive GAN weight `‖∇_W rec‖ / (‖∇_W G‖ + 1e-4)`, clamped to [0, 1e4], with W
/// the decoder's last conv weight, rec = Σ|x̂ − x| / pixels and G = share · (−mean D(x̂)) as they
/// enter the loss: the weighted generator term then pulls on the last layer as hard as
/// λ_GAN × the reconstruction. Both gradients are taken without touching the loss's graph:
/// ∂rec/∂x̂ = sign(x̂ − x)/pixels in closed form, ∂G/∂x̂ through the frozen discriminator on a
/// fresh leaf, and ∇_W = Σ δ ⊗ im2col(input of the last conv). A constant of the step (as the
/// `.detach()` in VideoVAE+).
fn adaptive_gan_weight<B: AutodiffBackend>(
    model: &VaeModel<B>,
    frozen: &PatchDiscriminator<B>,
    x_hat: &Tensor<B, 5>,
    x: &Tensor<B, 5>,
    last_features: &Tensor<B, 5>,
    pixels: f64,
    share: f64,
) -> f64 {
    let x_hat = x_hat.clone().inner();
    let rec_grad = (x_hat.clone() - x.clone().inner()).sign() / pixels;
    let leaf = Tensor::<B, 5>::from_inner(x_hat).require_grad();
    let grads = (frozen.forward(leaf.clone()).mean().neg() * share).backward();
    let Some(g_grad) = leaf.grad(&grads) else { return 0.0 };
    let conv = &model.vae.spatial_decoder.conv_out;
    let [_, _, kt, kh, kw] = conv.weight.dims();
    let (cols, _) = im2col(last_features.clone().inner(), [kt, kh, kw], conv.stride, conv_padding(conv));
    let cols = cols.swap_dims(1, 2); // [b, P, c·K]
    let weight_grad_norm = |delta: Tensor<B::InnerBackend, 5>| {
        let [b, c, t, h, w] = delta.dims();
        let g = delta.reshape([b, c, t * h * w]).matmul(cols.clone()).sum_dim(0); // [1, 3, c·K]
        f64::from(tensor_to_vec(g.powi_scalar(2).sum().sqrt())[0])
    };
    let ratio = weight_grad_norm(rec_grad) / (weight_grad_norm(g_grad) + 1e-4);
    ratio.clamp(0.0, 1e4)
}

/// Reconstruction quality of the VAE on some clips.
#[derive(Clone, Debug, serde::Serialize)]
pub struct VaeReport {
    /// Clips of T frames reconstructed.
    pub videos: usize,
    pub frames: usize,
    /// Mean PSNR over frames (dB), through the z2 posterior mean.
    pub psnr_db: f64,
    /// The same for the interim z2 encoding of the same frames read back as a picture (each
    /// 8×8 patch of a 4-frame group painted its mean colour): what a latent of the same size
    /// carries without learning.
    pub interim_z2_psnr_db: f64,
}

/// PSNR of the VAE (and of the interim encoding) on `videos` (each T frames) with their texts.
pub fn reconstruction_report(
    encoder: &VideoLatentEncoder,
    videos: &[(Vec<&[u8]>, String)],
    height: usize,
    width: usize,
) -> Result<VaeReport> {
    let (mut sum, mut interim, mut frames) = (0.0, 0.0, 0usize);
    for (video, text) in videos {
        let out = encoder.reconstruct(video, text, height, width)?;
        let painted = interim_picture(video, height, width);
        for ((f, r), p) in video.iter().zip(&out).zip(&painted) {
            sum += psnr(f, r);
            interim += psnr(f, p);
            frames += 1;
        }
    }
    let n = frames.max(1) as f64;
    Ok(VaeReport { videos: videos.len(), frames, psnr_db: sum / n, interim_z2_psnr_db: interim / n })
}

/// The interim z2's colour channels as frames: every pixel of an 8×8 patch of a group of 4
/// frames gets the group's mean colour over that patch.
fn interim_picture(video: &[&[u8]], height: usize, width: usize) -> Vec<Vec<u8>> {
    let mut out = vec![vec![0u8; height * width * 3]; video.len()];
    for g in 0..video.len() / 4 {
        for py in 0..height / 8 {
            for px in 0..width / 8 {
                let mut rgb = [0.0f64; 3];
                for f in &video[g * 4..g * 4 + 4] {
                    for y in py * 8..py * 8 + 8 {
                        for x in px * 8..px * 8 + 8 {
                            for (c, acc) in rgb.iter_mut().enumerate() {
                                *acc += f[(y * width + x) * 3 + c] as f64;
                            }
                        }
                    }
                }
                for frame in &mut out[g * 4..g * 4 + 4] {
                    for y in py * 8..py * 8 + 8 {
                        for x in px * 8..px * 8 + 8 {
                            for (c, acc) in rgb.iter().enumerate() {
                                frame[(y * width + x) * 3 + c] = (acc / 256.0).round() as u8;
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// How a `vae` run went.
pub fn summary(first: &dyn Fn(&str) -> f64, last: &dyn Fn(&str) -> f64) -> String {
    format!(
        "recon L1 {:.4} -> {:.4}, KL {:.2}, GAN generator {:.4}, discriminator {:.4}",
        first("recon_loss"),
        last("recon_loss"),
        last("kl_loss"),
        last("gan_g_loss"),
        last("gan_d_loss")
    )
}

/// `hyworld eval` of a `vae` checkpoint: reconstruction PSNR (through the z2 posterior mean)
/// of the held-out clips' samples' future frames, next to the PSNR of the interim z2 encoding
/// of the same frames.
pub fn evaluate(data: &CheckpointData, url: &str, request: &EvalRequest, progress: Progress<'_>) -> Result<Evaluation> {
    let cfg = data.job_config(url, &request.overrides)?;
    let encoder = VideoLatentEncoder::from_checkpoint_data(data, url)?;
    if cfg.data.holdout_clips == 0 {
        return Err(Error::Invalid("the checkpoint's job holds out no clips (data.holdout_clips = 0)".into()));
    }
    let clips = read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
    let dataset = TokenDataset::open(Storage::open(&cfg.data.url)?)?;
    let (_, held) = split_holdout(&cfg, &dataset)?;
    let t = cfg.data.latent_frames;
    let mut videos = Vec::with_capacity(held.len());
    for i in held {
        let (ci, k) =
            dataset.get(i)?.origin.ok_or_else(|| Error::Invalid(format!("held-out sample {i} has no clip")))?;
        let (clip, k) = (&clips[ci as usize], k as usize);
        let frames: Vec<&[u8]> = (k + 1..=k + t).map(|f| clip.frame(f)).collect();
        videos.push((frames, clip.scene_text(k)));
    }
    let (h, w) = (clips[0].height, clips[0].width);
    progress("reconstruct held-out clips", 0, videos.len());
    let report = reconstruction_report(&encoder, &videos, h, w)?;
    progress("reconstruct held-out clips", videos.len(), videos.len());
    let summary = serde_json::json!({ "checkpoint": url, "held_out_clips": cfg.data.holdout_clips, "vae": report });
    Ok(Evaluation { table: Vec::new(), summary, per_scene: None })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::Cpu;

    #[test]
    fn the_adaptive_gan_weight_is_the_ratio_of_last_layer_gradient_norms_from_autodiff() {
        use burn::optim::GradientsParams;
        type Ad = burn::backend::Autodiff<Cpu>;
        let device = Default::default();
        let dims = crate::tokenize::video_vae::tiny_dims(5, 4);
        let model = VaeModel::<Ad>::new(&dims, 11, &device);
        let mut rng = Rng::new(2);
        let frames: Vec<Vec<u8>> = (0..8).map(|_| (0..16 * 16 * 3).map(|_| rng.below(256) as u8).collect()).collect();
        let video: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
        let x = videos_to_tensor::<Ad>(&[video], 16, 16, &device);
        let text = model.vae.text_context(text_tensor(&[vec![1, 2]], 4, &device));
        let (pixels, share) = (3.0 * 8.0 * 256.0 * 2.0, 0.5);
        let frozen = model.discriminator.clone().no_grad();
        let weight_grad_norm = |loss: Tensor<Ad, 1>| {
            let params = GradientsParams::from_grads(loss.backward(), &model);
            let g = params.get::<Cpu, 5>(model.vae.spatial_decoder.conv_out.weight.id).unwrap();
            (tensor_to_vec(g).iter().map(|v| (*v as f64).powi(2)).sum::<f64>()).sqrt()
        };
        let out = model.vae.forward(x.clone(), &text, None);
        let rec = weight_grad_norm((out.reconstruction - x.clone()).abs().sum() / pixels);
        let out = model.vae.forward(x.clone(), &text, None);
        let generator = weight_grad_norm(frozen.forward(out.reconstruction).mean().neg() * share);
        let out = model.vae.forward(x.clone(), &text, None);
        let w = adaptive_gan_weight(&model, &frozen, &out.reconstruction, &x, &out.last_features, pixels, share);
        let expected = rec / (generator + 1e-4);
        assert!(w > 0.0 && (w - expected).abs() < 1e-3 * expected, "{w} vs {expected}");
    }

    #[test]
    fn the_interim_picture_of_constant_frames_is_exact() {
        let frame = vec![77u8; 8 * 16 * 3];
        let video: Vec<&[u8]> = (0..4).map(|_| frame.as_slice()).collect();
        assert!(interim_picture(&video, 8, 16).iter().all(|f| *f == frame));
    }
}
