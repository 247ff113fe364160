//! The coordinator's gRPC service: [`Job`] behind a mutex, a watch channel that wakes waiting
//! registrations whenever the job changes, and a watchdog that ticks the job's clock.
//!
//! If the coordinator process dies, nothing is lost that matters: its state is derived from the
//! config and the checkpoint store. Workers notice within the heartbeat timeout and exit with an
//! error naming the coordinator; restarted (by hand, Slurm or Kubernetes) against a restarted
//! coordinator, they register again and the job resumes from the last committed checkpoint.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::watch;
use tonic::{Request, Response, Status};
use trainer::checkpoint;
use trainer::storage::Storage;

use crate::accept::{GrpcLimits, grpc_incoming};
use crate::job::{Job, JobSpec, Refusal, ReportOutcome};
use crate::pb::coordinator_server::{Coordinator, CoordinatorServer};
use crate::{Error, pb};

/// Where the first generation starts; later generations start from the newest committed
/// checkpoint (or this, if none has been committed since).
#[derive(Clone, Debug, Default, PartialEq)]
pub enum ResumeFrom {
    /// Step 0.
    #[default]
    Fresh,
    /// The newest committed checkpoint of the job.
    Latest,
    /// This checkpoint URL.
    At(String),
}

#[derive(Clone)]
struct Shared {
    job: Arc<Mutex<Job>>,
    changed: Arc<watch::Sender<u64>>,
    checkpoints: Storage,
    first: ResumeFrom,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Job> {
        self.job.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn notify(&self) {
        self.changed.send_modify(|v| *v += 1);
    }

    fn check_token(&self, token: &str) -> Result<(), Status> {
        if !trainer::secret::tokens_match(token, &self.lock().spec().token) {
            return Err(Status::unauthenticated("wrong job token"));
        }
        Ok(())
    }

    /// The resume point of a generation about to start (blocking I/O on the checkpoint store).
    fn resume_point(&self, generation: u64) -> Result<Option<String>, Error> {
        let job = self.lock().spec().job.clone();
        let latest = || checkpoint::latest(&self.checkpoints, &job);
        Ok(match (&self.first, generation) {
            (ResumeFrom::Fresh, 0) => None,
            (ResumeFrom::At(url), 0) => Some(url.clone()),
            (ResumeFrom::Latest, 0) => Some(latest()?.ok_or_else(|| {
                Error::Server(format!("--resume latest: no checkpoint of job {job} under {}", self.checkpoints.url()))
            })?),
            (ResumeFrom::At(url), _) => Some(latest()?.unwrap_or_else(|| url.clone())),
            (_, _) => latest()?,
        })
    }

    /// Form the generation whose world just completed.
    async fn form(&self) {
        let generation = self.lock().generation();
        // A plain thread: the storage facade runs its own runtime, which cannot be entered
        // from a thread of this one.
        let me = self.clone();
        let (tx, rx) = tokio::sync::oneshot::channel();
        std::thread::spawn(move || {
            let _ = tx.send(me.resume_point(generation));
        });
        let resume = rx.await.unwrap_or_else(|_| Err(Error::Server("the resume-point thread panicked".into())));
        {
            let mut job = self.lock();
            if job.generation() == generation {
                let formed = resume.map_err(|e| e.to_string()).and_then(|r| job.form_generation(r, Instant::now()));
                if let Err(message) = formed {
                    job.fail_with(message, Instant::now());
                }
            }
        }
        self.notify();
    }
}

fn refusal(r: Refusal) -> Status {
    match r {
        Refusal::Ended(m) => Status::failed_precondition(m),
        Refusal::Full(m) => Status::resource_exhausted(m),
        Refusal::Superseded => {
            Status::aborted("another process registered for the same node and device; this registration is void")
        }
    }
}

#[tonic::async_trait]
impl Coordinator for Shared {
    async fn register(&self, request: Request<pb::RegisterRequest>) -> Result<Response<pb::Assignment>, Status> {
        let req = request.into_inner();
        self.check_token(&req.token)?;
        let mut changed = self.changed.subscribe();
        let (worker_id, complete) = self.lock().register(&req, Instant::now()).map_err(refusal)?;
        tracing::info!(
            worker_id,
            node = %req.node_id,
            device = req.device_index,
            pid = req.pid,
            reason = %req.reason,
            "worker registered"
        );
        self.notify();
        if complete {
            self.form().await;
        }
        loop {
            if let Some(outcome) = self.lock().assignment_for(worker_id) {
                return outcome.map(Response::new).map_err(refusal);
            }
            // The sender lives as long as `self`.
            let _ = changed.changed().await;
        }
    }

    async fn heartbeat(&self, request: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatReply>, Status> {
        let beat = request.into_inner();
        self.check_token(&beat.token)?;
        let (reply, moved) = {
            let mut job = self.lock();
            let before = (job.generation(), job.phase());
            let reply = job.heartbeat(&beat, Instant::now());
            (reply, before != (job.generation(), job.phase()))
        };
        if moved {
            self.notify();
        }
        Ok(Response::new(reply))
    }

    async fn report_checkpoint(
        &self,
        request: Request<pb::CheckpointReport>,
    ) -> Result<Response<pb::CheckpointCommitted>, Status> {
        let report = request.into_inner();
        self.check_token(&report.token)?;
        let mut changed = self.changed.subscribe();
        let outcome = self.lock().report_checkpoint(&report).map_err(Status::aborted)?;
        if let ReportOutcome::Commit(files) = outcome {
            // The manifest write is blocking I/O on the storage facade's own runtime: a plain thread.
            let me = self.clone();
            let step = report.step;
            std::thread::spawn(move || {
                let (info, keep_last) = {
                    let job = me.lock();
                    let spec = job.spec();
                    let info = checkpoint::CommitInfo {
                        job: spec.job.clone(),
                        step,
                        world_size: spec.world_size(),
                        config_hash: spec.config_hash.clone(),
                        stage: spec.stage,
                    };
                    (info, spec.keep_last)
                };
                let files = files
                    .into_iter()
                    .map(|f| checkpoint::FileEntry { name: f.name, size: f.size, sha256: f.sha256 })
                    .collect();
                let result = checkpoint::commit(&me.checkpoints, &info, files)
                    .and_then(|url| Ok((url, checkpoint::retain(&me.checkpoints, &info.job, keep_last)?)))
                    .map_err(|e| e.to_string());
                match &result {
                    Ok((url, deleted)) => tracing::info!(step, %url, deleted = deleted.len(), "checkpoint committed"),
                    Err(e) => tracing::error!(step, error = %e, "checkpoint commit failed"),
                }
                me.lock().checkpoint_committed(step, result);
                me.notify();
            });
        }
        loop {
            {
                let job = self.lock();
                if let Some(result) = job.commit_outcome(report.step) {
                    return result
                        .map(|(url, deleted)| Response::new(pb::CheckpointCommitted { url, deleted }))
                        .map_err(Status::internal);
                }
                if job.generation() != report.generation || job.phase().is_terminal() {
                    return Err(Status::aborted(format!(
                        "generation {} ended before checkpoint {} was committed",
                        report.generation, report.step
                    )));
                }
            }
            let _ = changed.changed().await;
        }
    }

    async fn command(&self, request: Request<pb::CommandRequest>) -> Result<Response<pb::CommandReply>, Status> {
        let req = request.into_inner();
        self.check_token(&req.token)?;
        let action = pb::Action::try_from(req.action).unwrap_or(pb::Action::Unspecified);
        let message = self.lock().command(action).map_err(Status::failed_precondition)?;
        Ok(Response::new(pb::CommandReply { message }))
    }

    async fn status(&self, request: Request<pb::StatusRequest>) -> Result<Response<pb::JobStatus>, Status> {
        self.check_token(&request.get_ref().token)?;
        Ok(Response::new(self.lock().status(Instant::now())))
    }
}

/// The certificate chain and private key (PEM) the gRPC server presents.
#[derive(Clone)]
pub struct TlsIdentity {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsIdentity")
            .field("cert_pem", &format!("{} bytes", self.cert_pem.len()))
            .finish_non_exhaustive()
    }
}

/// How the gRPC server guards itself, and whether it speaks TLS.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Serve TLS with this identity; `None` serves plaintext HTTP/2.
    pub tls: Option<TlsIdentity>,
    /// The longest any call may run before it fails with `CANCELLED`. Calls wait on purpose
    /// (a `Register` until the world is complete, a `ReportCheckpoint` until the commit), so
    /// this must be longer than the job's rendezvous timeout and its checkpoint uploads.
    pub request_timeout: Duration,
    /// Calls in flight on one connection; more wait. A worker has at most four at once
    /// (register or report, heartbeat, command, status).
    pub calls_per_connection: usize,
    /// HTTP/2 keep-alive: a ping this often, and a connection whose peer does not answer one
    /// within as long again is closed (a hung or vanished client frees its slot).
    pub keepalive: Duration,
    /// Connection cap, and the deadline on a new connection's first bytes.
    pub limits: GrpcLimits,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            tls: None,
            request_timeout: Duration::from_secs(600),
            calls_per_connection: 32,
            keepalive: Duration::from_secs(10),
            limits: GrpcLimits::default(),
        }
    }
}

/// A running coordinator.
pub struct CoordinatorHandle {
    pub addr: SocketAddr,
    tls: bool,
    shared: Shared,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    server: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

impl CoordinatorHandle {
    /// `http://addr`, or `https://addr` when serving TLS, for clients.
    pub fn url(&self) -> String {
        format!("{}://{}", if self.tls { "https" } else { "http" }, self.addr)
    }

    /// The job right now.
    pub fn status(&self) -> pb::JobStatus {
        self.shared.lock().status(Instant::now())
    }

    /// Wait until the job has succeeded or failed.
    pub async fn finished(&self) -> pb::JobStatus {
        let mut changed = self.shared.changed.subscribe();
        loop {
            let status = self.status();
            if self.shared.lock().phase().is_terminal() {
                return status;
            }
            let _ = changed.changed().await;
        }
    }

    /// Stop serving, after letting workers collect their final replies for `grace`.
    pub async fn shut_down(mut self, grace: Duration) -> Result<(), Error> {
        tokio::time::sleep(grace).await;
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        match (&mut self.server).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(Error::Server(e.to_string())),
            Err(e) => Err(Error::Server(e.to_string())),
        }
    }
}

/// Serve the job on `listener` until shut down. Must be called inside a tokio runtime.
pub fn serve(
    spec: JobSpec,
    checkpoints: Storage,
    first: ResumeFrom,
    listener: tokio::net::TcpListener,
    options: ServeOptions,
) -> Result<CoordinatorHandle, Error> {
    let addr = listener.local_addr().map_err(|e| Error::Server(e.to_string()))?;
    let job = Arc::new(Mutex::new(Job::new(spec, Instant::now())));
    let (changed, _) = watch::channel(0u64);
    let shared = Shared { job, changed: Arc::new(changed), checkpoints, first };

    // The watchdog: the job's clock, 10 ticks a second.
    let ticker = shared.clone();
    tokio::spawn(async move {
        let mut interval = tokio::time::interval(Duration::from_millis(100));
        loop {
            interval.tick().await;
            let (lost, ended) = {
                let mut job = ticker.lock();
                let before = job.phase();
                let lost = job.tick(Instant::now());
                (lost, before != job.phase())
            };
            if !lost.is_empty() || ended {
                ticker.notify();
            }
        }
    });

    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let service = CoordinatorServer::new(shared.clone());
    let mut builder = tonic::transport::Server::builder()
        .timeout(options.request_timeout)
        .concurrency_limit_per_connection(options.calls_per_connection)
        .http2_keepalive_interval(Some(options.keepalive))
        .http2_keepalive_timeout(Some(options.keepalive));
    let tls = options.tls.is_some();
    if let Some(identity) = options.tls {
        // The handshake deadline: a client that stops halfway through it is dropped.
        let config = tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(identity.cert_pem, identity.key_pem))
            .timeout(options.limits.first_bytes_within);
        builder = builder.tls_config(config).map_err(|e| Error::Server(format!("TLS: {e}")))?;
    }
    let incoming = grpc_incoming(listener, options.limits);
    let server = tokio::spawn(builder.add_service(service).serve_with_incoming_shutdown(incoming, async {
        let _ = rx.await;
    }));
    tracing::info!(%addr, tls, "coordinator listening");
    Ok(CoordinatorHandle { addr, tls, shared, shutdown: Some(tx), server })
}

impl CoordinatorHandle {
    /// The shared job, for the Prometheus endpoint and an in-process launcher.
    pub fn job(&self) -> Arc<Mutex<Job>> {
        self.shared.job.clone()
    }
}
