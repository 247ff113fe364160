//! Host-side training batches: next-token labels and per-target loss weights from the id
//! ranges, the Q positions and the z2 targets.

use super::sequence::drop_parts;
use super::shards::Sample;
use crate::config::PretrainConfig;
use crate::tokenize::vocab::{Modality, VocabLayout};

/// Label value of a position that carries no loss (PyTorch's ignore_index).
pub const IGNORE: i32 = -100;

/// One (micro-)batch of pre-training samples, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct PretrainBatch {
    pub batch: usize,
    pub seq_len: usize,
    pub latent_dim: usize,
    /// [batch, seq] global token ids.
    pub input_ids: Vec<i32>,
    /// [batch, seq] next-token targets, IGNORE where there is no loss.
    pub labels: Vec<i32>,
    /// [batch, seq] loss weight of each target (1 language/action, λ1 vision, 0 ignored).
    pub loss_weights: Vec<f32>,
    /// [batch, seq] modality code of each target.
    pub target_modality: Vec<u8>,
    /// [batch] index of Q in each row (0 in a sequence without Q).
    pub q_positions: Vec<i32>,
    /// [batch, latent_dim] z2 targets.
    pub z2: Vec<f32>,
}

impl PretrainBatch {
    /// Batch `samples` (all of the same `seq_len`).
    pub fn from_samples(samples: &[&Sample], layout: &VocabLayout, lambda_vision: f64) -> Self {
        Self::from_samples_with(samples, layout, lambda_vision, &PretrainConfig::default())
    }

    /// Batch `samples` with only the sequence parts `parts` keeps (the ablation variants).
    pub fn from_samples_with(
        samples: &[&Sample],
        layout: &VocabLayout,
        lambda_vision: f64,
        parts: &PretrainConfig,
    ) -> Self {
        let seq_len = samples.first().map_or(0, |s| s.input_ids.len());
        let latent_dim = samples.first().map_or(0, |s| s.z2.len());
        let (input_ids, q_positions): (Vec<i32>, Vec<i32>) = if parts.query_token && parts.future_vision {
            let ids = samples.iter().flat_map(|s| s.input_ids.iter().map(|&x| x as i32)).collect();
            (ids, samples.iter().map(|s| s.q_pos as i32).collect())
        } else {
            let mut ids = Vec::with_capacity(samples.len() * seq_len);
            let mut qs = Vec::with_capacity(samples.len());
            for s in samples {
                let (kept, q) = drop_parts(&s.input_ids, s.q_pos, parts);
                ids.extend(kept.iter().map(|&x| x as i32));
                qs.push(q.unwrap_or(0) as i32);
            }
            (ids, qs)
        };
        let z2 = samples.iter().flat_map(|s| s.z2.iter().copied()).collect();
        Self::from_parts(samples.len(), seq_len, latent_dim, input_ids, q_positions, z2, layout, lambda_vision)
    }

    /// Build labels and weights from ids (used for data read back from a dumped batch too).
    /// With λ1 = 0 vision tokens are no targets at all, so no vision CE is computed or logged.
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        batch: usize,
        seq_len: usize,
        latent_dim: usize,
        input_ids: Vec<i32>,
        q_positions: Vec<i32>,
        z2: Vec<f32>,
        layout: &VocabLayout,
        lambda_vision: f64,
    ) -> Self {
        let mut labels = vec![IGNORE; batch * seq_len];
        let mut loss_weights = vec![0.0; batch * seq_len];
        let mut target_modality = vec![Modality::None as u8; batch * seq_len];
        for row in 0..batch {
            for i in 0..seq_len.saturating_sub(1) {
                let target = input_ids[row * seq_len + i + 1];
                let modality = layout.modality(target as u32);
                let weight = match modality {
                    Modality::None => continue,
                    Modality::Vision if lambda_vision == 0.0 => continue,
                    Modality::Language | Modality::Action => 1.0,
                    Modality::Vision => lambda_vision as f32,
                };
                labels[row * seq_len + i] = target;
                loss_weights[row * seq_len + i] = weight;
                target_modality[row * seq_len + i] = modality as u8;
            }
        }
        PretrainBatch { batch, seq_len, latent_dim, input_ids, labels, loss_weights, target_modality, q_positions, z2 }
    }

    /// Σ w over this batch's targets.
    pub fn weight_sum(&self) -> f64 {
        self.loss_weights.iter().map(|&w| w as f64).sum()
    }

    /// Non-padding tokens in the batch (for tokens/s).
    pub fn real_tokens(&self) -> usize {
        self.input_ids.iter().filter(|&&x| x as u32 != crate::tokenize::vocab::PAD).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenize::vocab;

    #[test]
    fn labels_shift_by_one_and_weights_follow_the_target_range() {
        let l = VocabLayout { specials: 16, language: 4, visual: 4, action: 4 };
        // [bos] lang [boi] vis [eoi] Q [boa] act [eoa] pad
        let ids = vec![
            vocab::BOS as i32,
            l.language_id(1) as i32,
            vocab::BOI as i32,
            l.visual_id(2) as i32,
            vocab::EOI as i32,
            vocab::QUERY as i32,
            vocab::BOA as i32,
            l.action_id(3) as i32,
            vocab::EOA as i32,
            vocab::PAD as i32,
        ];
        let b = PretrainBatch::from_parts(1, ids.len(), 1, ids.clone(), vec![5], vec![0.0], &l, 0.5);
        assert_eq!(b.labels, vec![ids[1], IGNORE, ids[3], IGNORE, IGNORE, ids[6], ids[7], ids[8], IGNORE, IGNORE]);
        assert_eq!(b.loss_weights, vec![1.0, 0.0, 0.5, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        assert_eq!(b.weight_sum(), 4.5);
        assert_eq!(b.real_tokens(), 9);
        // λ1 = 0 (the pure latent world model): the vision code is no target at all.
        let b = PretrainBatch::from_parts(1, ids.len(), 1, ids.clone(), vec![5], vec![0.0], &l, 0.0);
        assert_eq!(b.labels[2], IGNORE);
        assert_eq!(b.target_modality[2], Modality::None as u8);
        assert_eq!(b.weight_sum(), 4.0);
    }
}

/// Format tag of a dumped batch file.
pub const BATCH_FORMAT: &str = "hyworld-batch-v1";

impl PretrainBatch {
    /// The debug-contract file: `input_ids`, `labels`, `loss_weights`, `q_positions`, `z2`.
    pub fn to_safetensors(&self) -> crate::Result<Vec<u8>> {
        use crate::tensorfile::{NamedTensor, write_tensors};
        let (b, s) = (self.batch, self.seq_len);
        let meta = std::collections::BTreeMap::from([("format".to_string(), BATCH_FORMAT.to_string())]);
        write_tensors(
            &[
                NamedTensor::i32("input_ids", vec![b, s], self.input_ids.clone()),
                NamedTensor::i32("labels", vec![b, s], self.labels.clone()),
                NamedTensor::f32("loss_weights", vec![b, s], self.loss_weights.clone()),
                NamedTensor::i32("q_positions", vec![b], self.q_positions.clone()),
                NamedTensor::f32("z2", vec![b, self.latent_dim], self.z2.clone()),
            ],
            &meta,
        )
    }

    /// Read a batch file; labels and weights are taken as stored, the target modality is
    /// derived from the labels' id ranges.
    pub fn from_safetensors(bytes: &[u8], location: &str, layout: &VocabLayout) -> crate::Result<Self> {
        use crate::Error;
        let file = crate::tensorfile::TensorFile::parse(bytes, location)?;
        let (shape, input_ids) = file.i32("input_ids")?;
        let [b, s] = shape[..] else {
            return Err(Error::format(location, format!("input_ids must be [batch, seq], got {shape:?}")));
        };
        let (ls, labels) = file.i32("labels")?;
        file.check_shape("labels", &ls, &[b, s])?;
        let loss_weights = file.f32_shaped("loss_weights", &[b, s])?;
        let (qs, q_positions) = file.i32("q_positions")?;
        file.check_shape("q_positions", &qs, &[b])?;
        let (zs, z2) = file.f32("z2")?;
        if zs.len() != 2 || zs[0] != b {
            return Err(Error::format(location, format!("z2 must be [batch, latent_dim], got {zs:?}")));
        }
        let vocab = layout.vocab_size() as i32;
        if let Some(bad) =
            input_ids.iter().chain(labels.iter().filter(|&&l| l != IGNORE)).find(|&&x| x < 0 || x >= vocab)
        {
            return Err(Error::format(location, format!("token id {bad} outside the vocabulary (size {vocab})")));
        }
        if let Some(bad) = q_positions.iter().find(|&&q| q < 0 || q as usize >= s) {
            return Err(Error::format(location, format!("q_positions entry {bad} outside the sequence")));
        }
        let target_modality = labels
            .iter()
            .map(|&l| if l == IGNORE { Modality::None as u8 } else { layout.modality(l as u32) as u8 })
            .collect();
        Ok(PretrainBatch {
            batch: b,
            seq_len: s,
            latent_dim: zs[1],
            input_ids,
            labels,
            loss_weights,
            target_modality,
            q_positions,
            z2,
        })
    }
}
