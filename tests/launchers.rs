//! The cluster launch templates in `ops/`: the Slurm sbatch script runs a real 4-worker job on
//! the local two-node Slurm cluster that `ops/test.sh` starts (`ops/slurm/local-cluster.sh`), and
//! the Kubernetes manifest passes `kubernetes-validate --strict`, with its pod script parsed by
//! bash and its shape matching the paper config.
//!
//! Both fail rather than skip when their tools are missing, so a CI without them cannot pass
//! silently.

mod common;
use common::*;

use std::path::Path;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn python() -> String {
    std::env::var("HYWORLD_PYTHON").unwrap_or_else(|_| "/var/tmp/hyworld-venv/bin/python".into())
}

/// A free port whose successor is free too (coordinator + metrics).
fn free_port_pair() -> u16 {
    // Below the kernel's ephemeral range (32768 and up), so that no outgoing connection made in
    // the meantime takes one of them as its local port (it once took the metrics port, and the
    // coordinator's 0.0.0.0 bind failed); both checked on 0.0.0.0 as the job binds them.
    let start = 20000 + (std::process::id() % 5000) as u16 * 2;
    (0..5000u16)
        .map(|i| 20000 + (start - 20000 + 2 * i) % 10000)
        .find(|&port| {
            let a = std::net::TcpListener::bind(("0.0.0.0", port));
            let b = std::net::TcpListener::bind(("0.0.0.0", port + 1));
            a.is_ok() && b.is_ok()
        })
        .expect("no free port pair in 20000..30000")
}

#[test]
fn the_slurm_template_runs_a_4_worker_job_on_the_local_cluster() {
    let sinfo = Command::new("sinfo").args(["-h", "-N", "-o", "%N %t"]).output();
    let nodes = match sinfo {
        Ok(out) if out.status.success() => String::from_utf8_lossy(&out.stdout).into_owned(),
        other => panic!("no local Slurm cluster (start it with ops/slurm/local-cluster.sh start): {other:?}"),
    };
    assert!(nodes.lines().count() >= 2, "the local cluster needs two nodes: {nodes}");

    let tmp = tempdir();
    let dir = tmp.path();
    let set = [
        format!("job.run_dir={}", dir.join("runs").display()),
        format!("checkpoint.url={}", dir.join("ckpt").display()),
        format!("data.url={}", dir.join("data/tokens").display()),
        format!("data.raw_url={}", dir.join("data/raw").display()),
        "data.num_clips=8".into(),
        "train.steps=10".into(),
    ];
    let set: Vec<String> = set.iter().map(|kv| format!("--set {kv}")).collect();
    let out = Command::new("sbatch")
        .args(["--wait", "--nodes=2", "--ntasks-per-node=2", "--gpus-per-node=0", "--cpus-per-task=1"])
        .arg(Path::new(ROOT).join("ops/slurm/hyworld-2x16.sbatch"))
        .current_dir(dir)
        .env("HYWORLD_TOKEN", "slurm-test")
        .env("HYWORLD_BIN", BIN)
        .env("HYWORLD_CONFIG", Path::new(ROOT).join("configs/tiny-cpu-4w.toml"))
        .env("HYWORLD_SET", set.join(" "))
        .env("HYWORLD_GPUS_PER_TASK", "0")
        .env("HYWORLD_RING_HOST", "127.0.0.1")
        .env("MASTER_PORT", free_port_pair().to_string())
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("sbatch");
    let logs: String = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("hyworld-"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap_or_default())
        .collect();
    assert!(
        out.status.success(),
        "sbatch failed: {}\n{}\njob output:\n{logs}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(logs.contains("job tiny-cpu-4w succeeded"), "{logs}");
    assert_eq!(logs.matches("worker done").count(), 4, "four workers finished:\n{logs}");
    let metrics = read_metrics(&dir.join("runs/tiny-cpu-4w/metrics.jsonl"));
    assert_eq!(steps(&metrics), (1..=10).collect::<Vec<_>>());
    assert!(dir.join("ckpt/tiny-cpu-4w/step-000000010/MANIFEST.json").exists());
}

#[test]
fn the_kubernetes_manifest_validates_and_matches_the_paper_shape() {
    let manifest = Path::new(ROOT).join("ops/k8s/hyworld-indexed-job.yaml");
    let py = python();
    let validator = Path::new(&py).with_file_name("kubernetes-validate");
    let out = Command::new(&validator)
        .arg("--strict")
        .arg(&manifest)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (tests/reference/requirements.txt): {e}", validator.display()));
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // The shape, and the pod script, pulled out with a YAML parser.
    let script = r#"
import json, sys, yaml
docs = list(yaml.safe_load_all(open(sys.argv[1])))
job = next(d for d in docs if d["kind"] == "Job")
svc = next(d for d in docs if d["kind"] == "Service")
c = job["spec"]["template"]["spec"]["containers"][0]
env = {e["name"]: e.get("value") for e in c["env"]}
print(json.dumps({
    "completions": job["spec"]["completions"], "mode": job["spec"]["completionMode"],
    "subdomain": job["spec"]["template"]["spec"]["subdomain"], "service": svc["metadata"]["name"],
    "headless": svc["spec"]["clusterIP"], "workers": env["WORKERS_PER_NODE"], "config": env["HYWORLD_CONFIG"],
    "gpus": c["resources"]["limits"]["nvidia.com/gpu"], "script": c["args"][0],
}))
"#;
    let out = Command::new(&py).args(["-c", script]).arg(&manifest).output().expect("python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["mode"], "Indexed");
    assert_eq!((v["subdomain"].as_str(), v["headless"].as_str()), (v["service"].as_str(), Some("None")));
    let config = Path::new(ROOT).join(v["config"].as_str().unwrap());
    let printed = Command::new(BIN).args(["config", "print", "--config"]).arg(&config).output().unwrap();
    let printed = String::from_utf8_lossy(&printed.stdout);
    let field = |section: &str, key: &str| -> String {
        let body = printed.split(&format!("[{section}]")).nth(1).unwrap_or_default();
        body.lines()
            .find_map(|l| l.trim().strip_prefix(&format!("{key} = ")).map(|s| s.trim().to_string()))
            .unwrap_or_else(|| panic!("no {section}.{key} in config print"))
    };
    assert_eq!(v["completions"].to_string(), field("cluster", "nodes"), "one pod per node");
    assert_eq!(v["workers"].as_str().unwrap(), field("cluster", "workers_per_node"), "one worker per GPU");
    assert_eq!(v["gpus"].to_string(), field("cluster", "workers_per_node"));
    let bash = Command::new("bash").args(["-n", "-c", v["script"].as_str().unwrap()]).output().unwrap();
    assert!(bash.status.success(), "the pod script does not parse: {}", String::from_utf8_lossy(&bash.stderr));
}
