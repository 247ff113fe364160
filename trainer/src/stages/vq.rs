//! The `vq` stage: trains the learned image tokenizer (`tokenize/vqgan.rs`) on the clips'
//! frames through the same loop, sampler, gradient exchange and checkpoints as the other stages.
//! A training sample is the current frame of a dataset sample (its clip and frame are recorded
//! in the shards), so `data.holdout_clips` holds frames out here too.

use burn::module::Param;
use burn::tensor::Tensor;
use burn::tensor::backend::AutodiffBackend;

use super::{Denominators, Draw, EvalRequest, Evaluation, Objective, StageInputs, Start};
use crate::checkpoint::CheckpointData;
use crate::data::pipeline::read_tokenizers;
use crate::data::raw::read_raw;
use crate::data::shards::Sample;
use crate::kmeans;
use crate::metrics::LossSums;
use crate::model::params::{float_tensor, tensor_to_vec};
use crate::rng::Rng;
use crate::sim::clip::Clip;
use crate::storage::Storage;
use crate::tokenize::frames::FrameTokenizer;
use crate::tokenize::vqgan::{Vqgan, VqganDims, config_from_json, config_json, frames_to_tensor, psnr};
use crate::{Error, Result};

/// The logged terms: mean L1 reconstruction, mean codebook + β commitment (+ entropy) term.
pub const TERMS: &[&str] = &["recon_loss", "quant_loss"];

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
    pub fn new(inputs: &StageInputs<'_>) -> Result<Self> {
        let (cfg, dataset, train_ids) = (inputs.cfg, inputs.dataset, inputs.train_ids);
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

/// Denominators of the `vq` loss over the global batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VqNorm {
    /// Pixel values reconstructed.
    pub recon_count: f64,
    /// Code values quantized.
    pub quant_count: f64,
}

impl Denominators for VqNorm {
    fn to_vec(&self) -> Vec<f64> {
        vec![self.recon_count, self.quant_count]
    }

    fn from_vec(v: &[f64]) -> Self {
        VqNorm { recon_count: v[0], quant_count: v[1] }
    }
}

impl<B: AutodiffBackend> Objective<B> for VqObjective {
    type Model = Vqgan<B>;
    type Batch = FrameBatch;
    type Norm = VqNorm;

    fn init_model(&self, device: &B::Device, _start: Start) -> Result<Vqgan<B>> {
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
        config_json(&self.dims)
    }

    fn check_saved_config(&self, json: &str, url: &str) -> Result<()> {
        match config_from_json(json, url) {
            Ok(d) if d == self.dims => Ok(()),
            _ => Err(Error::Invalid(format!("{url}: not a VQ tokenizer checkpoint of this job's shape"))),
        }
    }

    fn batch(&self, draw: &Draw<'_>) -> Result<FrameBatch> {
        let frames =
            draw.samples.iter().map(|s| Ok(self.frame(origin_of(s)?)?.to_vec())).collect::<Result<Vec<_>>>()?;
        Ok(FrameBatch { frames, height: self.clips[0].height, width: self.clips[0].width })
    }

    fn norm(&self, batches: &[FrameBatch]) -> VqNorm {
        let frames: usize = batches.iter().map(|b| b.frames.len()).sum();
        let (h, w) = batches.first().map_or((0, 0), |b| (b.height, b.width));
        VqNorm {
            recon_count: (frames * 3 * h * w) as f64,
            quant_count: (frames * self.dims.code_dim * (h / 8) * (w / 8)) as f64,
        }
    }

    fn loss(
        &self,
        model: &Vqgan<B>,
        batch: &FrameBatch,
        norm: &VqNorm,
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
        let sums = LossSums::new().mean("recon_loss", v[0] as f64, (n * 3 * batch.height * batch.width) as f64).mean(
            "quant_loss",
            v[1] as f64,
            quant_count,
        );
        (loss, sums)
    }

    /// `recon + quant`.
    fn total(&self, sums: &LossSums) -> f64 {
        sums.mean_of("recon_loss") + sums.mean_of("quant_loss")
    }

    fn tokens(&self, batch: &FrameBatch) -> usize {
        batch.frames.len() * (batch.height / 8) * (batch.width / 8)
    }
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
pub fn tokenizer_report(tokenizer: &FrameTokenizer, frames: &[&[u8]], height: usize, width: usize) -> Result<VqReport> {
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

/// How a `vq` run went.
pub fn summary(first: &dyn Fn(&str) -> f64, last: &dyn Fn(&str) -> f64) -> String {
    format!(
        "recon L1 {:.4} -> {:.4}, codebook + commitment + entropy {:.4}",
        first("recon_loss"),
        last("recon_loss"),
        last("quant_loss")
    )
}

/// `hyworld eval` of a `vq` checkpoint: PSNR and codebook use on every frame of the held-out
/// clips, next to the image tokenizer of the dataset the stage trained on.
pub fn evaluate(data: &CheckpointData, url: &str, request: &EvalRequest) -> Result<Evaluation> {
    let cfg = data.job_config(url, &request.overrides)?;
    let learned = FrameTokenizer::from_checkpoint_data(data, url)?;
    let clips = read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
    let held = cfg.data.holdout_clips.min(clips.len());
    if held == 0 {
        return Err(Error::Invalid("the checkpoint's job holds out no clips (data.holdout_clips = 0)".into()));
    }
    let frames: Vec<&[u8]> =
        clips[clips.len() - held..].iter().flat_map(|c| (0..c.num_frames()).map(move |f| c.frame(f))).collect();
    let (h, w) = (clips[0].height, clips[0].width);
    let report = tokenizer_report(&learned, &frames, h, w)?;
    let (_, interim) = read_tokenizers(&Storage::open(&cfg.data.url)?)?;
    let reference = tokenizer_report(&interim, &frames, h, w)?;
    let summary = serde_json::json!({
        "checkpoint": url,
        "held_out_clips": held,
        "vq": report,
        "dataset_tokenizer": { "file": interim.file_name(), "report": reference },
    });
    Ok(Evaluation { table: Vec::new(), summary, per_scene: None })
}
