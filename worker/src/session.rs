//! One worker process's life: register with the coordinator, train as the rank it is given while
//! a heartbeat task reports progress and carries commands back, and register again whenever a
//! generation ends, until the job ends.
//!
//! The heartbeat task runs on its own runtime thread, so a worker blocked in a collective still
//! beats; when the coordinator ends the generation, the task breaks the ring (shutting its
//! sockets down), the training loop fails fast with `Aborted`, and the worker rejoins.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use coordinator::pb;
use coordinator::pb::coordinator_client::CoordinatorClient;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use trainer::checkpoint;
use trainer::checkpoint::commit::{Committed, Committer};
use trainer::collective::Collective;
use trainer::collective::nccl::NcclCollective;
use trainer::collective::tcp::{TcpCollective, TcpGroupConfig};
use trainer::config::{CollectiveBackend, JobConfig};
use trainer::control::RunControl;
use trainer::train::{Resume, RunInfo, StepReport, TrainObserver, TrainOptions, TrainSummary};

use crate::Error;

/// How this worker joins a job.
#[derive(Clone, Debug)]
pub struct WorkerOptions {
    /// `http://host:port`, `https://host:port` (or `host:port`) of the coordinator.
    pub coordinator: String,
    /// The CA certificate (PEM) that signed a TLS coordinator's certificate; with it the
    /// worker speaks TLS (`host:port` means `https://host:port`).
    pub tls_ca: Option<PathBuf>,
    pub token: String,
    /// The host this worker runs on; a node's workers get adjacent ranks.
    pub node_id: String,
    /// Accelerator index on the node (LOCAL_RANK).
    pub device_index: u32,
    /// Host name or address other workers reach this one at (the ring listens on a free port).
    pub ring_host: String,
    /// How long to keep trying to reach the coordinator at start.
    pub connect_timeout: Duration,
    /// WORLD_SIZE as the launcher set it: must match the job's world.
    pub launcher_world: Option<usize>,
    /// RANK as the launcher set it: only a hint (the coordinator orders ranks by node and device).
    pub launcher_rank: Option<usize>,
}

/// How a generation ended, as the heartbeat task saw it.
#[derive(Clone, Debug)]
enum Ending {
    Rejoin(String),
    JobEnded(String),
    CoordinatorLost(String),
}

/// What the heartbeats report, updated by the training loop.
struct Progress {
    state: pb::WorkerState,
    last: Option<StepReport>,
    checkpoint: (String, u64),
    error: String,
}

impl Progress {
    fn beat(&self, token: &str, a: &pb::Assignment) -> pb::HeartbeatRequest {
        let last = self.last.as_ref();
        pb::HeartbeatRequest {
            token: token.into(),
            worker_id: a.worker_id,
            generation: a.generation,
            state: self.state as i32,
            step: last.map_or(0, |r| r.step),
            loss: last.map(|r| pb::LossTerms {
                total: r.loss,
                terms: r.terms.iter().map(|&(k, v)| (k.to_string(), v)).collect(),
            }),
            tokens_per_s: last.map_or(0.0, |r| r.tokens_per_s),
            step_ms: last.map_or(0.0, |r| r.step_ms),
            compute_ms: last.map_or(0.0, |r| r.compute_ms),
            collective_ms: last.map_or(0.0, |r| r.collective_ms),
            last_checkpoint: self.checkpoint.0.clone(),
            last_checkpoint_step: self.checkpoint.1,
            error: self.error.clone(),
            straggler_scores: last.map(|r| r.straggler_scores.clone()).unwrap_or_default(),
        }
    }
}

/// Feeds the training loop's events into [`Progress`], and the step into the log span.
struct Reporter(Arc<Mutex<Progress>>, tracing::Span);

impl TrainObserver for Reporter {
    fn on_start(&mut self, info: &RunInfo) {
        tracing::info!(start_step = info.start_step, total_steps = info.total_steps, "training");
        lock(&self.0).state = pb::WorkerState::Training;
    }
    fn on_step(&mut self, report: &StepReport) {
        self.1.record("step", report.step);
        lock(&self.0).last = Some(report.clone());
    }
    fn on_checkpoint(&mut self, url: &str, step: u64) {
        lock(&self.0).checkpoint = (url.to_string(), step);
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// `host:port` → `http://host:port`, or `https://host:port` for a TLS client.
pub fn coordinator_url(address: &str, tls: bool) -> String {
    match (address.contains("://"), tls) {
        (true, _) => address.to_string(),
        (false, false) => format!("http://{address}"),
        (false, true) => format!("https://{address}"),
    }
}

/// Connect to the coordinator, retrying until `timeout` (it may start after the workers); with
/// `tls_ca`, over TLS, trusting the coordinator's certificate if that CA signed it for the host
/// in `url`.
///
/// HTTP/2 keep-alive pings (every 5 s, 5 s to answer, also while idle) make any call in flight
/// fail when the coordinator is hung or cut off — a long-polling `Register` included — instead of
/// waiting forever on a connection that looks open.
pub async fn connect(url: &str, tls_ca: Option<&Path>, timeout: Duration) -> Result<CoordinatorClient<Channel>, Error> {
    let deadline = Instant::now() + timeout;
    let url = coordinator_url(url, tls_ca.is_some());
    let mut endpoint = Channel::from_shared(url.clone())
        .map_err(|e| Error::Coordinator(format!("coordinator address {url}: {e}")))?
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(5))
        .keep_alive_while_idle(true)
        .connect_timeout(Duration::from_secs(5));
    match (url.starts_with("https://"), tls_ca) {
        (true, Some(ca)) => {
            let pem = std::fs::read(ca).map_err(|e| Error::Refused(format!("--tls-ca {}: {e}", ca.display())))?;
            let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            endpoint =
                endpoint.tls_config(tls).map_err(|e| Error::Refused(format!("--tls-ca {}: {e}", ca.display())))?;
        }
        (true, None) => {
            return Err(Error::Refused(format!(
                "{url} is TLS: pass --tls-ca (or HYWORLD_TLS_CA) with the CA certificate that signed the coordinator's"
            )));
        }
        (false, Some(ca)) => {
            return Err(Error::Refused(format!(
                "--tls-ca {} is set but the coordinator address {url} is plaintext: use https://",
                ca.display()
            )));
        }
        (false, None) => {}
    }
    loop {
        match endpoint.connect().await {
            Ok(channel) => return Ok(CoordinatorClient::new(channel)),
            Err(e) if Instant::now() >= deadline => {
                return Err(Error::Coordinator(format!(
                    "cannot reach the coordinator at {url} within {:.0} s: {e}",
                    timeout.as_secs_f64()
                )));
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

fn rpc_error(url: &str, what: &str, s: tonic::Status) -> Error {
    match s.code() {
        tonic::Code::Unauthenticated => {
            Error::Refused(format!("the coordinator at {url} refused {what}: {}", s.message()))
        }
        tonic::Code::FailedPrecondition | tonic::Code::DeadlineExceeded => Error::JobEnded(s.message().to_string()),
        tonic::Code::Unavailable => Error::Coordinator(format!(
            "the coordinator at {url} stopped answering during {what} (dead, hung or unreachable: {})",
            s.message()
        )),
        _ => Error::Coordinator(format!("{what} at {url}: {} ({:?})", s.message(), s.code())),
    }
}

/// Run this worker until the job ends: `Ok` with the last generation's summary when training
/// finished, `Err` when the job failed, the coordinator was lost, or it refused us.
pub fn run(opts: &WorkerOptions) -> Result<TrainSummary, Error> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("heartbeat")
        .enable_all()
        .build()
        .map_err(|e| Error::Coordinator(format!("cannot start the runtime: {e}")))?;
    let url = coordinator_url(&opts.coordinator, opts.tls_ca.is_some());
    let client = rt.block_on(connect(&url, opts.tls_ca.as_deref(), opts.connect_timeout))?;
    let mut reason = String::new();
    loop {
        // A fresh ring port per generation: the old one may still be in TIME_WAIT on a peer.
        let bind_host = if is_loopback(&opts.ring_host) { opts.ring_host.as_str() } else { "0.0.0.0" };
        let listener = TcpListener::bind((bind_host, 0))
            .map_err(|e| Error::Coordinator(format!("cannot open a ring port on {bind_host}: {e}")))?;
        let port = listener.local_addr().map_err(|e| Error::Coordinator(e.to_string()))?.port();
        let request = pb::RegisterRequest {
            token: opts.token.clone(),
            node_id: opts.node_id.clone(),
            device_index: opts.device_index,
            ring_address: format!("{}:{port}", opts.ring_host),
            pid: std::process::id(),
            reason: std::mem::take(&mut reason),
            group_id: trainer::collective::propose_group_id(),
        };
        let assignment = rt
            .block_on(client.clone().register(request))
            .map_err(|s| rpc_error(&url, "the registration", s))?
            .into_inner();
        tracing::info!(
            generation = assignment.generation,
            rank = assignment.rank,
            world = assignment.world_size,
            resume = %assignment.resume_from,
            "joined"
        );
        if let Some(world) = opts.launcher_world
            && world != assignment.world_size as usize
        {
            return Err(Error::Refused(format!(
                "the launcher says WORLD_SIZE={world} but the coordinator's job has {} workers \
                 (cluster.nodes × cluster.workers_per_node)",
                assignment.world_size
            )));
        }
        if let Some(rank) = opts.launcher_rank
            && rank != assignment.rank as usize
        {
            tracing::info!(
                launcher_rank = rank,
                rank = assignment.rank,
                "the coordinator's rank differs from the launcher's"
            );
        }
        let progress = Arc::new(Mutex::new(Progress {
            state: pb::WorkerState::Starting,
            last: None,
            checkpoint: (String::new(), 0),
            error: String::new(),
        }));
        let control = Arc::new(RunControl::new());
        let ending = Arc::new(Mutex::new(None));
        let beats = rt.spawn(heartbeats(
            client.clone(),
            opts.token.clone(),
            assignment.clone(),
            progress.clone(),
            control.clone(),
            ending.clone(),
        ));
        let result = train_generation(
            &assignment,
            listener,
            (rt.handle(), &client),
            (&opts.node_id, opts.device_index as usize),
            &opts.token,
            &control,
            &progress,
        );
        beats.abort();
        let error = match result {
            Ok(summary) => {
                lock(&progress).state = pb::WorkerState::Finished;
                let beat = lock(&progress).beat(&opts.token, &assignment);
                // The coordinator must see FINISHED, or it would time this worker out and wait
                // for a replacement that nobody starts: retry a few times before giving up.
                let delivered = rt.block_on(async {
                    for _ in 0..5 {
                        let mut c = client.clone();
                        let reply = tokio::time::timeout(Duration::from_secs(2), c.heartbeat(beat.clone())).await;
                        if let Ok(Ok(_)) = reply {
                            return true;
                        }
                        tokio::time::sleep(Duration::from_millis(500)).await;
                    }
                    false
                });
                if !delivered {
                    tracing::warn!(
                        generation = assignment.generation,
                        "could not tell the coordinator this worker finished"
                    );
                }
                tracing::info!(generation = assignment.generation, "finished");
                return Ok(summary);
            }
            Err(e) => e,
        };
        match lock(&ending).take() {
            Some(Ending::JobEnded(m)) => return Err(Error::JobEnded(m)),
            Some(Ending::CoordinatorLost(m)) => return Err(Error::Coordinator(m)),
            Some(Ending::Rejoin(m)) => {
                tracing::warn!(generation = assignment.generation, why = %m, "generation ended; rejoining");
                reason = m;
            }
            None => {
                // Our own failure, or the ring broke under us: say so at once, so the coordinator
                // ends the generation without waiting for a heartbeat timeout.
                tracing::error!(generation = assignment.generation, error = %error, "training failed; rejoining");
                let beat = {
                    let mut p = lock(&progress);
                    p.state = pb::WorkerState::Failed;
                    p.error = error.to_string();
                    p.beat(&opts.token, &assignment)
                };
                let reply = rt.block_on(async {
                    tokio::time::timeout(Duration::from_secs(5), client.clone().heartbeat(beat)).await
                });
                if let Ok(Ok(r)) = reply
                    && r.get_ref().action == pb::Action::Exit as i32
                {
                    return Err(Error::JobEnded(r.into_inner().message));
                }
                reason = error.to_string();
            }
        }
    }
}

/// Checkpoint reports go to the coordinator, which writes the manifest once every rank of the
/// generation has reported.
struct CoordinatorCommitter {
    runtime: tokio::runtime::Handle,
    client: CoordinatorClient<Channel>,
    token: String,
    assignment: pb::Assignment,
    timeout: Duration,
}

impl Committer for CoordinatorCommitter {
    fn report(&self, step: u64, rank: usize, files: Vec<checkpoint::FileEntry>) -> trainer::Result<Committed> {
        let report = pb::CheckpointReport {
            token: self.token.clone(),
            worker_id: self.assignment.worker_id,
            generation: self.assignment.generation,
            step,
            rank: rank as u32,
            files: files.into_iter().map(|f| pb::FileEntry { name: f.name, size: f.size, sha256: f.sha256 }).collect(),
        };
        let mut client = self.client.clone();
        let timeout = self.timeout;
        let reply =
            self.runtime.block_on(async move { tokio::time::timeout(timeout, client.report_checkpoint(report)).await });
        match reply {
            Ok(Ok(r)) => {
                let r = r.into_inner();
                Ok(Committed { url: r.url, deleted: r.deleted })
            }
            Ok(Err(status)) => Err(trainer::Error::Invalid(format!(
                "rank {rank}: checkpoint {step} not committed by the coordinator: {}",
                status.message()
            ))),
            Err(_) => Err(trainer::Error::Invalid(format!(
                "rank {rank}: checkpoint {step}: no commit from the coordinator within {:.0} s",
                timeout.as_secs_f64()
            ))),
        }
    }
}

/// One generation: join the ring and train from the assignment's resume point.
fn train_generation(
    a: &pb::Assignment,
    listener: TcpListener,
    coordinator: (&tokio::runtime::Handle, &CoordinatorClient<Channel>),
    (node_id, device_index): (&str, usize),
    token: &str,
    control: &Arc<RunControl>,
    progress: &Arc<Mutex<Progress>>,
) -> trainer::Result<TrainSummary> {
    // Every log line of this generation carries who logs it and at which step.
    let span = tracing::info_span!(
        "worker",
        rank = a.rank,
        node = tracing::field::Empty,
        generation = a.generation,
        step = tracing::field::Empty
    );
    span.record("node", node_id);
    let _entered = span.enter();
    let cfg = JobConfig::from_toml_str(&a.config_toml, "the config sent by the coordinator")?;
    let mut collective: Box<dyn Collective> = match cfg.cluster.collective {
        CollectiveBackend::Nccl => {
            drop(listener);
            Box::new(NcclCollective::join(a.rank as usize, a.world_size as usize, &a.group_id, device_index)?)
        }
        _ => {
            let ring = TcpGroupConfig {
                rank: a.rank as usize,
                peers: a.peers.clone(),
                token: token.into(),
                generation: a.generation,
                group_id: a.group_id.clone(),
                timeout: cfg.cluster.collective_timeout(),
                cancel: Some(control.abort_flag()),
            };
            let tcp = TcpCollective::connect_with(&ring, listener)?;
            let handle = tcp.abort_handle();
            control.on_abort(move || handle.abort());
            Box::new(tcp)
        }
    };
    let opts = TrainOptions {
        resume: (!a.resume_from.is_empty()).then(|| Resume::At(a.resume_from.clone())),
        stop_after: None,
        control: Some(control.clone()),
        committer: Some(Arc::new(CoordinatorCommitter {
            runtime: coordinator.0.clone(),
            client: coordinator.1.clone(),
            token: token.into(),
            assignment: a.clone(),
            timeout: Duration::from_secs_f64(2.0 * cfg.checkpoint.upload_timeout_s),
        })),
        // The coordinator restarts from its own job's checkpoints: the config is the job's.
        allow_changes: Vec::new(),
    };
    let mut reporter = Reporter(progress.clone(), span.clone());
    trainer::train::train_on_backend(&cfg, &opts, device_index, collective.as_mut(), &mut reporter)
}

/// Beat every interval; act on the replies; give up on a coordinator silent for the timeout.
async fn heartbeats(
    client: CoordinatorClient<Channel>,
    token: String,
    assignment: pb::Assignment,
    progress: Arc<Mutex<Progress>>,
    control: Arc<RunControl>,
    ending: Arc<Mutex<Option<Ending>>>,
) {
    let interval = Duration::from_secs_f64(assignment.heartbeat_interval_s.max(0.01));
    let timeout = Duration::from_secs_f64(assignment.heartbeat_timeout_s);
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_ok = Instant::now();
    let end = |e: Ending, message: String| {
        *lock(&ending) = Some(e);
        control.abort(message);
    };
    loop {
        ticker.tick().await;
        let beat = lock(&progress).beat(&token, &assignment);
        let reply =
            tokio::time::timeout(interval.max(Duration::from_millis(500)), client.clone().heartbeat(beat)).await;
        let reply = match reply {
            Ok(Ok(r)) => r.into_inner(),
            Ok(Err(s)) if s.code() == tonic::Code::Unauthenticated => {
                return end(Ending::JobEnded(s.message().into()), format!("refused: {}", s.message()));
            }
            failed => {
                if last_ok.elapsed() > timeout {
                    let why = match failed {
                        Ok(Err(s)) => s.message().to_string(),
                        _ => "no reply".into(),
                    };
                    let message = format!(
                        "lost the coordinator: no heartbeat reply for {:.1} s ({why}); stopping",
                        last_ok.elapsed().as_secs_f64()
                    );
                    tracing::error!("{message}");
                    return end(Ending::CoordinatorLost(message.clone()), message);
                }
                continue;
            }
        };
        last_ok = Instant::now();
        match pb::Action::try_from(reply.action).unwrap_or(pb::Action::Continue) {
            pb::Action::AbortAndRejoin => return end(Ending::Rejoin(reply.message.clone()), reply.message),
            pb::Action::Exit => return end(Ending::JobEnded(reply.message.clone()), reply.message),
            pb::Action::Stop => control.request_stop(),
            pb::Action::Checkpoint => control.request_checkpoint(),
            pb::Action::Continue | pb::Action::Unspecified => {}
        }
    }
}

fn is_loopback(host: &str) -> bool {
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// This machine's host name (the default node id and ring host).
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".into())
}
