//! What each subcommand does: load the config, call the library, print the result.

use std::path::Path;

use anyhow::{Context, Result, bail};
use trainer::checkpoint;
use trainer::collective::tcp::{TcpCollective, TcpGroupConfig};
use trainer::config::CollectiveBackend;
use trainer::config::JobConfig;
use trainer::data::batch::PretrainBatch;
use trainer::data::pipeline;
use trainer::data::sampler::Sampler;
use trainer::data::shards::TokenDataset;
use trainer::storage::Storage;
use trainer::tokenize::vocab::VocabLayout;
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

pub fn train(args: &ConfigArgs, resume: Option<String>, stop_after: Option<u64>, ring: &RingArgs) -> Result<()> {
    let cfg = load_config(args)?;
    if cfg.cluster.backend == trainer::config::Backend::Cuda {
        return train_cuda(&cfg, resume, stop_after);
    }
    let resume = resume.map(|r| if r == "latest" { Resume::Latest } else { Resume::At(r) });
    let opts = TrainOptions { resume, stop_after, ..Default::default() };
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
        use trainer::config::Stage;
        // The terms that say how this stage's run went.
        let detail = match cfg.job.stage {
            Stage::Vae => format!(
                "recon L1 {:.4} -> {:.4}, KL {:.2}, GAN generator {:.4}, discriminator {:.4}",
                first.recon_loss, last.recon_loss, last.kl_loss, last.gan_g_loss, last.gan_d_loss
            ),
            Stage::Vq => format!(
                "recon L1 {:.4} -> {:.4}, codebook + commitment + entropy {:.4}",
                first.recon_loss, last.recon_loss, last.quant_loss
            ),
            Stage::Cofinetune => format!(
                "{:?} head: action loss {:.4} -> {:.4}, latent_mse {:.4}",
                cfg.cofinetune.head, first.action_loss, last.action_loss, last.latent_mse
            ),
            Stage::Pretrain => format!(
                "ce_language {:.3}, ce_action {:.3}, ce_vision {:.3}, latent_mse {:.4}",
                last.ce_language, last.ce_action, last.ce_vision, last.latent_mse
            ),
        };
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
    let (anchors, url) = trainer::cofinetune::fit_and_score_anchors(&cfg, &dataset, k, iters, &mut |d, t| {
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

/// The job config a checkpoint stored, with `overrides` applied.
fn checkpoint_config(
    data: &checkpoint::CheckpointData,
    checkpoint_url: &str,
    overrides: &[String],
) -> Result<JobConfig> {
    Ok(JobConfig::from_toml_with_overrides(&data.config_toml, &format!("{checkpoint_url} (config.toml)"), overrides)?)
}

/// A co-fine-tuned policy with the job and data it came from.
pub struct Policy {
    pub cfg: JobConfig,
    pub dataset: TokenDataset,
    pub objective: trainer::cofinetune::CofinetuneObjective,
    pub model: trainer::model::cofinetune::CofinetuneModel<Cpu>,
}

/// Inference runs on the CPU backend.
pub type Cpu = burn::backend::NdArray<f32>;

/// Load a co-fine-tuning checkpoint, its stored config (+ overrides) and its dataset.
pub fn load_policy(checkpoint_url: &str, overrides: &[String]) -> Result<Policy> {
    policy_from(&checkpoint::load(checkpoint_url)?, checkpoint_url, overrides)
}

/// The same from a checkpoint already loaded.
pub fn policy_from(data: &checkpoint::CheckpointData, checkpoint_url: &str, overrides: &[String]) -> Result<Policy> {
    let mut cfg = checkpoint_config(data, checkpoint_url, overrides)?;
    let (model, dims) = trainer::cofinetune::model_from_checkpoint::<Cpu>(data, checkpoint_url, &Default::default())?;
    let dataset = TokenDataset::open(Storage::open(&cfg.data.url)?)?;
    cfg.cofinetune.init.clear();
    let train_ids = trainer::train::training_indices(&cfg, &dataset)?;
    let objective = trainer::cofinetune::CofinetuneObjective::new(&cfg, &dataset, dims.world.clone(), &train_ids)?;
    if objective.dims != dims {
        bail!("{checkpoint_url}: the model it holds does not match its own config (dataset or anchors changed?)");
    }
    Ok(Policy { cfg, dataset, objective, model })
}

/// `--scene` indices, or the held-out clips' samples.
fn scene_indices(policy: &Policy, scenes: &[usize]) -> Result<Vec<usize>> {
    if scenes.is_empty() {
        let (_, held) = trainer::train::split_holdout(&policy.cfg, &policy.dataset)?;
        if held.is_empty() {
            bail!("the checkpoint's job holds out no clips (data.holdout_clips = 0): name scenes with --scene I");
        }
        return Ok(held);
    }
    if let Some(bad) = scenes.iter().find(|&&i| i >= policy.dataset.len()) {
        bail!("--scene {bad}: the dataset has {} samples", policy.dataset.len());
    }
    Ok(scenes.to_vec())
}

/// `hyworld predict`: trajectories of a co-fine-tuned checkpoint on held-out (or chosen) scenes.
pub fn predict(checkpoint_url: &str, scenes: &[usize], overrides: &[String], out: Option<&Path>) -> Result<()> {
    let policy = load_policy(checkpoint_url, overrides)?;
    let indices = scene_indices(&policy, scenes)?;
    let predictions = trainer::cofinetune::predict_scenes(
        &policy.objective,
        &policy.model,
        &policy.dataset,
        &indices,
        policy.cfg.train.micro_batch,
        &Default::default(),
    )?;
    let n = predictions.len() as f64;
    let ade = predictions.iter().map(|p| p.ade).sum::<f64>() / n;
    let ade_cv = predictions.iter().map(|p| p.ade_constant_velocity).sum::<f64>() / n;
    if let Some(path) = out {
        let json = serde_json::to_vec_pretty(&predictions)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    println!(
        "{}",
        serde_json::json!({
            "checkpoint": checkpoint_url,
            "head": format!("{:?}", policy.objective.dims.head).to_lowercase(),
            "scenes": predictions.len(),
            "ade_m": ade,
            "ade_constant_velocity_m": ade_cv,
            "first_trajectory": predictions.first().map(|p| &p.predicted),
        })
    );
    Ok(())
}

/// What `eval` and `viz` need to rebuild scenes: raw clips and the dataset's tokenizers.
pub struct SceneData {
    pub clips: Vec<trainer::data::clip::Clip>,
    pub tokenizers: pipeline::Tokenizers,
    pub images: trainer::tokenize::frames::FrameTokenizer,
    pub latent: Option<trainer::vae_stage::VideoLatentEncoder>,
}

pub fn scene_data(policy: &Policy) -> Result<SceneData> {
    let clips = pipeline::read_raw(&Storage::open(&policy.cfg.data.raw_url)?, &mut |_, _, _| {})?;
    let (tokenizers, images) = pipeline::read_tokenizers(policy.dataset.storage())?;
    let latent = pipeline::read_latent_encoder(policy.dataset.storage())?;
    Ok(SceneData { clips, tokenizers, images, latent })
}

/// Score the policy and the baselines on `indices`.
pub fn evaluate_policy(
    policy: &Policy,
    data: &SceneData,
    indices: &[usize],
    corrupt: Option<&str>,
) -> Result<(Vec<trainer::eval::PlannerScore>, Vec<trainer::eval::SceneEval>)> {
    let corruption = corrupt.map(str::parse).transpose()?;
    let inputs = trainer::eval::EvalInputs {
        cfg: &policy.cfg,
        dataset: &policy.dataset,
        clips: &data.clips,
        tokenizers: &data.tokenizers,
        images: &data.images,
        latent: data.latent.as_ref(),
        corruption,
    };
    let mut bar = DataBar::default();
    let out = trainer::eval::evaluate(
        &inputs,
        &policy.objective,
        &policy.model,
        indices,
        &Default::default(),
        &mut |d, t| bar.update("evaluate scenes", d, t),
    )?;
    bar.finish();
    Ok(out)
}

/// `hyworld eval` of a `vq` stage checkpoint: PSNR and codebook use on the held-out clips'
/// frames (every frame of every held-out clip).
fn eval_vq(data: &checkpoint::CheckpointData, checkpoint_url: &str, overrides: &[String]) -> Result<()> {
    let cfg = checkpoint_config(data, checkpoint_url, overrides)?;
    let learned = trainer::tokenize::frames::FrameTokenizer::from_checkpoint_data(data, checkpoint_url)?;
    let clips = pipeline::read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
    let held = cfg.data.holdout_clips.min(clips.len());
    if held == 0 {
        bail!("the checkpoint's job holds out no clips (data.holdout_clips = 0)");
    }
    let frames: Vec<&[u8]> =
        clips[clips.len() - held..].iter().flat_map(|c| (0..c.num_frames()).map(move |f| c.frame(f))).collect();
    let (h, w) = (clips[0].height, clips[0].width);
    let report = trainer::vq_stage::evaluate(&learned, &frames, h, w)?;
    // The reference in the same run: the image tokenizer of the dataset the stage trained on.
    let (_, interim) = pipeline::read_tokenizers(&Storage::open(&cfg.data.url)?)?;
    let reference = trainer::vq_stage::evaluate(&interim, &frames, h, w)?;
    println!(
        "{}",
        serde_json::json!({
            "checkpoint": checkpoint_url,
            "held_out_clips": held,
            "vq": report,
            "dataset_tokenizer": { "file": interim.file_name(), "report": reference },
        })
    );
    Ok(())
}

/// A pre-trained world model with the job and data it came from.
pub struct WorldModelRun {
    pub cfg: JobConfig,
    pub dataset: TokenDataset,
    pub layout: VocabLayout,
    pub model: trainer::model::world_model::WorldModel<Cpu>,
}

/// Load a pre-training checkpoint already read from `checkpoint_url`.
pub fn world_model_from(
    data: &checkpoint::CheckpointData,
    checkpoint_url: &str,
    overrides: &[String],
) -> Result<WorldModelRun> {
    let cfg = checkpoint_config(data, checkpoint_url, overrides)?;
    let (model, dims) = trainer::train::model_from_checkpoint_data::<Cpu>(data, checkpoint_url, &Default::default())?;
    let dataset = TokenDataset::open(Storage::open(&cfg.data.url)?)?;
    let layout = VocabLayout::new(&cfg.tokens);
    if dims.vocab_size != layout.vocab_size() as usize || dims.latent_dim != dataset.index.latent_dim() {
        bail!(
            "{checkpoint_url}: the model has vocab {} and dim(z2) {}, its dataset {} needs {} and {}",
            dims.vocab_size,
            dims.latent_dim,
            cfg.data.url,
            layout.vocab_size(),
            dataset.index.latent_dim()
        );
    }
    Ok(WorldModelRun { cfg, dataset, layout, model })
}

/// The world model's greedy rollout of the future frames of dataset sample `index`.
pub fn imagine(run: &WorldModelRun, index: usize) -> Result<trainer::imagine::ImaginedFrames> {
    Ok(trainer::imagine::imagine_future(&run.model, &run.layout, run.dataset.get(index)?, &Default::default())?)
}

/// `hyworld eval` of a pre-training checkpoint: next-token accuracy per modality, the CE terms
/// and latent MSE on the held-out samples, and on the first scenes (or `--scene`s) the world
/// model's imagined future frames against the logged ones (token accuracy, PSNR of both decoded).
fn eval_world_model(
    data: &checkpoint::CheckpointData,
    checkpoint_url: &str,
    scenes: &[usize],
    overrides: &[String],
) -> Result<()> {
    /// Open-loop rollouts cost one forward pass per generated token.
    const IMAGINED_SCENES: usize = 8;
    let run = world_model_from(data, checkpoint_url, overrides)?;
    let (_, held) = trainer::train::split_holdout(&run.cfg, &run.dataset)?;
    if held.is_empty() && scenes.is_empty() {
        bail!("the checkpoint's job holds out no clips (data.holdout_clips = 0): name scenes with --scene I");
    }
    if let Some(bad) = scenes.iter().find(|&&i| i >= run.dataset.len()) {
        bail!("--scene {bad}: the dataset has {} samples", run.dataset.len());
    }
    let indices = if scenes.is_empty() { held.clone() } else { scenes.to_vec() };
    let samples = indices.iter().map(|&i| run.dataset.get(i)).collect::<trainer::Result<Vec<_>>>()?;
    let mut bar = DataBar::default();
    let report = trainer::imagine::evaluate_world_model(
        &run.model,
        &run.layout,
        &samples.iter().collect::<Vec<_>>(),
        run.cfg.train.micro_batch,
        &Default::default(),
        &mut |d, t| bar.update("teacher-forced", d, t),
    );
    bar.finish();
    let (_, images) = pipeline::read_tokenizers(run.dataset.storage())?;
    let (h, w) = (run.cfg.data.image_height, run.cfg.data.image_width);
    let rollout_scenes: Vec<usize> =
        if scenes.is_empty() { indices.iter().copied().take(IMAGINED_SCENES).collect() } else { indices.clone() };
    // The baseline in the same run: the current frame copied to every future one.
    let (mut model_hits, mut copy_hits, mut total) = (0usize, 0usize, 0usize);
    let (mut model_psnr, mut copy_psnr, mut frames) = (0.0f64, 0.0f64, 0usize);
    for (k, &i) in rollout_scenes.iter().enumerate() {
        let f = imagine(&run, i)?;
        let current = &f.logged[f.first - 1];
        for (logged, imagined) in f.logged[f.first..].iter().zip(&f.imagined) {
            let hits = |guess: &[u32]| logged.iter().zip(guess).filter(|(a, b)| a == b).count();
            model_hits += hits(imagined);
            copy_hits += hits(current);
            total += logged.len();
            let truth = images.decode(logged, h, w);
            model_psnr += trainer::tokenize::vqgan::psnr(&truth, &images.decode(imagined, h, w));
            copy_psnr += trainer::tokenize::vqgan::psnr(&truth, &images.decode(current, h, w));
            frames += 1;
        }
        bar.update("imagine future frames", k + 1, rollout_scenes.len());
    }
    bar.finish();
    println!(
        "{}",
        serde_json::json!({
            "checkpoint": checkpoint_url,
            "samples": report.samples,
            "next_token_accuracy": {
                "language": report.language.rate(),
                "vision": report.vision.rate(),
                "action": report.action.rate(),
            },
            "ce": { "language": report.ce_language, "vision": report.ce_vision, "action": report.ce_action },
            "latent_mse": report.latent_mse,
            "imagined": {
                "scenes": rollout_scenes.len(),
                "frames": frames,
                "token_accuracy": model_hits as f64 / total.max(1) as f64,
                "psnr_vs_logged_tokens_db": model_psnr / frames.max(1) as f64,
                "copy_current_frame": {
                    "token_accuracy": copy_hits as f64 / total.max(1) as f64,
                    "psnr_vs_logged_tokens_db": copy_psnr / frames.max(1) as f64,
                },
            },
        })
    );
    Ok(())
}

/// `hyworld eval` of a `vae` stage checkpoint: reconstruction PSNR (through the z2 posterior
/// mean) of the held-out clips' samples' future frames, next to the PSNR of the interim z2
/// encoding of the same frames.
fn eval_vae(data: &checkpoint::CheckpointData, checkpoint_url: &str, overrides: &[String]) -> Result<()> {
    let cfg = checkpoint_config(data, checkpoint_url, overrides)?;
    let encoder = trainer::vae_stage::VideoLatentEncoder::from_checkpoint_data(data, checkpoint_url)?;
    if cfg.data.holdout_clips == 0 {
        bail!("the checkpoint's job holds out no clips (data.holdout_clips = 0)");
    }
    let clips = pipeline::read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
    let dataset = TokenDataset::open(Storage::open(&cfg.data.url)?)?;
    let (_, held) = trainer::train::split_holdout(&cfg, &dataset)?;
    let t = cfg.data.latent_frames;
    let mut videos = Vec::with_capacity(held.len());
    for i in held {
        let (ci, k) = dataset.get(i)?.origin.context("a held-out sample without its clip")?;
        let (clip, k) = (&clips[ci as usize], k as usize);
        let frames: Vec<&[u8]> = (k + 1..=k + t).map(|f| clip.frame(f)).collect();
        videos.push((frames, trainer::vae_stage::scene_text(clip, k)));
    }
    let (h, w) = (clips[0].height, clips[0].width);
    let mut bar = DataBar::default();
    bar.update("reconstruct held-out clips", 0, videos.len());
    let report = trainer::vae_stage::evaluate(&encoder, &videos, h, w)?;
    bar.finish();
    println!(
        "{}",
        serde_json::json!({ "checkpoint": checkpoint_url, "held_out_clips": cfg.data.holdout_clips, "vae": report })
    );
    Ok(())
}

/// `hyworld eval`: PDMS and its sub-scores of the policy and the baselines (or, for a `vq`
/// stage checkpoint, the tokenizer's reconstruction quality).
pub fn eval(
    checkpoint_url: &str,
    scenes: &[usize],
    corrupt: Option<&str>,
    overrides: &[String],
    out: Option<&Path>,
) -> Result<()> {
    let checkpoint = checkpoint::load(checkpoint_url)?;
    if checkpoint.model_config_json.contains("\"vqgan\"") {
        return eval_vq(&checkpoint, checkpoint_url, overrides);
    }
    if trainer::vae_stage::is_vae_config(&checkpoint.model_config_json) {
        return eval_vae(&checkpoint, checkpoint_url, overrides);
    }
    if trainer::model::cofinetune::CofinetuneDims::from_json(&checkpoint.model_config_json).is_none() {
        return eval_world_model(&checkpoint, checkpoint_url, scenes, overrides);
    }
    let policy = policy_from(&checkpoint, checkpoint_url, overrides)?;
    let indices = scene_indices(&policy, scenes)?;
    let data = scene_data(&policy)?;
    let (scores, per_scene) = evaluate_policy(&policy, &data, &indices, corrupt)?;
    if let Some(path) = out {
        std::fs::write(path, serde_json::to_vec_pretty(&per_scene)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{} scenes, corruption: {}", indices.len(), corrupt.unwrap_or("none"));
    println!("{:<18} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7}", "planner", "NC", "DAC", "TTC", "C", "EP", "PDMS");
    for s in &scores {
        println!(
            "{:<18} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>7.4}",
            s.planner, s.nc, s.dac, s.ttc, s.c, s.ep, s.pdms
        );
    }
    println!("{}", serde_json::json!({ "checkpoint": checkpoint_url, "corruption": corrupt, "scores": scores }));
    Ok(())
}

pub fn data_synth(args: &ConfigArgs) -> Result<()> {
    let cfg = load_config(args)?;
    let raw = Storage::open(&cfg.data.raw_url)?;
    let mut bar = DataBar::default();
    let index = pipeline::synthesize(&cfg, &raw, &mut |s, d, t| bar.update(s, d, t))?;
    bar.finish();
    println!("wrote {} clips to {}", index.clips.len(), raw.url());
    Ok(())
}

pub fn data_tokenize(args: &ConfigArgs, vq: Option<&str>, vae: Option<&str>) -> Result<()> {
    let cfg = load_config(args)?;
    let raw = Storage::open(&cfg.data.raw_url)?;
    let out = Storage::open(&cfg.data.url)?;
    let images = vq.map(trainer::tokenize::frames::FrameTokenizer::from_checkpoint).transpose()?;
    let latent = vae.map(trainer::vae_stage::VideoLatentEncoder::from_checkpoint).transpose()?;
    let mut bar = DataBar::default();
    let clips = pipeline::read_raw(&raw, &mut |s, d, t| bar.update(s, d, t))?;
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
    Ok(())
}

/// The first global batch of the job, as one batch.
pub fn dump_batch(args: &ConfigArgs, out: &Path) -> Result<()> {
    let cfg = load_config(args)?;
    let mut bar = DataBar::default();
    let storage = pipeline::ensure_dataset(&cfg, &mut |s, d, t| bar.update(s, d, t))?;
    bar.finish();
    let dataset = TokenDataset::open(storage)?;
    let layout = VocabLayout::new(&cfg.tokens);
    let train_ids = trainer::train::training_indices(&cfg, &dataset)?;
    let indices: Vec<usize> = Sampler::new(train_ids.len(), cfg.job.seed)
        .next_indices(cfg.global_batch())
        .into_iter()
        .map(|i| train_ids[i])
        .collect();
    let samples = indices.iter().map(|&i| dataset.get(i)).collect::<trainer::Result<Vec<_>>>()?;
    let batch = PretrainBatch::from_samples(&samples.iter().collect::<Vec<_>>(), &layout, cfg.loss.lambda_vision);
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
    let layout = VocabLayout::new(&cfg.tokens);
    let bytes = std::fs::read(batch_path).with_context(|| format!("reading {}", batch_path.display()))?;
    let batch = PretrainBatch::from_safetensors(&bytes, &batch_path.display().to_string(), &layout)?;
    let (model, dims) = trainer::train::model_from_checkpoint::<B>(checkpoint, device)?;
    if dims.vocab_size != layout.vocab_size() as usize || dims.latent_dim != batch.latent_dim {
        bail!(
            "{checkpoint}: model has vocab {} and latent_dim {}, the batch/config need {} and {}",
            dims.vocab_size,
            dims.latent_dim,
            layout.vocab_size(),
            batch.latent_dim
        );
    }
    let terms = trainer::step::evaluate_batch(&model, &batch, cfg.loss.lambda_latent, device);
    println!(
        "{}",
        serde_json::json!({
            "ce": terms.ce,
            "ce_language": terms.ce_language,
            "ce_action": terms.ce_action,
            "ce_vision": terms.ce_vision,
            "latent_mse": terms.latent_mse,
            "total": terms.total,
        })
    );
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

/// One process on one GPU (`LOCAL_RANK` picks it), single rank for now.
#[cfg(feature = "cuda")]
fn train_cuda(cfg: &JobConfig, resume: Option<String>, stop_after: Option<u64>) -> Result<()> {
    if cfg.cluster.world_size() != 1 {
        bail!("cluster.backend = \"cuda\" runs one GPU per process; multi-GPU jobs come with the NCCL collective");
    }
    let local_rank = local_rank();
    let resume = resume.map(|r| if r == "latest" { Resume::Latest } else { Resume::At(r) });
    let opts = TrainOptions { resume, stop_after, ..Default::default() };
    let mut observer = BarObserver::new(cfg.train.log_every);
    let summary = trainer::train::train_on_backend(
        cfg,
        &opts,
        local_rank,
        &mut trainer::collective::Solo::default(),
        &mut observer,
    )?;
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
fn train_cuda(_: &JobConfig, _: Option<String>, _: Option<u64>) -> Result<()> {
    bail!("cluster.backend = \"cuda\" needs a binary built with `cargo build --release --features cuda`")
}
