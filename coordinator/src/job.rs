//! The job as the coordinator sees it: phase, generation, who is registered, who is training,
//! who was lost. Pure state and rules, with time passed in, so every transition is unit-tested
//! without a network; [`crate::service`] puts it behind gRPC.
//!
//! Rules, in one place:
//! - A generation forms when `nodes × workers_per_node` workers have registered for it.
//! - A member is lost when its heartbeats stop for the timeout, when it reports FAILED, or when a
//!   new process registers for its (node, device) — a restarted or rejoining worker. Losing a
//!   member ends the generation: the generation number goes up, everyone else is told to abort
//!   and register again, and the next generation resumes from the last committed checkpoint.
//! - Every generation after the first counts as a restart; more than `max_restarts` fails the job.
//! - A rendezvous that does not complete within its timeout fails the job, naming who is missing.

use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

use crate::pb;
use crate::ranks::{WorkerSlot, assign_ranks};

/// What the coordinator is told about the job (from its config).
#[derive(Clone, Debug)]
pub struct JobSpec {
    pub job: String,
    pub nodes: usize,
    pub workers_per_node: usize,
    pub token: String,
    pub config_toml: String,
    pub total_steps: u64,
    pub heartbeat_interval: Duration,
    pub heartbeat_timeout: Duration,
    pub rendezvous_timeout: Duration,
    pub max_restarts: u32,
    /// Written into checkpoint manifests.
    pub config_hash: String,
    /// The training stage, written into checkpoint manifests.
    pub stage: trainer::config::Stage,
    /// Committed checkpoints kept after each commit (0 keeps all).
    pub keep_last: usize,
}

impl JobSpec {
    pub fn world_size(&self) -> usize {
        self.nodes * self.workers_per_node
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Waiting for the world of the current generation to register.
    Rendezvous,
    Running,
    Succeeded,
    Failed,
}

impl Phase {
    pub fn name(self) -> &'static str {
        match self {
            Phase::Rendezvous => "RENDEZVOUS",
            Phase::Running => "RUNNING",
            Phase::Succeeded => "SUCCEEDED",
            Phase::Failed => "FAILED",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(self, Phase::Succeeded | Phase::Failed)
    }
}

/// Why a registration was turned away.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// The job has ended.
    Ended(String),
    /// The world of the running generation is full and nobody was replaced.
    Full(String),
    /// Another process registered for the same (node, device) after this one.
    Superseded,
}

/// A checkpoint being committed.
enum Commit {
    /// Reports so far, by rank, from one generation.
    Collecting { generation: u64, files: Vec<Option<Vec<pb::FileEntry>>> },
    /// Every rank reported; the manifest is being written.
    Writing,
    /// Committed (URL, deleted) or failed.
    Done(Result<(String, Vec<String>), String>),
}

/// What a checkpoint report leads to.
#[derive(Debug, PartialEq)]
pub enum ReportOutcome {
    /// Other ranks have not reported yet.
    Waiting,
    /// This was the last report: write the manifest over these files (rank order).
    Commit(Vec<pb::FileEntry>),
}

struct Registration {
    worker_id: u64,
    slot: WorkerSlot,
    pid: u32,
    /// The communicator group id the worker proposed.
    group_id: Vec<u8>,
}

/// A worker of the running (or just ended) generation.
struct Member {
    worker_id: u64,
    rank: u32,
    slot: WorkerSlot,
    pid: u32,
    state: pb::WorkerState,
    last_beat: Instant,
    beat: Option<pb::HeartbeatRequest>,
}

/// The coordinator's whole state. Small and derived: the config, plus what workers told it since
/// it started; the resume point comes from the checkpoint store.
pub struct Job {
    spec: JobSpec,
    started: Instant,
    phase: Phase,
    phase_since: Instant,
    message: String,
    generation: u64,
    next_worker_id: u64,
    pending: Vec<Registration>,
    superseded: Vec<u64>,
    members: Vec<Member>,
    assignments: HashMap<u64, pb::Assignment>,
    restarts: u32,
    last_checkpoint: (String, u64),
    lost: Vec<pb::LostWorker>,
    generation_started: Vec<f64>,
    /// A STOP or CHECKPOINT for rank 0, delivered with its next heartbeat reply.
    command_for_rank0: Option<pb::Action>,
    commits: std::collections::BTreeMap<u64, Commit>,
}

impl Job {
    pub fn new(spec: JobSpec, now: Instant) -> Self {
        Job {
            spec,
            started: now,
            phase: Phase::Rendezvous,
            phase_since: now,
            message: "waiting for workers".into(),
            generation: 0,
            next_worker_id: 1,
            pending: Vec::new(),
            superseded: Vec::new(),
            members: Vec::new(),
            assignments: HashMap::new(),
            restarts: 0,
            last_checkpoint: (String::new(), 0),
            lost: Vec::new(),
            generation_started: Vec::new(),
            command_for_rank0: None,
            commits: Default::default(),
        }
    }

    pub fn spec(&self) -> &JobSpec {
        &self.spec
    }
    pub fn phase(&self) -> Phase {
        self.phase
    }
    pub fn generation(&self) -> u64 {
        self.generation
    }
    pub fn message(&self) -> &str {
        &self.message
    }
    pub fn restarts(&self) -> u32 {
        self.restarts
    }
    /// Last committed checkpoint reported by rank 0 (URL, step).
    pub fn last_checkpoint(&self) -> (&str, u64) {
        (&self.last_checkpoint.0, self.last_checkpoint.1)
    }
    /// Every lost worker so far.
    pub fn lost(&self) -> &[pb::LostWorker] {
        &self.lost
    }

    fn secs(&self, t: Instant) -> f64 {
        t.saturating_duration_since(self.started).as_secs_f64()
    }

    /// Admit a worker to the next generation. Returns its id and whether the world is now
    /// complete (then the caller finds the resume point and calls [`Job::form_generation`]).
    pub fn register(&mut self, req: &pb::RegisterRequest, now: Instant) -> Result<(u64, bool), Refusal> {
        if self.phase.is_terminal() {
            return Err(Refusal::Ended(format!("the job has ended ({}): {}", self.phase.name(), self.message)));
        }
        let slot = WorkerSlot {
            node_id: req.node_id.clone(),
            device_index: req.device_index,
            address: req.ring_address.clone(),
        };
        if self.phase == Phase::Running {
            let Some(i) = self.members.iter().position(|m| same_device(&m.slot, &slot)) else {
                return Err(Refusal::Full(format!(
                    "the job is running with its {} workers and none runs on node {} device {}",
                    self.spec.world_size(),
                    slot.node_id,
                    slot.device_index
                )));
            };
            let reason = if req.pid == self.members[i].pid && !req.reason.is_empty() {
                format!("rejoined after: {}", req.reason)
            } else {
                format!("replaced by a new process (pid {})", req.pid)
            };
            self.lose(i, reason, now);
            if self.phase.is_terminal() {
                return Err(Refusal::Ended(self.message.clone()));
            }
        }
        // The generation already ended (a neighbour reported the broken ring): a new process
        // for a member's device still tells which worker is gone, for the record.
        if let Some(m) = self.members.iter().find(|m| same_device(&m.slot, &slot) && m.pid != req.pid)
            && !self.lost.iter().any(|l| l.pid == m.pid)
        {
            self.lost.push(pb::LostWorker {
                generation: self.generation.saturating_sub(1),
                node_id: m.slot.node_id.clone(),
                device_index: m.slot.device_index,
                pid: m.pid,
                reason: format!("process gone: replaced by a new process (pid {})", req.pid),
                detected_at_s: self.secs(now),
                last_heartbeat_s: self.secs(m.last_beat),
                silent: false,
            });
        }
        if let Some(i) = self.pending.iter().position(|p| same_device(&p.slot, &slot)) {
            let old = self.pending.remove(i);
            self.superseded.push(old.worker_id);
        }
        let worker_id = self.next_worker_id;
        self.next_worker_id += 1;
        self.pending.push(Registration { worker_id, slot, pid: req.pid, group_id: req.group_id.clone() });
        self.message = format!("{} of {} workers registered", self.pending.len(), self.spec.world_size());
        Ok((worker_id, self.pending.len() == self.spec.world_size()))
    }

    /// Start the generation once its world is complete: ranks, peers, resume point.
    /// Returns false (and changes nothing) if the world is no longer complete.
    pub fn form_generation(&mut self, resume_from: Option<String>, now: Instant) -> Result<bool, String> {
        if self.phase != Phase::Rendezvous || self.pending.len() != self.spec.world_size() {
            return Ok(false);
        }
        let slots: Vec<WorkerSlot> = self.pending.iter().map(|p| p.slot.clone()).collect();
        let assignment =
            assign_ranks(&slots, self.spec.nodes, self.spec.workers_per_node).map_err(|e| e.to_string())?;
        let peers: Vec<String> = assignment.ring.iter().map(|&i| slots[i].address.clone()).collect();
        // One proposal wins, so every rank joins the same communicator; rank 0's, as NCCL's
        // ncclGetUniqueId is meant to be called by rank 0.
        let group_id = self.pending[assignment.ring[0]].group_id.clone();
        let pending = std::mem::take(&mut self.pending);
        self.members = pending
            .into_iter()
            .enumerate()
            .map(|(i, p)| Member {
                worker_id: p.worker_id,
                rank: assignment.rank_of[i] as u32,
                slot: p.slot,
                pid: p.pid,
                state: pb::WorkerState::Starting,
                last_beat: now,
                beat: None,
            })
            .collect();
        self.members.sort_by_key(|m| m.rank);
        self.assignments = self
            .members
            .iter()
            .map(|m| {
                (
                    m.worker_id,
                    pb::Assignment {
                        worker_id: m.worker_id,
                        generation: self.generation,
                        rank: m.rank,
                        world_size: self.spec.world_size() as u32,
                        peers: peers.clone(),
                        config_toml: self.spec.config_toml.clone(),
                        resume_from: resume_from.clone().unwrap_or_default(),
                        heartbeat_interval_s: self.spec.heartbeat_interval.as_secs_f64(),
                        heartbeat_timeout_s: self.spec.heartbeat_timeout.as_secs_f64(),
                        group_id: group_id.clone(),
                    },
                )
            })
            .collect();
        self.phase = Phase::Running;
        self.phase_since = now;
        self.message = match &resume_from {
            Some(url) => format!("generation {} resumes from {url}", self.generation),
            None => format!("generation {} starts from step 0", self.generation),
        };
        self.generation_started.push(self.secs(now));
        tracing::info!(generation = self.generation, resume = ?resume_from, "world complete, training starts");
        Ok(true)
    }

    /// What a registered worker waits for: `Some(Ok)` its assignment, `Some(Err)` a refusal,
    /// `None` keep waiting.
    pub fn assignment_for(&self, worker_id: u64) -> Option<Result<pb::Assignment, Refusal>> {
        if let Some(a) = self.assignments.get(&worker_id) {
            return Some(Ok(a.clone()));
        }
        if self.superseded.contains(&worker_id) {
            return Some(Err(Refusal::Superseded));
        }
        if self.phase.is_terminal() {
            return Some(Err(Refusal::Ended(self.message.clone())));
        }
        if !self.pending.iter().any(|p| p.worker_id == worker_id) {
            // Registered for a generation that ended before it formed.
            return Some(Err(Refusal::Superseded));
        }
        None
    }

    /// Record a heartbeat and say what the worker should do.
    pub fn heartbeat(&mut self, beat: &pb::HeartbeatRequest, now: Instant) -> pb::HeartbeatReply {
        let reply = |action: pb::Action, generation: u64, message: String| pb::HeartbeatReply {
            action: action as i32,
            generation,
            message,
        };
        if self.phase.is_terminal() {
            return reply(pb::Action::Exit, self.generation, format!("{}: {}", self.phase.name(), self.message));
        }
        let Some(i) = self.members.iter().position(|m| m.worker_id == beat.worker_id) else {
            return reply(pb::Action::AbortAndRejoin, self.generation, "unknown worker: register again".into());
        };
        if beat.generation != self.generation || self.phase != Phase::Running {
            return reply(
                pb::Action::AbortAndRejoin,
                self.generation,
                format!("generation {} has ended: register for generation {}", beat.generation, self.generation),
            );
        }
        let state = pb::WorkerState::try_from(beat.state).unwrap_or(pb::WorkerState::Unspecified);
        let member = &mut self.members[i];
        member.last_beat = now;
        member.state = state;
        member.beat = Some(beat.clone());
        let rank = member.rank;
        if !beat.last_checkpoint.is_empty() && beat.last_checkpoint_step >= self.last_checkpoint.1 {
            self.last_checkpoint = (beat.last_checkpoint.clone(), beat.last_checkpoint_step);
        }
        if state == pb::WorkerState::Failed {
            self.lose(i, format!("rank {rank} reported a failure: {}", beat.error), now);
            let action = if self.phase.is_terminal() { pb::Action::Exit } else { pb::Action::AbortAndRejoin };
            return reply(action, self.generation, self.message.clone());
        }
        if self.members.iter().all(|m| m.state == pb::WorkerState::Finished) {
            self.phase = Phase::Succeeded;
            self.phase_since = now;
            self.message = format!("trained to step {}", beat.step);
            tracing::info!(generation = self.generation, step = beat.step, "job finished");
            return reply(pb::Action::Exit, self.generation, self.message.clone());
        }
        if rank == 0
            && state == pb::WorkerState::Training
            && let Some(action) = self.command_for_rank0.take()
        {
            return reply(action, self.generation, String::new());
        }
        reply(pb::Action::Continue, self.generation, String::new())
    }

    /// Take one rank's checkpoint files.
    pub fn report_checkpoint(&mut self, r: &pb::CheckpointReport) -> Result<ReportOutcome, String> {
        if r.generation != self.generation || self.phase != Phase::Running {
            return Err(format!("generation {} has ended", r.generation));
        }
        let world = self.spec.world_size();
        let Some(member) = self.members.iter().find(|m| m.worker_id == r.worker_id) else {
            return Err("unknown worker".into());
        };
        if member.rank != r.rank {
            return Err(format!("worker {} is rank {}, not {}", r.worker_id, member.rank, r.rank));
        }
        let entry = self
            .commits
            .entry(r.step)
            .or_insert_with(|| Commit::Collecting { generation: r.generation, files: vec![None; world] });
        if let Commit::Done(Err(_)) = entry {
            *entry = Commit::Collecting { generation: r.generation, files: vec![None; world] };
        }
        if let Commit::Collecting { generation, .. } = entry
            && *generation != r.generation
        {
            *entry = Commit::Collecting { generation: r.generation, files: vec![None; world] };
        }
        match entry {
            Commit::Collecting { files, .. } => {
                files[r.rank as usize] = Some(r.files.clone());
                if files.iter().all(Option::is_some) {
                    let all = files.iter_mut().flat_map(|f| f.take().unwrap_or_default()).collect();
                    *entry = Commit::Writing;
                    return Ok(ReportOutcome::Commit(all));
                }
                Ok(ReportOutcome::Waiting)
            }
            Commit::Writing | Commit::Done(_) => Ok(ReportOutcome::Waiting),
        }
    }

    /// The manifest of the checkpoint at `step` was written (or not).
    pub fn checkpoint_committed(&mut self, step: u64, result: Result<(String, Vec<String>), String>) {
        if let Ok((url, _)) = &result
            && step >= self.last_checkpoint.1
        {
            self.last_checkpoint = (url.clone(), step);
        }
        self.commits.insert(step, Commit::Done(result));
        // Old outcomes are only needed by late reporters of the same step.
        while self.commits.len() > 16 {
            self.commits.pop_first();
        }
    }

    /// The outcome of the commit at `step`, once known.
    pub fn commit_outcome(&self, step: u64) -> Option<Result<(String, Vec<String>), String>> {
        match self.commits.get(&step) {
            Some(Commit::Done(r)) => Some(r.clone()),
            _ => None,
        }
    }

    /// Queue STOP or CHECKPOINT for rank 0, which makes every rank follow at the same step.
    pub fn command(&mut self, action: pb::Action) -> Result<String, String> {
        if self.phase.is_terminal() {
            return Err(format!("the job has ended ({})", self.phase.name()));
        }
        match action {
            pb::Action::Stop | pb::Action::Checkpoint => {
                self.command_for_rank0 = Some(action);
                Ok(format!("{} queued for rank 0 of generation {}", action.as_str_name(), self.generation))
            }
            other => Err(format!("{} is not a command a user can send", other.as_str_name())),
        }
    }

    /// Time passes: find silent members and overdue rendezvous. Returns the workers lost now.
    pub fn tick(&mut self, now: Instant) -> Vec<pb::LostWorker> {
        let before = self.lost.len();
        match self.phase {
            Phase::Running => {
                let timeout = self.spec.heartbeat_timeout;
                if let Some(i) = self.members.iter().position(|m| {
                    m.state != pb::WorkerState::Finished && now.saturating_duration_since(m.last_beat) > timeout
                }) {
                    let silent = now.saturating_duration_since(self.members[i].last_beat).as_secs_f64();
                    self.lose_member(i, format!("no heartbeat for {silent:.1} s"), true, now);
                }
            }
            Phase::Rendezvous if now.saturating_duration_since(self.phase_since) > self.spec.rendezvous_timeout => {
                self.fail_with(
                    format!(
                        "rendezvous of generation {} timed out after {:.0} s: {}",
                        self.generation,
                        self.spec.rendezvous_timeout.as_secs_f64(),
                        self.missing()
                    ),
                    now,
                );
            }
            _ => {}
        }
        self.lost[before..].to_vec()
    }

    /// Who has registered and who not, per node.
    fn missing(&self) -> String {
        let mut per_node = BTreeMap::<&str, usize>::new();
        for p in &self.pending {
            *per_node.entry(&p.slot.node_id).or_default() += 1;
        }
        let nodes: Vec<String> =
            per_node.iter().map(|(node, n)| format!("node {node}: {n} of {}", self.spec.workers_per_node)).collect();
        let mut text = format!("{} of {} workers registered", self.pending.len(), self.spec.world_size());
        if !nodes.is_empty() {
            text.push_str(&format!(" ({})", nodes.join(", ")));
        }
        if per_node.len() < self.spec.nodes {
            text.push_str(&format!(
                "; {} of {} nodes never registered",
                self.spec.nodes - per_node.len(),
                self.spec.nodes
            ));
        }
        text
    }

    fn lose(&mut self, i: usize, reason: String, now: Instant) {
        self.lose_member(i, reason, false, now);
    }

    fn lose_member(&mut self, i: usize, reason: String, silent: bool, now: Instant) {
        if self.end_after_a_finished_rank(i, &reason, now) {
            return;
        }
        let m = &self.members[i];
        tracing::warn!(
            generation = self.generation,
            rank = m.rank,
            node = %m.slot.node_id,
            device = m.slot.device_index,
            pid = m.pid,
            %reason,
            "worker lost"
        );
        self.lost.push(pb::LostWorker {
            generation: self.generation,
            node_id: m.slot.node_id.clone(),
            device_index: m.slot.device_index,
            pid: m.pid,
            reason: reason.clone(),
            detected_at_s: self.secs(now),
            last_heartbeat_s: self.secs(m.last_beat),
            silent,
        });
        let rank = m.rank;
        self.generation += 1;
        self.assignments.clear();
        self.command_for_rank0 = None;
        if self.restarts >= self.spec.max_restarts {
            self.fail_with(
                format!(
                    "rank {rank} lost ({reason}) and the job has used all {} restarts (cluster.max_restarts)",
                    self.spec.max_restarts
                ),
                now,
            );
            return;
        }
        self.restarts += 1;
        self.phase = Phase::Rendezvous;
        self.phase_since = now;
        self.message = format!("rank {rank} lost ({reason}); waiting for the world of generation {}", self.generation);
    }

    /// A rank lost once another has finished cannot be restarted: the finished workers have
    /// exited, so a new generation's rendezvous would only time out. Ranks step in lockstep, so a
    /// finished rank means every rank passed the last step; if that step's checkpoint committed,
    /// the job's result is safe and it succeeded, otherwise it fails now, saying why.
    fn end_after_a_finished_rank(&mut self, i: usize, reason: &str, now: Instant) -> bool {
        let Some(done) = self
            .members
            .iter()
            .filter(|m| m.state == pb::WorkerState::Finished)
            .map(|m| m.beat.as_ref().map_or(0, |b| b.step))
            .max()
        else {
            return false;
        };
        let rank = self.members[i].rank;
        let (url, step) = self.last_checkpoint.clone();
        if step >= done && !url.is_empty() {
            tracing::warn!(rank, %reason, step, "a rank was lost after the final checkpoint; the job is done");
            self.phase = Phase::Succeeded;
            self.phase_since = now;
            self.message = format!("trained to step {done} (rank {rank} lost after the final checkpoint: {reason})");
        } else {
            self.fail_with(
                format!(
                    "rank {rank} lost ({reason}) after other ranks finished step {done} and exited, \
                     and step {done} has no committed checkpoint (the last is step {step}): \
                     resume from the last checkpoint with --resume latest"
                ),
                now,
            );
        }
        true
    }

    /// End the job as failed.
    pub fn fail_with(&mut self, message: String, now: Instant) {
        tracing::error!(%message, "job failed");
        self.phase = Phase::Failed;
        self.phase_since = now;
        self.message = message;
        self.pending.clear();
        self.assignments.clear();
    }

    /// The job for `hyworld status`.
    pub fn status(&self, now: Instant) -> pb::JobStatus {
        let scores =
            self.members.first().and_then(|m| m.beat.as_ref()).map(|b| b.straggler_scores.clone()).unwrap_or_default();
        let ranks: Vec<pb::RankStatus> = self
            .members
            .iter()
            .map(|m| {
                let b = m.beat.clone().unwrap_or_default();
                pb::RankStatus {
                    rank: m.rank,
                    node_id: m.slot.node_id.clone(),
                    device_index: m.slot.device_index,
                    pid: m.pid,
                    state: m.state as i32,
                    step: b.step,
                    heartbeat_age_s: now.saturating_duration_since(m.last_beat).as_secs_f64(),
                    tokens_per_s: b.tokens_per_s,
                    compute_ms: b.compute_ms,
                    collective_ms: b.collective_ms,
                    loss: b.loss,
                    error: b.error,
                    straggler_score: scores.get(m.rank as usize).copied().unwrap_or(0.0),
                }
            })
            .collect();
        let rank0 = ranks.first();
        pb::JobStatus {
            job: self.spec.job.clone(),
            phase: self.phase.name().into(),
            message: self.message.clone(),
            generation: self.generation,
            restarts: self.restarts,
            max_restarts: self.spec.max_restarts,
            world_size: self.spec.world_size() as u32,
            registered: if self.phase == Phase::Rendezvous { self.pending.len() } else { self.members.len() } as u32,
            step: rank0.map_or(0, |r| r.step),
            total_steps: self.spec.total_steps,
            tokens_per_s: rank0.map_or(0.0, |r| r.tokens_per_s),
            last_checkpoint: self.last_checkpoint.0.clone(),
            last_checkpoint_step: self.last_checkpoint.1,
            ranks,
            lost: self.lost.clone(),
            uptime_s: self.secs(now),
            generation_started_at_s: self.generation_started.clone(),
        }
    }
}

fn same_device(a: &WorkerSlot, b: &WorkerSlot) -> bool {
    a.node_id == b.node_id && a.device_index == b.device_index
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(max_restarts: u32) -> JobSpec {
        JobSpec {
            job: "t".into(),
            nodes: 2,
            workers_per_node: 2,
            token: "tok".into(),
            config_toml: String::new(),
            total_steps: 10,
            heartbeat_interval: Duration::from_secs(1),
            heartbeat_timeout: Duration::from_secs(5),
            rendezvous_timeout: Duration::from_secs(30),
            max_restarts,
            config_hash: "h".into(),
            stage: trainer::config::Stage::Pretrain,
            keep_last: 0,
        }
    }

    fn req(node: &str, device: u32, pid: u32) -> pb::RegisterRequest {
        pb::RegisterRequest {
            token: "tok".into(),
            node_id: node.into(),
            device_index: device,
            ring_address: format!("{node}:{device}"),
            pid,
            reason: String::new(),
            group_id: format!("proposed by {node}:{device} pid {pid}").into_bytes(),
        }
    }

    fn beat(a: &pb::Assignment, state: pb::WorkerState, step: u64) -> pb::HeartbeatRequest {
        pb::HeartbeatRequest {
            worker_id: a.worker_id,
            generation: a.generation,
            state: state as i32,
            step,
            ..Default::default()
        }
    }

    /// Register a full world and form the generation; assignments in rank order.
    fn start(job: &mut Job, t: Instant) -> Vec<pb::Assignment> {
        let mut ids = Vec::new();
        for (i, (node, dev)) in [("b", 1), ("a", 0), ("b", 0), ("a", 1)].into_iter().enumerate() {
            let (id, complete) = job.register(&req(node, dev, 100 + i as u32), t).unwrap();
            assert_eq!(complete, i == 3);
            ids.push(id);
        }
        assert!(job.form_generation(None, t).unwrap());
        let mut out: Vec<_> = ids.iter().map(|&id| job.assignment_for(id).unwrap().unwrap()).collect();
        out.sort_by_key(|a| a.rank);
        out
    }

    #[test]
    fn a_complete_world_gets_node_local_ranks() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        assert_eq!(job.phase(), Phase::Running);
        assert_eq!(a[0].peers, vec!["a:0", "a:1", "b:0", "b:1"]);
        assert!(a.iter().all(|x| x.world_size == 4 && x.generation == 0));
        // Every rank gets rank 0's proposal (a:0 registered second, pid 101), not its own.
        assert!(a.iter().all(|x| x.group_id == b"proposed by a:0 pid 101"), "{:?}", a[1].group_id);
    }

    #[test]
    fn a_silent_worker_is_lost_after_the_timeout_and_the_generation_moves_on() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        let later = t + Duration::from_secs(4);
        for x in &a[..3] {
            job.heartbeat(&beat(x, pb::WorkerState::Training, 7), later);
        }
        assert!(job.tick(t + Duration::from_millis(4900)).is_empty());
        let lost = job.tick(t + Duration::from_millis(5100));
        assert_eq!(lost.len(), 1);
        assert_eq!((lost[0].node_id.as_str(), lost[0].device_index, lost[0].silent), ("b", 1, true));
        assert_eq!((job.generation(), job.phase(), job.restarts()), (1, Phase::Rendezvous, 1));
        // Survivors are told to rejoin.
        let r = job.heartbeat(&beat(&a[0], pb::WorkerState::Training, 8), t + Duration::from_secs(6));
        assert_eq!(r.action, pb::Action::AbortAndRejoin as i32);
    }

    #[test]
    fn a_replacement_process_ends_the_generation_at_once() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        start(&mut job, t);
        let (_, complete) = job.register(&req("a", 1, 999), t).unwrap();
        assert!(!complete);
        assert_eq!((job.generation(), job.phase()), (1, Phase::Rendezvous));
        assert!(job.lost()[0].reason.contains("replaced"), "{:?}", job.lost());
    }

    #[test]
    fn after_a_reported_failure_the_replaced_process_is_named_too() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        let mut failed = beat(&a[0], pb::WorkerState::Failed, 4);
        failed.error = "receiving from rank 3: closed".into();
        job.heartbeat(&failed, t);
        assert_eq!((job.generation(), job.lost().len()), (1, 1));
        // Rank 2 (node b device 0, pid 102) was the one killed: its replacement registers.
        job.register(&req("b", 0, 777), t).unwrap();
        let named: Vec<u32> = job.lost().iter().map(|l| l.pid).collect();
        assert_eq!(named, vec![101, 102], "{:?}", job.lost());
        assert_eq!(job.restarts(), 1, "one generation ended, one restart");
    }

    #[test]
    fn restarts_are_bounded() {
        let t = Instant::now();
        let mut job = Job::new(spec(1), t);
        start(&mut job, t);
        job.register(&req("a", 1, 999), t).unwrap();
        assert_eq!(job.phase(), Phase::Rendezvous);
        for (node, dev) in [("a", 0), ("b", 0), ("b", 1)] {
            job.register(&req(node, dev, 1), t).unwrap();
        }
        assert!(job.form_generation(Some("ckpt".into()), t).unwrap());
        let err = job.register(&req("b", 0, 5), t).unwrap_err();
        assert!(matches!(err, Refusal::Ended(ref m) if m.contains("max_restarts")), "{err:?}");
        assert_eq!(job.phase(), Phase::Failed);
    }

    #[test]
    fn an_incomplete_rendezvous_times_out_naming_what_is_missing() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let (id, _) = job.register(&req("a", 0, 1), t).unwrap();
        job.register(&req("a", 1, 2), t).unwrap();
        job.register(&req("b", 0, 3), t).unwrap();
        job.tick(t + Duration::from_secs(31));
        assert_eq!(job.phase(), Phase::Failed);
        assert!(
            job.message().contains("3 of 4 workers registered (node a: 2 of 2, node b: 1 of 2)"),
            "{}",
            job.message()
        );
        assert!(matches!(job.assignment_for(id), Some(Err(Refusal::Ended(_)))));
    }

    #[test]
    fn the_job_succeeds_when_every_rank_finished_and_commands_reach_rank_0() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        job.command(pb::Action::Checkpoint).unwrap();
        let r = job.heartbeat(&beat(&a[1], pb::WorkerState::Training, 3), t);
        assert_eq!(r.action, pb::Action::Continue as i32);
        let r = job.heartbeat(&beat(&a[0], pb::WorkerState::Training, 3), t);
        assert_eq!(r.action, pb::Action::Checkpoint as i32);
        for x in &a {
            job.heartbeat(&beat(x, pb::WorkerState::Finished, 10), t);
        }
        assert_eq!(job.phase(), Phase::Succeeded);
        assert!(job.tick(t + Duration::from_secs(60)).is_empty(), "finished workers are not lost");
    }

    #[test]
    fn a_rank_lost_after_the_others_finished_ends_the_job_instead_of_a_hopeless_restart() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        let mut last = beat(&a[0], pb::WorkerState::Training, 10);
        (last.last_checkpoint, last.last_checkpoint_step) = ("file:///c/step-10".into(), 10);
        job.heartbeat(&last, t);
        for x in &a[1..] {
            job.heartbeat(&beat(x, pb::WorkerState::Finished, 10), t);
        }
        let lost = job.tick(t + Duration::from_secs(60));
        assert!(lost.is_empty(), "{lost:?}");
        assert_eq!(job.phase(), Phase::Succeeded, "{}", job.message());
        assert!(job.message().contains("rank 0 lost after the final checkpoint"), "{}", job.message());
        assert_eq!((job.generation(), job.restarts()), (0, 0));

        // Without a checkpoint of the last step, nothing can resume it here: fail at once.
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        for x in &a[1..] {
            job.heartbeat(&beat(x, pb::WorkerState::Finished, 10), t);
        }
        let mut failed = beat(&a[0], pb::WorkerState::Failed, 10);
        failed.error = "disk full".into();
        let r = job.heartbeat(&failed, t);
        assert_eq!((job.phase(), r.action), (Phase::Failed, pb::Action::Exit as i32));
        assert!(
            job.message().contains("rank 0 lost (rank 0 reported a failure: disk full) after"),
            "{}",
            job.message()
        );
        assert!(job.message().contains("no committed checkpoint (the last is step 0)"), "{}", job.message());
    }

    #[test]
    fn a_checkpoint_commits_once_every_rank_reported_in_rank_order() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let a = start(&mut job, t);
        let report = |x: &pb::Assignment, generation: u64| pb::CheckpointReport {
            worker_id: x.worker_id,
            generation,
            step: 5,
            rank: x.rank,
            files: vec![pb::FileEntry { name: format!("f{}", x.rank), size: 1, sha256: "s".into() }],
            ..Default::default()
        };
        assert!(job.report_checkpoint(&report(&a[0], 1)).is_err(), "a stale generation is refused");
        for x in [&a[2], &a[0], &a[3]] {
            assert_eq!(job.report_checkpoint(&report(x, 0)), Ok(ReportOutcome::Waiting));
        }
        let ReportOutcome::Commit(files) = job.report_checkpoint(&report(&a[1], 0)).unwrap() else {
            panic!("the last report commits")
        };
        assert_eq!(files.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), ["f0", "f1", "f2", "f3"]);
        assert_eq!(job.commit_outcome(5), None);
        job.checkpoint_committed(5, Ok(("url5".into(), vec![])));
        assert_eq!(job.commit_outcome(5), Some(Ok(("url5".into(), vec![]))));
        assert_eq!(job.last_checkpoint(), ("url5", 5));
    }

    #[test]
    fn a_duplicate_registration_supersedes_the_older_one() {
        let t = Instant::now();
        let mut job = Job::new(spec(3), t);
        let (old, _) = job.register(&req("a", 0, 1), t).unwrap();
        job.register(&req("a", 0, 2), t).unwrap();
        assert_eq!(job.assignment_for(old), Some(Err(Refusal::Superseded)));
    }
}
