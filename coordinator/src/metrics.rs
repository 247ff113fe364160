//! The Prometheus text endpoint (`GET /metrics`): the job's step, throughput, generation,
//! restarts and per-rank heartbeat age. A few lines of HTTP/1.1 are all a scraper needs, so no
//! HTTP framework is pulled in for it; what a framework would add against slow or idle clients
//! is here in a few lines too: a deadline on each connection as a whole, a cap on connections,
//! and accept failures met with a pause (`crate::accept`).

use std::fmt::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::Semaphore;

use crate::accept::{AcceptBackoff, Throttle, accept, take_slot};
use crate::job::Job;
use crate::pb;

/// The exposition text for one status snapshot.
pub fn render(status: &pb::JobStatus) -> String {
    let mut out = String::new();
    let job = escape(&status.job);
    let mut gauge = |name: &str, help: &str, kind: &str, samples: Vec<(String, f64)>| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for (labels, value) in samples {
            let _ = writeln!(out, "{name}{{job=\"{job}\"{labels}}} {value}");
        }
    };
    let one = |v: f64| vec![(String::new(), v)];
    gauge("hyworld_step", "Optimizer steps completed (rank 0).", "gauge", one(status.step as f64));
    gauge("hyworld_total_steps", "Steps the job trains for.", "gauge", one(status.total_steps as f64));
    gauge("hyworld_tokens_per_second", "Training throughput of the whole job.", "gauge", one(status.tokens_per_s));
    gauge(
        "hyworld_generation",
        "Current generation (bumped on every lost worker).",
        "gauge",
        one(status.generation as f64),
    );
    gauge("hyworld_restarts_total", "Generations started after the first.", "counter", one(status.restarts as f64));
    gauge("hyworld_world_size", "Configured number of workers.", "gauge", one(status.world_size as f64));
    gauge(
        "hyworld_registered_workers",
        "Workers registered in the current generation.",
        "gauge",
        one(status.registered as f64),
    );
    gauge(
        "hyworld_last_checkpoint_step",
        "Step of the last committed checkpoint.",
        "gauge",
        one(status.last_checkpoint_step as f64),
    );
    gauge("hyworld_lost_workers_total", "Workers lost so far.", "counter", one(status.lost.len() as f64));
    let phases = ["RENDEZVOUS", "RUNNING", "SUCCEEDED", "FAILED"];
    gauge(
        "hyworld_phase",
        "1 for the job's current phase.",
        "gauge",
        phases.iter().map(|p| (format!(",phase=\"{p}\""), (status.phase == *p) as u8 as f64)).collect(),
    );
    let per_rank = |f: &dyn Fn(&pb::RankStatus) -> f64| -> Vec<(String, f64)> {
        status.ranks.iter().map(|r| (format!(",rank=\"{}\",node=\"{}\"", r.rank, escape(&r.node_id)), f(r))).collect()
    };
    gauge(
        "hyworld_heartbeat_age_seconds",
        "Seconds since each rank's last heartbeat.",
        "gauge",
        per_rank(&|r| r.heartbeat_age_s),
    );
    gauge("hyworld_rank_step", "Steps completed per rank.", "gauge", per_rank(&|r| r.step as f64));
    gauge("hyworld_rank_compute_ms", "Last step's compute time per rank.", "gauge", per_rank(&|r| r.compute_ms));
    gauge(
        "hyworld_rank_straggler_score",
        "Compute time over the median rank's, averaged over the straggler window.",
        "gauge",
        per_rank(&|r| r.straggler_score),
    );
    gauge(
        "hyworld_rank_collective_ms",
        "Last step's collective wait per rank.",
        "gauge",
        per_rank(&|r| r.collective_ms),
    );
    out
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// What the metrics endpoint allows. A scrape is one short request and reply, so every
/// connection gets one deadline for both, and few are needed at once.
#[derive(Clone, Debug)]
pub struct MetricsLimits {
    /// Connections served at once; one more is closed as soon as it is accepted.
    pub max_connections: usize,
    /// Time from accepting a connection to the last byte of the reply; a client still sending
    /// its request (or not reading the reply) then is cut off.
    pub deadline: Duration,
}

impl Default for MetricsLimits {
    fn default() -> Self {
        MetricsLimits { max_connections: 64, deadline: Duration::from_secs(10) }
    }
}

/// Answer `GET /metrics` (and `/`) on `listener` until the runtime stops.
pub async fn serve(listener: tokio::net::TcpListener, job: Arc<Mutex<Job>>) {
    serve_with(listener, job, MetricsLimits::default()).await
}

/// [`serve`] under other limits.
pub async fn serve_with(listener: tokio::net::TcpListener, job: Arc<Mutex<Job>>, limits: MetricsLimits) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let (mut backoff, mut accept_warnings, mut over_cap) =
        (AcceptBackoff::default(), Throttle::default(), Throttle::default());
    loop {
        let (socket, peer) = accept(&listener, &mut backoff, &mut accept_warnings, "metrics").await;
        let Some(slot) = take_slot(&slots, &mut over_cap, peer, limits.max_connections, "metrics") else {
            continue;
        };
        let job = job.clone();
        tokio::spawn(async move {
            let _slot = slot;
            if tokio::time::timeout(limits.deadline, answer(socket, &job)).await.is_err() {
                tracing::debug!(%peer, deadline_s = limits.deadline.as_secs_f64(), "metrics request timed out; closed");
            }
        });
    }
}

/// Read one request (up to its blank line, at most 16 KiB) and write the reply.
async fn answer(mut socket: tokio::net::TcpStream, job: &Mutex<Job>) {
    let mut request = Vec::new();
    let mut buf = [0u8; 1024];
    while !request.windows(4).any(|w| w == b"\r\n\r\n") && request.len() < 16 * 1024 {
        match socket.read(&mut buf).await {
            Ok(0) | Err(_) => return,
            Ok(n) => request.extend_from_slice(&buf[..n]),
        }
    }
    let line = String::from_utf8_lossy(&request).lines().next().unwrap_or_default().to_string();
    let path = line.split_whitespace().nth(1).unwrap_or("/");
    let (code, body) = if path == "/metrics" || path == "/" {
        let status = job.lock().unwrap_or_else(|e| e.into_inner()).status(Instant::now());
        ("200 OK", render(&status))
    } else {
        ("404 Not Found", "not found; try /metrics\n".to_string())
    };
    let response = format!(
        "HTTP/1.1 {code}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = socket.write_all(response.as_bytes()).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sample_line_is_well_formed() {
        let status = pb::JobStatus {
            job: "j\"x".into(),
            phase: "RUNNING".into(),
            step: 7,
            ranks: vec![pb::RankStatus { rank: 1, node_id: "n0".into(), heartbeat_age_s: 0.5, ..Default::default() }],
            ..Default::default()
        };
        let text = render(&status);
        assert!(text.contains("hyworld_step{job=\"j\\\"x\"} 7\n"), "{text}");
        assert!(text.contains("hyworld_heartbeat_age_seconds{job=\"j\\\"x\",rank=\"1\",node=\"n0\"} 0.5\n"), "{text}");
        assert!(text.contains("hyworld_phase{job=\"j\\\"x\",phase=\"RUNNING\"} 1\n"), "{text}");
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let (name, value) = line.rsplit_once(' ').unwrap();
            assert!(name.starts_with("hyworld_") && name.ends_with('}'), "{line}");
            value.parse::<f64>().unwrap_or_else(|_| panic!("not a number: {line}"));
        }
    }

    fn job() -> Arc<Mutex<Job>> {
        let spec = crate::JobSpec {
            job: "m".into(),
            nodes: 1,
            workers_per_node: 1,
            token: "t".into(),
            config_toml: String::new(),
            total_steps: 1,
            heartbeat_interval: Duration::from_secs(1),
            heartbeat_timeout: Duration::from_secs(5),
            rendezvous_timeout: Duration::from_secs(30),
            max_restarts: 0,
            config_hash: String::new(),
            stage: trainer::config::Stage::Pretrain,
            keep_last: 0,
        };
        Arc::new(Mutex::new(Job::new(spec, Instant::now())))
    }

    /// What the server sends before closing, or `None` if it still holds the connection open
    /// after `within`.
    async fn reply_within(s: &mut tokio::net::TcpStream, within: Duration) -> Option<String> {
        let mut text = Vec::new();
        match tokio::time::timeout(within, s.read_to_end(&mut text)).await {
            Ok(_) => Some(String::from_utf8_lossy(&text).into_owned()),
            Err(_) => None,
        }
    }

    #[tokio::test]
    async fn idle_connections_are_cut_at_the_deadline_and_one_over_the_cap_at_once() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let limits = MetricsLimits { max_connections: 2, deadline: Duration::from_millis(600) };
        tokio::spawn(serve_with(listener, job(), limits));
        let connect = || tokio::net::TcpStream::connect(addr);
        let (mut idle, mut dripping) = (connect().await.unwrap(), connect().await.unwrap());
        dripping.write_all(b"GET /metrics HTTP/1.1\r\n").await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut over = connect().await.unwrap();
        assert_eq!(reply_within(&mut over, Duration::from_millis(300)).await.as_deref(), Some(""), "over the cap");
        let started = Instant::now();
        assert_eq!(reply_within(&mut idle, Duration::from_secs(3)).await.as_deref(), Some(""), "idle one");
        assert_eq!(reply_within(&mut dripping, Duration::from_secs(3)).await.as_deref(), Some(""), "half a request");
        assert!(started.elapsed() < Duration::from_secs(1), "cut after {:?}", started.elapsed());
        // Their slots are free again: a scrape is answered.
        let mut scrape = connect().await.unwrap();
        scrape.write_all(b"GET /metrics HTTP/1.1\r\n\r\n").await.unwrap();
        let text = reply_within(&mut scrape, Duration::from_secs(3)).await.expect("answered");
        assert!(text.starts_with("HTTP/1.1 200 OK") && text.contains("hyworld_step{job=\"m\"} 0"), "{text}");
    }
}
