//! The Prometheus text endpoint (`GET /metrics`): the job's step, throughput, generation,
//! restarts and per-rank heartbeat age. A few lines of HTTP/1.1 are all a scraper needs, so no
//! HTTP framework is pulled in for it.

use std::fmt::Write;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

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

/// Answer `GET /metrics` (and `/`) on `listener` until the runtime stops.
pub async fn serve(listener: tokio::net::TcpListener, job: Arc<Mutex<Job>>) {
    loop {
        let Ok((mut socket, _)) = listener.accept().await else { continue };
        let job = job.clone();
        tokio::spawn(async move {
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
        });
    }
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
}
