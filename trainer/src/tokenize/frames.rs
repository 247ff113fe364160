//! The image tokenizer a dataset's visual tokens come from: the learned VQGAN of the `vq` stage
//! (`hyworld data tokenize --vq CKPT`), or the interim k-means codebook over 8×8 patch features
//! that `data tokenize` fits when no learned tokenizer is given (the documented fallback).
//! Stored next to the shards under the name the index records.

use std::collections::BTreeMap;

use crate::checkpoint::weights::{KeyMap, Missing, restore};
use crate::checkpoint::{CheckpointData, read_host_tensors};
use crate::model::params::{ParamTable, export_params};
use crate::tensorfile::{NamedTensor, TensorFile, write_tensors};
use crate::tokenize::vq::{VQ_FILE, VqCodebook, patch_features};
use crate::tokenize::vqgan::{Vqgan, VqganDims, config_from_json, config_json, frames_to_tensor, tensor_to_frames};
use crate::{Error, Result};

/// File name of a learned tokenizer next to the shards.
pub const VQGAN_FILE: &str = "vqgan.safetensors";
pub const VQGAN_FORMAT: &str = "hyworld-vqgan-v1";

type Cpu = burn::backend::NdArray<f32>;

/// One of the two image tokenizers.
pub enum FrameTokenizer {
    KMeans(VqCodebook),
    Learned(Box<Vqgan<Cpu>>, VqganDims),
}

impl FrameTokenizer {
    /// A learned tokenizer from a `vq` stage checkpoint.
    pub fn from_checkpoint(url: &str) -> Result<Self> {
        Self::from_checkpoint_data(&crate::checkpoint::load(url)?, url)
    }

    /// The same from a checkpoint already loaded (`url` names it in errors).
    pub fn from_checkpoint_data(data: &CheckpointData, url: &str) -> Result<Self> {
        let dims = config_from_json(&data.model_config_json, url)?;
        let fresh = Vqgan::<Cpu>::new(&dims, 0, &Default::default());
        let (model, _) = restore(fresh, &data.model, &KeyMap::identity(), Missing::Refuse, url)?;
        Ok(FrameTokenizer::Learned(Box::new(model), dims))
    }

    /// Codebook size.
    pub fn codebook_size(&self) -> usize {
        match self {
            FrameTokenizer::KMeans(vq) => vq.size,
            FrameTokenizer::Learned(_, d) => d.codebook,
        }
    }

    /// The codes of one frame (row-major over the H/8 × W/8 grid).
    pub fn codes(&self, frame: &[u8], height: usize, width: usize) -> Result<Vec<u32>> {
        match self {
            FrameTokenizer::KMeans(vq) => Ok(vq.quantize(&patch_features(frame, height, width)?)),
            FrameTokenizer::Learned(m, _) => {
                let x = frames_to_tensor::<Cpu>(&[frame], height, width, &Default::default());
                let codes: Vec<i64> = m.tokenize(x).into_data().convert::<i64>().to_vec().unwrap_or_default();
                Ok(codes.into_iter().map(|c| c as u32).collect())
            }
        }
    }

    /// A frame back from its codes.
    pub fn decode(&self, codes: &[u32], height: usize, width: usize) -> Vec<u8> {
        match self {
            FrameTokenizer::KMeans(vq) => vq.decode_frame(codes, height, width),
            FrameTokenizer::Learned(m, _) => {
                let ids = crate::model::params::int_tensor::<Cpu, 2>(
                    codes.iter().map(|&c| c as i64).collect(),
                    [1, codes.len()],
                    &Default::default(),
                );
                tensor_to_frames(m.decode_codes(ids, height / 8, width / 8)).pop().unwrap_or_default()
            }
        }
    }

    /// The file it is stored in next to the shards.
    pub fn file_name(&self) -> &'static str {
        match self {
            FrameTokenizer::KMeans(_) => VQ_FILE,
            FrameTokenizer::Learned(..) => VQGAN_FILE,
        }
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        match self {
            FrameTokenizer::KMeans(vq) => vq.to_safetensors(),
            FrameTokenizer::Learned(m, dims) => {
                let tensors: Vec<NamedTensor> = export_params(m.as_ref(), &ParamTable::of(m.as_ref()))
                    .into_iter()
                    .map(|t| NamedTensor::f32(t.name, t.shape, t.data))
                    .collect();
                let meta = BTreeMap::from([
                    ("format".to_string(), VQGAN_FORMAT.to_string()),
                    ("config".to_string(), config_json(dims)),
                ]);
                write_tensors(&tensors, &meta)
            }
        }
    }

    /// Read the tokenizer stored as `file_name` (`location` names it in errors).
    pub fn from_safetensors(file_name: &str, bytes: &[u8], location: &str) -> Result<Self> {
        if file_name != VQGAN_FILE {
            return Ok(FrameTokenizer::KMeans(VqCodebook::from_safetensors(bytes, location)?));
        }
        let file = TensorFile::parse(bytes, location)?;
        if file.meta("format")? != VQGAN_FORMAT {
            return Err(Error::format(location, format!("metadata format is not {VQGAN_FORMAT:?}")));
        }
        let dims = config_from_json(file.meta("config")?, location)?;
        let fresh = Vqgan::<Cpu>::new(&dims, 0, &Default::default());
        let (model, _) = restore(fresh, &read_host_tensors(&file)?, &KeyMap::identity(), Missing::Refuse, location)?;
        Ok(FrameTokenizer::Learned(Box::new(model), dims))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_learned_tokenizer_round_trips_through_its_file_and_codes_stay_in_range() {
        let dims = VqganDims { channels: 4, code_dim: 3, codebook: 8 };
        let t = FrameTokenizer::Learned(Box::new(Vqgan::new(&dims, 5, &Default::default())), dims);
        let frame: Vec<u8> = (0..32 * 64 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let codes = t.codes(&frame, 32, 64).unwrap();
        assert_eq!(codes.len(), 32);
        assert!(codes.iter().all(|&c| c < 8));
        let back = FrameTokenizer::from_safetensors(VQGAN_FILE, &t.to_safetensors().unwrap(), "t").unwrap();
        assert_eq!(back.codes(&frame, 32, 64).unwrap(), codes);
        assert_eq!(back.decode(&codes, 32, 64), t.decode(&codes, 32, 64));
    }
}
