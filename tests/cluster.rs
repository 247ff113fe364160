//! Multi-process jobs with real processes on 127.0.0.1: `hyworld launch` (a coordinator and 4
//! worker processes, 2 simulated nodes × 2), `hyworld coordinator` + `hyworld worker` by hand,
//! and the failure modes — a worker killed with SIGKILL, a wrong token, a worker that never
//! arrives, a coordinator that dies.

mod common;
use common::*;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const CONFIG_4W: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-4w.toml");

fn command(args: &[String]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args).env("RUST_BACKTRACE", "0").env_remove("HYWORLD_TOKEN");
    c
}

fn output(args: &[String]) -> Output {
    command(args).output().unwrap_or_else(|e| panic!("cannot run hyworld: {e}"))
}

fn succeed(args: &[String]) -> String {
    let out = output(args);
    assert!(out.status.success(), "`hyworld {}` failed:\n{}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn metrics_of(root: &Path, job: &str) -> Metrics {
    read_metrics(&root.join("runs").join(job).join("metrics.jsonl"))
}

fn launch_args(root: &Path, data: &Path, extra: &[&str]) -> Vec<String> {
    let mut args = strings(&["launch", CONFIG_4W]);
    args.extend(dir_sets(root, data, extra));
    args
}

/// The coordinator URL a running launch wrote to `launch.json`, with its job token after a
/// space (`status` takes both).
fn launched_coordinator(root: &Path, deadline: Instant) -> String {
    let path = root.join("runs/tiny-cpu-4w/launch.json");
    loop {
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(v) = serde_json::from_str::<Value>(&text)
        {
            return format!("{} {}", v["coordinator"].as_str().unwrap(), v["token"].as_str().unwrap());
        }
        assert!(Instant::now() < deadline, "no {} appeared", path.display());
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn status(launched: &str) -> Option<Value> {
    let (url, token) = launched.split_once(' ').unwrap_or((launched, ""));
    let out = output(&strings(&["status", "--coordinator", url, "--token", token, "--json"]));
    out.status.success().then(|| serde_json::from_slice(&out.stdout).expect("status --json prints JSON"))
}

/// Poll `hyworld status` until `ready` holds, failing with `what` at the deadline.
fn wait_status(url: &str, deadline: Instant, what: &str, ready: impl Fn(&Value) -> bool) -> Value {
    loop {
        if let Some(s) = status(url)
            && ready(&s)
        {
            return s;
        }
        assert!(Instant::now() < deadline, "{what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn step_of(s: &Value) -> u64 {
    s["step"].as_u64().unwrap_or(0)
}

fn generation_of(s: &Value) -> u64 {
    s["generation"].as_u64().unwrap_or(0)
}

fn wait_ok(child: Child, what: &str) -> String {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{what} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn a_launched_job_follows_the_single_process_curve_and_survives_a_killed_worker() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let schedule = ["train.steps=30", "checkpoint.every_steps=5"];

    // References in one process: 1 rank × 8, and 2 × 2 ranks as threads (same ring order).
    let single = tmp.path().join("single");
    let mut args = strings(&["train"]);
    args.extend(dir_sets(&single, &data, &[&schedule[..], &["job.name=tiny-cpu-4w", "train.micro_batch=8"]].concat()));
    succeed(&args);
    let mut args = strings(&["train", "--config", CONFIG_4W]);
    let threads = tmp.path().join("threads");
    args.extend(dir_sets(&threads, &data, &[&schedule[..], &["cluster.collective=local"]].concat()));
    succeed(&args);

    // 4 worker processes through the coordinator.
    let clean = tmp.path().join("clean");
    let stdout = succeed(&launch_args(&clean, &data, &schedule));
    assert!(stdout.contains("on 4 workers") && stdout.contains("restarts: 0"), "{stdout}");
    assert!(clean.join("ckpt/tiny-cpu-4w/step-000000030/MANIFEST.json").exists(), "{stdout}");
    let (reference, local, launched) =
        (metrics_of(&single, "tiny-cpu-4w"), metrics_of(&threads, "tiny-cpu-4w"), metrics_of(&clean, "tiny-cpu-4w"));
    assert_same_curve("4 launched processes vs 4 threads", &launched, &local);
    assert_eq!(steps(&launched), (1..=30).collect::<Vec<_>>());
    for (a, b) in launched.iter().zip(&reference) {
        let (x, y) = (number(a, "loss"), number(b, "loss"));
        assert!((x - y).abs() <= 1e-4 * y, "step {}: 4 processes {x} vs 1 process {y}", number(a, "step"));
    }

    // The same job with one worker killed at a random step.
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos() as u64;
    let (kill_step, victim) = (6 + seed % 17, (seed / 17 % 4) as usize);
    eprintln!("killing rank {victim} at step {kill_step} (seed {seed})");
    let killed = tmp.path().join("killed");
    let launch =
        command(&launch_args(&killed, &data, &schedule)).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let url = launched_coordinator(&killed, deadline);
    let running = wait_status(&url, deadline, &format!("the job never reached step {kill_step}"), |s| {
        s["phase"] == "RUNNING" && step_of(s) >= kill_step
    });
    let pid = running["ranks"][victim]["pid"].as_u64().unwrap();
    let killed_at = Instant::now();
    assert!(Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap().success());
    let within = killed_at + Duration::from_secs(5);
    wait_status(&url, within, "the lost worker was not detected within 5 s", |s| generation_of(s) > 0);
    let detected = killed_at.elapsed();
    eprintln!("detected after {detected:?}");
    let stdout = wait_ok(launch, "the launch with a killed worker");
    assert!(stdout.contains("restarts: 1"), "{stdout}");
    assert!(stdout.contains(&format!("pid {pid}")), "the lost worker is named: {stdout}");
    assert_same_curve("killed and recovered vs uninterrupted", &metrics_of(&killed, "tiny-cpu-4w"), &launched);
}

/// `hyworld coordinator` on a free port; returns the child and its URL (its first stdout line).
fn start_coordinator(root: &Path, data: &Path, token: &str, extra: &[&str]) -> (Child, String) {
    let mut args = strings(&["coordinator", "--config", CONFIG_4W, "--listen", "127.0.0.1:0"]);
    args.extend(strings(&["--metrics-listen", "127.0.0.1:0", "--token", token]));
    args.extend(dir_sets(root, data, extra));
    let mut child = command(&args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.as_mut().unwrap()).read_line(&mut line).unwrap();
    let url = line.split_whitespace().nth(1).unwrap_or_else(|| panic!("no URL in {line:?}")).to_string();
    (child, url)
}

fn worker(url: &str, token: &str, node: &str, device: u32) -> Child {
    let args =
        strings(&["worker", "--coordinator", url, "--token", token, "--node-id", node, "--ring-host", "127.0.0.1"]);
    command(&[args, strings(&["--device", &device.to_string()])].concat())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn stderr_of_failure(child: Child, what: &str) -> String {
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success(), "{what} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_wrong_token_is_refused_and_a_missing_worker_times_the_rendezvous_out() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let (coordinator, url) =
        start_coordinator(tmp.path(), &data, "s3cret", &["cluster.rendezvous_timeout_s=4", "cluster.max_restarts=0"]);
    let err = stderr_of_failure(worker(&url, "guess", "node0", 0), "a worker with a wrong token");
    assert!(err.contains("refused") && err.contains("wrong job token"), "{err}");
    // Status tells who trains where: it needs the token too.
    assert!(status(&url).is_none() && status(&format!("{url} guess")).is_none(), "status answered without the token");
    assert!(status(&format!("{url} s3cret")).is_some(), "status refused the right token");

    // Three of four arrive; the fourth never does.
    let started = Instant::now();
    let workers: Vec<Child> =
        [("node0", 0), ("node0", 1), ("node1", 0)].iter().map(|&(n, d)| worker(&url, "s3cret", n, d)).collect();
    let expected = "rendezvous of generation 0 timed out after 4 s: 3 of 4 workers registered (node node0: 2 of 2, node node1: 1 of 2)";
    for (i, w) in workers.into_iter().enumerate() {
        let err = stderr_of_failure(w, "a worker of an incomplete world");
        assert!(err.contains(expected), "worker {i}: {err}");
    }
    let err = stderr_of_failure(coordinator, "the coordinator of an incomplete world");
    assert!(err.contains(expected), "{err}");
    assert!(started.elapsed() < Duration::from_secs(30), "took {:?}", started.elapsed());
}

#[test]
fn workers_stop_loudly_when_the_coordinator_dies_and_a_stop_command_ends_a_job_cleanly() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let one = ["cluster.nodes=1", "cluster.workers_per_node=1", "train.micro_batch=8", "train.steps=100000"];
    // Data first, so the worker does not spend its first seconds synthesizing.
    let mut args = strings(&["data", "tokenize", "--config", CONFIG_4W]);
    args.extend(dir_sets(tmp.path(), &data, &[]));
    let mut synth = strings(&["data", "synth", "--config", CONFIG_4W]);
    synth.extend(dir_sets(tmp.path(), &data, &[]));
    succeed(&synth);
    succeed(&args);

    // A stop command: the job ends after a step with a committed checkpoint.
    let stopped = tmp.path().join("stopped");
    let (coordinator, url) = start_coordinator(&stopped, &data, "t", &one);
    let w = worker(&url, "t", "node0", 0);
    let deadline = Instant::now() + Duration::from_secs(60);
    wait_status(&format!("{url} t"), deadline, "the job never reached step 3", |s| step_of(s) >= 3);
    // A checkpoint command: committed at the next step rank 0 sees it, off the every-20 schedule.
    succeed(&strings(&["job", "checkpoint", "--coordinator", &url, "--token", "t"]));
    let committed = wait_status(&format!("{url} t"), deadline, "the requested checkpoint was never committed", |s| {
        s["last_checkpoint_step"].as_u64().unwrap_or(0) > 0
    });
    let asked = committed["last_checkpoint_step"].as_u64().unwrap();
    assert!(asked % 20 != 0, "checkpoint at step {asked} is a periodic one, not the requested one");
    succeed(&strings(&["job", "stop", "--coordinator", &url, "--token", "t"]));
    wait_ok(w, "the stopped worker");
    let out = wait_ok(coordinator, "the coordinator of a stopped job");
    assert!(out.contains("succeeded"), "{out}");
    let metrics = metrics_of(&stopped, "tiny-cpu-4w");
    let last = *steps(&metrics).last().unwrap();
    assert!((3..1000).contains(&last), "stopped at step {last}");
    let ckpt = stopped.join(format!("ckpt/tiny-cpu-4w/step-{last:09}/MANIFEST.json"));
    assert!(ckpt.exists(), "no checkpoint at the stop step: {}", ckpt.display());

    // The coordinator dies: the worker notices within the heartbeat timeout and exits with an error.
    let orphan = tmp.path().join("orphan");
    let (mut coordinator, url) =
        start_coordinator(&orphan, &data, "t", &[&one[..], &["cluster.heartbeat_timeout_s=2"]].concat());
    let w = worker(&url, "t", "node0", 0);
    let deadline = Instant::now() + Duration::from_secs(60);
    wait_status(&format!("{url} t"), deadline, "the job never started", |s| step_of(s) >= 1);
    coordinator.kill().unwrap();
    coordinator.wait().unwrap();
    let killed_at = Instant::now();
    let err = stderr_of_failure(w, "a worker whose coordinator died");
    assert!(err.contains("lost the coordinator"), "{err}");
    assert!(killed_at.elapsed() < Duration::from_secs(20), "the worker took {:?} to stop", killed_at.elapsed());

    // A hung coordinator (SIGSTOP: its sockets stay open) while a worker waits in Register: the
    // HTTP/2 keep-alive gives up on it.
    let hung = tmp.path().join("hung");
    let two = ["cluster.nodes=1", "cluster.workers_per_node=2"];
    let (mut coordinator, url) = start_coordinator(&hung, &data, "t", &two);
    let w = worker(&url, "t", "node0", 0);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(Command::new("kill").args(["-STOP", &coordinator.id().to_string()]).status().unwrap().success());
    let stopped_at = Instant::now();
    let err = stderr_of_failure(w, "a worker whose coordinator hung");
    assert!(err.contains("stopped answering"), "{err}");
    assert!(stopped_at.elapsed() < Duration::from_secs(30), "the worker took {:?} to give up", stopped_at.elapsed());
    coordinator.kill().unwrap();
    coordinator.wait().unwrap();
}

/// `GET /metrics` from the coordinator's Prometheus endpoint.
fn scrape(url: &str) -> String {
    use std::io::{Read, Write};
    let addr = url.trim_start_matches("http://").split('/').next().unwrap();
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET /metrics HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    text
}

#[test]
fn a_hung_worker_is_found_by_its_silence_killed_and_replaced() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let root = tmp.path().join("hung");
    let extra = [
        "train.steps=30",
        "checkpoint.every_steps=5",
        "cluster.heartbeat_interval_s=0.5",
        "cluster.heartbeat_timeout_s=2",
    ];
    let launch =
        command(&launch_args(&root, &data, &extra)).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let url = launched_coordinator(&root, deadline);
    let running = wait_status(&url, deadline, "the job never reached step 8", |s| step_of(s) >= 8);
    let pid = running["ranks"][1]["pid"].as_u64().unwrap();
    let metrics_url: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("runs/tiny-cpu-4w/launch.json")).unwrap()).unwrap();
    let text = scrape(metrics_url["metrics"].as_str().unwrap());
    assert!(text.contains("hyworld_phase{job=\"tiny-cpu-4w\",phase=\"RUNNING\"} 1"), "{text}");
    assert_eq!(text.matches("hyworld_heartbeat_age_seconds{").count(), 4, "{text}");

    // SIGSTOP: the process and its sockets stay, only its heartbeats stop.
    let stopped_at = Instant::now();
    assert!(Command::new("kill").args(["-STOP", &pid.to_string()]).status().unwrap().success());
    let within = stopped_at + Duration::from_secs(10);
    wait_status(&url, within, "the hung worker was not detected", |s| generation_of(s) > 0);
    let detected = stopped_at.elapsed();
    assert!(detected >= Duration::from_millis(1500), "detected after {detected:?}, before the 2 s timeout could pass");
    let stdout = wait_ok(launch, "the launch with a hung worker");
    assert!(stdout.contains(&format!("pid {pid}")) && stdout.contains("no heartbeat"), "{stdout}");
    assert_eq!(steps(&metrics_of(&root, "tiny-cpu-4w")), (1..=30).collect::<Vec<_>>());
}
