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

use std::collections::BTreeMap;

use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::backend::{AutodiffBackend, Backend};

use crate::checkpoint::read_host_tensors;
use crate::checkpoint::weights::{KeyMap, match_weights};
use crate::checkpoint::{self};
use crate::config::JobConfig;
use crate::data::clip::{COMMAND_TEXTS, Clip};
use crate::data::pipeline::read_raw;
use crate::data::shards::{Sample, TokenDataset};
use crate::model::params::{ParamTable, export_params, float_tensor, load_values, tensor_to_vec};
use crate::objective::Objective;
use crate::rng::Rng;
use crate::step::{LossNorm, LossSums};
use crate::storage::Storage;
use crate::tensorfile::{NamedTensor, TensorFile, write_tensors};
use crate::tokenize::video_vae::{
    PatchDiscriminator, VideoVae, VideoVaeDims, conv_padding, hinge_discriminator_loss, im2col, tensor_to_videos,
    text_tensor, videos_to_tensor,
};
use crate::tokenize::vqgan::psnr;
use crate::tokenize::words::WordTokenizer;
use crate::{Error, Result};

/// File name of a video VAE stored next to the shards it encoded z2 for.
pub const VAE_FILE: &str = "video_vae.safetensors";
pub const VAE_FORMAT: &str = "hyworld-video-vae-v1";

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

/// The text of a sample at frame `k` of `clip`: its command words and the clip's description.
pub fn scene_text(clip: &Clip, k: usize) -> String {
    let command = COMMAND_TEXTS.get(clip.commands[k] as usize).copied().unwrap_or("unknown");
    format!("{command} {}", clip.description)
}

/// The VAE's config as stored in checkpoints: its sizes and its text vocabulary.
pub fn config_json(dims: &VideoVaeDims, words: &WordTokenizer) -> String {
    serde_json::json!({ "architectures": ["HyWorldVideoVAE"], "video_vae": dims, "text_words": words.words })
        .to_string()
}

fn config_from_json(text: &str, location: &str) -> Result<(VideoVaeDims, WordTokenizer)> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| Error::format(location, e.to_string()))?;
    let bad = || Error::format(location, "not a video VAE (its model config has no `video_vae` entry)");
    let dims: VideoVaeDims = serde_json::from_value(v.get("video_vae").cloned().ok_or_else(bad)?).map_err(|_| bad())?;
    let words: Vec<String> =
        serde_json::from_value(v.get("text_words").cloned().ok_or_else(bad)?).map_err(|_| bad())?;
    Ok((dims, WordTokenizer { words }))
}

/// Whether a checkpoint's model config is a video VAE's.
pub fn is_vae_config(json: &str) -> bool {
    json.contains("\"video_vae\"")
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
    pub fn new(cfg: &JobConfig, _train_ids: &[usize], _dataset: &TokenDataset) -> Result<Self> {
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

impl<B: AutodiffBackend> Objective<B> for VaeObjective {
    type Model = VaeModel<B>;
    type Batch = VideoBatch;

    fn init_model(&self, device: &B::Device) -> Result<VaeModel<B>> {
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

    fn batch(&self, samples: &[&Sample], _indices: &[usize], first_ordinal: u64, step: u64) -> Result<VideoBatch> {
        let (mut videos, mut texts) = (Vec::new(), Vec::new());
        let (mut noise_z1, mut noise_z2) = (Vec::new(), Vec::new());
        let (h, w) = (self.clips[0].height, self.clips[0].width);
        let c = self.dims.latent_channels;
        let z1 = c * self.frames * (h / 8) * (w / 8);
        for (j, s) in samples.iter().enumerate() {
            let (clip, k) = self.clip(s)?;
            videos.push((k + 1..=k + self.frames).flat_map(|f| clip.frame(f).iter().copied()).collect());
            texts.push(self.words.encode(&scene_text(clip, k)));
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
            gan: step >= self.gan_start_step,
        })
    }

    fn norm(&self, batches: &[VideoBatch]) -> LossNorm {
        let pixels: usize = batches.iter().map(|b| b.videos.len() * b.pixels_per_sample()).sum();
        LossNorm { recon_count: pixels as f64, ..LossNorm::default() }
    }

    fn loss(
        &self,
        model: &VaeModel<B>,
        batch: &VideoBatch,
        norm: LossNorm,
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
        let pixels = norm.recon_count.max(1.0);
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
        let sums = LossSums {
            recon: v[0],
            recon_count: (n * batch.pixels_per_sample()) as f64,
            kl: v[1],
            kl_count: n as f64,
            gan_generator: g * n as f64,
            gan_discriminator: d * n as f64,
            gan_count,
            weighted_kl_gan: self.lambda_kl * v[1] / pixels + (self.lambda_gan * d_weight * g + d) * share,
            ..LossSums::default()
        };
        (loss, sums)
    }

    fn lambda_latent(&self) -> f64 {
        0.0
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

type Cpu = burn::backend::NdArray<f32>;

/// A trained VAE on the CPU, for z2 extraction and evaluation.
pub struct VideoLatentEncoder {
    pub model: VideoVae<Cpu>,
    pub dims: VideoVaeDims,
    pub words: WordTokenizer,
}

impl VideoLatentEncoder {
    /// The VAE a `vae` stage checkpoint holds.
    pub fn from_checkpoint(url: &str) -> Result<Self> {
        Self::from_checkpoint_data(&checkpoint::load(url)?, url)
    }

    /// The same from a checkpoint already loaded (`url` names it in errors).
    pub fn from_checkpoint_data(data: &checkpoint::CheckpointData, url: &str) -> Result<Self> {
        let (dims, words) = config_from_json(&data.model_config_json, url)?;
        let model = VaeModel::<Cpu>::new(&dims, 0, &Default::default());
        let table = ParamTable::of(&model);
        let (values, _) = match_weights(&table, &data.model, &KeyMap::identity(), false, url)?;
        let model = load_values(model, values.into_iter().flatten().collect());
        Ok(VideoLatentEncoder { model: model.vae, dims, words })
    }

    fn inputs(
        &self,
        frames: &[&[u8]],
        text: &str,
        height: usize,
        width: usize,
    ) -> Result<(Tensor<Cpu, 5>, Tensor<Cpu, 2, burn::tensor::Int>)> {
        if frames.is_empty() || frames.len() % 4 != 0 || height % 8 != 0 || width % 8 != 0 {
            return Err(Error::Invalid(format!(
                "the video VAE needs a multiple of 4 frames with sides multiple of 8, got {} of {height}×{width}",
                frames.len()
            )));
        }
        if frames.iter().any(|f| f.len() != height * width * 3) {
            return Err(Error::Invalid(format!("video VAE frames must be {height}×{width}×3")));
        }
        let device = Default::default();
        let x = videos_to_tensor::<Cpu>(&[frames.to_vec()], height, width, &device);
        Ok((x, text_tensor(&[self.words.encode(text)], self.dims.text_len, &device)))
    }

    /// z2 of `frames` with `text`: the posterior mean, C-order (c′, T/4, H/8, W/8) — the layout
    /// of the interim encoding (`data/latent.rs`).
    pub fn latent(&self, frames: &[&[u8]], text: &str, height: usize, width: usize) -> Result<Vec<f32>> {
        let (x, ids) = self.inputs(frames, text, height, width)?;
        let ctx = self.model.text_context(ids);
        Ok(tensor_to_vec(self.model.latent(x, &ctx)))
    }

    /// The frames decoded from their z2 posterior mean.
    pub fn reconstruct(&self, frames: &[&[u8]], text: &str, height: usize, width: usize) -> Result<Vec<Vec<u8>>> {
        let (x, ids) = self.inputs(frames, text, height, width)?;
        let ctx = self.model.text_context(ids);
        let out = self.model.forward(x, &ctx, None);
        Ok(tensor_to_videos(out.reconstruction).pop().unwrap_or_default())
    }

    /// The VAE as a safetensors file (stored next to the shards whose z2 it encoded).
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let tensors: Vec<NamedTensor> = export_params(&self.model, &ParamTable::of(&self.model))
            .into_iter()
            .map(|t| NamedTensor::f32(t.name, t.shape, t.data))
            .collect();
        let meta = BTreeMap::from([
            ("format".to_string(), VAE_FORMAT.to_string()),
            ("config".to_string(), config_json(&self.dims, &self.words)),
        ]);
        write_tensors(&tensors, &meta)
    }

    /// Read a VAE written by [`VideoLatentEncoder::to_safetensors`] (`location` names it in errors).
    pub fn from_safetensors(bytes: &[u8], location: &str) -> Result<Self> {
        let file = TensorFile::parse(bytes, location)?;
        if file.meta("format")? != VAE_FORMAT {
            return Err(Error::format(location, format!("metadata format is not {VAE_FORMAT:?}")));
        }
        let (dims, words) = config_from_json(file.meta("config")?, location)?;
        let model = VideoVae::<Cpu>::new(&dims, 0, &Default::default());
        let table = ParamTable::of(&model);
        let (values, _) = match_weights(&table, &read_host_tensors(&file)?, &KeyMap::identity(), false, location)?;
        Ok(VideoLatentEncoder { model: load_values(model, values.into_iter().flatten().collect()), dims, words })
    }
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
pub fn evaluate(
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_encoder_round_trips_through_its_file_and_gives_z2_of_the_interim_shape() {
        let words = WordTokenizer::fit(["go left", "a road"]);
        let dims = crate::tokenize::video_vae::tiny_dims(words.vocab_size() as usize + 1, 6);
        let e = VideoLatentEncoder { model: VideoVae::new(&dims, 3, &Default::default()), dims, words };
        let frames: Vec<Vec<u8>> =
            (0..8).map(|f| (0..32 * 64 * 3).map(|i| ((i * 5 + f * 31) % 256) as u8).collect()).collect();
        let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
        let z = e.latent(&refs, "go left a road", 32, 64).unwrap();
        assert_eq!(z.len(), 4 * 2 * 4 * 8);
        let back = VideoLatentEncoder::from_safetensors(&e.to_safetensors().unwrap(), "t").unwrap();
        assert_eq!(back.latent(&refs, "go left a road", 32, 64).unwrap(), z);
        assert!(e.latent(&refs[..3], "x", 32, 64).is_err());
    }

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
