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
        // Counts are bounded by the bytes that hold them before anything is sized by them (an
        // index claiming 3e9 samples made the sampler allocate 24 GB): every sample stores at
        // least its token ids (i32) and modalities (u8), 5 bytes per position.
        if index.seq_len == 0 {
            return Err(Error::format(&location, "seq_len is 0"));
        }
        let sizes = storage.object_sizes("")?;
        let mut starts = Vec::with_capacity(index.shards.len());
        let mut total: usize = 0;
        for shard in &index.shards {
            let size = *sizes
                .get(&shard.file)
                .ok_or_else(|| Error::format(&location, format!("lists shard {}, which is not there", shard.file)))?;
            let at_most = size / (5 * index.seq_len as u64);
            if shard.samples as u64 > at_most {
                return Err(Error::format(
                    &location,
                    format!(
                        "says {} holds {} samples; its {size} bytes hold at most {at_most} of seq_len {}",
                        shard.file, shard.samples, index.seq_len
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
