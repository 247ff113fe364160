//! The `vq` stage: trains the learned image tokenizer (`tokenize/vqgan.rs`) on the clips'
//! frames through the same loop, sampler, gradient exchange and checkpoints as the other stages.
//! A training sample is the current frame of a dataset sample (its clip and frame are recorded
//! in the shards), so `data.holdout_clips` holds frames out here too.

use burn::module::Param;
use burn::tensor::Tensor;
use burn::tensor::backend::{AutodiffBackend, Backend};

use crate::checkpoint::weights::{KeyMap, match_weights};
use crate::checkpoint::{self};
use crate::config::JobConfig;
use crate::data::clip::Clip;
use crate::data::pipeline::read_raw;
use crate::data::shards::{Sample, TokenDataset};
use crate::kmeans;
use crate::model::params::{ParamTable, float_tensor, load_values, tensor_to_vec};
use crate::objective::Objective;
use crate::rng::Rng;
use crate::step::{LossNorm, LossSums};
use crate::storage::Storage;
use crate::tokenize::frames::FrameTokenizer;
use crate::tokenize::vqgan::{Vqgan, VqganDims, frames_to_tensor, psnr};
use crate::{Error, Result};

/// Frames whose encodings seed the codebook (k-means), so no code starts dead.
const CODEBOOK_INIT_FRAMES: usize = 64;
const CODEBOOK_INIT_ITERS: usize = 20;

/// One micro-batch of frames.
pub struct FrameBatch {
    pub frames: Vec<Vec<u8>>,
    pub height: usize,
    pub width: usize,
}

/// The tokenizer-training objective.
pub struct VqObjective {
    pub dims: VqganDims,
    pub beta: f64,
    pub entropy_weight: f64,
    pub entropy_temperature: f64,
    pub seed: u64,
    clips: Vec<Clip>,
    /// Dataset samples of the training clips: where codebook-init frames come from.
    init_frames: Vec<(u32, u32)>,
}

impl VqObjective {
    pub fn new(cfg: &JobConfig, dataset: &TokenDataset, train_ids: &[usize]) -> Result<Self> {
        let clips = read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
        let stride = (train_ids.len() / CODEBOOK_INIT_FRAMES).max(1);
        let init_frames = train_ids
            .iter()
            .step_by(stride)
            .take(CODEBOOK_INIT_FRAMES)
            .map(|&i| origin_of(&dataset.get(i)?))
            .collect::<Result<_>>()?;
        Ok(VqObjective {
            dims: VqganDims {
                channels: cfg.vq.channels,
                code_dim: cfg.vq.code_dim,
                codebook: cfg.tokens.visual_codebook as usize,
            },
            beta: cfg.vq.beta,
            entropy_weight: cfg.vq.entropy_weight,
            entropy_temperature: cfg.vq.entropy_temperature,
            seed: cfg.job.seed,
            clips,
            init_frames,
        })
    }

    fn frame(&self, (clip, frame): (u32, u32)) -> Result<&[u8]> {
        let c = self.clips.get(clip as usize).ok_or_else(|| Error::Invalid(format!("no raw clip {clip}")))?;
        if frame as usize >= c.num_frames() {
            return Err(Error::Invalid(format!("clip {clip} has no frame {frame}")));
        }
        Ok(c.frame(frame as usize))
    }
}

fn origin_of(s: &Sample) -> Result<(u32, u32)> {
    s.origin
        .ok_or_else(|| Error::Invalid("the vq stage needs shards that record each sample's clip; re-tokenize".into()))
}

/// The tokenizer's config as stored in its checkpoints.
pub fn dims_json(dims: &VqganDims) -> String {
    serde_json::json!({ "architectures": ["HyWorldVQGAN"], "vqgan": dims }).to_string()
}

fn dims_from_json(text: &str) -> Option<VqganDims> {
    let v: serde_json::Value = serde_json::from_str(text).ok()?;
    serde_json::from_value(v.get("vqgan")?.clone()).ok()
}

impl<B: AutodiffBackend> Objective<B> for VqObjective {
    type Model = Vqgan<B>;
    type Batch = FrameBatch;

    fn init_model(&self, device: &B::Device) -> Result<Vqgan<B>> {
        let mut model = Vqgan::<B>::new(&self.dims, self.seed, device);
        // k-means over the fresh encoder's outputs on spread-out training frames, so no code
        // starts far from every input.
        let (h, w) = (self.clips[0].height, self.clips[0].width);
        let frames = self.init_frames.iter().map(|&o| self.frame(o)).collect::<Result<Vec<_>>>()?;
        let z = model.encode(frames_to_tensor::<B>(&frames, h, w, device));
        let [b, d, zh, zw] = z.dims();
        // The lookup is by cosine: cluster the directions.
        let mut points = tensor_to_vec(z.permute([0, 2, 3, 1]).reshape([b * zh * zw, d]));
        for p in points.chunks_mut(d) {
            let n = p.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            p.iter_mut().for_each(|x| *x /= n);
        }
        let k = self.dims.codebook.min(b * zh * zw);
        let mut rng = Rng::derive(self.seed, "vqgan-codebook", 0);
        let (mut centers, _) = kmeans::fit(&points, d, k, CODEBOOK_INIT_ITERS, &mut rng);
        // More codes than init points: the rest are random points.
        while centers.len() < self.dims.codebook * d {
            let i = rng.below((b * zh * zw) as u64) as usize;
            centers.extend_from_slice(&points[i * d..(i + 1) * d]);
        }
        model.codebook = Param::from_tensor(float_tensor(centers, [self.dims.codebook, d], device));
        Ok(model)
    }

    fn model_config_json(&self) -> String {
        dims_json(&self.dims)
    }

    fn check_saved_config(&self, json: &str, url: &str) -> Result<()> {
        match dims_from_json(json) {
            Some(d) if d == self.dims => Ok(()),
            _ => Err(Error::Invalid(format!("{url}: not a VQ tokenizer checkpoint of this job's shape"))),
        }
    }

    fn batch(&self, samples: &[&Sample], _indices: &[usize], _first_ordinal: u64, _step: u64) -> Result<FrameBatch> {
        let frames = samples.iter().map(|s| Ok(self.frame(origin_of(s)?)?.to_vec())).collect::<Result<Vec<_>>>()?;
        Ok(FrameBatch { frames, height: self.clips[0].height, width: self.clips[0].width })
    }

    fn norm(&self, batches: &[FrameBatch]) -> LossNorm {
        let frames: usize = batches.iter().map(|b| b.frames.len()).sum();
        let (h, w) = batches.first().map_or((0, 0), |b| (b.height, b.width));
        LossNorm {
            recon_count: (frames * 3 * h * w) as f64,
            quant_count: (frames * self.dims.code_dim * (h / 8) * (w / 8)) as f64,
            ..LossNorm::default()
        }
    }

    fn loss(
        &self,
        model: &Vqgan<B>,
        batch: &FrameBatch,
        norm: LossNorm,
        device: &B::Device,
    ) -> (Tensor<B, 1>, LossSums) {
        let refs: Vec<&[u8]> = batch.frames.iter().map(Vec::as_slice).collect();
        let x = frames_to_tensor::<B>(&refs, batch.height, batch.width, device);
        let quantized = model.quantize(model.encode(x.clone()));
        let recon = (model.reconstruct(&quantized) - x).abs().sum();
        let n = batch.frames.len();
        let quant_count = (n * self.dims.code_dim * (batch.height / 8) * (batch.width / 8)) as f64;
        // A per-batch mean, scaled to this batch's share of the summed quantization terms.
        let entropy = quantized.entropy_penalty(self.entropy_temperature) * (self.entropy_weight * quant_count);
        let (z, q) = (quantized.z, quantized.q);
        let codebook = (z.clone().detach() - q.clone()).powi_scalar(2).sum();
        let commit = (z - q.detach()).powi_scalar(2).sum();
        let quant = codebook + commit * self.beta + entropy;
        let loss = recon.clone() / norm.recon_count.max(1.0) + quant.clone() / norm.quant_count.max(1.0);
        let v = tensor_to_vec(Tensor::cat(vec![recon, quant], 0));
        let sums = LossSums {
            recon: v[0] as f64,
            recon_count: (n * 3 * batch.height * batch.width) as f64,
            quant: v[1] as f64,
            quant_count,
            ..LossSums::default()
        };
        (loss, sums)
    }

    fn lambda_latent(&self) -> f64 {
        0.0
    }

    fn tokens(&self, batch: &FrameBatch) -> usize {
        batch.frames.len() * (batch.height / 8) * (batch.width / 8)
    }
}

/// The tokenizer a loaded `vq` checkpoint (`url`, for errors) holds.
pub fn model_from_checkpoint<B: Backend>(
    data: &checkpoint::CheckpointData,
    url: &str,
    device: &B::Device,
) -> Result<Vqgan<B>> {
    let dims = dims_from_json(&data.model_config_json)
        .ok_or_else(|| Error::format(url, "not a VQ tokenizer checkpoint (no `vqgan` model config)"))?;
    let model = Vqgan::<B>::new(&dims, 0, device);
    let table = ParamTable::of(&model);
    let (values, _) = match_weights(&table, &data.model, &KeyMap::identity(), false, url)?;
    Ok(load_values(model, values.into_iter().flatten().collect()))
}

/// Reconstruction quality and codebook use on some frames.
#[derive(Clone, Debug, serde::Serialize)]
pub struct VqReport {
    pub frames: usize,
    pub psnr_db: f64,
    /// Distinct codes used / codebook size.
    pub codebook_usage: f64,
}

/// PSNR and codebook use of an image tokenizer (learned or the interim k-means) on `frames`.
pub fn evaluate(tokenizer: &FrameTokenizer, frames: &[&[u8]], height: usize, width: usize) -> Result<VqReport> {
    let mut used = vec![false; tokenizer.codebook_size()];
    let mut psnr_sum = 0.0;
    for frame in frames {
        let codes = tokenizer.codes(frame, height, width)?;
        for &c in &codes {
            if let Some(u) = used.get_mut(c as usize) {
                *u = true;
            }
        }
        psnr_sum += psnr(frame, &tokenizer.decode(&codes, height, width));
    }
    Ok(VqReport {
        frames: frames.len(),
        psnr_db: psnr_sum / frames.len().max(1) as f64,
        codebook_usage: used.iter().filter(|&&u| u).count() as f64 / used.len().max(1) as f64,
    })
}
