//! Tokenized dataset shards: fixed-length samples in safetensors files plus `index.json`,
//! read lazily through object storage (format in `docs/data-format.md`).

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use crate::storage::{Storage, sha256_hex};
use crate::tensorfile::{NamedTensor, TensorFile, write_tensors};
use crate::tokenize::vocab::VocabLayout;
use crate::{Error, Result};

/// Name of the dataset index object.
pub const INDEX_FILE: &str = "index.json";
/// Format tag of the index and of every shard.
pub const FORMAT: &str = "hyworld-tokens-v1";

/// One shard file of the index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub samples: usize,
    /// Hex SHA-256 of the file, checked on every read.
    pub sha256: String,
}

/// `index.json`: what every shard holds and how it was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetIndex {
    pub format: String,
    /// Tokens per sample (padded).
    pub seq_len: usize,
    /// z2 shape [c′, T/4, H/8, W/8].
    pub latent_shape: [usize; 4],
    /// Vocabulary ranges the ids use.
    pub vocab: VocabLayout,
    /// Past ego-relative deltas per sample (for co-fine-tuning).
    pub history_steps: usize,
    /// Future ego-relative deltas per sample.
    pub future_steps: usize,
    pub num_samples: usize,
    pub shards: Vec<ShardEntry>,
    /// Tokenizer artefacts next to the index.
    pub tokenizer_file: String,
    pub vq_codebook_file: String,
    /// Where the raw clips came from.
    pub source: String,
    /// The video VAE (next to the index) whose posterior means the z2 are; absent: the
    /// interim encoding of `data/latent.rs`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latent_file: Option<String>,
}

impl DatasetIndex {
    pub fn latent_dim(&self) -> usize {
        self.latent_shape.iter().product()
    }
}

/// One training sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// [seq_len] global token ids, right-padded.
    pub input_ids: Vec<u32>,
    /// [seq_len] modality code of each token.
    pub modality: Vec<u8>,
    pub q_pos: usize,
    /// Tokens before padding.
    pub length: usize,
    /// [latent_dim] z2 target.
    pub z2: Vec<f32>,
    /// Past SE(2) deltas (dx, dy, dθ), oldest first, in metres/radians (not normalised).
    pub history: Vec<[f32; 3]>,
    /// Future SE(2) deltas from the current pose, 0.5 s apart.
    pub future: Vec<[f32; 3]>,
    /// Future poses in the current ego frame (x, y, heading).
    pub future_poses: Vec<[f32; 3]>,
    /// Driving command at the current frame.
    pub command: u8,
    /// Where the sample comes from: (clip number in the raw index, current frame). Shards
    /// written before this field existed have none.
    pub origin: Option<(u32, u32)>,
}

fn triples(v: &[[f32; 3]]) -> Vec<f32> {
    v.iter().flatten().copied().collect()
}

fn untriples(v: &[f32]) -> Vec<[f32; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Serialise samples (all of the index's shape) as one shard.
pub fn write_shard(samples: &[Sample], index: &DatasetIndex) -> Result<Vec<u8>> {
    let n = samples.len();
    let (s, z) = (index.seq_len, index.latent_dim());
    let (h, f) = (index.history_steps, index.future_steps);
    for (i, x) in samples.iter().enumerate() {
        if x.input_ids.len() != s
            || x.modality.len() != s
            || x.z2.len() != z
            || x.history.len() != h
            || x.future.len() != f
            || x.future_poses.len() != f
        {
            return Err(Error::Invalid(format!("sample {i} does not match the index shape")));
        }
    }
    let tensors = vec![
        NamedTensor::i32(
            "input_ids",
            vec![n, s],
            samples.iter().flat_map(|x| x.input_ids.iter().map(|&v| v as i32)).collect(),
        ),
        NamedTensor::u8("modality", vec![n, s], samples.iter().flat_map(|x| x.modality.iter().copied()).collect()),
        NamedTensor::i32("q_pos", vec![n], samples.iter().map(|x| x.q_pos as i32).collect()),
        NamedTensor::i32("length", vec![n], samples.iter().map(|x| x.length as i32).collect()),
        NamedTensor::f32("z2", vec![n, z], samples.iter().flat_map(|x| x.z2.iter().copied()).collect()),
        NamedTensor::f32("history", vec![n, h, 3], samples.iter().flat_map(|x| triples(&x.history)).collect()),
        NamedTensor::f32("future", vec![n, f, 3], samples.iter().flat_map(|x| triples(&x.future)).collect()),
        NamedTensor::f32(
            "future_poses",
            vec![n, f, 3],
            samples.iter().flat_map(|x| triples(&x.future_poses)).collect(),
        ),
        NamedTensor::u8("command", vec![n], samples.iter().map(|x| x.command).collect()),
    ];
    let mut tensors = tensors;
    if samples.iter().all(|x| x.origin.is_some()) {
        let origins: Vec<(u32, u32)> = samples.iter().filter_map(|x| x.origin).collect();
        tensors.push(NamedTensor::i32("clip", vec![n], origins.iter().map(|o| o.0 as i32).collect()));
        tensors.push(NamedTensor::i32("frame", vec![n], origins.iter().map(|o| o.1 as i32).collect()));
    }
    let meta = BTreeMap::from([("format".to_string(), FORMAT.to_string())]);
    write_tensors(&tensors, &meta)
}

/// Parse a shard written by [`write_shard`], checking every shape against the index.
pub fn read_shard(bytes: &[u8], location: &str, index: &DatasetIndex) -> Result<Vec<Sample>> {
    let file = TensorFile::parse(bytes, location)?;
    if file.meta("format")? != FORMAT {
        return Err(Error::format(location, format!("format is `{}`, expected `{FORMAT}`", file.meta("format")?)));
    }
    let (shape, ids) = file.i32("input_ids")?;
    if shape.len() != 2 || shape[1] != index.seq_len {
        return Err(Error::format(
            location,
            format!("input_ids has shape {shape:?}, index says seq_len {}", index.seq_len),
        ));
    }
    let n = shape[0];
    let (s, z) = (index.seq_len, index.latent_dim());
    let (h, f) = (index.history_steps, index.future_steps);
    let (ms, modality) = file.u8("modality")?;
    file.check_shape("modality", &ms, &[n, s])?;
    let (qs, q_pos) = file.i32("q_pos")?;
    file.check_shape("q_pos", &qs, &[n])?;
    let (ls, length) = file.i32("length")?;
    file.check_shape("length", &ls, &[n])?;
    let z2 = file.f32_shaped("z2", &[n, z])?;
    let history = file.f32_shaped("history", &[n, h, 3])?;
    let future = file.f32_shaped("future", &[n, f, 3])?;
    let future_poses = file.f32_shaped("future_poses", &[n, f, 3])?;
    let (cs, command) = file.u8("command")?;
    file.check_shape("command", &cs, &[n])?;
    let origins = if file.contains("clip") {
        let (cls, clip) = file.i32("clip")?;
        file.check_shape("clip", &cls, &[n])?;
        let (fs, frame) = file.i32("frame")?;
        file.check_shape("frame", &fs, &[n])?;
        Some(clip.into_iter().zip(frame).map(|(c, f)| (c.max(0) as u32, f.max(0) as u32)).collect::<Vec<_>>())
    } else {
        None
    };
    let vocab = index.vocab.vocab_size() as i32;
    (0..n)
        .map(|i| {
            let row = &ids[i * s..(i + 1) * s];
            if let Some(bad) = row.iter().find(|&&x| x < 0 || x >= vocab) {
                return Err(Error::format(
                    location,
                    format!("sample {i}: token id {bad} outside the vocabulary (size {vocab})"),
                ));
            }
            let q = q_pos[i];
            if q < 0 || q as usize >= s {
                return Err(Error::format(location, format!("sample {i}: q_pos {q} outside the sequence")));
            }
            Ok(Sample {
                input_ids: row.iter().map(|&x| x as u32).collect(),
                modality: modality[i * s..(i + 1) * s].to_vec(),
                q_pos: q as usize,
                length: length[i].max(0) as usize,
                z2: z2[i * z..(i + 1) * z].to_vec(),
                history: untriples(&history[i * h * 3..(i + 1) * h * 3]),
                future: untriples(&future[i * f * 3..(i + 1) * f * 3]),
                future_poses: untriples(&future_poses[i * f * 3..(i + 1) * f * 3]),
                command: command[i],
                origin: origins.as_ref().map(|o| o[i]),
            })
        })
        .collect()
}

/// The bytes every sample of `index`'s shape takes in a shard at least (the tensors
/// [`write_shard`] always writes, without the file header); `None` if it overflows.
fn sample_bytes(index: &DatasetIndex) -> Option<u64> {
    let latent = index.latent_shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d as u64))?;
    let steps = (index.future_steps as u64).checked_mul(2)?.checked_add(index.history_steps as u64)?;
    // input_ids (i32) and modality (u8) per position, z2 (f32), 3 f32 per history, future and
    // future_poses step, q_pos and length (i32) and command (u8).
    (index.seq_len as u64)
        .checked_mul(5)?
        .checked_add(latent.checked_mul(4)?)?
        .checked_add(steps.checked_mul(12)?)?
        .checked_add(9)
}

/// A tokenized dataset opened through object storage; shards load on first use and stay cached.
pub struct TokenDataset {
    storage: Storage,
    pub index: DatasetIndex,
    /// First global sample index of each shard.
    starts: Vec<usize>,
    cache: Mutex<HashMap<usize, Arc<Vec<Sample>>>>,
}

impl TokenDataset {
    /// Whether `storage` holds a dataset index.
    pub fn exists(storage: &Storage) -> Result<bool> {
        storage.exists(INDEX_FILE)
    }

    /// Open the dataset at `storage` (reads only the index).
    pub fn open(storage: Storage) -> Result<Self> {
        let location = storage.url_of(INDEX_FILE);
        let bytes = storage.get(INDEX_FILE)?;
        let index: DatasetIndex =
            serde_json::from_slice(&bytes).map_err(|e| Error::format(&location, e.to_string()))?;
        if index.format != FORMAT {
            return Err(Error::format(&location, format!("format is `{}`, expected `{FORMAT}`", index.format)));
        }
        // Counts and sizes are bounded by the bytes that hold them before anything is sized by
        // them (an index claiming 3e9 samples made the sampler allocate 24 GB).
        if index.seq_len == 0 {
            return Err(Error::format(&location, "seq_len is 0"));
        }
        // Token ids are I32 in the shards and the stages size the model by these sums and
        // products, which overflowed silently in a release build (and panicked in a debug one).
        let v = &index.vocab;
        let vocab = [v.specials, v.language, v.visual, v.action].into_iter().try_fold(0u32, u32::checked_add);
        if vocab.is_none_or(|n| n > i32::MAX as u32) {
            return Err(Error::format(
                &location,
                format!("vocab {:?} has more ids than an i32 token id can name", index.vocab),
            ));
        }
        let bytes_per_sample = sample_bytes(&index)
            .ok_or_else(|| Error::format(&location, "seq_len, latent_shape and the step counts overflow"))?;
        let sizes = storage.object_sizes("")?;
        let mut starts = Vec::with_capacity(index.shards.len());
        let mut total: usize = 0;
        for shard in &index.shards {
            let size = *sizes
                .get(&shard.file)
                .ok_or_else(|| Error::format(&location, format!("lists shard {}, which is not there", shard.file)))?;
            let at_most = size / bytes_per_sample;
            if shard.samples as u64 > at_most {
                return Err(Error::format(
                    &location,
                    format!(
                        "says {} holds {} samples; its {size} bytes hold at most {at_most} of {bytes_per_sample} \
                         bytes each (seq_len {}, latent_shape {:?}, history_steps {}, future_steps {})",
                        shard.file,
                        shard.samples,
                        index.seq_len,
                        index.latent_shape,
                        index.history_steps,
                        index.future_steps
                    ),
                ));
            }
            starts.push(total);
            total = total
                .checked_add(shard.samples)
                .ok_or_else(|| Error::format(&location, "the shards' sample counts overflow"))?;
        }
        if total != index.num_samples || total == 0 {
            return Err(Error::format(
                &location,
                format!("shards hold {total} samples, num_samples says {}", index.num_samples),
            ));
        }
        Ok(TokenDataset { storage, index, starts, cache: Mutex::new(HashMap::new()) })
    }

    pub fn len(&self) -> usize {
        self.index.num_samples
    }

    pub fn is_empty(&self) -> bool {
        self.index.num_samples == 0
    }

    /// Where the dataset lives.
    pub fn storage(&self) -> &Storage {
        &self.storage
    }

    fn shard(&self, s: usize) -> Result<Arc<Vec<Sample>>> {
        if let Some(hit) = self.cache.lock().map_err(|_| Error::Invalid("shard cache poisoned".into()))?.get(&s) {
            return Ok(hit.clone());
        }
        let entry = &self.index.shards[s];
        let location = self.storage.url_of(&entry.file);
        let bytes = self.storage.get(&entry.file)?;
        if sha256_hex(&bytes) != entry.sha256 {
            return Err(Error::format(&location, "checksum differs from index.json (corrupted or replaced shard)"));
        }
        let samples = read_shard(&bytes, &location, &self.index)?;
        if samples.len() != entry.samples {
            return Err(Error::format(
                &location,
                format!("holds {} samples, index says {}", samples.len(), entry.samples),
            ));
        }
        let samples = Arc::new(samples);
        self.cache.lock().map_err(|_| Error::Invalid("shard cache poisoned".into()))?.insert(s, samples.clone());
        Ok(samples)
    }

    /// Sample `i` of the global order.
    pub fn get(&self, i: usize) -> Result<Sample> {
        if i >= self.len() {
            return Err(Error::Invalid(format!("sample {i} out of range (dataset has {})", self.len())));
        }
        let s = self.starts.partition_point(|&start| start <= i) - 1;
        Ok(self.shard(s)?[i - self.starts[s]].clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index() -> DatasetIndex {
        DatasetIndex {
            format: FORMAT.into(),
            seq_len: 6,
            latent_shape: [1, 1, 1, 2],
            vocab: VocabLayout { specials: 8, language: 4, visual: 4, action: 4 },
            history_steps: 1,
            future_steps: 2,
            num_samples: 3,
            shards: Vec::new(),
            tokenizer_file: "tokenizer.json".into(),
            vq_codebook_file: "vq_codebook.safetensors".into(),
            source: "memory:///raw".into(),
            latent_file: None,
        }
    }

    /// A dataset of one shard of three samples in a memory store, with `edit` applied to its
    /// index after the shard was written.
    fn dataset(edit: impl FnOnce(&mut DatasetIndex)) -> Result<TokenDataset> {
        let storage = Storage::open("memory:///").unwrap();
        let mut index = index();
        let samples: Vec<Sample> = (0..3)
            .map(|i| Sample {
                input_ids: vec![1, 9, 13, 17, 2, 0],
                modality: vec![0, 1, 2, 3, 0, 0],
                q_pos: 3,
                length: 5,
                z2: vec![i as f32, 0.5],
                history: vec![[1.0, 0.0, 0.0]],
                future: vec![[1.0, 0.0, 0.0]; 2],
                future_poses: vec![[1.0, 0.0, 0.0]; 2],
                command: 1,
                origin: Some((0, i)),
            })
            .collect();
        let bytes = write_shard(&samples, &index).unwrap();
        index.shards.push(ShardEntry {
            file: "shard-00000.safetensors".into(),
            samples: 3,
            sha256: sha256_hex(&bytes),
        });
        storage.put("shard-00000.safetensors", bytes).unwrap();
        edit(&mut index);
        storage.put(INDEX_FILE, serde_json::to_vec(&index).unwrap()).unwrap();
        TokenDataset::open(storage)
    }

    #[test]
    fn a_written_dataset_opens_and_reads_back() {
        let d = dataset(|_| {}).unwrap();
        assert_eq!(d.len(), 3);
        assert_eq!(d.get(2).unwrap().z2, vec![2.0, 0.5]);
        assert!(d.get(3).is_err());
    }

    #[test]
    fn an_index_whose_vocabulary_or_latent_shape_overflows_is_refused_by_field() {
        // Accepted before: the stages then sized the model by a wrapped sum or product.
        let e = dataset(|i| i.vocab.action = u32::MAX).err().unwrap().to_string();
        assert!(e.contains("index.json") && e.contains("vocab") && e.contains("i32"), "{e}");
        let e = dataset(|i| i.latent_shape = [1 << 32, 1 << 32, 1, 1]).err().unwrap().to_string();
        assert!(e.contains("latent_shape") && e.contains("overflow"), "{e}");
    }

    #[test]
    fn an_index_whose_sample_shape_the_shard_cannot_hold_is_refused_before_reading_it() {
        // A latent of 2^40 values per sample was accepted (the shard is only read on first
        // use) and handed to the stages to size the model by.
        for edit in [
            (|i: &mut DatasetIndex| i.latent_shape = [1 << 10, 1 << 10, 1 << 10, 1 << 10]) as fn(&mut DatasetIndex),
            |i| i.history_steps = 1 << 40,
            |i| i.seq_len = 1 << 30,
        ] {
            let e = dataset(edit).err().unwrap().to_string();
            assert!(e.contains("shard-00000.safetensors holds 3 samples") && e.contains("hold at most 0"), "{e}");
        }
    }
}
