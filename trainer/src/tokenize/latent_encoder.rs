//! The trained video VAE as the tokenizer of z2: the `vae` stage's checkpoint (or the file stored
//! next to the shards whose z2 it encoded) loaded on the CPU, the posterior mean of the future
//! frames given the scene text, and the VAE's config as checkpoints store it.

use std::collections::BTreeMap;

use burn::tensor::Tensor;

use crate::checkpoint::weights::{KeyMap, Missing, restore};
use crate::checkpoint::{CheckpointData, read_host_tensors};
use crate::model::params::{ParamTable, export_params, tensor_to_vec};
use crate::tensorfile::{NamedTensor, TensorFile, write_tensors};
use crate::tokenize::video_vae::{VideoVae, VideoVaeDims, tensor_to_videos, text_tensor, videos_to_tensor};
use crate::tokenize::words::WordTokenizer;
use crate::{Error, Result};

/// File name of a video VAE stored next to the shards it encoded z2 for.
pub const VAE_FILE: &str = "video_vae.safetensors";
pub const VAE_FORMAT: &str = "hyworld-video-vae-v1";
/// Where the VAE's parameters sit in a `vae` stage checkpoint (the stage's model is the VAE
/// and its discriminator).
pub const TRAINED_PREFIX: &str = "vae.";

type Cpu = burn::backend::NdArray<f32>;

/// The VAE's config as stored in checkpoints: its sizes and its text vocabulary.
pub fn config_json(dims: &VideoVaeDims, words: &WordTokenizer) -> String {
    serde_json::json!({ "architectures": ["HyWorldVideoVAE"], "video_vae": dims, "text_words": words.words })
        .to_string()
}

/// Read what [`config_json`] wrote (`location` names it in errors).
pub fn config_from_json(text: &str, location: &str) -> Result<(VideoVaeDims, WordTokenizer)> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| Error::format(location, e.to_string()))?;
    let bad = || Error::format(location, "not a video VAE (its model config has no `video_vae` entry)");
    let dims: VideoVaeDims = serde_json::from_value(v.get("video_vae").cloned().ok_or_else(bad)?).map_err(|_| bad())?;
    let words: Vec<String> =
        serde_json::from_value(v.get("text_words").cloned().ok_or_else(bad)?).map_err(|_| bad())?;
    Ok((dims, WordTokenizer { words }))
}

/// A trained VAE on the CPU, for z2 extraction and evaluation.
pub struct VideoLatentEncoder {
    pub model: VideoVae<Cpu>,
    pub dims: VideoVaeDims,
    pub words: WordTokenizer,
}

impl VideoLatentEncoder {
    /// The VAE a `vae` stage checkpoint holds.
    pub fn from_checkpoint(url: &str) -> Result<Self> {
        Self::from_checkpoint_data(&crate::checkpoint::load(url)?, url)
    }

    /// The same from a checkpoint already loaded (`url` names it in errors). The stage trains
    /// the VAE beside its discriminator, whose parameters (`discriminator.…`) are left unread.
    pub fn from_checkpoint_data(data: &CheckpointData, url: &str) -> Result<Self> {
        let (dims, words) = config_from_json(&data.model_config_json, url)?;
        let fresh = VideoVae::<Cpu>::new(&dims, 0, &Default::default());
        let (model, _) = restore(fresh, &data.model, &KeyMap::strip(TRAINED_PREFIX), Missing::Refuse, url)?;
        Ok(VideoLatentEncoder { model, dims, words })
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
        let fresh = VideoVae::<Cpu>::new(&dims, 0, &Default::default());
        let (model, _) = restore(fresh, &read_host_tensors(&file)?, &KeyMap::identity(), Missing::Refuse, location)?;
        Ok(VideoLatentEncoder { model, dims, words })
    }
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
}
