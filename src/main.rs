//! `hyworld`: the one command users type. Subcommands map to the rooms of the workspace;
//! everything real lives in the `trainer` library.

mod bench;
mod bench_kernels;
mod bench_memory;
mod cluster;
mod commands;
mod plot;
mod progress;
mod viz;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

/// Distributed trainer for HyWorldVLA (world-model pre-training on CPU or GPU).
#[derive(Parser, Debug)]
#[command(name = "hyworld", version, about)]
struct Cli {
    /// Log lines as readable text (`human`) or one JSON object per line (`json`, with a
    /// worker's rank, node, generation and step in its `span`). `RUST_LOG` filters either.
    #[arg(long, global = true, env = "HYWORLD_LOG_FORMAT", default_value = "human", value_parser = ["human", "json"])]
    log_format: String,
    #[command(subcommand)]
    command: Command,
}

/// Where the job config comes from.
#[derive(Args, Debug, Clone)]
pub struct ConfigArgs {
    /// Job config (TOML); without it the embedded tiny CPU defaults are used.
    #[arg(long, short = 'c')]
    pub config: Option<PathBuf>,
    /// Override a config value, e.g. `--set train.steps=50` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train in this process (single-process CPU mode by default).
    Train {
        #[command(flatten)]
        config: ConfigArgs,
        /// Resume from `latest` (newest valid checkpoint of the job) or a checkpoint URL/path.
        #[arg(long)]
        resume: Option<String>,
        /// Stop after this many steps of this invocation (the schedule still targets train.steps).
        #[arg(long)]
        stop_after: Option<u64>,
        /// With --resume: a config field (or a whole section, e.g. `optim`) this run may change
        /// from the checkpoint's (repeatable). Locations, train.steps, logging, checkpointing,
        /// [cluster] and [init] may always change; anything else is refused, naming the fields.
        #[arg(long = "allow-change", value_name = "FIELD")]
        allow_change: Vec<String>,
        /// Start from these weights: a checkpoint of ours (URL or path) or a Hugging Face model
        /// directory (config.json + safetensors shards, e.g. Emu3's); the same as
        /// `--set init.url=URL`. Pre-training and co-fine-tuning.
        #[arg(long)]
        init: Option<String>,
        #[command(flatten)]
        ring: RingArgs,
    },
    /// Predict trajectories with a co-fine-tuned checkpoint: 8 × (x, y, heading) per scene, with
    /// the average displacement error against the log and the constant-velocity baseline's.
    Predict {
        /// Co-fine-tuning checkpoint (URL or path); its stored config names the dataset.
        #[arg(long)]
        checkpoint: String,
        /// Dataset sample indices to predict (repeatable); default: the held-out clips'
        /// samples (`data.holdout_clips`).
        #[arg(long = "scene")]
        scenes: Vec<usize>,
        /// Override a value of the checkpoint's config, e.g. `--set data.url=…` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Write every scene's trajectories as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run a multi-process job on this machine: a coordinator and one worker process per
    /// (node, device) of the config, restarting any worker that dies.
    Launch {
        /// Job config (TOML) with cluster.collective = "tcp".
        config: PathBuf,
        /// Override a config value, e.g. `--set train.steps=50` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Resume from `latest` or a checkpoint URL/path.
        #[arg(long)]
        resume: Option<String>,
        /// Start from these weights (a checkpoint or an HF model directory; `init.url`).
        #[arg(long)]
        init: Option<String>,
        /// Where the Prometheus endpoint listens.
        #[arg(long, default_value = "127.0.0.1:0")]
        metrics_listen: String,
    },
    /// Serve one job: admit workers, assign ranks, watch heartbeats, restart from checkpoints.
    Coordinator {
        #[command(flatten)]
        config: ConfigArgs,
        /// gRPC listen address.
        #[arg(long, default_value = "0.0.0.0:29400")]
        listen: String,
        /// Prometheus endpoint listen address.
        #[arg(long, default_value = "0.0.0.0:29401")]
        metrics_listen: String,
        /// Job token workers must present.
        #[arg(long, env = "HYWORLD_TOKEN", hide_env_values = true, default_value = "")]
        token: String,
        /// Resume the first generation from `latest` or a checkpoint URL/path.
        #[arg(long)]
        resume: Option<String>,
    },
    /// Join a job as one data-parallel worker (flags default from MASTER_ADDR/MASTER_PORT,
    /// LOCAL_RANK, SLURM_* and JOB_COMPLETION_INDEX).
    Worker {
        /// Coordinator `host:port` or URL (default: MASTER_ADDR:MASTER_PORT).
        #[arg(long)]
        coordinator: Option<String>,
        #[arg(long, env = "HYWORLD_TOKEN", hide_env_values = true, default_value = "")]
        token: String,
        /// Node id (default: `node-<NODE_RANK|SLURM_NODEID|JOB_COMPLETION_INDEX>`, else the host name).
        #[arg(long)]
        node_id: Option<String>,
        /// Device index on the node (default: LOCAL_RANK / SLURM_LOCALID, else 0).
        #[arg(long)]
        device: Option<u32>,
        /// Host name or address other workers reach this one at (default: the host name).
        #[arg(long, env = "HYWORLD_RING_HOST")]
        ring_host: Option<String>,
        /// Seconds to keep trying to reach the coordinator at start.
        #[arg(long, default_value_t = 120.0)]
        connect_timeout_s: f64,
        /// CA certificate (PEM) of a TLS coordinator (`cluster.tls_cert`); connects with https.
        #[arg(long, env = "HYWORLD_TLS_CA")]
        tls_ca: Option<PathBuf>,
    },
    /// Show a job's state: generation, step, per-rank heartbeats, throughput, last checkpoint.
    Status {
        /// Coordinator `host:port` or URL.
        #[arg(long)]
        coordinator: String,
        /// The job token (a local launch writes it to `runs/<job>/launch.json`).
        #[arg(long, env = "HYWORLD_TOKEN", hide_env_values = true, default_value = "")]
        token: String,
        /// One JSON object instead of the table.
        #[arg(long)]
        json: bool,
        /// Redraw every second until the job ends.
        #[arg(long)]
        watch: bool,
        /// CA certificate (PEM) of a TLS coordinator; connects with https.
        #[arg(long, env = "HYWORLD_TLS_CA")]
        tls_ca: Option<PathBuf>,
    },
    /// Ask a running job to stop (after a final checkpoint) or to checkpoint now.
    Job {
        #[arg(value_parser = ["stop", "checkpoint"])]
        action: String,
        #[arg(long)]
        coordinator: String,
        #[arg(long, env = "HYWORLD_TOKEN", hide_env_values = true, default_value = "")]
        token: String,
        /// CA certificate (PEM) of a TLS coordinator; connects with https.
        #[arg(long, env = "HYWORLD_TLS_CA")]
        tls_ca: Option<PathBuf>,
    },
    /// Draw PNG curves from runs' metrics: loss terms (log axis), learning rate, tokens/s;
    /// several runs are overlaid.
    Plot {
        /// Run directories (`runs/<job>`) or metrics.jsonl files.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        #[arg(long, default_value = "curves.png")]
        out: PathBuf,
    },
    /// Score a co-fine-tuned policy NAVSIM-style (NC, DAC, TTC, C, EP, PDMS) on held-out scenes
    /// rebuilt from their raw clips, next to constant velocity, a reference planner and the
    /// human log; `--corrupt` re-tokenizes the scenes after fog, rain, darkening or blur. Given a
    /// `vq` stage checkpoint: reconstruction PSNR and codebook use on the held-out clips' frames;
    /// given a `vae` stage checkpoint: reconstruction PSNR of the held-out samples' future clips.
    /// Given a pre-training checkpoint: next-token accuracy per modality, CE and latent MSE on
    /// the held-out samples, and the world model's imagined future frames against the log's.
    Eval {
        #[arg(long)]
        checkpoint: String,
        #[arg(long = "scene")]
        scenes: Vec<usize>,
        #[arg(long, value_parser = ["fog", "rain", "dark", "blur"])]
        corrupt: Option<String>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Every scene's plans and PDMS as JSON.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Draw one scene to PNG: the front camera (and its VQ tokens decoded), and a bird's-eye
    /// view of the road, the other vehicles and the logged, predicted and baseline trajectories.
    /// Given a pre-training checkpoint (as `--checkpoint`, or `--world-model` next to a policy):
    /// the frames t … t + 4 s the world model imagines, next to the log's.
    Viz {
        #[arg(long)]
        checkpoint: String,
        /// A pre-training checkpoint of the same data: adds its imagined future frames.
        #[arg(long)]
        world_model: Option<String>,
        /// Dataset sample index (default: the first held-out scene).
        #[arg(long)]
        scene: Option<usize>,
        #[arg(long, value_parser = ["fog", "rain", "dark", "blur"])]
        corrupt: Option<String>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        #[arg(long, default_value = "scene.png")]
        out: PathBuf,
    },
    /// Write a pre-training checkpoint as a Hugging Face model directory: config.json
    /// (LlamaConfig), sharded safetensors + model.safetensors.index.json, the latent head and
    /// query under their own names, and the language tokenizer.json if the data used one.
    Export {
        /// Pre-training checkpoint (URL or path).
        #[arg(long)]
        checkpoint: String,
        /// Output directory (path or URL).
        #[arg(long)]
        out: String,
        /// Largest safetensors file in MiB (a bigger tensor gets a file of its own).
        #[arg(long, default_value_t = 4096.0)]
        max_shard_mib: f64,
        /// Element type on disk.
        #[arg(long, default_value = "f32", value_parser = ["f32", "bf16"])]
        dtype: String,
        /// Token rows in `ours` (our vocabulary's order) or `source` order (the ids of the model
        /// the run started from, through the vocabulary map it recorded).
        #[arg(long, default_value = "ours", value_parser = ["ours", "source"])]
        vocab: String,
    },
    /// The paper's ablation on this machine: every variant × seed of a sweep file pre-trains,
    /// co-fine-tunes and is scored on the held-out scenes (clean and corrupted), then one table
    /// of means ± std over the seeds. Resumable: run it again after an interruption and only
    /// unfinished cells run (a cut-off stage resumes from its newest checkpoint).
    Sweep {
        /// Sweep file (TOML), e.g. configs/ablation-tiny.toml.
        config: PathBuf,
    },
    /// Inspect checkpoints in any store.
    Ckpt {
        #[command(subcommand)]
        command: CkptCommand,
    },
    /// Benchmarks that print JSON figures.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Dataset commands.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Per-rank memory of a job, term by term (parameters, gradients, master weights, moments,
    /// activations, logits, exchange buffers, host RAM) against `cluster.device_memory_gib`.
    Plan {
        #[command(flatten)]
        config: ConfigArgs,
        /// Attention the activations assume: `flash` or `explicit` (default: `HYWORLD_ATTENTION`).
        #[arg(long)]
        attention: Option<String>,
        /// Token cross-entropy: `fused` or `burn` (default: `HYWORLD_CE`).
        #[arg(long)]
        ce: Option<String>,
        /// Fused passes, as `HYWORLD_FUSED` names them (`norm,swiglu`, `all`, `burn`; default:
        /// the variable): the norm's and SwiGLU's keep less for the backward.
        #[arg(long)]
        fused: Option<String>,
    },
    /// Show or check a config.
    Config {
        #[command(subcommand)]
        command: ConfigCommand,
    },
    /// Debugging contract for cross-checking against other implementations.
    Debug {
        #[command(subcommand)]
        command: DebugCommand,
    },
}

/// `--init URL` as the config override it stands for.
fn with_init(mut config: ConfigArgs, init: Option<String>) -> ConfigArgs {
    if let Some(url) = init {
        config.overrides.push(format!("init.url={url}"));
    }
    config
}

/// A static TCP ring (`cluster.collective = "tcp"`): this process is one rank of it.
#[derive(Args, Debug, Clone, Default)]
pub struct RingArgs {
    /// This process's rank.
    #[arg(long)]
    pub rank: Option<usize>,
    /// Ring listen addresses of all ranks in rank order, comma-separated (host:port,…).
    #[arg(long, value_delimiter = ',')]
    pub peers: Vec<String>,
    /// Job token every rank presents in the ring handshake (required; prefer the environment
    /// variable, which `ps` does not show).
    #[arg(long, env = "HYWORLD_TOKEN", hide_env_values = true, default_value = "")]
    pub token: String,
}

#[derive(Subcommand, Debug)]
enum CkptCommand {
    /// Every checkpoint of a job (`<checkpoint.url>/<job>`): step, complete or why not, size.
    List { job_url: String },
    /// Check one checkpoint's manifest and every file's size and checksum.
    Verify { url: String },
    /// One checkpoint's manifest, training state and tensors.
    Inspect { url: String },
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Ring all-reduce bandwidth (median time, algbw, busbw) against raw loopback TCP and,
    /// with --reference, torch.distributed's Gloo in the same run.
    Allreduce(bench::AllreduceArgs),
    /// Checkpoint cost for a model of about --mib MiB of state (weights + AdamW moments): the
    /// training pause (copy to host) vs a plain copy of the same bytes, and the upload rate vs a
    /// raw multipart put of the same bytes to the same store.
    Checkpoint(bench::CheckpointArgs),
    /// One pre-training step (forward, backward, clip, AdamW) at the config's model and batch
    /// shape on synthetic tokens, timed like `shared/bench/torch_pretrain_ref.py`: one JSON line
    /// with step ms (median), tokens/s, model TFLOP/s and MFU.
    Step(bench::StepArgs),
    /// The model's kernels (matmul, attention softmax, token cross-entropy) one at a time:
    /// output and input gradients against an f64 host reference, forward + backward time
    /// against burn's own op (on cuda, the kernels HYWORLD_MATMUL / HYWORLD_SOFTMAX /
    /// HYWORLD_CE chose).
    Kernels(bench_kernels::KernelsArgs),
    /// One rank of `bench allreduce` (started by it).
    #[command(hide = true)]
    AllreduceRank(bench::RankArgs),
    /// Resident memory of the gradient exchange and the optimizer per rank, for each
    /// `cluster.zero_stage` and two model sizes (one process per rank over TCP): the exchange's
    /// peak above the gradients, and the optimizer's bytes beside the replicated one's.
    Memory(bench_memory::MemoryArgs),
    /// One rank of `bench memory` (started by it).
    #[command(hide = true)]
    MemoryRank(bench_memory::MemoryRankArgs),
}

#[derive(Subcommand, Debug)]
enum DataCommand {
    /// Generate raw clips from the procedural driving world into `data.raw_url`.
    Synth {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Fit the tokenizers on the raw clips at `data.raw_url` and write shards to `data.url`.
    Tokenize {
        #[command(flatten)]
        config: ConfigArgs,
        /// Take the visual tokens from this `vq` stage checkpoint (the learned tokenizer)
        /// instead of fitting the interim k-means codebook.
        #[arg(long)]
        vq: Option<String>,
        /// Take z2 from this `vae` stage checkpoint (the video VAE's posterior mean of the
        /// future frames) instead of the interim encoding.
        #[arg(long)]
        vae: Option<String>,
    },
    /// Fit the selection head's K anchor trajectories (k-means over the training samples'
    /// future trajectories), score every anchor in every sample's scene (NC, DAC, TTC, C, EP
    /// from the raw clips), and write both as safetensors to `cofinetune.anchors_url`.
    Anchors {
        #[command(flatten)]
        config: ConfigArgs,
        /// Number of anchors (default: cofinetune.num_anchors).
        #[arg(long)]
        k: Option<usize>,
        /// Lloyd iterations at most.
        #[arg(long, default_value_t = 25)]
        iters: usize,
        /// Write here instead of cofinetune.anchors_url.
        #[arg(long)]
        out: Option<String>,
    },
}

#[derive(Subcommand, Debug)]
enum ConfigCommand {
    /// Print the effective config (defaults + file + overrides) as TOML.
    Print {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Check a config and report the first bad field.
    Validate {
        #[command(flatten)]
        config: ConfigArgs,
    },
}

#[derive(Subcommand, Debug)]
enum DebugCommand {
    /// Write the first global batch of the job as safetensors
    /// (`input_ids`, `labels`, `loss_weights`, `q_positions`, `z2`).
    DumpBatch {
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        out: PathBuf,
    },
    /// Print the loss terms of a batch file under a checkpoint's weights, as JSON.
    EvalLoss {
        #[command(flatten)]
        config: ConfigArgs,
        /// Checkpoint directory (URL or path).
        #[arg(long)]
        checkpoint: String,
        #[arg(long)]
        batch: PathBuf,
        /// Evaluate on `cpu` (ndarray) or `cuda` (a `--features cuda` build; LOCAL_RANK picks the GPU).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
}

fn main() {
    if let Err(e) = run() {
        // The whole cause chain on one line; no backtrace for user errors even when
        // RUST_BACKTRACE is set in the environment.
        eprintln!("error: {e:#}");
        // 3 tells a restart loop around `hyworld worker` that restarting cannot help.
        let final_for_worker =
            matches!(e.downcast_ref::<worker::Error>(), Some(worker::Error::JobEnded(_) | worker::Error::Refused(_)));
        std::process::exit(if final_for_worker { 3 } else { 1 });
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    let filter = || tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    if cli.log_format == "json" {
        tracing_subscriber::fmt()
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .with_env_filter(filter())
            .with_writer(std::io::stderr)
            .init();
    } else {
        tracing_subscriber::fmt().with_env_filter(filter()).with_writer(std::io::stderr).init();
    }
    // Workers started by `launch` log the same way.
    // SAFETY: single-threaded here, before any thread is started.
    unsafe { std::env::set_var("HYWORLD_LOG_FORMAT", &cli.log_format) };
    match cli.command {
        Command::Train { config, resume, stop_after, allow_change, init, ring } => {
            commands::train(&with_init(config, init), resume, stop_after, allow_change, &ring)
        }
        Command::Eval { checkpoint, scenes, corrupt, overrides, out } => {
            commands::eval(&checkpoint, &scenes, corrupt.as_deref(), &overrides, out.as_deref())
        }
        Command::Viz { checkpoint, world_model, scene, corrupt, overrides, out } => {
            viz::draw(&checkpoint, world_model.as_deref(), scene, corrupt.as_deref(), &overrides, &out)
        }
        Command::Predict { checkpoint, scenes, overrides, out } => {
            commands::predict(&checkpoint, &scenes, &overrides, out.as_deref())
        }
        Command::Launch { config, overrides, resume, init, metrics_listen } => cluster::launch(
            &with_init(ConfigArgs { config: Some(config), overrides }, init),
            &cluster::LaunchArgs { resume, metrics_addr: metrics_listen },
        ),
        Command::Coordinator { config, listen, metrics_listen, token, resume } => {
            cluster::coordinator(&config, &cluster::CoordinatorArgs { listen, metrics_listen, token, resume })
        }
        Command::Worker { coordinator, token, node_id, device, ring_host, connect_timeout_s, tls_ca } => {
            cluster::worker(&cluster::WorkerArgs {
                coordinator,
                tls_ca,
                token,
                node_id,
                device,
                ring_host,
                connect_timeout_s,
            })
        }
        Command::Plot { runs, out } => {
            let drawn = plot::plot(&runs, &out)?;
            println!("drew {} series from {} runs to {}", drawn.series, drawn.runs, out.display());
            Ok(())
        }
        Command::Status { coordinator, token, json, watch, tls_ca } => {
            cluster::status(&coordinator, &token, tls_ca.as_deref(), json, watch)
        }
        Command::Job { action, coordinator, token, tls_ca } => {
            let action =
                if action == "stop" { coordinator::pb::Action::Stop } else { coordinator::pb::Action::Checkpoint };
            cluster::command(&coordinator, &token, tls_ca.as_deref(), action)
        }
        Command::Export { checkpoint, out, max_shard_mib, dtype, vocab } => {
            commands::export(&checkpoint, &out, max_shard_mib, &dtype, &vocab)
        }
        Command::Sweep { config } => commands::sweep(&config),
        Command::Ckpt { command: CkptCommand::List { job_url } } => commands::ckpt_list(&job_url),
        Command::Ckpt { command: CkptCommand::Verify { url } } => commands::ckpt_verify(&url),
        Command::Ckpt { command: CkptCommand::Inspect { url } } => commands::ckpt_inspect(&url),
        Command::Bench { command: BenchCommand::Allreduce(args) } => bench::allreduce(&args),
        Command::Bench { command: BenchCommand::AllreduceRank(args) } => bench::allreduce_rank(&args),
        Command::Bench { command: BenchCommand::Memory(args) } => bench_memory::memory(&args),
        Command::Bench { command: BenchCommand::MemoryRank(args) } => bench_memory::memory_rank(&args),
        Command::Bench { command: BenchCommand::Checkpoint(args) } => bench::checkpoint(&args),
        Command::Bench { command: BenchCommand::Step(args) } => bench::step(&args),
        Command::Bench { command: BenchCommand::Kernels(args) } => bench_kernels::kernels(&args),
        Command::Data { command: DataCommand::Synth { config } } => commands::data_synth(&config),
        Command::Data { command: DataCommand::Tokenize { config, vq, vae } } => {
            commands::data_tokenize(&config, vq.as_deref(), vae.as_deref())
        }
        Command::Data { command: DataCommand::Anchors { config, k, iters, out } } => {
            commands::data_anchors(&config, k, iters, out)
        }
        Command::Plan { config, attention, ce, fused } => commands::plan(
            &config,
            &commands::PlanChoice { attention: attention.as_deref(), ce: ce.as_deref(), fused: fused.as_deref() },
        ),
        Command::Config { command: ConfigCommand::Print { config } } => commands::config_print(&config),
        Command::Config { command: ConfigCommand::Validate { config } } => commands::config_validate(&config),
        Command::Debug { command: DebugCommand::DumpBatch { config, out } } => commands::dump_batch(&config, &out),
        Command::Debug { command: DebugCommand::EvalLoss { config, checkpoint, batch, device } } => {
            commands::eval_loss(&config, &checkpoint, &batch, &device)
        }
    }
}
