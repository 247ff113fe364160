//! What each subcommand does: load the config, call the library, print the result.

use std::path::Path;

use anyhow::{Context, Result, bail};
use trainer::checkpoint;
use trainer::collective::tcp::{TcpCollective, TcpGroupConfig};
use trainer::config::{CollectiveBackend, JobConfig};
use trainer::data::batch::PretrainBatch;
use trainer::data::shards::TokenDataset;
use trainer::data::{pipeline, raw};
use trainer::model::kernels::FusedPasses;
use trainer::plan;
use trainer::stages::{self, EvalRequest};
use trainer::storage::Storage;
use trainer::tokenize::frames::FrameTokenizer;
use trainer::tokenize::latent_encoder::VideoLatentEncoder;
use trainer::train::{CpuBackend, Resume, Silent, TrainOptions};

use crate::progress::{BarObserver, DataBar};
use crate::{ConfigArgs, RingArgs};

/// The GPU this process runs on: `LOCAL_RANK` as the launchers set it, else 0.
#[cfg(feature = "cuda")]
pub fn local_rank() -> usize {
    std::env::var("LOCAL_RANK").ok().and_then(|v| v.parse().ok()).unwrap_or(0)
}

/// The effective config: file (or embedded defaults) + overrides, validated.
pub fn load_config(args: &ConfigArgs) -> Result<JobConfig> {
    let (text, location) = match &args.config {
        Some(path) => (
            std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?,
            path.display().to_string(),
        ),
        None => (String::new(), "embedded defaults".to_string()),
    };
    Ok(JobConfig::from_toml_with_overrides(&text, &location, &args.overrides)?)
}

pub fn train(
    args: &ConfigArgs,
    resume: Option<String>,
    stop_after: Option<u64>,
    allow_changes: Vec<String>,
    ring: &RingArgs,
) -> Result<()> {
    let cfg = load_config(args)?;
    let resume = resume.map(|r| if r == "latest" { Resume::Latest } else { Resume::At(r) });
    let opts = TrainOptions { resume, stop_after, allow_changes, ..Default::default() };
    if cfg.cluster.backend == trainer::config::Backend::Cuda {
        return train_cuda(&cfg, opts);
    }
    let started = std::time::Instant::now();
    let world = cfg.cluster.world_size();
    let mut observer = BarObserver::new(cfg.train.log_every);
    let summary = match (world, cfg.cluster.collective, ring.rank) {
        (1, _, None) => trainer::train::train::<CpuBackend>(
            &cfg,
            &opts,
            &Default::default(),
            &mut trainer::collective::Solo::default(),
            &mut observer,
        )?,
        (_, CollectiveBackend::Local, None) => trainer::train::train_local_group(&cfg, &opts, &mut observer)?,
        (_, CollectiveBackend::Tcp, Some(rank)) => {
            if ring.peers.len() != world {
                bail!("--peers lists {} addresses but the config's world size is {world}", ring.peers.len());
            }
            // Anyone who reaches a ring port could otherwise join with the empty default.
            if ring.token.is_empty() {
                bail!(
                    "a static TCP ring of {world} ranks needs a job token, the same on every rank: set HYWORLD_TOKEN                      (or pass --token)"
                );
            }
            let mut tcp = TcpCollective::connect(&TcpGroupConfig {
                rank,
                peers: ring.peers.clone(),
                token: ring.token.clone(),
                generation: 0,
                group_id: Vec::new(),
                timeout: cfg.cluster.collective_timeout(),
                cancel: None,
            })?;
            if rank == 0 {
                trainer::train::train::<CpuBackend>(&cfg, &opts, &Default::default(), &mut tcp, &mut observer)?
            } else {
                trainer::train::train::<CpuBackend>(&cfg, &opts, &Default::default(), &mut tcp, &mut Silent)?
            }
        }
        (_, CollectiveBackend::Tcp, None) => {
            bail!(
                "cluster.collective = \"tcp\": start one process per rank with --rank R --peers host:port,… (or use \"local\")"
            )
        }
        (_, CollectiveBackend::Nccl, _) => {
            bail!(
                "cluster.collective = \"nccl\": start the ranks with `hyworld launch` (one worker per GPU; the coordinator hands out the NCCL id)"
            )
        }
        (_, CollectiveBackend::Local, Some(_)) => {
            bail!("--rank is for cluster.collective = \"tcp\"; the local collective runs all ranks in this process")
        }
    };
    observer.finish();
    if ring.rank.unwrap_or(0) != 0 {
        return Ok(());
    }
    if let (Some(first), Some(last)) = (summary.steps.first(), summary.steps.last()) {
        let detail = stages::run_summary(&cfg, &|k| first.term(k), &|k| last.term(k));
        println!(
            "trained steps {}..{} in {:.1}s: loss {:.4} -> {:.4} ({detail})",
            first.step,
            last.step,
            started.elapsed().as_secs_f64(),
            first.loss,
            last.loss
        );
    }
    println!("metrics: {}", summary.metrics_path.display());
    if let Some(url) = summary.last_checkpoint {
        println!("checkpoint: {url}");
    }
    Ok(())
}

pub fn data_anchors(args: &ConfigArgs, k: Option<usize>, iters: usize, out: Option<String>) -> Result<()> {
    let mut cfg = load_config(args)?;
    if let Some(out) = out {
        cfg.cofinetune.anchors_url = out;
    }
    let k = k.unwrap_or(cfg.cofinetune.num_anchors);
    let mut bar = DataBar::default();
    let storage = pipeline::ensure_dataset(&cfg, &mut |s, d, t| bar.update(s, d, t))?;
    let dataset = TokenDataset::open(storage)?;
    let (anchors, url) = stages::cofinetune::anchors::fit_and_score_anchors(&cfg, &dataset, k, iters, &mut |d, t| {
        bar.update("score anchors", d, t)
    })?;
    bar.finish();
    println!(
        "wrote {} anchors of {} poses, scored in {} scenes, to {url}: mean squared distance to the nearest anchor {:.3} (after seeding {:.3})",
        anchors.k,
        anchors.steps,
        anchors.scored_samples(),
        anchors.distortion.last().copied().unwrap_or(0.0),
        anchors.distortion.first().copied().unwrap_or(0.0)
    );
    Ok(())
}

/// `hyworld predict`: trajectories of a co-fine-tuned checkpoint on held-out (or chosen) scenes.
pub fn predict(checkpoint_url: &str, scenes: &[usize], overrides: &[String], out: Option<&Path>) -> Result<()> {
    let (predictions, summary) = stages::cofinetune::predict_checkpoint(checkpoint_url, scenes, overrides)?;
    if let Some(path) = out {
        let json = serde_json::to_vec_pretty(&predictions)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{summary}");
    Ok(())
}

/// `hyworld eval`: the checkpoint evaluated by the stage that wrote it (a policy's PDMS and
/// sub-scores next to the baselines, a world model's accuracy and imagined frames, a
/// tokenizer's or VAE's reconstruction).
pub fn eval(
    checkpoint_url: &str,
    scenes: &[usize],
    corrupt: Option<&str>,
    overrides: &[String],
    out: Option<&Path>,
) -> Result<()> {
    let checkpoint = checkpoint::load(checkpoint_url)?;
    let request =
        EvalRequest { scenes: scenes.to_vec(), corrupt: corrupt.map(str::to_string), overrides: overrides.to_vec() };
    let mut bar = DataBar::default();
    let evaluation = stages::evaluate(&checkpoint, checkpoint_url, &request, &mut |s, d, t| bar.update(s, d, t))?;
    bar.finish();
    if let (Some(path), Some(per_scene)) = (out, &evaluation.per_scene) {
        std::fs::write(path, serde_json::to_vec_pretty(per_scene)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    for line in &evaluation.table {
        println!("{line}");
    }
    println!("{}", evaluation.summary);
    Ok(())
}

/// `hyworld sweep`: run (or finish) the sweep, one line per cell, then the table.
pub fn sweep(path: &Path) -> Result<()> {
    let sweep = trainer::sweep::Sweep::open(path)?;
    let started = std::time::Instant::now();
    let mut observer = SweepLines { bar: BarObserver::new(100) };
    let report = trainer::sweep::run(&sweep, &mut observer)?;
    observer.bar.finish();
    for (cell, outcome) in &report.outcomes {
        println!("cell {cell}: {}", describe(outcome));
    }
    for line in &report.table {
        println!("{line}");
    }
    println!("table: {} ({:.0} s)", report.table_path.display(), started.elapsed().as_secs_f64());
    Ok(())
}

fn describe(outcome: &trainer::sweep::CellOutcome) -> String {
    use trainer::sweep::{CellOutcome, StageRun};
    let stage = |s: &StageRun| match s {
        StageRun::Trained => "trained".to_string(),
        StageRun::Resumed(step) => format!("resumed from step {step}"),
        StageRun::Done => "done earlier".to_string(),
    };
    match outcome {
        CellOutcome::Reused => "finished earlier, reused".to_string(),
        CellOutcome::Ran { pretrain, cofinetune } => {
            format!("ran (pre-training {}, co-fine-tuning {})", stage(pretrain), stage(cofinetune))
        }
    }
}

/// The training bars of every cell, and a log line when a cell moves on.
struct SweepLines {
    bar: BarObserver,
}

impl trainer::train::TrainObserver for SweepLines {
    fn on_data_progress(&mut self, stage: &str, done: usize, total: usize) {
        self.bar.on_data_progress(stage, done, total);
    }
    fn on_start(&mut self, info: &trainer::train::RunInfo) {
        self.bar.on_start(info);
    }
    fn on_step(&mut self, report: &trainer::train::StepReport) {
        self.bar.on_step(report);
    }
    fn on_checkpoint(&mut self, url: &str, step: u64) {
        self.bar.on_checkpoint(url, step);
    }
}

impl trainer::sweep::SweepObserver for SweepLines {
    fn on_cell(&mut self, cell: &trainer::sweep::Cell, message: &str) {
        self.bar.finish();
        tracing::info!(cell = %cell.name, "{message}");
    }
}

pub fn data_synth(args: &ConfigArgs) -> Result<()> {
    let cfg = load_config(args)?;
    let raw = Storage::open(&cfg.data.raw_url)?;
    let mut bar = DataBar::default();
    let index = raw::synthesize(&cfg, &raw, &mut |s, d, t| bar.update(s, d, t))?;
    bar.finish();
    println!("wrote {} clips to {}", index.clips.len(), raw.url());
    Ok(())
}

pub fn data_tokenize(args: &ConfigArgs, vq: Option<&str>, vae: Option<&str>) -> Result<()> {
    let cfg = load_config(args)?;
    let raw = Storage::open(&cfg.data.raw_url)?;
    let out = Storage::open(&cfg.data.url)?;
    let images = vq.map(FrameTokenizer::from_checkpoint).transpose()?;
    let latent = vae.map(VideoLatentEncoder::from_checkpoint).transpose()?;
    let mut bar = DataBar::default();
    let clips = raw::read_raw(&raw, &mut |s, d, t| bar.update(s, d, t))?;
    let index = pipeline::tokenize_with(&cfg, &clips, raw.url(), &out, images, latent.as_ref(), &mut |s, d, t| {
        bar.update(s, d, t)
    })?;
    bar.finish();
    println!("wrote {} samples in {} shards to {}", index.num_samples, index.shards.len(), out.url());
    Ok(())
}

pub fn config_print(args: &ConfigArgs) -> Result<()> {
    let cfg = load_config(args)?;
    print!("{}", cfg.to_toml());
    println!(
        "# derived: vocab_size = {}, latent_dim = {}, global_batch = {}, world_size = {}",
        cfg.tokens.vocab_size(),
        cfg.data.latent_dim(),
        cfg.global_batch(),
        cfg.cluster.world_size()
    );
    Ok(())
}

pub fn config_validate(args: &ConfigArgs) -> Result<()> {
    let cfg = load_config(args)?;
    println!("ok: job {} ({} workers, global batch {})", cfg.job.name, cfg.cluster.world_size(), cfg.global_batch());
    // A GPU job whose memory plan does not fit the device is worth a word before it is launched.
    if cfg.cluster.backend == trainer::config::Backend::Cuda
        && let Some(plan) = memory_plan(&cfg, &PlanChoice::default())?
        && !plan.fits()
    {
        println!("warning: the memory plan {} (`hyworld plan` shows every term)", plan.overflow_message());
    }
    Ok(())
}

/// The kernels `hyworld plan` names, each None for the variable the run would read.
#[derive(Default)]
pub struct PlanChoice<'a> {
    pub attention: Option<&'a str>,
    pub ce: Option<&'a str>,
    pub fused: Option<&'a str>,
}

/// The job's memory plan with the attention, cross-entropy and fused passes the run would use
/// (the `HYWORLD_ATTENTION`, `HYWORLD_CE` and `HYWORLD_FUSED` variables, unless named here).
fn memory_plan(cfg: &JobConfig, choice: &PlanChoice<'_>) -> Result<Option<plan::MemoryPlan>> {
    let Some(shape) = stages::model_shape(cfg) else { return Ok(None) };
    let chosen =
        |named: Option<&str>, variable: &str| named.map(str::to_string).or_else(|| std::env::var(variable).ok());
    let attention = match chosen(choice.attention, "HYWORLD_ATTENTION").as_deref() {
        Some(a) if a.starts_with("flash") => plan::AttentionKind::Flash,
        _ => plan::AttentionKind::Explicit,
    };
    let fused_ce = chosen(choice.ce, "HYWORLD_CE").as_deref() == Some("fused");
    let fused = FusedPasses::parse(&chosen(choice.fused, "HYWORLD_FUSED").unwrap_or_default()).map_err(|e| {
        // The parser names the variable; the flag, when given, is what to correct.
        anyhow::anyhow!("{}", if choice.fused.is_some() { e.replacen("HYWORLD_FUSED", "--fused", 1) } else { e })
    })?;
    let kernels = plan::PlanKernels { attention, fused_ce, fused_norm: fused.norm, fused_swiglu: fused.swiglu };
    Ok(Some(plan::plan(cfg, &shape, kernels)))
}

/// `hyworld plan`: per-rank device memory and host RAM of a job, term by term.
pub fn plan(args: &ConfigArgs, choice: &PlanChoice<'_>) -> Result<()> {
    let cfg = load_config(args)?;
    let Some(plan) = memory_plan(&cfg, choice)? else {
        bail!("job.stage = {:?}: the memory plan covers the transformer stages (pretrain, cofinetune)", cfg.job.stage);
    };
    let c = &cfg.cluster;
    println!(
        "job {} ({:?}): {} ranks, {:?}, {:?} collective, ZeRO stage {}, micro-batch {} × {} tokens",
        cfg.job.name,
        cfg.job.stage,
        c.world_size(),
        c.precision,
        c.collective,
        c.zero_stage,
        cfg.train.micro_batch,
        cfg.data.seq_len
    );
    for line in plan.render() {
        println!("{line}");
    }
    Ok(())
}

/// The first global batch of the job, as one batch.
pub fn dump_batch(args: &ConfigArgs, out: &Path) -> Result<()> {
    let cfg = load_config(args)?;
    let mut bar = DataBar::default();
    let storage = pipeline::ensure_dataset(&cfg, &mut |s, d, t| bar.update(s, d, t))?;
    bar.finish();
    let batch = stages::pretrain::first_global_batch(&cfg, &TokenDataset::open(storage)?)?;
    std::fs::write(out, batch.to_safetensors()?).with_context(|| format!("writing {}", out.display()))?;
    println!("wrote batch of {} × {} tokens to {}", batch.batch, batch.seq_len, out.display());
    Ok(())
}

pub fn eval_loss(args: &ConfigArgs, checkpoint: &str, batch_path: &Path, device: &str) -> Result<()> {
    match device {
        "cpu" => eval_loss_on::<burn::backend::NdArray<f32>>(args, checkpoint, batch_path, &Default::default()),
        #[cfg(feature = "cuda")]
        "cuda" => {
            let local_rank = local_rank();
            eval_loss_on::<burn::backend::Cuda>(
                args,
                checkpoint,
                batch_path,
                &burn::backend::cuda::CudaDevice::new(local_rank),
            )
        }
        other => {
            bail!("--device {other}: this build knows `cpu`{}", if cfg!(feature = "cuda") { " and `cuda`" } else { "" })
        }
    }
}

fn eval_loss_on<B: burn::tensor::backend::Backend>(
    args: &ConfigArgs,
    checkpoint: &str,
    batch_path: &Path,
    device: &B::Device,
) -> Result<()> {
    let cfg = load_config(args)?;
    let layout = cfg.tokens.layout();
    let bytes = std::fs::read(batch_path).with_context(|| format!("reading {}", batch_path.display()))?;
    let batch = PretrainBatch::from_safetensors(&bytes, &batch_path.display().to_string(), &layout)?;
    let (model, dims) = stages::pretrain::load_world_model::<B>(checkpoint, device)?;
    if dims.vocab_size != layout.vocab_size() as usize || dims.latent_dim != batch.latent_dim {
        bail!(
            "{checkpoint}: model has vocab {} and latent_dim {}, the batch/config need {} and {}",
            dims.vocab_size,
            dims.latent_dim,
            layout.vocab_size(),
            batch.latent_dim
        );
    }
    let mut terms = stages::pretrain::loss::evaluate_batch(&model, &batch, cfg.loss.lambda_latent, device);
    // The debug contract names the total `total`.
    let total = terms.remove("loss").unwrap_or(f64::NAN);
    let mut out = serde_json::Map::new();
    out.extend(terms.into_iter().map(|(k, v)| (k, v.into())));
    out.insert("total".into(), total.into());
    println!("{}", serde_json::Value::Object(out));
    Ok(())
}

pub fn ckpt_list(job_url: &str) -> Result<()> {
    let job = Storage::open(job_url)?;
    let steps: Vec<String> = job.list_dirs("")?.into_iter().filter(|d| d.starts_with("step-")).collect();
    if steps.is_empty() {
        println!("no checkpoints under {}", job.url());
        return Ok(());
    }
    println!("{:<16} {:>10} {:>12}  {:<16} status", "checkpoint", "step", "bytes", "config");
    for name in steps {
        let dir = job.child(&name);
        match checkpoint::verify(&dir) {
            Ok(m) => {
                let bytes: u64 = m.files.iter().map(|f| f.size).sum();
                let hash = m.config_hash.get(..12).unwrap_or(&m.config_hash);
                println!("{name:<16} {:>10} {bytes:>12}  {hash:<16} complete", m.step);
            }
            Err(e) => println!("{name:<16} {:>10} {:>12}  {:<16} INCOMPLETE: {e}", "-", "-", "-"),
        }
    }
    Ok(())
}

pub fn ckpt_verify(url: &str) -> Result<()> {
    let dir = Storage::open(url)?;
    let m = checkpoint::verify(&dir)?;
    println!(
        "ok: {} step {} ({} files, {} bytes)",
        dir.url(),
        m.step,
        m.files.len(),
        m.files.iter().map(|f| f.size).sum::<u64>()
    );
    Ok(())
}

pub fn ckpt_inspect(url: &str) -> Result<()> {
    let data = checkpoint::load(url)?;
    let dir = Storage::open(url)?;
    let manifest = checkpoint::verify(&dir)?;
    println!("checkpoint {}", dir.url());
    println!(
        "job {} step {} world_size {} config_hash {}",
        manifest.job, manifest.step, manifest.world_size, manifest.config_hash
    );
    for f in &manifest.files {
        println!("  file {:<24} {:>12} bytes  sha256 {}", f.name, f.size, f.sha256);
    }
    for s in &data.states {
        println!("  rank {} state: step {} sampler_position {} rng {:?}", s.rank, s.step, s.sampler_position, s.rng);
    }
    println!("model config: {}", data.model_config_json);
    println!("model tensors ({}):", data.model.len());
    for t in &data.model {
        println!("  {:<52} {:?}", t.name, t.shape);
    }
    println!("optimizer: step {}, {} tensors", data.optimizer_step, data.optimizer.len());
    Ok(())
}

pub fn export(checkpoint_url: &str, out: &str, max_shard_mib: f64, dtype: &str, vocab: &str) -> Result<()> {
    use trainer::hf::export::{ExportDtype, ExportOptions, ExportVocab, export_checkpoint};
    if !(max_shard_mib > 0.0) {
        bail!("--max-shard-mib must be positive, got {max_shard_mib}");
    }
    let opts = ExportOptions {
        max_shard_bytes: (max_shard_mib * 1024.0 * 1024.0) as u64,
        dtype: if dtype == "bf16" { ExportDtype::Bf16 } else { ExportDtype::F32 },
        vocab: if vocab == "source" { ExportVocab::Source } else { ExportVocab::Ours },
    };
    let summary = export_checkpoint(checkpoint_url, out, &opts)?;
    println!(
        "exported {} tensors ({} parameters, vocabulary {}) to {out}: {}{}",
        summary.tensors,
        summary.parameters,
        summary.vocab_size,
        summary.files.join(", "),
        if summary.tokenizer { "" } else { " (no tokenizer.json: the data used the word list)" }
    );
    Ok(())
}

/// One process on one GPU (`LOCAL_RANK` picks it), a single rank: `hyworld train` runs a
/// multi-GPU job through the coordinator and its workers. With `cluster.collective = "nccl"`
/// the rank still joins an NCCL communicator (of one), so the gradient exchange, and with a
/// `cluster.zero_stage` the sharded optimizer, take their device path as on a multi-GPU job.
#[cfg(feature = "cuda")]
fn train_cuda(cfg: &JobConfig, opts: TrainOptions) -> Result<()> {
    if cfg.cluster.world_size() != 1 {
        bail!(
            "cluster.backend = \"cuda\" trains one GPU per `hyworld train`; run a multi-GPU job through the coordinator and workers (docs/coordinator.md)"
        );
    }
    let local_rank = local_rank();
    let mut collective: Box<dyn trainer::collective::Collective> = match cfg.cluster.collective {
        CollectiveBackend::Nccl => {
            let id = trainer::collective::nccl::unique_id()?;
            Box::new(trainer::collective::nccl::NcclCollective::join(0, 1, &id, local_rank)?)
        }
        _ => Box::new(trainer::collective::Solo::default()),
    };
    let mut observer = BarObserver::new(cfg.train.log_every);
    let summary = trainer::train::train_on_backend(cfg, &opts, local_rank, collective.as_mut(), &mut observer)?;
    observer.finish();
    if let (Some(first), Some(last)) = (summary.steps.first(), summary.steps.last()) {
        println!(
            "trained steps {}..{} on cuda:{local_rank} ({:?}): loss {:.4} -> {:.4}, last step {:.1} ms, {:.0} tok/s",
            first.step, last.step, cfg.cluster.precision, first.loss, last.loss, last.step_ms, last.tokens_per_s
        );
    }
    println!("metrics: {}", summary.metrics_path.display());
    Ok(())
}

#[cfg(not(feature = "cuda"))]
fn train_cuda(_: &JobConfig, _: TrainOptions) -> Result<()> {
    bail!("cluster.backend = \"cuda\" needs a binary built with `cargo build --release --features cuda`")
}
