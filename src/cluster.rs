//! The multi-process commands: `launch` (a coordinator and every worker on this machine),
//! `coordinator` and `worker` (the two halves, for clusters), `status` and `job`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use coordinator::accept::GrpcLimits;
use coordinator::pb::coordinator_client::CoordinatorClient;
use coordinator::{JobSpec, ResumeFrom, ServeOptions, TlsIdentity, pb};
use indicatif::{ProgressBar, ProgressStyle};
use trainer::config::{CollectiveBackend, JobConfig};
use trainer::data::pipeline;
use trainer::storage::Storage;
use worker::LaunchEnv;

use crate::ConfigArgs;
use crate::commands::load_config;
use crate::progress::DataBar;

/// The coordinator's view of the config.
fn job_spec(cfg: &JobConfig, token: &str) -> JobSpec {
    JobSpec {
        job: cfg.job.name.clone(),
        nodes: cfg.cluster.nodes,
        workers_per_node: cfg.cluster.workers_per_node,
        token: token.into(),
        config_toml: cfg.to_toml(),
        total_steps: cfg.train.steps,
        heartbeat_interval: Duration::from_secs_f64(cfg.cluster.heartbeat_interval_s),
        heartbeat_timeout: Duration::from_secs_f64(cfg.cluster.heartbeat_timeout_s),
        rendezvous_timeout: Duration::from_secs_f64(cfg.cluster.rendezvous_timeout_s),
        max_restarts: cfg.cluster.max_restarts,
        config_hash: cfg.hash(),
        stage: cfg.job.stage,
        keep_last: cfg.checkpoint.keep_last,
    }
}

/// How the gRPC server guards itself for this job: calls may wait as long as the job's own
/// timers let them (a `Register` through the rendezvous, a `ReportCheckpoint` through the
/// slowest rank's upload), and every worker needs a connection.
fn serve_options(cfg: &JobConfig, tls: Option<TlsIdentity>) -> ServeOptions {
    let longest_wait = cfg.cluster.rendezvous_timeout_s.max(2.0 * cfg.checkpoint.upload_timeout_s);
    let defaults = ServeOptions::default();
    let max_connections = defaults.limits.max_connections.max(2 * cfg.cluster.world_size() + 64);
    ServeOptions {
        tls,
        request_timeout: Duration::from_secs_f64(longest_wait + 60.0),
        limits: GrpcLimits { max_connections, ..defaults.limits.clone() },
        ..defaults
    }
}

fn resume_from(resume: Option<String>) -> ResumeFrom {
    match resume.as_deref() {
        None => ResumeFrom::Fresh,
        Some("latest") => ResumeFrom::Latest,
        Some(url) => ResumeFrom::At(url.to_string()),
    }
}

fn require_worker_collective(cfg: &JobConfig) -> Result<()> {
    if cfg.cluster.collective == CollectiveBackend::Local {
        bail!(
            "cluster.collective is \"local\" (threads in one process); worker processes need \
             cluster.collective = \"tcp\" or \"nccl\" (or run `hyworld train` for the in-process group)"
        );
    }
    Ok(())
}

/// A random job token (when the user gives none).
fn random_token() -> String {
    let mut bytes = [0u8; 16];
    if let Ok(mut f) = std::fs::File::open("/dev/urandom") {
        use std::io::Read;
        let _ = f.read_exact(&mut bytes);
    }
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos();
    bytes.iter().zip(nanos.to_le_bytes()).map(|(b, n)| format!("{:02x}", b ^ n)).collect()
}

async fn serve_metrics(addr: &str, job: std::sync::Arc<std::sync::Mutex<coordinator::Job>>) -> Result<String> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("metrics endpoint: cannot listen on {addr}"))?;
    let url = format!("http://{}/metrics", listener.local_addr()?);
    tokio::spawn(coordinator::metrics::serve(listener, job));
    Ok(url)
}

/// Where a launched job's coordinator can be found (for `hyworld status` and tests).
/// `launch.json` beside the run's metrics: where the coordinator and its metrics listen, and
/// the job token (`hyworld status`/`job` need it), readable by this user only.
fn write_launch_file(cfg: &JobConfig, coordinator: &str, metrics: &str, token: &str) -> Result<PathBuf> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let dir = PathBuf::from(&cfg.job.run_dir).join(&cfg.job.name);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("launch.json");
    let text = serde_json::json!({ "coordinator": coordinator, "metrics": metrics, "pid": std::process::id(), "token": token });
    let _ = std::fs::remove_file(&path);
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
        .with_context(|| format!("writing {}", path.display()))?;
    file.write_all(format!("{text}\n").as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// One worker process of a local launch.
struct Slot {
    node: usize,
    device: usize,
    child: Option<Child>,
    starts: u32,
}

impl Slot {
    fn name(&self) -> String {
        format!("node{}/{}", self.node, self.device)
    }
}

pub struct LaunchArgs {
    pub resume: Option<String>,
    pub metrics_addr: String,
}

/// `hyworld launch`: the coordinator in this process, one worker process per (node, device),
/// each restarted when it dies (as Slurm or Kubernetes restart policies would on a cluster).
pub fn launch(args: &ConfigArgs, launch: &LaunchArgs) -> Result<()> {
    let cfg = load_config(args)?;
    require_worker_collective(&cfg)?;
    let started = Instant::now();
    // The data first, so no worker waits at its first barrier while rank 0 synthesizes.
    let mut bar = DataBar::default();
    pipeline::ensure_dataset(&cfg, &mut |s, d, t| bar.update(s, d, t))?;
    bar.finish();
    let token = std::env::var("HYWORLD_TOKEN").ok().filter(|t| !t.is_empty()).unwrap_or_else(random_token);
    let checkpoints = Storage::open_with(&cfg.checkpoint.url, &cfg.checkpoint.storage_options())?;
    let logs = PathBuf::from(&cfg.job.run_dir).join(&cfg.job.name).join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let exe = std::env::current_exe().context("finding the hyworld binary")?;

    if !cfg.cluster.tls_cert.is_empty() {
        tracing::warn!(
            "cluster.tls_cert is set, but `hyworld launch` serves its workers on 127.0.0.1 only, in plaintext; \
             TLS is for `hyworld coordinator`"
        );
    }

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let status = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let resume = resume_from(launch.resume.clone());
        let coord = coordinator::serve(job_spec(&cfg, &token), checkpoints, resume, listener, serve_options(&cfg, None))?;
        let metrics = serve_metrics(&launch.metrics_addr, coord.job()).await?;
        let launch_file = write_launch_file(&cfg, &coord.url(), &metrics, &token)?;
        tracing::info!(coordinator = %coord.url(), %metrics, launch = %launch_file.display(), logs = %logs.display(), "job launched");

        let spawn = |slot: &mut Slot| -> Result<()> {
            let log_path = logs.join(format!("node{}-{}.log", slot.node, slot.device));
            let log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path)?;
            let child = Command::new(&exe)
                .args(["worker", "--coordinator", &coord.url(), "--ring-host", "127.0.0.1"])
                .args(["--node-id", &format!("node{}", slot.node), "--device", &slot.device.to_string()])
                .env("HYWORLD_TOKEN", &token)
                // Its coordinator is plaintext on 127.0.0.1 (see above), whatever CA the user's
                // environment names for other coordinators.
                .env_remove("HYWORLD_TLS_CA")
                .env("HYWORLD_LOG_FORMAT", std::env::var("HYWORLD_LOG_FORMAT").unwrap_or_default())
                .env("RUST_BACKTRACE", "0")
                .stdout(Stdio::from(log.try_clone()?))
                .stderr(Stdio::from(log))
                .spawn()
                .with_context(|| format!("starting worker {}", slot.name()))?;
            slot.child = Some(child);
            slot.starts += 1;
            Ok(())
        };
        let mut slots = Vec::new();
        for node in 0..cfg.cluster.nodes {
            for device in 0..cfg.cluster.workers_per_node {
                let mut slot = Slot { node, device, child: None, starts: 0 };
                spawn(&mut slot)?;
                slots.push(slot);
            }
        }

        let bar = ProgressBar::new(cfg.train.steps);
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] step {pos}/{len} {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        let mut lost_seen = 0;
        let mut last_log = Instant::now();
        let status = loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let status = coord.status();
            if status.phase == "SUCCEEDED" || status.phase == "FAILED" {
                break status;
            }
            // A worker the coordinator gave up on but that still runs is hung: kill it, so the
            // restart below replaces it.
            for lost in status.lost[lost_seen..].iter().filter(|l| l.silent) {
                for slot in slots.iter_mut() {
                    let name = slot.name();
                    if let Some(child) = slot.child.as_mut()
                        && child.id() == lost.pid
                        && child.try_wait().ok().flatten().is_none()
                    {
                        tracing::warn!(worker = %name, pid = lost.pid, reason = %lost.reason, "killing the lost worker");
                        let _ = child.kill();
                    }
                }
            }
            lost_seen = status.lost.len();
            for slot in slots.iter_mut() {
                let Some(child) = slot.child.as_mut() else { continue };
                let Ok(Some(exit)) = child.try_wait() else { continue };
                slot.child = None;
                if exit.success() {
                    continue;
                }
                if slot.starts > cfg.cluster.max_restarts {
                    tracing::error!(worker = %slot.name(), %exit, "worker exited; not restarting it again (cluster.max_restarts)");
                    continue;
                }
                tracing::warn!(worker = %slot.name(), %exit, "worker exited; restarting it");
                spawn(slot)?;
            }
            bar.set_position(status.step);
            bar.set_message(format!("generation {} | {:.0} tok/s | {}", status.generation, status.tokens_per_s, status.message));
            if bar.is_hidden() && last_log.elapsed() > Duration::from_secs(10) {
                tracing::info!(step = status.step, generation = status.generation, phase = %status.phase, "{}", status.message);
                last_log = Instant::now();
            }
        };
        bar.finish_and_clear();
        // Workers leave on their own once told the job ended; give them a moment, then make sure.
        let deadline = Instant::now() + Duration::from_secs(30);
        for slot in slots.iter_mut() {
            let name = slot.name();
            if let Some(child) = slot.child.as_mut() {
                while child.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                if child.try_wait().ok().flatten().is_none() {
                    tracing::warn!(worker = %name, "worker still running after the job ended; killing it");
                    let _ = child.kill();
                    let _ = child.wait();
                }
            }
        }
        coord.shut_down(Duration::ZERO).await?;
        anyhow::Ok(status)
    })?;
    report(&cfg, &status, started.elapsed())
}

/// The end of a multi-process job, in the same words as `train`'s.
fn report(cfg: &JobConfig, status: &pb::JobStatus, elapsed: Duration) -> Result<()> {
    if status.phase != "SUCCEEDED" {
        bail!("job {} failed: {}", status.job, status.message);
    }
    let metrics_path = PathBuf::from(&cfg.job.run_dir).join(&cfg.job.name).join("metrics.jsonl");
    let text = std::fs::read_to_string(&metrics_path).with_context(|| format!("reading {}", metrics_path.display()))?;
    let lines: Vec<serde_json::Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    if let (Some(first), Some(last)) = (lines.first(), lines.last()) {
        let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let detail = trainer::stages::run_summary(cfg, &|k| f(first, k), &|k| f(last, k));
        println!(
            "trained steps {}..{} in {:.1}s on {} workers: loss {:.4} -> {:.4} ({detail})",
            f(first, "step"),
            f(last, "step"),
            elapsed.as_secs_f64(),
            status.world_size,
            f(first, "loss"),
            f(last, "loss"),
        );
    }
    println!("metrics: {}", metrics_path.display());
    if !status.last_checkpoint.is_empty() {
        println!("checkpoint: {}", status.last_checkpoint);
    }
    println!("restarts: {} (generation {})", status.restarts, status.generation);
    for lost in &status.lost {
        println!(
            "lost: generation {} node {} device {} pid {} at {:.1}s: {}",
            lost.generation, lost.node_id, lost.device_index, lost.pid, lost.detected_at_s, lost.reason
        );
    }
    Ok(())
}

pub struct CoordinatorArgs {
    pub listen: String,
    pub metrics_listen: String,
    pub token: String,
    pub resume: Option<String>,
}

/// `hyworld coordinator`: serve one job until it ends; exit status says how it ended.
pub fn coordinator(args: &ConfigArgs, c: &CoordinatorArgs) -> Result<()> {
    let cfg = load_config(args)?;
    require_worker_collective(&cfg)?;
    if c.token.is_empty() {
        bail!("the coordinator needs a job token: --token or HYWORLD_TOKEN");
    }
    let tls = cfg.cluster.read_tls_files()?.map(|(cert_pem, key_pem)| TlsIdentity { cert_pem, key_pem });
    let checkpoints = Storage::open_with(&cfg.checkpoint.url, &cfg.checkpoint.storage_options())?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let status = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind(&c.listen)
            .await
            .with_context(|| format!("coordinator: cannot listen on {}", c.listen))?;
        let resume = resume_from(c.resume.clone());
        let coord =
            coordinator::serve(job_spec(&cfg, &c.token), checkpoints, resume, listener, serve_options(&cfg, tls))?;
        let metrics = serve_metrics(&c.metrics_listen, coord.job()).await?;
        // The one line a script needs to find us.
        println!("coordinator {} metrics {metrics}", coord.url());
        let status = coord.finished().await;
        // Workers learn the ending from their next heartbeat reply.
        coord.shut_down(Duration::from_secs_f64(cfg.cluster.heartbeat_interval_s * 2.0 + 0.5)).await?;
        anyhow::Ok(status)
    })?;
    if status.phase != "SUCCEEDED" {
        bail!("job {} failed: {}", status.job, status.message);
    }
    println!("job {} succeeded: {}", status.job, status.message);
    Ok(())
}

pub struct WorkerArgs {
    pub coordinator: Option<String>,
    pub tls_ca: Option<PathBuf>,
    pub token: String,
    pub node_id: Option<String>,
    pub device: Option<u32>,
    pub ring_host: Option<String>,
    pub connect_timeout_s: f64,
}

/// `hyworld worker`: join a job; the launcher's environment fills what the flags leave out.
pub fn worker(w: &WorkerArgs) -> Result<()> {
    let env = LaunchEnv::from_process()?;
    let coordinator = w
        .coordinator
        .clone()
        .or(env.coordinator.clone())
        .context("no coordinator: pass --coordinator host:port or set MASTER_ADDR (and MASTER_PORT)")?;
    let node_id =
        w.node_id.clone().or_else(|| env.node_rank.map(|n| format!("node-{n:05}"))).unwrap_or_else(worker::hostname);
    let device = w.device.or(env.local_rank.map(|r| r as u32)).unwrap_or(0);
    let opts = worker::WorkerOptions {
        coordinator,
        tls_ca: w.tls_ca.clone(),
        token: w.token.clone(),
        node_id,
        device_index: device,
        ring_host: w.ring_host.clone().unwrap_or_else(worker::hostname),
        connect_timeout: Duration::from_secs_f64(w.connect_timeout_s),
        launcher_world: env.world_size,
        launcher_rank: env.rank,
    };
    let summary = worker::run(&opts)?;
    if let Some(last) = summary.steps.last() {
        tracing::info!(step = last.step, loss = last.loss, "worker done");
    }
    Ok(())
}

async fn client(url: &str, tls_ca: Option<&Path>) -> Result<CoordinatorClient<tonic::transport::Channel>> {
    Ok(worker::session::connect(url, tls_ca, Duration::from_secs(5)).await?)
}

/// `hyworld status`: the job as the coordinator sees it.
pub fn status(url: &str, token: &str, tls_ca: Option<&Path>, json: bool, watch: bool) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut c = client(url, tls_ca).await?;
        loop {
            let s = c
                .status(pb::StatusRequest { token: token.into() })
                .await
                .with_context(|| format!("status from {url}"))?
                .into_inner();
            if json {
                println!("{}", status_json(&s));
            } else {
                if watch {
                    print!("\x1b[2J\x1b[H");
                }
                print!("{}", status_table(&s));
            }
            if !watch || s.phase == "SUCCEEDED" || s.phase == "FAILED" {
                return Ok(());
            }
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
    })
}

fn state_name(state: i32) -> &'static str {
    pb::WorkerState::try_from(state).map_or("?", |s| s.as_str_name())
}

fn status_json(s: &pb::JobStatus) -> serde_json::Value {
    let ranks: Vec<serde_json::Value> = s
        .ranks
        .iter()
        .map(|r| {
            serde_json::json!({
                "rank": r.rank, "node": r.node_id, "device": r.device_index, "pid": r.pid,
                "state": state_name(r.state), "step": r.step, "heartbeat_age_s": r.heartbeat_age_s,
                "tokens_per_s": r.tokens_per_s, "compute_ms": r.compute_ms, "collective_ms": r.collective_ms,
                "straggler_score": r.straggler_score,
                "loss": r.loss.as_ref().map(|l| l.total), "error": r.error,
            })
        })
        .collect();
    let lost: Vec<serde_json::Value> = s
        .lost
        .iter()
        .map(|l| {
            serde_json::json!({
                "generation": l.generation, "node": l.node_id, "device": l.device_index, "pid": l.pid,
                "reason": l.reason, "detected_at_s": l.detected_at_s, "last_heartbeat_s": l.last_heartbeat_s,
            })
        })
        .collect();
    serde_json::json!({
        "job": s.job, "phase": s.phase, "message": s.message, "generation": s.generation,
        "restarts": s.restarts, "max_restarts": s.max_restarts, "world_size": s.world_size,
        "registered": s.registered, "step": s.step, "total_steps": s.total_steps,
        "tokens_per_s": s.tokens_per_s, "last_checkpoint": s.last_checkpoint,
        "last_checkpoint_step": s.last_checkpoint_step, "uptime_s": s.uptime_s,
        "generation_started_at_s": s.generation_started_at_s, "ranks": ranks, "lost": lost,
    })
}

fn status_table(s: &pb::JobStatus) -> String {
    let mut out = format!(
        "job {}  {}  generation {}  restarts {}/{}  step {}/{}  {:.0} tok/s\n{}\nlast checkpoint: {}\n",
        s.job,
        s.phase,
        s.generation,
        s.restarts,
        s.max_restarts,
        s.step,
        s.total_steps,
        s.tokens_per_s,
        s.message,
        if s.last_checkpoint.is_empty() {
            "none".to_string()
        } else {
            format!("step {} {}", s.last_checkpoint_step, s.last_checkpoint)
        }
    );
    out.push_str(&format!(
        "{:>4}  {:<12} {:>3}  {:>8}  {:<9} {:>7}  {:>8}  {:>9}  {:>10}  {:>10}  {:>9}  {:>9}\n",
        "rank",
        "node",
        "dev",
        "pid",
        "state",
        "step",
        "beat_age",
        "tok/s",
        "compute_ms",
        "collect_ms",
        "straggler",
        "loss"
    ));
    for r in &s.ranks {
        out.push_str(&format!(
            "{:>4}  {:<12} {:>3}  {:>8}  {:<9} {:>7}  {:>7.1}s  {:>9.0}  {:>10.1}  {:>10.1}  {:>9.2}  {:>9.4}\n",
            r.rank,
            r.node_id,
            r.device_index,
            r.pid,
            state_name(r.state),
            r.step,
            r.heartbeat_age_s,
            r.tokens_per_s,
            r.compute_ms,
            r.collective_ms,
            r.straggler_score,
            r.loss.as_ref().map_or(f64::NAN, |l| l.total)
        ));
    }
    for l in &s.lost {
        out.push_str(&format!(
            "lost: generation {} node {} device {} pid {} at {:.1}s (last heartbeat {:.1}s): {}\n",
            l.generation, l.node_id, l.device_index, l.pid, l.detected_at_s, l.last_heartbeat_s, l.reason
        ));
    }
    out
}

/// `hyworld job stop|checkpoint`.
pub fn command(url: &str, token: &str, tls_ca: Option<&Path>, action: pb::Action) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut c = client(url, tls_ca).await?;
        let reply = c
            .command(pb::CommandRequest { token: token.into(), action: action as i32 })
            .await
            .with_context(|| format!("{} at {url}", action.as_str_name()))?;
        println!("{}", reply.into_inner().message);
        Ok(())
    })
}
