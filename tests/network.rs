//! The coordinator's network under pressure, with real processes on 127.0.0.1: hundreds of idle
//! connections to its metrics and gRPC ports (under a 128-descriptor limit, as in issue 22) stall
//! neither `hyworld status` nor a registering worker; a process out of descriptors pauses
//! between failed accepts instead of spinning; and a TLS coordinator trains a job for clients
//! holding its CA while refusing plaintext and strangers' CAs.
//!
//! The TLS test makes its certificates with the `openssl` command line (a CA and a server
//! certificate it signs for 127.0.0.1).

mod common;
use common::*;

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const CONFIG_4W: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-4w.toml");
const ONE_WORKER: &[&str] = &["cluster.nodes=1", "cluster.workers_per_node=1", "train.micro_batch=8"];

fn command(args: &[String]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args).env("RUST_BACKTRACE", "0").env_remove("HYWORLD_TOKEN").env_remove("HYWORLD_TLS_CA");
    c
}

/// A running `hyworld coordinator`: the child, its gRPC URL and its metrics URL.
struct Coordinator {
    child: Child,
    url: String,
    metrics: String,
}

impl Drop for Coordinator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Coordinator {
    /// Start one on free ports; `fd_limit` runs it under `ulimit -n`.
    fn start(root: &Path, fd_limit: Option<u32>, extra: &[&str]) -> Coordinator {
        let mut args = strings(&["coordinator", "--config", CONFIG_4W, "--listen", "127.0.0.1:0"]);
        args.extend(strings(&["--metrics-listen", "127.0.0.1:0", "--token", "t"]));
        args.extend(dir_sets(root, &root.join("data"), &[ONE_WORKER, extra].concat()));
        let mut cmd = match fd_limit {
            Some(n) => {
                let mut c = Command::new("sh");
                c.arg("-c").arg(format!("ulimit -n {n} && exec \"$0\" \"$@\"")).arg(BIN).args(&args);
                c.env("RUST_BACKTRACE", "0").env_remove("HYWORLD_TOKEN");
                c
            }
            None => command(&args),
        };
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.as_mut().unwrap()).read_line(&mut line).unwrap();
        let words: Vec<&str> = line.split_whitespace().collect();
        assert!(words.len() == 4 && words[0] == "coordinator", "not the coordinator's first line: {line:?}");
        Coordinator { url: words[1].to_string(), metrics: words[3].to_string(), child }
    }

    fn grpc_addr(&self) -> String {
        self.url.split("://").nth(1).unwrap().to_string()
    }

    fn metrics_addr(&self) -> String {
        self.metrics.trim_start_matches("http://").split('/').next().unwrap().to_string()
    }

    /// CPU seconds the process has used (user + system).
    fn cpu_seconds(&self) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap();
        let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
        // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
        let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
        ticks / 100.0
    }

    /// The share of one core it uses over `window`.
    fn cpu_over(&self, window: Duration) -> f64 {
        let before = self.cpu_seconds();
        std::thread::sleep(window);
        (self.cpu_seconds() - before) / window.as_secs_f64()
    }
}

fn status(url: &str, extra: &[&str]) -> Output {
    let mut args = strings(&["status", "--coordinator", url, "--token", "t", "--json"]);
    args.extend(strings(extra));
    command(&args).output().unwrap()
}

fn status_json(url: &str, extra: &[&str]) -> Option<Value> {
    let out = status(url, extra);
    out.status.success().then(|| serde_json::from_slice(&out.stdout).expect("status --json prints JSON"))
}

fn worker(url: &str, extra: &[&str]) -> Child {
    let mut args = strings(&["worker", "--coordinator", url, "--token", "t", "--node-id", "node0"]);
    args.extend(strings(&["--ring-host", "127.0.0.1", "--device", "0"]));
    args.extend(strings(extra));
    command(&args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
}

/// Up to `n` connections to `addr` that send nothing (a connect that fails or hangs is skipped:
/// what matters is what the coordinator does with the rest).
fn idle_connections(addr: &str, n: usize) -> Vec<TcpStream> {
    let addr: std::net::SocketAddr = addr.parse().unwrap();
    (0..n).filter_map(|_| TcpStream::connect_timeout(&addr, Duration::from_millis(200)).ok()).collect()
}

/// Poll status until a worker has registered; how long that took.
fn wait_registered(url: &str, extra: &[&str], within: Duration) -> Duration {
    let started = Instant::now();
    loop {
        if let Some(s) = status_json(url, extra)
            && s["registered"].as_u64().unwrap_or(0) >= 1
        {
            return started.elapsed();
        }
        assert!(started.elapsed() < within, "no worker registered within {within:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn two_hundred_idle_connections_stall_neither_status_nor_a_registering_worker() {
    let tmp = tempdir();
    let coordinator = Coordinator::start(tmp.path(), Some(128), &[]);
    let limits = std::fs::read_to_string(format!("/proc/{}/limits", coordinator.child.id())).unwrap();
    assert!(limits.lines().any(|l| l.starts_with("Max open files") && l.contains(" 128 ")), "{limits}");

    let metrics_idle = idle_connections(&coordinator.metrics_addr(), 200);
    let grpc_idle = idle_connections(&coordinator.grpc_addr(), 200);
    assert!(metrics_idle.len() + grpc_idle.len() >= 300, "{} + {} connections", metrics_idle.len(), grpc_idle.len());
    std::thread::sleep(Duration::from_millis(500));
    let cpu = coordinator.cpu_over(Duration::from_secs(2));
    eprintln!("400 idle connections: coordinator CPU {:.0} %", cpu * 100.0);

    let asked = Instant::now();
    let out = status(&coordinator.url, &[]);
    let answered = asked.elapsed();
    assert!(out.status.success(), "status failed after {answered:?}: {}", String::from_utf8_lossy(&out.stderr));
    let before: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(before["registered"], 0, "{before}");
    let w = worker(&coordinator.url, &[]);
    let registered = wait_registered(&coordinator.url, &[], Duration::from_secs(10));
    eprintln!("400 idle connections: status in {answered:?}, a worker registered in {registered:?}");
    assert!(answered < Duration::from_secs(3), "status took {answered:?}");
    assert!(cpu < 0.08, "the coordinator used {:.0} % of a core holding idle connections", cpu * 100.0);
    drop(w);
}

#[test]
fn a_coordinator_out_of_descriptors_pauses_between_accepts_instead_of_spinning() {
    let tmp = tempdir();
    let coordinator = Coordinator::start(tmp.path(), None, &[]);
    let pid = coordinator.child.id().to_string();
    let open = std::fs::read_dir(format!("/proc/{pid}/fd")).unwrap().count();
    // Room for two more descriptors: the next accepts fail with EMFILE while connections wait.
    let limit = |soft: usize| {
        let ok = Command::new("prlimit").args(["--pid", &pid, &format!("--nofile={soft}:")]).status().unwrap();
        assert!(ok.success(), "prlimit failed");
    };
    limit(open + 2);
    let _metrics_idle = idle_connections(&coordinator.metrics_addr(), 30);
    let _grpc_idle = idle_connections(&coordinator.grpc_addr(), 30);
    std::thread::sleep(Duration::from_millis(300));
    let cpu = coordinator.cpu_over(Duration::from_secs(2));
    eprintln!("out of descriptors ({} open): coordinator CPU {:.0} %", open + 2, cpu * 100.0);
    // A spinning accept loop gets what a loaded machine leaves it: 26 % here, with the load at 8.
    assert!(cpu < 0.08, "the coordinator used {:.0} % of a core retrying accept", cpu * 100.0);

    // Descriptors back: it answers again (the backoff is at most 1 s).
    limit(4096);
    let asked = Instant::now();
    let out = status(&coordinator.url, &[]);
    assert!(out.status.success(), "status failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(asked.elapsed() < Duration::from_secs(4), "status took {:?}", asked.elapsed());
}

/// `openssl` with `args` in `dir`, which must succeed.
fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl").args(args).current_dir(dir).output().expect("the openssl command line");
    assert!(out.status.success(), "openssl {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

/// A CA (`<name>-ca.pem`) and, signed by it for 127.0.0.1, a server certificate and key
/// (`<name>-server.pem`, `<name>-server.key`).
fn make_certificates(dir: &Path, name: &str) {
    let ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"];
    let (ca, ca_key) = (format!("{name}-ca.pem"), format!("{name}-ca.key"));
    let subject = format!("/CN={name} test CA");
    openssl(
        dir,
        &[&["req", "-x509"][..], &ec, &["-keyout", &ca_key, "-out", &ca, "-days", "2", "-subj", &subject]].concat(),
    );
    let (server, key, csr) = (format!("{name}-server.pem"), format!("{name}-server.key"), format!("{name}.csr"));
    openssl(dir, &[&["req"][..], &ec, &["-keyout", &key, "-out", &csr, "-subj", "/CN=127.0.0.1"]].concat());
    let ext = format!("{name}.ext");
    std::fs::write(
        dir.join(&ext),
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n",
    )
    .unwrap();
    let sign = ["x509", "-req", "-in", &csr, "-CA", &ca, "-CAkey", &ca_key, "-CAcreateserial"];
    openssl(dir, &[&sign[..], &["-out", &server, "-days", "2", "-extfile", &ext]].concat());
}

#[test]
fn a_tls_coordinator_trains_a_job_for_clients_with_its_ca_and_refuses_plaintext_and_strangers() {
    let tmp = tempdir();
    let certs = tmp.path().join("certs");
    std::fs::create_dir_all(&certs).unwrap();
    make_certificates(&certs, "job");
    make_certificates(&certs, "other");
    let file = |name: &str| certs.join(name).display().to_string();
    let tls_cert = format!("cluster.tls_cert={}", file("job-server.pem"));
    let tls_key = format!("cluster.tls_key={}", file("job-server.key"));

    // A missing file is named by its field before anything listens.
    let mut args = strings(&["coordinator", "--config", CONFIG_4W, "--listen", "127.0.0.1:0", "--token", "t"]);
    let missing = format!("cluster.tls_key={}", file("nope.key"));
    args.extend(dir_sets(tmp.path(), &tmp.path().join("data"), &[&tls_cert[..], &missing]));
    let out = command(&args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("cluster.tls_key") && err.contains("nope.key"), "{err}");

    let coordinator = Coordinator::start(tmp.path(), None, &[&tls_cert, &tls_key, "train.steps=2"]);
    assert!(coordinator.url.starts_with("https://127.0.0.1:"), "{}", coordinator.url);
    let ca = file("job-ca.pem");
    let s = status_json(&coordinator.url, &["--tls-ca", &ca]).expect("status with the job's CA");
    assert_eq!(s["phase"], "RENDEZVOUS");
    // `host:port` with a CA means https.
    assert!(status_json(&coordinator.grpc_addr(), &["--tls-ca", &ca]).is_some(), "host:port with --tls-ca");

    let plaintext = status(&format!("http://{}", coordinator.grpc_addr()), &[]);
    assert!(!plaintext.status.success(), "a plaintext client was answered");
    let stranger = status(&coordinator.url, &["--tls-ca", &file("other-ca.pem")]);
    assert!(!stranger.status.success(), "a client trusting another CA was answered");
    let no_ca = status(&coordinator.url, &[]);
    let err = String::from_utf8_lossy(&no_ca.stderr);
    assert!(!no_ca.status.success() && err.contains("--tls-ca"), "{err}");

    let w = worker(&coordinator.url, &["--tls-ca", &ca]);
    let out = w.wait_with_output().unwrap();
    assert!(out.status.success(), "the TLS worker failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let mut coordinator = coordinator;
    let exit = coordinator.child.wait().unwrap();
    assert!(exit.success(), "the coordinator of the TLS job failed");
    let metrics = read_metrics(&tmp.path().join("runs/tiny-cpu-4w/metrics.jsonl"));
    assert_eq!(steps(&metrics), [1, 2]);
}
