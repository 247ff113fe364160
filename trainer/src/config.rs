//! The job configuration: one TOML file is the single source of truth for a run.
//!
//! Every section is a typed struct with `deny_unknown_fields`; every field has a default (the
//! embedded defaults are the tiny CPU job, identical to `configs/tiny-cpu.toml`) and is checked
//! by [`JobConfig::validate`], whose errors name the dotted field path.

use serde::{Deserialize, Serialize};

use crate::tokenize::vocab::{MIN_SPECIALS, VocabLayout};
use crate::{Error, Result};

/// A whole job: what to train, on what data, how, and where to store it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JobConfig {
    pub job: JobSection,
    pub model: ModelConfig,
    pub tokens: TokensConfig,
    pub data: DataConfig,
    pub loss: LossConfig,
    pub pretrain: PretrainConfig,
    pub optim: OptimConfig,
    pub train: TrainConfig,
    pub checkpoint: CheckpointConfig,
    pub cluster: ClusterConfig,
    pub init: InitConfig,
    pub cofinetune: CofinetuneConfig,
    pub vq: VqConfig,
    pub vae: VaeConfig,
}

/// Where a job's first weights come from (pre-training and co-fine-tuning; docs/hf.md).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitConfig {
    /// A checkpoint of ours (its model tensors only are read) or a Hugging Face model directory
    /// (`config.json` + `model.safetensors[.index.json]`, e.g. Emu3's); empty = random weights.
    /// `--init` sets it.
    pub url: String,
    /// JSON file mapping the HF model's token ids onto our vocabulary ranges
    /// (`hf::vocab`); empty = the source vocabulary is ours, id for id.
    pub vocab_map: String,
}

/// Which training stage a job runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// World-model pre-training: weighted next-token CE over L/V/A tokens + latent MSE.
    #[default]
    Pretrain,
    /// Co-fine-tuning: backbone on the history + the joint-attention action expert with a flow
    /// or selection head, + λ3 latent MSE (`[cofinetune]`).
    Cofinetune,
    /// The learned image tokenizer (VQGAN-style, `[vq]`): L1 reconstruction + codebook +
    /// β commitment, on the clips' frames.
    Vq,
    /// The video VAE that supplies z2 (`[vae]`): L1 reconstruction + λ_KL KL + λ_GAN hinge GAN
    /// (after `vae.gan_start_step`), on each sample's `data.latent_frames` future frames.
    Vae,
}

/// Identity of the job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JobSection {
    /// Job name; names the run directory `runs/<name>/` and the checkpoint prefix.
    pub name: String,
    /// Seed of every random stream (weights, data synthesis, sampler order).
    pub seed: u64,
    /// Training stage.
    pub stage: Stage,
    /// Local directory for metrics and logs of this job (a subdirectory `<name>` is used).
    pub run_dir: String,
}

impl Default for JobSection {
    fn default() -> Self {
        JobSection { name: "tiny-cpu".into(), seed: 42, stage: Stage::Pretrain, run_dir: "runs".into() }
    }
}

/// Backbone (Llama-style decoder) and latent head sizes. Names follow the HF Llama config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Width d of the residual stream.
    pub hidden_size: usize,
    /// Number of decoder blocks.
    pub num_hidden_layers: usize,
    /// Query heads; `hidden_size / num_attention_heads` is the head dim (must be even for RoPE).
    pub num_attention_heads: usize,
    /// Key/value heads (grouped-query attention); must divide `num_attention_heads`.
    pub num_key_value_heads: usize,
    /// SwiGLU inner width.
    pub intermediate_size: usize,
    /// RoPE base θ.
    pub rope_theta: f64,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// Hidden width of the latent head MLP (d → latent_hidden → dim(z2)).
    pub latent_hidden_size: usize,
    /// Standard deviation of the normal initialisation of weight matrices and embeddings.
    pub initializer_range: f64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            hidden_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            intermediate_size: 176,
            rope_theta: 10_000.0,
            rms_norm_eps: 1e-5,
            latent_hidden_size: 128,
            initializer_range: 0.02,
        }
    }
}

impl ModelConfig {
    /// Dimension of one attention head.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }
}

/// Layout of the one shared vocabulary `[specials | language | visual | action]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TokensConfig {
    /// Number of special ids at the start of the vocabulary (at least 8 are used).
    pub specials: u32,
    /// Size of the language (word) range.
    pub language_vocab: u32,
    /// Size of the visual code range (= VQ codebook size).
    pub visual_codebook: u32,
    /// Size of the action range (= FAST BPE vocabulary size).
    pub action_vocab: u32,
    /// FAST: DCT coefficients are multiplied by this before rounding.
    pub fast_scale: f64,
    /// k-means iterations when fitting the VQ codebook.
    pub vq_kmeans_iters: usize,
    /// The language tokens: `"words"` (the word list of the command texts) or the path/URL of a
    /// Hugging Face `tokenizer.json` whose vocabulary is the language range (its size must be
    /// `language_vocab`).
    pub language_tokenizer: String,
}

impl Default for TokensConfig {
    fn default() -> Self {
        TokensConfig {
            specials: 16,
            language_vocab: 32,
            visual_codebook: 64,
            action_vocab: 256,
            fast_scale: 10.0,
            vq_kmeans_iters: 15,
            language_tokenizer: WORDS_TOKENIZER.into(),
        }
    }
}

/// Fields a resume may change without being told (`field_matches` patterns): the job's name and
/// where things are stored, how long it runs and how often it logs and saves, how it is spread
/// over machines (a resume re-slices), and the starting weights (the checkpoint has them).
pub const RESUME_MAY_CHANGE: &[&str] = &[
    "job.name",
    "job.run_dir",
    "train.steps",
    "train.log_every",
    "checkpoint",
    "cluster",
    "data.url",
    "data.raw_url",
    "data.synthesize_if_missing",
    "init",
    "cofinetune.init",
];

/// Whether dotted `field` is `pattern` or lies in the section `pattern` names.
pub fn field_matches(field: &str, pattern: &str) -> bool {
    field == pattern || field.strip_prefix(pattern).is_some_and(|rest| rest.starts_with('.'))
}

/// `tokens.language_tokenizer` for the built-in word list.
pub const WORDS_TOKENIZER: &str = "words";

impl TokensConfig {
    /// Total vocabulary size (rows of the embedding and the LM head).
    pub fn vocab_size(&self) -> u32 {
        self.specials + self.language_vocab + self.visual_codebook + self.action_vocab
    }

    /// The vocabulary layout these sizes describe.
    pub fn layout(&self) -> VocabLayout {
        VocabLayout {
            specials: self.specials,
            language: self.language_vocab,
            visual: self.visual_codebook,
            action: self.action_vocab,
        }
    }
}

/// The dataset: where it lives, and (for the synthetic world) how to generate it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Tokenized dataset location (path or object-store URL); `index.json` is read from it.
    pub url: String,
    /// Raw clips location (path or URL) that `data tokenize` reads and `data synth` writes.
    pub raw_url: String,
    /// Generate the synthetic dataset when `url` has no `index.json`.
    pub synthesize_if_missing: bool,
    /// Number of synthetic clips to generate.
    pub num_clips: usize,
    /// Length of one synthetic clip in seconds.
    pub clip_seconds: f32,
    /// Camera frame height in pixels (multiple of 8).
    pub image_height: usize,
    /// Camera frame width in pixels (multiple of 8).
    pub image_width: usize,
    /// Other vehicles per synthetic clip (at most), driving in the ego's direction.
    pub max_agents: usize,
    /// Fixed length every token sequence is padded to.
    pub seq_len: usize,
    /// History H in seconds.
    pub history_seconds: f32,
    /// Future T in seconds.
    pub future_seconds: f32,
    /// Chunk length in seconds (one L/V/A triple per chunk).
    pub chunk_seconds: f32,
    /// Number of chunks N; must equal (H + T) / chunk + 1.
    pub chunks: usize,
    /// Log rate of poses and frames in Hz.
    pub hz: f32,
    /// Stride between consecutive samples in one clip, in seconds.
    pub sample_stride_seconds: f32,
    /// Channels c′ of the latent target z2.
    pub latent_channels: usize,
    /// Future frames encoded into z2 (T frames; z2 has T/4 temporal slots).
    pub latent_frames: usize,
    /// Samples per tokenized shard file.
    pub shard_samples: usize,
    /// The synthetic world's mix of junctions, oncoming traffic and obstacles (`[data.world]`).
    pub world: crate::sim::world::WorldMix,
    /// The last this-many clips are held out of training in every stage (evaluation and
    /// `hyworld predict` read them).
    pub holdout_clips: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            url: "runs/data/tiny-v2/tokens".into(),
            raw_url: "runs/data/tiny-v2/raw".into(),
            synthesize_if_missing: true,
            num_clips: 48,
            clip_seconds: 12.0,
            image_height: 32,
            image_width: 64,
            max_agents: 4,
            seq_len: 256,
            history_seconds: 1.0,
            future_seconds: 4.0,
            chunk_seconds: 1.0,
            chunks: 6,
            hz: 2.0,
            sample_stride_seconds: 0.5,
            latent_channels: 4,
            latent_frames: 8,
            shard_samples: 256,
            world: Default::default(),
            holdout_clips: 0,
        }
    }
}

impl DataConfig {
    /// Visual tokens per frame (8× down-sampling in both directions).
    pub fn tokens_per_frame(&self) -> usize {
        (self.image_height / 8) * (self.image_width / 8)
    }

    /// Shape of z2: c′ × T/4 × H/8 × W/8.
    pub fn latent_shape(&self) -> [usize; 4] {
        [self.latent_channels, self.latent_frames / 4, self.image_height / 8, self.image_width / 8]
    }

    /// Number of values in z2.
    pub fn latent_dim(&self) -> usize {
        self.latent_shape().iter().product()
    }

    /// Log steps per chunk (2 at 2 Hz and 1 s chunks).
    pub fn steps_per_chunk(&self) -> usize {
        (self.chunk_seconds * self.hz).round() as usize
    }
}

/// Loss weights λ1, λ2.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// λ1: weight of vision-token targets in the weighted CE (language and action weigh 1).
    pub lambda_vision: f64,
    /// λ2: weight of the latent MSE ‖ẑ2 − z2‖².
    pub lambda_latent: f64,
    /// Token-weighted CE mean (`tokens`) or the paper's per-chunk means (`per_chunk`).
    pub ce_normalisation: CeNormalisation,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig { lambda_vision: 0.5, lambda_latent: 0.1, ce_normalisation: CeNormalisation::Tokens }
    }
}

/// What the pre-training sequences hold: the whole layout (the hybrid model), or the paper's
/// ablation variants (docs/eval.md): without Q, the pure world-action model; without the future
/// frames' vision tokens, the pure latent world model. The stored dataset is the same for all.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// The query token Q after the current frame, where the latent head predicts ẑ2 (false:
    /// no Q and no latent head; needs `loss.lambda_latent = 0`).
    pub query_token: bool,
    /// The vision tokens of the future frames (false: the backbone never sees or predicts
    /// them; the history frames stay).
    pub future_vision: bool,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig { query_token: true, future_vision: true }
    }
}

/// How the pre-training CE terms are normalised.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CeNormalisation {
    /// One token-weighted mean, Σ w·ce / Σ w over every labelled target of the global batch
    /// (PyTorch's weighted mean, as DriveVLA-W0): vision, most of the targets, dominates.
    #[default]
    Tokens,
    /// The paper's Σ_j CE(L^j) + Σ_j CE(A^j) + λ1 Σ_j CE(V^j), every CE the mean over the
    /// global batch's targets of that modality in chunk j: each (chunk, modality) weighs the
    /// same whatever its token count.
    PerChunk,
}

/// AdamW and the learning-rate schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Peak learning rate (reached after warmup).
    pub lr: f64,
    /// Floor of the cosine decay.
    pub min_lr: f64,
    /// Linear warmup steps from 0 to `lr`.
    pub warmup_steps: u64,
    /// AdamW β1.
    pub beta1: f64,
    /// AdamW β2.
    pub beta2: f64,
    /// AdamW ε.
    pub eps: f64,
    /// Decoupled weight decay (not applied to norms and biases).
    pub weight_decay: f64,
    /// Global gradient-norm clip; 0 disables clipping.
    pub grad_clip: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            lr: 3e-3,
            min_lr: 3e-4,
            warmup_steps: 20,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-6,
            weight_decay: 0.1,
            grad_clip: 1.0,
        }
    }
}

/// The training loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Optimizer steps to run.
    pub steps: u64,
    /// Samples per micro-batch on one worker.
    pub micro_batch: usize,
    /// Micro-batches accumulated per optimizer step.
    pub grad_accum: usize,
    /// Print a log line every this many steps (metrics JSONL gets every step).
    pub log_every: u64,
    /// Recompute activations in the backward instead of keeping them (`model::recompute`).
    pub activation_checkpointing: ActivationCheckpointing,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 200,
            micro_batch: 8,
            grad_accum: 1,
            log_every: 10,
            activation_checkpointing: ActivationCheckpointing::None,
        }
    }
}

/// What the forward keeps for the backward.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivationCheckpointing {
    /// Every activation of the graph (fastest, most memory).
    #[default]
    None,
    /// Each backbone layer's input only; the backward re-runs one layer at a time (pre-training
    /// and co-fine-tuning; the action expert keeps its graph).
    Layer,
}

/// Where and how often checkpoints are written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Base location (path or object-store URL); checkpoints go to `<url>/<job>/step-NNNNNNNNN/`.
    pub url: String,
    /// Save every this many steps (0: only at the end).
    pub every_steps: u64,
    /// Committed checkpoints kept per job (older ones are deleted after each commit); 0 keeps all.
    pub keep_last: usize,
    /// Upload in the background: training pauses only for the copy to host memory.
    #[serde(rename = "async")]
    pub async_save: bool,
    /// Bound on each storage request including its retries, in seconds.
    pub upload_timeout_s: f64,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig {
            url: "runs/checkpoints".into(),
            every_steps: 100,
            keep_last: 3,
            async_save: true,
            upload_timeout_s: 120.0,
        }
    }
}

impl CheckpointConfig {
    /// Request bounds for the checkpoint store.
    pub fn storage_options(&self) -> crate::storage::StorageOptions {
        crate::storage::StorageOptions {
            timeout: std::time::Duration::from_secs_f64(self.upload_timeout_s),
            ..Default::default()
        }
    }
}

/// Compute backend of a worker.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// CPU (burn-ndarray), always available.
    #[default]
    Ndarray,
    /// NVIDIA GPU (burn-cuda); needs a binary built with `--features cuda`.
    Cuda,
}

/// Float type a worker's model computes in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Parameters, activations, gradients and optimizer state in f32.
    #[default]
    F32,
    /// Parameters, activations and gradients in bf16; f32 master weights, Adam moments, loss
    /// and gradient norm (what checkpoints hold). GPU only: burn-ndarray has no bf16 kernels.
    Bf16,
}

/// How data-parallel ranks exchange gradients.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CollectiveBackend {
    /// Ranks are threads of one process (single-process multi-worker mode).
    #[default]
    Local,
    /// Ranks are processes joined by a TCP ring.
    Tcp,
    /// Ranks are processes, one per GPU, joined by an NCCL communicator whose id the
    /// coordinator hands out (needs `cluster.backend = "cuda"` and a `--features cuda` build).
    Nccl,
}

/// The shape of the data-parallel job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// Compute backend.
    pub backend: Backend,
    /// Float type of the model on that backend (`bf16` needs `backend = "cuda"`).
    pub precision: Precision,
    /// Nodes in the job.
    pub nodes: usize,
    /// Worker processes (one per accelerator) on each node.
    pub workers_per_node: usize,
    /// Gradient exchange between ranks.
    pub collective: CollectiveBackend,
    /// All-reduce bucket size in MiB (gradients are packed in parameter walk order).
    pub bucket_mib: f64,
    /// How the optimizer is spread over the ranks (ZeRO): 0 every rank holds all of it; 1 each
    /// rank keeps the f32 master weights and AdamW moments of its slice of the parameters only,
    /// updates that slice and all-gathers the result; 2 as 1, and the gradient is
    /// reduce-scattered bucket by bucket so no rank holds a full-size reduced gradient.
    pub zero_stage: u8,
    /// Memory of one accelerator, GiB: what `hyworld plan` measures a config against.
    pub device_memory_gib: f64,
    /// Connect deadline and per-read/write timeout of the collective, in seconds.
    pub collective_timeout_s: f64,
    /// Workers send a heartbeat to the coordinator this often, in seconds.
    pub heartbeat_interval_s: f64,
    /// A worker silent this long is lost (and a worker that cannot reach the coordinator this
    /// long stops), in seconds.
    pub heartbeat_timeout_s: f64,
    /// How long the coordinator waits for the whole world to register, in seconds.
    pub rendezvous_timeout_s: f64,
    /// Generations after the first (each loss of a worker starts one) before the job fails.
    pub max_restarts: u32,
    /// Steps over which a rank's compute time is compared with the median rank's.
    pub straggler_window: usize,
    /// A rank whose compute time stays above this multiple of the median for a whole window is
    /// named in a warning.
    pub straggler_factor: f64,
    /// PEM certificate chain `hyworld coordinator` presents on its gRPC port; with
    /// `tls_key` it serves TLS only (clients pass `--tls-ca`). Empty: plaintext. Read when the
    /// coordinator starts; workers receive the path with the config but never open it.
    pub tls_cert: String,
    /// PEM private key of `tls_cert`.
    pub tls_key: String,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            backend: Backend::Ndarray,
            precision: Precision::F32,
            nodes: 1,
            workers_per_node: 1,
            collective: CollectiveBackend::Local,
            bucket_mib: 25.0,
            zero_stage: 0,
            device_memory_gib: 80.0,
            collective_timeout_s: 60.0,
            heartbeat_interval_s: 1.0,
            heartbeat_timeout_s: 5.0,
            rendezvous_timeout_s: 120.0,
            max_restarts: 3,
            straggler_window: 20,
            straggler_factor: 1.5,
            tls_cert: String::new(),
            tls_key: String::new(),
        }
    }
}

/// Which head turns the action expert's states into a trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionHead {
    /// Flow matching over 8 noisy waypoint tokens; 10 Euler steps at inference.
    #[default]
    Flow,
    /// Scores K anchor trajectories; argmax at inference.
    Selection,
}

/// How the flow head draws τ in training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TauDistribution {
    /// openpi: 0.999 · Beta(α, β) + 0.001 (mass near τ = 1, the noisy end).
    #[default]
    Beta,
    /// DriveVLA-W0: 1 − (0.999 · Beta(α, β) + 0.001) (mass near the data).
    FlippedBeta,
}

/// What the flow head's trajectory values are.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlowTarget {
    /// The 8 SE(2) deltas, q01/q99-normalised (DriveVLA-W0); integrated into poses after sampling.
    #[default]
    Deltas,
    /// The 8 poses in the ego frame, standardised per waypoint and coordinate over the
    /// training samples: sampling noise is not integrated along the trajectory.
    Poses,
}

/// Which KL the selection head minimises.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SelectionKl {
    /// KL(p_pred ‖ p_gt), as the paper writes it.
    #[default]
    PredGt,
    /// ½ [KL(p_gt ‖ p_pred) + KL(p_pred ‖ p_gt)], as DriveVLA-W0's code.
    Symmetric,
}

/// The co-fine-tuning stage: the action expert and its head (SPEC §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CofinetuneConfig {
    /// A pre-training checkpoint (URL or path) whose backbone, latent query and latent head
    /// initialise this job; empty = start from random weights. `--init` sets it.
    pub init: String,
    pub head: ActionHead,
    /// Width d_e of the expert's residual stream (heads and head_dim are the backbone's).
    pub expert_hidden_size: usize,
    /// SwiGLU inner width of the expert's MLPs.
    pub expert_intermediate_size: usize,
    /// Feed ẑ2 (projected to d_e) to the expert as a token; off for the ablation.
    pub latent_token: bool,
    /// λ3: weight of the latent MSE ‖ẑ2 − z2‖².
    pub lambda_latent: f64,
    /// Euler steps of flow sampling at inference.
    pub flow_steps: usize,
    /// Scale s of the sampler's start x_1 = s·ε at inference: 1 draws a plan from the learned
    /// distribution; 0 starts every plan at the noise mean (one deterministic plan, no residual
    /// per-waypoint noise).
    pub flow_start_noise: f64,
    /// Degree of the least-squares polynomial in time, through the ego at t = 0, that the flow
    /// head's waypoints are projected on before they are returned (each of x, y, heading);
    /// 0 returns them raw. Comfort is judged on jerk, which waypoint scatter dominates.
    pub plan_degree: usize,
    pub tau_distribution: TauDistribution,
    pub flow_target: FlowTarget,
    pub tau_alpha: f64,
    pub tau_beta: f64,
    /// Anchor trajectories (+ per-sample sub-scores) of the selection head, written by
    /// `hyworld data anchors` (fitted at the start of training when missing).
    pub anchors_url: String,
    /// K, when the anchors are fitted here.
    pub num_anchors: usize,
    /// Learnable query tokens of the selection head in the expert.
    pub selection_queries: usize,
    /// Attention heads of the anchor encoder / decoder.
    pub selection_heads: usize,
    pub selection_encoder_layers: usize,
    pub selection_decoder_layers: usize,
    /// NeRF positional-encoding frequencies per anchor coordinate.
    pub pe_frequencies: usize,
    /// Metres per unit of that encoding (the anchor poses are divided by it first, as NeRF
    /// normalises its inputs to [-1, 1]); 1 encodes raw metres.
    pub pe_scale: f64,
    /// Weight of log softmax(−‖τ_i − τ_gt‖ / σ) in the target logits.
    pub imitation_weight: f64,
    /// σ of the imitation term (metres).
    pub imitation_sigma: f64,
    pub kl: SelectionKl,
}

impl Default for CofinetuneConfig {
    fn default() -> Self {
        CofinetuneConfig {
            init: String::new(),
            head: ActionHead::Flow,
            expert_hidden_size: 32,
            expert_intermediate_size: 64,
            latent_token: true,
            lambda_latent: 0.1,
            flow_steps: 10,
            flow_start_noise: 1.0,
            plan_degree: 0,
            tau_distribution: TauDistribution::Beta,
            flow_target: FlowTarget::Deltas,
            tau_alpha: 1.5,
            tau_beta: 1.0,
            anchors_url: "runs/data/tiny-v2/anchors.safetensors".into(),
            num_anchors: 64,
            selection_queries: 8,
            selection_heads: 4,
            selection_encoder_layers: 1,
            selection_decoder_layers: 1,
            pe_frequencies: 10,
            pe_scale: 1.0,
            imitation_weight: 0.1,
            imitation_sigma: 1.0,
            kl: SelectionKl::PredGt,
        }
    }
}

impl CofinetuneConfig {
    /// τ sampling as the flow module draws it.
    pub fn tau_sampling(&self) -> crate::flow::TauSampling {
        let (alpha, beta) = (self.tau_alpha, self.tau_beta);
        match self.tau_distribution {
            TauDistribution::Beta => crate::flow::TauSampling::Beta { alpha, beta },
            TauDistribution::FlippedBeta => crate::flow::TauSampling::FlippedBeta { alpha, beta },
        }
    }

    fn validate(&self) -> Result<()> {
        positive("cofinetune.expert_hidden_size", self.expert_hidden_size)?;
        positive("cofinetune.expert_intermediate_size", self.expert_intermediate_size)?;
        non_negative_f("cofinetune.lambda_latent", self.lambda_latent)?;
        positive("cofinetune.flow_steps", self.flow_steps)?;
        non_negative_f("cofinetune.flow_start_noise", self.flow_start_noise)?;
        positive_f("cofinetune.tau_alpha", self.tau_alpha)?;
        positive_f("cofinetune.tau_beta", self.tau_beta)?;
        non_empty("cofinetune.anchors_url", &self.anchors_url)?;
        positive("cofinetune.num_anchors", self.num_anchors)?;
        positive("cofinetune.selection_queries", self.selection_queries)?;
        positive("cofinetune.selection_heads", self.selection_heads)?;
        if self.expert_hidden_size % self.selection_heads != 0 {
            return Err(Error::config(
                "cofinetune.selection_heads",
                format!("must divide cofinetune.expert_hidden_size ({})", self.expert_hidden_size),
            ));
        }
        positive("cofinetune.pe_frequencies", self.pe_frequencies)?;
        positive_f("cofinetune.pe_scale", self.pe_scale)?;
        non_negative_f("cofinetune.imitation_weight", self.imitation_weight)?;
        positive_f("cofinetune.imitation_sigma", self.imitation_sigma)?;
        Ok(())
    }
}

/// The `vq` stage's tokenizer (its codebook size is `tokens.visual_codebook`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VqConfig {
    /// Channels of every conv stage of the encoder and decoder.
    pub channels: usize,
    /// Dimension of a code.
    pub code_dim: usize,
    /// β of the commitment term.
    pub beta: f64,
    /// Weight of the entropy penalty that keeps codes in use (0 = off).
    pub entropy_weight: f64,
    /// Temperature of the soft code assignments in that penalty (squared-distance units).
    pub entropy_temperature: f64,
}

impl Default for VqConfig {
    fn default() -> Self {
        VqConfig { channels: 32, code_dim: 8, beta: 0.25, entropy_weight: 0.1, entropy_temperature: 0.1 }
    }
}

/// The `vae` stage's video VAE (its latent channels are `data.latent_channels`, its clip
/// length `data.latent_frames`) and loss weights (SPEC §1: λ_GAN 0.5 on after a configured
/// step, λ_KL 1e-6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VaeConfig {
    /// Width c of the spatial encoder's first level (levels are c·[1, 2, 2]; the decoder mirrors).
    pub channels: usize,
    /// Width of the temporal encoder and decoder (3D ResNet blocks).
    pub temporal_channels: usize,
    /// Width of the learned text embeddings (keys and values of every cross-attention).
    pub text_dim: usize,
    /// Heads of every text cross-attention; must divide `text_dim`.
    pub text_heads: usize,
    /// Text positions (command words + the clip's description; longer texts are cut).
    pub text_tokens: usize,
    /// Width of the 3D PatchGAN discriminator's first layer (then ×2, ×4).
    pub disc_channels: usize,
    /// λ_KL: weight of KL(q(z2) ‖ N(0, I)) (summed per sample) against the L1 reconstruction
    /// (summed per sample), as VideoVAE+ weighs them.
    pub lambda_kl: f64,
    /// λ_GAN: weight of the generator's hinge term, times VideoVAE+'s adaptive weight
    /// ‖∇ rec‖ / ‖∇ G‖ at the decoder's last layer.
    pub lambda_gan: f64,
    /// Optimizer steps before the GAN terms (generator and discriminator) switch on (the
    /// paper: 50K of 100K steps; the tiny default: half of the tiny 200-step run).
    pub gan_start_step: u64,
}

impl Default for VaeConfig {
    fn default() -> Self {
        VaeConfig {
            channels: 8,
            temporal_channels: 16,
            text_dim: 16,
            text_heads: 2,
            text_tokens: 24,
            disc_channels: 8,
            lambda_kl: 1e-6,
            lambda_gan: 0.5,
            gan_start_step: 100,
        }
    }
}

impl VaeConfig {
    fn validate(&self) -> Result<()> {
        positive("vae.channels", self.channels)?;
        positive("vae.temporal_channels", self.temporal_channels)?;
        positive("vae.text_dim", self.text_dim)?;
        positive("vae.text_heads", self.text_heads)?;
        if self.text_dim % self.text_heads != 0 {
            return Err(Error::config("vae.text_heads", format!("must divide vae.text_dim ({})", self.text_dim)));
        }
        positive("vae.text_tokens", self.text_tokens)?;
        positive("vae.disc_channels", self.disc_channels)?;
        non_negative_f("vae.lambda_kl", self.lambda_kl)?;
        non_negative_f("vae.lambda_gan", self.lambda_gan)?;
        Ok(())
    }
}

impl ClusterConfig {
    /// Total number of data-parallel workers.
    pub fn world_size(&self) -> usize {
        self.nodes * self.workers_per_node
    }

    /// Elements of f32 per all-reduce bucket.
    pub fn bucket_elems(&self) -> usize {
        ((self.bucket_mib * 1024.0 * 1024.0 / 4.0) as usize).max(1)
    }

    pub fn collective_timeout(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(self.collective_timeout_s)
    }

    /// The coordinator's TLS certificate chain and key (PEM), `None` for plaintext. The error
    /// names the field whose file is missing or is not PEM.
    pub fn read_tls_files(&self) -> Result<Option<(Vec<u8>, Vec<u8>)>> {
        if self.tls_cert.is_empty() && self.tls_key.is_empty() {
            return Ok(None);
        }
        let read = |field: &str, path: &str| {
            let bytes =
                std::fs::read(path).map_err(|e| Error::config(field, format!("{path}: cannot read it: {e}")))?;
            if !String::from_utf8_lossy(&bytes).contains("-----BEGIN ") {
                return Err(Error::config(field, format!("{path} is not a PEM file (no -----BEGIN line)")));
            }
            Ok(bytes)
        };
        Ok(Some((read("cluster.tls_cert", &self.tls_cert)?, read("cluster.tls_key", &self.tls_key)?)))
    }
}

impl JobConfig {
    /// Parse a TOML document; `location` names it in errors.
    pub fn from_toml_str(text: &str, location: &str) -> Result<Self> {
        Self::from_toml_with_overrides(text, location, &[])
    }

    /// Read a TOML file.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parse TOML (empty text = embedded defaults), apply `key=value` overrides, validate.
    ///
    /// Overrides use dotted paths (`train.steps=50`); the value is parsed as a TOML value and
    /// falls back to a plain string, so `job.name=foo` needs no quotes.
    pub fn from_toml_with_overrides(text: &str, location: &str, overrides: &[String]) -> Result<Self> {
        let mut doc: toml::Table = toml::from_str(text).map_err(|e| Error::format(location, e.to_string()))?;
        let known: toml::Table = toml::Table::try_from(JobConfig::default())
            .map_err(|e| Error::Invalid(format!("serialising defaults: {e}")))?;
        for item in overrides {
            apply_override(&mut doc, &known, item)?;
        }
        let config: JobConfig =
            toml::Value::Table(doc).try_into().map_err(|e: toml::de::Error| Error::format(location, e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// The config as TOML text (what `config print` shows and checkpoints store).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot serialise config: {e}\n"))
    }

    /// A stable hash of the config (hex SHA-256 of its canonical TOML), recorded in checkpoints.
    pub fn hash(&self) -> String {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(self.to_toml().as_bytes()))
    }

    /// Global batch in samples: micro_batch × grad_accum × world.
    pub fn global_batch(&self) -> usize {
        self.train.micro_batch * self.train.grad_accum * self.cluster.world_size()
    }

    /// Dotted paths of the fields whose values differ between this config and `other`.
    pub fn changed_fields(&self, other: &JobConfig) -> Vec<String> {
        fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                        flatten(&key, v, out);
                    }
                }
                other => {
                    out.insert(prefix.to_string(), other.to_string());
                }
            }
        }
        let fields = |c: &JobConfig| {
            let mut out = std::collections::BTreeMap::new();
            if let Ok(v) = toml::from_str::<toml::Value>(&c.to_toml()) {
                flatten("", &v, &mut out);
            }
            out
        };
        let (a, b) = (fields(self), fields(other));
        let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
        keys.sort();
        keys.dedup();
        keys.into_iter().filter(|k| a.get(*k) != b.get(*k)).cloned().collect()
    }

    /// The job's starting weights: `init.url`, or the older `cofinetune.init` it replaces.
    pub fn init_url(&self) -> &str {
        match (self.init.url.is_empty(), self.job.stage) {
            (false, _) => &self.init.url,
            (true, Stage::Cofinetune) => &self.cofinetune.init,
            _ => "",
        }
    }

    /// Check every value; the error names the first offending field.
    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        positive("model.hidden_size", m.hidden_size)?;
        positive("model.num_hidden_layers", m.num_hidden_layers)?;
        positive("model.num_attention_heads", m.num_attention_heads)?;
        positive("model.num_key_value_heads", m.num_key_value_heads)?;
        positive("model.intermediate_size", m.intermediate_size)?;
        positive("model.latent_hidden_size", m.latent_hidden_size)?;
        if m.hidden_size % m.num_attention_heads != 0 {
            return Err(Error::config(
                "model.num_attention_heads",
                format!("must divide model.hidden_size ({})", m.hidden_size),
            ));
        }
        if m.num_attention_heads % m.num_key_value_heads != 0 {
            return Err(Error::config(
                "model.num_key_value_heads",
                format!("must divide model.num_attention_heads ({})", m.num_attention_heads),
            ));
        }
        if m.head_dim() % 2 != 0 {
            return Err(Error::config(
                "model.num_attention_heads",
                format!("must give an even head dim for RoPE (hidden_size / num_attention_heads = {})", m.head_dim()),
            ));
        }
        positive_f("model.rope_theta", m.rope_theta)?;
        positive_f("model.rms_norm_eps", m.rms_norm_eps)?;
        positive_f("model.initializer_range", m.initializer_range)?;

        let t = &self.tokens;
        if t.specials < MIN_SPECIALS {
            return Err(Error::config("tokens.specials", format!("must be at least {}", MIN_SPECIALS)));
        }
        positive("tokens.language_vocab", t.language_vocab as usize)?;
        if t.visual_codebook < 2 {
            return Err(Error::config("tokens.visual_codebook", "must be at least 2"));
        }
        if t.action_vocab < 2 {
            return Err(Error::config("tokens.action_vocab", "must be at least 2"));
        }
        positive_f("tokens.fast_scale", t.fast_scale)?;
        positive("tokens.vq_kmeans_iters", t.vq_kmeans_iters)?;
        non_empty("tokens.language_tokenizer", &t.language_tokenizer)?;
        if !self.init.vocab_map.is_empty() && self.init_url().is_empty() {
            return Err(Error::config("init.vocab_map", "is set but init.url is empty: there is nothing to remap"));
        }
        if !self.init.url.is_empty() && !self.cofinetune.init.is_empty() && self.init.url != self.cofinetune.init {
            return Err(Error::config(
                "init.url",
                format!("is {:?} but cofinetune.init is {:?}: set one", self.init.url, self.cofinetune.init),
            ));
        }
        if !self.init.url.is_empty() && matches!(self.job.stage, Stage::Vq | Stage::Vae) {
            return Err(Error::config("init.url", "is for the pretrain and cofinetune stages"));
        }

        let d = &self.data;
        non_empty("data.url", &d.url)?;
        non_empty("data.raw_url", &d.raw_url)?;
        for (field, v) in [("data.image_height", d.image_height), ("data.image_width", d.image_width)] {
            if v == 0 || v % 8 != 0 {
                return Err(Error::config(field, format!("must be a positive multiple of 8, got {v}")));
            }
        }
        d.world.validate("data.world")?;
        positive("data.num_clips", d.num_clips)?;
        positive("data.seq_len", d.seq_len)?;
        positive("data.shard_samples", d.shard_samples)?;
        positive_f("data.hz", d.hz as f64)?;
        positive_f("data.chunk_seconds", d.chunk_seconds as f64)?;
        positive_f("data.sample_stride_seconds", d.sample_stride_seconds as f64)?;
        if d.history_seconds < d.chunk_seconds {
            return Err(Error::config("data.history_seconds", "must be at least data.chunk_seconds"));
        }
        let expected_chunks = ((d.history_seconds + d.future_seconds) / d.chunk_seconds).round() as usize + 1;
        if d.chunks != expected_chunks {
            return Err(Error::config(
                "data.chunks",
                format!(
                    "must equal (history_seconds + future_seconds) / chunk_seconds + 1 = {expected_chunks}, got {}",
                    d.chunks
                ),
            ));
        }
        if d.steps_per_chunk() == 0 || ((d.chunk_seconds * d.hz) - d.steps_per_chunk() as f32).abs() > 1e-4 {
            return Err(Error::config("data.chunk_seconds", "× data.hz must be a positive integer"));
        }
        if d.latent_frames == 0 || d.latent_frames % 4 != 0 {
            return Err(Error::config("data.latent_frames", "must be a positive multiple of 4"));
        }
        positive("data.latent_channels", d.latent_channels)?;
        let needed_clip = d.history_seconds + d.future_seconds + d.chunk_seconds + 1.0;
        if d.clip_seconds < needed_clip {
            return Err(Error::config(
                "data.clip_seconds",
                format!("must be at least history + future + one chunk + 1 s = {needed_clip}"),
            ));
        }

        let l = &self.loss;
        non_negative_f("loss.lambda_vision", l.lambda_vision)?;
        non_negative_f("loss.lambda_latent", l.lambda_latent)?;
        if !self.pretrain.query_token && l.lambda_latent != 0.0 {
            return Err(Error::config(
                "loss.lambda_latent",
                format!(
                    "is {} but pretrain.query_token = false leaves no Q for the latent head: set it to 0",
                    l.lambda_latent
                ),
            ));
        }
        if d.holdout_clips >= d.num_clips {
            return Err(Error::config(
                "data.holdout_clips",
                format!("({}) must leave clips to train on (data.num_clips = {})", d.holdout_clips, d.num_clips),
            ));
        }
        self.cofinetune.validate()?;
        positive("vq.channels", self.vq.channels)?;
        positive("vq.code_dim", self.vq.code_dim)?;
        non_negative_f("vq.beta", self.vq.beta)?;
        non_negative_f("vq.entropy_weight", self.vq.entropy_weight)?;
        positive_f("vq.entropy_temperature", self.vq.entropy_temperature)?;
        self.vae.validate()?;

        let o = &self.optim;
        positive_f("optim.lr", o.lr)?;
        non_negative_f("optim.min_lr", o.min_lr)?;
        if o.min_lr > o.lr {
            return Err(Error::config("optim.min_lr", "must not exceed optim.lr"));
        }
        for (field, b) in [("optim.beta1", o.beta1), ("optim.beta2", o.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(Error::config(field, format!("must be in [0, 1), got {b}")));
            }
        }
        positive_f("optim.eps", o.eps)?;
        non_negative_f("optim.weight_decay", o.weight_decay)?;
        non_negative_f("optim.grad_clip", o.grad_clip)?;

        let tr = &self.train;
        positive("train.steps", tr.steps as usize)?;
        positive("train.micro_batch", tr.micro_batch)?;
        positive("train.grad_accum", tr.grad_accum)?;
        positive("train.log_every", tr.log_every as usize)?;
        if tr.activation_checkpointing == ActivationCheckpointing::Layer
            && !matches!(self.job.stage, Stage::Pretrain | Stage::Cofinetune)
        {
            return Err(Error::config(
                "train.activation_checkpointing",
                format!(
                    "\"layer\" recomputes backbone layers: job.stage = \"pretrain\" or \"cofinetune\" (this job is {:?})",
                    self.job.stage
                ),
            ));
        }

        non_empty("checkpoint.url", &self.checkpoint.url)?;
        seconds("checkpoint.upload_timeout_s", self.checkpoint.upload_timeout_s)?;
        non_empty("job.name", &self.job.name)?;
        if self.job.name.contains('/') || self.job.name.contains("..") {
            return Err(Error::config("job.name", "must not contain '/' or '..'"));
        }
        if self.cluster.collective == CollectiveBackend::Nccl && self.cluster.backend != Backend::Cuda {
            return Err(Error::config(
                "cluster.collective",
                "\"nccl\" reduces on GPUs: it needs cluster.backend = \"cuda\"",
            ));
        }
        if self.cluster.precision == Precision::Bf16 && self.cluster.backend != Backend::Cuda {
            return Err(Error::config(
                "cluster.precision",
                "\"bf16\" needs cluster.backend = \"cuda\" (burn-ndarray has no bf16 kernels)",
            ));
        }
        positive("cluster.nodes", self.cluster.nodes)?;
        positive("cluster.workers_per_node", self.cluster.workers_per_node)?;
        positive_f("cluster.bucket_mib", self.cluster.bucket_mib)?;
        if self.cluster.zero_stage > 2 {
            return Err(Error::config(
                "cluster.zero_stage",
                format!(
                    "is {}; it must be 0 (replicated), 1 (sharded optimizer) or 2 (and sharded gradients)",
                    self.cluster.zero_stage
                ),
            ));
        }
        positive_f("cluster.device_memory_gib", self.cluster.device_memory_gib)?;
        seconds("cluster.collective_timeout_s", self.cluster.collective_timeout_s)?;
        seconds("cluster.heartbeat_interval_s", self.cluster.heartbeat_interval_s)?;
        positive("cluster.straggler_window", self.cluster.straggler_window)?;
        positive_f("cluster.straggler_factor", self.cluster.straggler_factor)?;
        seconds("cluster.rendezvous_timeout_s", self.cluster.rendezvous_timeout_s)?;
        seconds("cluster.heartbeat_timeout_s", self.cluster.heartbeat_timeout_s)?;
        if self.cluster.heartbeat_timeout_s <= self.cluster.heartbeat_interval_s {
            return Err(Error::config(
                "cluster.heartbeat_timeout_s",
                format!(
                    "({}) must be longer than cluster.heartbeat_interval_s ({})",
                    self.cluster.heartbeat_timeout_s, self.cluster.heartbeat_interval_s
                ),
            ));
        }
        // TLS needs both halves; whether the files exist is checked where they are read (the
        // coordinator), since workers validate the same config on hosts without them.
        match (self.cluster.tls_cert.is_empty(), self.cluster.tls_key.is_empty()) {
            (false, true) => return Err(Error::config("cluster.tls_key", "is empty but cluster.tls_cert is set")),
            (true, false) => return Err(Error::config("cluster.tls_cert", "is empty but cluster.tls_key is set")),
            _ => {}
        }
        Ok(())
    }
}

fn positive(field: &str, v: usize) -> Result<()> {
    if v == 0 { Err(Error::config(field, "must be positive")) } else { Ok(()) }
}

fn positive_f(field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 { Ok(()) } else { Err(Error::config(field, format!("must be positive, got {v}"))) }
}

/// The longest duration a config may name: 30 days, far inside what a `Duration` holds (a
/// value such as 1e30 would panic where it is converted).
pub const MAX_SECONDS: f64 = 30.0 * 86400.0;

/// A duration in seconds: finite, positive and at most [`MAX_SECONDS`].
fn seconds(field: &str, v: f64) -> Result<()> {
    positive_f(field, v)?;
    if v > MAX_SECONDS {
        return Err(Error::config(field, format!("is {v} s; at most {MAX_SECONDS} s (30 days)")));
    }
    Ok(())
}

fn non_negative_f(field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 { Ok(()) } else { Err(Error::config(field, format!("must be non-negative, got {v}"))) }
}

fn non_empty(field: &str, v: &str) -> Result<()> {
    if v.trim().is_empty() { Err(Error::config(field, "must not be empty")) } else { Ok(()) }
}

/// Apply one `section.field=value` (or `section.table.field=value`) override to a TOML
/// document, refusing keys the config does not have.
fn apply_override(doc: &mut toml::Table, known: &toml::Table, item: &str) -> Result<()> {
    let (key, raw) = item.split_once('=').ok_or_else(|| Error::Invalid(format!("--set {item}: expected key=value")))?;
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.len() < 2 || parts.iter().any(|p| p.is_empty()) {
        return Err(Error::config(key, "is not of the form section.field (overrides are section.field=value)"));
    }
    let (field, tables) = parts.split_last().expect("two parts or more");
    let mut known_table = known;
    for (depth, name) in tables.iter().enumerate() {
        known_table = known_table.get(*name).and_then(|v| v.as_table()).ok_or_else(|| {
            let what = if depth == 0 { "section" } else { "table" };
            Error::config(key, format!("is not a config key: there is no {what} `{}`", tables[..=depth].join(".")))
        })?;
    }
    if !known_table.contains_key(*field) {
        return Err(Error::config(key, "is not a config key"));
    }
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let mut table = doc;
    for (depth, name) in tables.iter().enumerate() {
        table = table
            .entry(name.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| Error::config(tables[..=depth].join("."), "must be a table"))?;
    }
    table.insert(field.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_defaults_validate_and_round_trip_through_toml() {
        let c = JobConfig::default();
        c.validate().unwrap();
        let back = JobConfig::from_toml_str(&c.to_toml(), "roundtrip").unwrap();
        assert_eq!(back, c);
        assert_eq!(c.hash(), back.hash());
    }

    #[test]
    fn kv_heads_must_divide_heads_and_error_names_the_field() {
        let err = JobConfig::from_toml_with_overrides("", "t", &["model.num_key_value_heads=3".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("model.num_key_value_heads must divide model.num_attention_heads"), "{err}");
    }

    #[test]
    fn unknown_fields_and_keys_are_refused_by_name() {
        let err = JobConfig::from_toml_str("[model]\nhidden = 3\n", "f.toml").unwrap_err().to_string();
        assert!(err.contains("f.toml") && err.contains("hidden"), "{err}");
        let err = JobConfig::from_toml_with_overrides("", "t", &["train.stepz=3".into()]).unwrap_err().to_string();
        assert!(err.contains("train.stepz"), "{err}");
        let err = JobConfig::from_toml_with_overrides("", "t", &["nope.x=3".into()]).unwrap_err().to_string();
        assert!(err.contains("nope"), "{err}");
    }

    #[test]
    fn overrides_parse_numbers_and_bare_strings() {
        let c = JobConfig::from_toml_with_overrides(
            "",
            "t",
            &["train.steps=7".into(), "job.name=abc".into(), "optim.lr=1e-2".into()],
        )
        .unwrap();
        assert_eq!(c.train.steps, 7);
        assert_eq!(c.job.name, "abc");
        assert_eq!(c.optim.lr, 1e-2);
    }

    #[test]
    fn the_world_mix_is_checked_by_name() {
        for (kv, field) in
            [("data.junction_prob=1.5", "data.junction_prob"), ("data.max_oncoming_lanes=0", "data.max_oncoming_lanes")]
        {
            let err = JobConfig::from_toml_with_overrides("", "t", &[kv.to_string()]).unwrap_err().to_string();
            assert!(err.starts_with(field), "{kv}: {err}");
        }
        let c = JobConfig::from_toml_with_overrides("", "t", &["data.world.obstacle_prob=0".to_string()]).unwrap();
        assert_eq!(crate::data::raw::world_config(&c).mix.obstacle_prob, 0.0);
    }

    /// The embedded defaults with `--set` overrides `kv`.
    fn with_overrides(kv: &[&str]) -> Result<JobConfig> {
        JobConfig::from_toml_with_overrides("", "t", &kv.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn nccl_needs_the_cuda_backend() {
        let set = with_overrides;
        let err = set(&["cluster.collective=nccl"]).unwrap_err().to_string();
        assert!(err.starts_with("cluster.collective") && err.contains("cuda"), "{err}");
        let c = set(&["cluster.collective=nccl", "cluster.backend=cuda"]).unwrap();
        assert_eq!(c.cluster.collective, CollectiveBackend::Nccl);
    }

    #[test]
    fn bf16_needs_the_cuda_backend() {
        let set = with_overrides;
        let err = set(&["cluster.precision=bf16"]).unwrap_err().to_string();
        assert!(err.starts_with("cluster.precision") && err.contains("cuda"), "{err}");
        let err = set(&["cluster.precision=fp8"]).unwrap_err().to_string();
        assert!(err.contains("precision"), "{err}");
        let c = set(&["cluster.precision=bf16", "cluster.backend=cuda"]).unwrap();
        assert_eq!(c.cluster.precision, Precision::Bf16);
    }

    #[test]
    fn chunk_count_must_match_horizon() {
        let err = JobConfig::from_toml_with_overrides("", "t", &["data.chunks=5".into()]).unwrap_err().to_string();
        assert!(err.starts_with("data.chunks"), "{err}");
        let err =
            JobConfig::from_toml_with_overrides("", "t", &["data.image_width=60".into()]).unwrap_err().to_string();
        assert!(err.starts_with("data.image_width"), "{err}");
    }

    #[test]
    fn shipped_configs_parse_and_tiny_equals_embedded_defaults() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let tiny = JobConfig::from_file(&root.join("tiny-cpu.toml")).unwrap();
        assert_eq!(tiny, JobConfig::default());
        let paper = JobConfig::from_file(&root.join("pretrain-2x16.toml")).unwrap();
        assert_eq!(paper.model.hidden_size, 4096);
        assert_eq!(paper.tokens.vocab_size(), 184_622);
        assert_eq!(paper.cluster.world_size(), 32);
        assert_eq!(paper.global_batch(), 128);
        assert_eq!(paper.data.latent_dim(), 5832);
        let bench = JobConfig::from_file(&root.join("bench-h100.toml")).unwrap();
        assert_eq!(
            (bench.model.hidden_size, bench.model.num_hidden_layers, bench.tokens.vocab_size(), bench.data.seq_len),
            (1024, 16, 43008, 2048)
        );
        assert_eq!(bench.data.latent_dim(), 5832);
        // bench-1b: the torch reference's `--config bench-1b`, on the bench data shape.
        let bench_1b = JobConfig::from_file(&root.join("bench-1b-h100.toml")).unwrap();
        let m = &bench_1b.model;
        assert_eq!(
            (m.hidden_size, m.num_hidden_layers, m.intermediate_size, m.latent_hidden_size, bench_1b.train.micro_batch),
            (2048, 20, 5632, 2048, 4)
        );
        assert_eq!((bench_1b.data, bench_1b.tokens), (bench.data.clone(), bench.tokens.clone()));

        // Co-fine-tuning: the tiny job shares its data with the 192-clip pre-training job; the
        // paper-scale job is the paper's recipe.
        let tiny_ft = JobConfig::from_file(&root.join("tiny-cpu-cofinetune.toml")).unwrap();
        let tiny_pt = JobConfig::from_file(&root.join("tiny-cpu-pretrain-192.toml")).unwrap();
        assert_eq!(tiny_ft.job.stage, Stage::Cofinetune);
        assert_eq!(tiny_ft.data, tiny_pt.data);
        assert_eq!((tiny_ft.model.clone(), tiny_ft.tokens.clone()), (tiny_pt.model.clone(), tiny_pt.tokens.clone()));
        let ft = JobConfig::from_file(&root.join("cofinetune-2x16.toml")).unwrap();
        assert_eq!(ft.job.stage, Stage::Cofinetune);
        assert_eq!(
            (ft.optim.lr, ft.train.steps, ft.global_batch(), ft.cofinetune.lambda_latent),
            (5e-5, 4000, 96, 0.1)
        );
        assert_eq!(ft.model, paper.model);
        assert_eq!(ft.cofinetune.num_anchors, 8192);
    }

    #[test]
    fn cofinetune_fields_are_checked_by_name() {
        for (kv, field) in [
            ("cofinetune.selection_heads=5", "cofinetune.selection_heads"),
            ("cofinetune.flow_steps=0", "cofinetune.flow_steps"),
            ("cofinetune.flow_start_noise=-1", "cofinetune.flow_start_noise"),
            ("cofinetune.pe_scale=0", "cofinetune.pe_scale"),
            ("cofinetune.tau_alpha=-1", "cofinetune.tau_alpha"),
            ("data.holdout_clips=48", "data.holdout_clips"),
            ("vae.text_heads=3", "vae.text_heads"),
            ("vae.lambda_kl=-1", "vae.lambda_kl"),
            ("vae.channels=0", "vae.channels"),
        ] {
            let err = JobConfig::from_toml_with_overrides("", "t", &[kv.into()]).unwrap_err().to_string();
            assert!(err.starts_with(field), "{kv}: {err}");
        }
        let c = JobConfig::from_toml_with_overrides(
            "",
            "t",
            &["cofinetune.head=selection".into(), "cofinetune.tau_distribution=flipped_beta".into()],
        )
        .unwrap();
        assert_eq!(c.cofinetune.head, ActionHead::Selection);
        assert_eq!(c.cofinetune.tau_sampling(), crate::flow::TauSampling::FlippedBeta { alpha: 1.5, beta: 1.0 });
    }

    #[test]
    fn changed_fields_name_every_differing_value_and_patterns_match_fields_or_sections() {
        let a = JobConfig::default();
        let b = JobConfig::from_toml_with_overrides("", "t", &["optim.lr=0.5".into(), "job.seed=7".into()]).unwrap();
        assert_eq!(a.changed_fields(&b), vec!["job.seed".to_string(), "optim.lr".into()]);
        assert!(a.changed_fields(&a.clone()).is_empty());
        assert!(field_matches("optim.lr", "optim") && field_matches("optim.lr", "optim.lr"));
        assert!(!field_matches("optim.lr", "opt") && !field_matches("optim", "optim.lr"));
    }

    #[test]
    fn tls_needs_both_files_and_a_missing_or_non_pem_one_is_named() {
        for (kv, field) in
            [("cluster.tls_cert=/c.pem", "cluster.tls_key"), ("cluster.tls_key=/k.pem", "cluster.tls_cert")]
        {
            let err = JobConfig::from_toml_with_overrides("", "t", &[kv.into()]).unwrap_err().to_string();
            assert!(err.starts_with(field), "{kv}: {err}");
        }
        assert_eq!(JobConfig::default().cluster.read_tls_files().unwrap(), None);
        let dir = tempfile::tempdir().unwrap();
        let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
        std::fs::write(&cert, "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n").unwrap();
        let mut c = ClusterConfig {
            tls_cert: cert.display().to_string(),
            tls_key: key.display().to_string(),
            ..ClusterConfig::default()
        };
        let err = c.read_tls_files().unwrap_err().to_string();
        assert!(err.starts_with("cluster.tls_key") && err.contains("key.pem: cannot read it"), "{err}");
        std::fs::write(&key, "not a key").unwrap();
        let err = c.read_tls_files().unwrap_err().to_string();
        assert!(err.starts_with("cluster.tls_key") && err.contains("is not a PEM file"), "{err}");
        std::fs::write(&key, "-----BEGIN PRIVATE KEY-----\nMC4\n-----END PRIVATE KEY-----\n").unwrap();
        let (cert_pem, key_pem) = c.read_tls_files().unwrap().expect("both files");
        assert!(cert_pem.starts_with(b"-----BEGIN CERTIFICATE") && key_pem.starts_with(b"-----BEGIN PRIVATE KEY"));
        c.tls_cert = dir.path().join("missing.pem").display().to_string();
        assert!(c.read_tls_files().unwrap_err().to_string().starts_with("cluster.tls_cert"));
    }
}
