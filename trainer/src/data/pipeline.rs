//! The tokenizing pipeline: `tokenize` fits the tokenizers on raw clips and writes the
//! pre-tokenized shards training reads; `ensure_dataset` makes a job's dataset exist
//! (synthesizing the raw clips first when allowed).
//!
//! Sample geometry (frame indices at `data.hz`): for the current frame k, chunk j starts at
//! `k + (j − H/chunk)·steps_per_chunk`; its L is the command there, its V that frame's VQ
//! codes, its A the FAST tokens of the next `steps_per_chunk` normalised SE(2) deltas. z2
//! encodes frames k+1 … k+latent_frames: the posterior mean of a trained video VAE
//! (`data tokenize --vae CKPT`, stored next to the shards) or, without one, the interim
//! encoding of `data/latent.rs` (the documented fallback). The history (3 deltas) and the future
//! (T·hz deltas) are stored raw for co-fine-tuning.

use serde::{Deserialize, Serialize};

use super::Progress;
use super::latent::encode_future_frames;
use super::raw::{read_raw, synthesize};
use super::sequence::{ChunkTokens, build_pretrain_sequence};
use super::shards::{DatasetIndex, FORMAT, INDEX_FILE, Sample, ShardEntry, write_shard};
use crate::config::{JobConfig, WORDS_TOKENIZER};
use crate::sim::clip::{COMMAND_TEXTS, Clip};
use crate::storage::{Storage, get_url, sha256_hex};
use crate::tokenize::actions::{ActionNormalizer, cumulate, relative_deltas};
use crate::tokenize::fast::FastTokenizer;
use crate::tokenize::frames::FrameTokenizer;
use crate::tokenize::language::LanguageTokenizer;
use crate::tokenize::latent_encoder::{VAE_FILE, VideoLatentEncoder};
use crate::tokenize::vocab::VocabLayout;
use crate::tokenize::vq::{VqCodebook, patch_features};
use crate::tokenize::words::WordTokenizer;
use crate::{Error, Result};

/// Past deltas stored per sample (DriveVLA-W0's 3 past steps).
pub const HISTORY_DELTAS: usize = 3;
/// Format tag of the tokenizer artefact.
pub const TOKENIZER_FORMAT: &str = "hyworld-tokenizers-v1";
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// The fitted tokenizers, stored next to the shards.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tokenizers {
    pub format: String,
    pub words: WordTokenizer,
    /// The Hugging Face tokenizer.json (its text) the language tokens come from when
    /// `tokens.language_tokenizer` named one; the word list otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hf_language: Option<String>,
    pub fast: FastTokenizer,
    pub normalizer: ActionNormalizer,
}

/// Where samples sit in clips.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    steps_per_chunk: usize,
    history_chunks: usize,
    chunks: usize,
    future_steps: usize,
    latent_frames: usize,
    stride: usize,
}

impl Tokenizers {
    /// The language tokenizer the samples were made with.
    pub fn language(&self) -> Result<LanguageTokenizer<'_>> {
        match &self.hf_language {
            Some(json) => LanguageTokenizer::hf(json, "the dataset's tokenizer.json (hf_language)"),
            None => Ok(LanguageTokenizer::Words(&self.words)),
        }
    }
}

/// The HF tokenizer.json `tokens.language_tokenizer` names (its text), or `None` for the
/// word list; its vocabulary must be exactly `tokens.language_vocab`.
pub fn configured_language_tokenizer(cfg: &JobConfig) -> Result<Option<String>> {
    let path = &cfg.tokens.language_tokenizer;
    if path == WORDS_TOKENIZER {
        return Ok(None);
    }
    let field = "tokens.language_tokenizer";
    let bytes = get_url(path).map_err(|e| Error::config(field, format!("cannot read {path}: {e}")))?;
    let json = String::from_utf8(bytes).map_err(|_| Error::format(path, "not UTF-8"))?;
    let size = LanguageTokenizer::hf(&json, path)?.vocab_size();
    if size != cfg.tokens.language_vocab {
        return Err(Error::config(
            "tokens.language_vocab",
            format!(
                "is {}, but {path} has {size} tokens (the language range is its vocabulary)",
                cfg.tokens.language_vocab
            ),
        ));
    }
    Ok(Some(json))
}

impl Geometry {
    fn new(cfg: &JobConfig) -> Self {
        let d = &cfg.data;
        Geometry {
            steps_per_chunk: d.steps_per_chunk(),
            history_chunks: (d.history_seconds / d.chunk_seconds).round() as usize,
            chunks: d.chunks,
            future_steps: (d.future_seconds * d.hz).round() as usize,
            latent_frames: d.latent_frames,
            stride: ((d.sample_stride_seconds * d.hz).round() as usize).max(1),
        }
    }

    /// Current-frame indices of every sample in a clip of `frames` frames.
    fn sample_frames(&self, frames: usize) -> Vec<usize> {
        let first = HISTORY_DELTAS.max(self.history_chunks * self.steps_per_chunk);
        let after =
            ((self.chunks - self.history_chunks) * self.steps_per_chunk).max(self.future_steps).max(self.latent_frames);
        if frames <= first + after {
            return Vec::new();
        }
        (first..frames - after).step_by(self.stride).collect()
    }

    fn chunk_start(&self, k: usize, j: usize) -> usize {
        k + j * self.steps_per_chunk - self.history_chunks * self.steps_per_chunk
    }
}

/// Normalised deltas of one action chunk, row-major [steps][3].
fn chunk_actions(deltas: &[[f32; 3]], start: usize, steps: usize, norm: &ActionNormalizer) -> Vec<f32> {
    deltas[start..start + steps].iter().flat_map(|d| norm.normalize(*d)).collect()
}

/// Fit the tokenizers on `clips` and write shards, tokenizers and `index.json` (last) to `out`;
/// the visual tokens come from the interim k-means codebook fitted here.
pub fn tokenize(
    cfg: &JobConfig,
    clips: &[Clip],
    source: &str,
    out: &Storage,
    progress: Progress<'_>,
) -> Result<DatasetIndex> {
    tokenize_with(cfg, clips, source, out, None, None, progress)
}

/// As [`tokenize`], with the visual tokens from `images` (a learned tokenizer of the `vq`
/// stage) and z2 from `latent` (a video VAE of the `vae` stage) when given.
pub fn tokenize_with(
    cfg: &JobConfig,
    clips: &[Clip],
    source: &str,
    out: &Storage,
    images: Option<FrameTokenizer>,
    latent: Option<&VideoLatentEncoder>,
    progress: Progress<'_>,
) -> Result<DatasetIndex> {
    let geo = Geometry::new(cfg);
    let layout = cfg.tokens.layout();
    let (h, w) = (cfg.data.image_height, cfg.data.image_width);
    for (i, clip) in clips.iter().enumerate() {
        if clip.height != h || clip.width != w {
            return Err(Error::config(
                "data.image_height",
                format!("× data.image_width is {h}×{w}, but clip {i} ({}) is {}×{}", clip.id, clip.height, clip.width),
            ));
        }
        // The geometry (steps per chunk, future steps, sample stride) is in log steps at
        // data.hz: a clip logged at another rate would be cut into chunks of the wrong length.
        if (clip.hz - cfg.data.hz).abs() > 1e-6 * cfg.data.hz {
            return Err(Error::config(
                "data.hz",
                format!(
                    "is {}, but clip {i} ({}) is logged at {} Hz: resample it, or set data.hz",
                    cfg.data.hz, clip.id, clip.hz
                ),
            ));
        }
    }
    let deltas: Vec<Vec<[f32; 3]>> = clips.iter().map(|c| relative_deltas(&c.poses)).collect();
    let windows: Vec<(usize, usize)> = clips
        .iter()
        .enumerate()
        .flat_map(|(ci, c)| geo.sample_frames(c.num_frames()).into_iter().map(move |k| (ci, k)))
        .collect();
    if windows.is_empty() {
        return Err(Error::config("data.clip_seconds", "is too short: no clip holds a single sample"));
    }

    // Fit: action normaliser and FAST on every chunk, VQ on every frame, words on the commands.
    let all_deltas: Vec<[f32; 3]> = deltas.iter().flatten().copied().collect();
    let normalizer = ActionNormalizer::fit(&all_deltas)?;
    let mut fast_chunks = Vec::new();
    for &(ci, k) in &windows {
        for j in 0..geo.chunks {
            fast_chunks.push(chunk_actions(&deltas[ci], geo.chunk_start(k, j), geo.steps_per_chunk, &normalizer));
        }
    }
    progress("fit FAST", 0, 1);
    let fast =
        FastTokenizer::fit(&fast_chunks, geo.steps_per_chunk, 3, cfg.tokens.fast_scale, cfg.tokens.action_vocab)?;
    progress("fit FAST", 1, 1);
    let images = match images {
        Some(t) => t,
        None => {
            // Patch features of every frame fit the interim codebook.
            let mut features = Vec::new();
            for c in clips {
                for f in 0..c.num_frames() {
                    features.extend(patch_features(c.frame(f), h, w)?);
                }
            }
            progress("fit VQ codebook", 0, 1);
            let vq = VqCodebook::fit(
                &features,
                cfg.tokens.visual_codebook as usize,
                cfg.tokens.vq_kmeans_iters,
                cfg.job.seed,
            )?;
            progress("fit VQ codebook", 1, 1);
            FrameTokenizer::KMeans(vq)
        }
    };
    if images.codebook_size() != cfg.tokens.visual_codebook as usize {
        return Err(Error::config(
            "tokens.visual_codebook",
            format!("is {}, but the image tokenizer has {} codes", cfg.tokens.visual_codebook, images.codebook_size()),
        ));
    }
    let words = WordTokenizer::fit(COMMAND_TEXTS.iter().copied());
    let hf_language = configured_language_tokenizer(cfg)?;
    if hf_language.is_none() && words.vocab_size() > cfg.tokens.language_vocab {
        return Err(Error::config(
            "tokens.language_vocab",
            format!("is {}, but the command texts need {} words", cfg.tokens.language_vocab, words.vocab_size()),
        ));
    }

    if let Some(vae) = latent
        && vae.dims.latent_channels != cfg.data.latent_channels
    {
        return Err(Error::config(
            "data.latent_channels",
            format!(
                "is {}, but the video VAE's latent has {} channels",
                cfg.data.latent_channels, vae.dims.latent_channels
            ),
        ));
    }
    let codes_per_clip: Vec<Vec<Vec<u32>>> = clips
        .iter()
        .map(|c| (0..c.num_frames()).map(|f| images.codes(c.frame(f), h, w)).collect())
        .collect::<Result<_>>()?;
    let mut index = DatasetIndex {
        format: FORMAT.into(),
        seq_len: cfg.data.seq_len,
        latent_shape: cfg.data.latent_shape(),
        vocab: layout,
        history_steps: HISTORY_DELTAS,
        future_steps: geo.future_steps,
        num_samples: 0,
        shards: Vec::new(),
        tokenizer_file: TOKENIZER_FILE.into(),
        vq_codebook_file: images.file_name().into(),
        source: source.to_string(),
        latent_file: latent.map(|_| VAE_FILE.to_string()),
    };
    let language = match &hf_language {
        Some(json) => LanguageTokenizer::hf(json, &cfg.tokens.language_tokenizer)?,
        None => LanguageTokenizer::Words(&words),
    };
    let builder = SampleBuilder { cfg, geo, layout, language, fast: &fast, normalizer: &normalizer, latent };
    let mut pending = Vec::with_capacity(cfg.data.shard_samples);
    for (n, &(ci, k)) in windows.iter().enumerate() {
        pending.push(builder.build(&clips[ci], ci, k, &deltas[ci], &|f| Ok(codes_per_clip[ci][f].clone()))?);
        if pending.len() == cfg.data.shard_samples || n + 1 == windows.len() {
            let file = format!("shard-{:05}.safetensors", index.shards.len());
            let bytes = write_shard(&pending, &index)?;
            let sha256 = sha256_hex(&bytes);
            out.put(&file, bytes)?;
            index.shards.push(ShardEntry { file, samples: pending.len(), sha256 });
            index.num_samples += pending.len();
            pending.clear();
        }
        progress("tokenize samples", n + 1, windows.len());
    }
    drop(builder);
    let tokenizers = Tokenizers { format: TOKENIZER_FORMAT.into(), words, hf_language, fast, normalizer };
    out.put(TOKENIZER_FILE, serde_json::to_vec_pretty(&tokenizers).map_err(|e| Error::Invalid(e.to_string()))?)?;
    out.put(images.file_name(), images.to_safetensors()?)?;
    if let Some(vae) = latent {
        out.put(VAE_FILE, vae.to_safetensors()?)?;
    }
    out.put(INDEX_FILE, serde_json::to_vec_pretty(&index).map_err(|e| Error::Invalid(e.to_string()))?)?;
    Ok(index)
}

/// Builds one sample of a clip with fitted tokenizers (tokenizing, and re-tokenizing a scene
/// whose frames were changed, e.g. corrupted for evaluation).
pub struct SampleBuilder<'a> {
    cfg: &'a JobConfig,
    geo: Geometry,
    layout: VocabLayout,
    language: LanguageTokenizer<'a>,
    fast: &'a FastTokenizer,
    normalizer: &'a ActionNormalizer,
    /// z2 from this VAE; the interim encoding when `None`.
    latent: Option<&'a VideoLatentEncoder>,
}

impl<'a> SampleBuilder<'a> {
    /// With a dataset's tokenizers (see [`read_tokenizers`]); z2 is the interim encoding unless
    /// [`SampleBuilder::with_latent`] gives the dataset's VAE ([`read_latent_encoder`]).
    pub fn new(cfg: &'a JobConfig, tokenizers: &'a Tokenizers) -> Result<Self> {
        Ok(SampleBuilder {
            cfg,
            geo: Geometry::new(cfg),
            layout: cfg.tokens.layout(),
            language: tokenizers.language()?,
            fast: &tokenizers.fast,
            normalizer: &tokenizers.normalizer,
            latent: None,
        })
    }

    /// z2 from `latent` (a video VAE) instead of the interim encoding.
    pub fn with_latent(self, latent: Option<&'a VideoLatentEncoder>) -> Self {
        SampleBuilder { latent, ..self }
    }

    /// Current-frame indices of every sample a clip of `frames` frames holds.
    pub fn sample_frames(&self, frames: usize) -> Vec<usize> {
        self.geo.sample_frames(frames)
    }

    /// The sample at current frame `k` of clip number `ci`; `deltas` are the clip's relative
    /// deltas and `codes(f)` frame f's VQ codes.
    pub fn build(
        &self,
        clip: &Clip,
        ci: usize,
        k: usize,
        deltas: &[[f32; 3]],
        codes: &dyn Fn(usize) -> Result<Vec<u32>>,
    ) -> Result<Sample> {
        let (geo, d) = (&self.geo, deltas);
        let chunks: Vec<ChunkTokens> = (0..geo.chunks)
            .map(|j| {
                let s = geo.chunk_start(k, j);
                let text = COMMAND_TEXTS[clip.commands[s] as usize];
                Ok(ChunkTokens {
                    language: self.language.encode(text)?,
                    visual: codes(s)?,
                    action: self.fast.encode(&chunk_actions(d, s, geo.steps_per_chunk, self.normalizer))?,
                })
            })
            .collect::<Result<_>>()?;
        let seq = build_pretrain_sequence(&self.layout, &chunks, geo.history_chunks, self.cfg.data.seq_len)?;
        let future_frames: Vec<&[u8]> = (k + 1..=k + geo.latent_frames).map(|f| clip.frame(f)).collect();
        let future = d[k..k + geo.future_steps].to_vec();
        let z2 = match self.latent {
            Some(vae) => vae.latent(&future_frames, &clip.scene_text(k), clip.height, clip.width)?,
            None => encode_future_frames(&future_frames, clip.height, clip.width)?,
        };
        Ok(Sample {
            input_ids: seq.input_ids,
            modality: seq.modality,
            q_pos: seq.q_pos,
            length: seq.length,
            z2,
            history: d[k - HISTORY_DELTAS..k].to_vec(),
            future_poses: cumulate(&future),
            future,
            command: clip.commands[k],
            origin: Some((ci as u32, k as u32)),
        })
    }
}

/// The HF tokenizer.json a dataset's language tokens came from (`None`: the word list, or a
/// dataset without tokenizers).
pub fn dataset_language_tokenizer(dataset: &Storage) -> Result<Option<String>> {
    if !dataset.exists(TOKENIZER_FILE)? {
        return Ok(None);
    }
    let location = dataset.url_of(TOKENIZER_FILE);
    let tokenizers: Tokenizers =
        serde_json::from_slice(&dataset.get(TOKENIZER_FILE)?).map_err(|e| Error::format(&location, e.to_string()))?;
    Ok(tokenizers.hf_language)
}

/// Read the tokenizers stored next to a dataset (the image tokenizer the index names).
pub fn read_tokenizers(dataset: &Storage) -> Result<(Tokenizers, FrameTokenizer)> {
    let location = dataset.url_of(TOKENIZER_FILE);
    let tokenizers: Tokenizers =
        serde_json::from_slice(&dataset.get(TOKENIZER_FILE)?).map_err(|e| Error::format(&location, e.to_string()))?;
    if tokenizers.format != TOKENIZER_FORMAT {
        return Err(Error::format(
            &location,
            format!("format is `{}`, expected `{TOKENIZER_FORMAT}`", tokenizers.format),
        ));
    }
    let index_location = dataset.url_of(INDEX_FILE);
    let index: DatasetIndex =
        serde_json::from_slice(&dataset.get(INDEX_FILE)?).map_err(|e| Error::format(&index_location, e.to_string()))?;
    let file = &index.vq_codebook_file;
    let images = FrameTokenizer::from_safetensors(file, &dataset.get(file)?, &dataset.url_of(file))?;
    Ok((tokenizers, images))
}

/// The video VAE whose posterior means a dataset's z2 are (`None`: the interim encoding).
pub fn read_latent_encoder(dataset: &Storage) -> Result<Option<VideoLatentEncoder>> {
    let location = dataset.url_of(INDEX_FILE);
    let index: DatasetIndex =
        serde_json::from_slice(&dataset.get(INDEX_FILE)?).map_err(|e| Error::format(&location, e.to_string()))?;
    match &index.latent_file {
        None => Ok(None),
        Some(file) => Ok(Some(VideoLatentEncoder::from_safetensors(&dataset.get(file)?, &dataset.url_of(file))?)),
    }
}

/// Make sure the configured dataset exists: synthesize and tokenize it if it is missing and
/// `data.synthesize_if_missing` allows. Returns the tokenized dataset's storage.
pub fn ensure_dataset(cfg: &JobConfig, progress: Progress<'_>) -> Result<Storage> {
    let tokens = Storage::open(&cfg.data.url)?;
    if tokens.exists(INDEX_FILE)? {
        return Ok(tokens);
    }
    if !cfg.data.synthesize_if_missing {
        return Err(Error::config(
            "data.url",
            format!(
                "{} has no {INDEX_FILE}; run `hyworld data tokenize` or set data.synthesize_if_missing",
                tokens.url()
            ),
        ));
    }
    let raw = Storage::open(&cfg.data.raw_url)?;
    if !raw.exists(INDEX_FILE)? {
        tracing::info!(raw = %raw.url(), clips = cfg.data.num_clips, "synthesizing driving clips");
        synthesize(cfg, &raw, progress)?;
    }
    let clips = read_raw(&raw, progress)?;
    tracing::info!(out = %tokens.url(), "tokenizing clips into shards");
    tokenize(cfg, &clips, raw.url(), &tokens, progress)?;
    Ok(tokens)
}
