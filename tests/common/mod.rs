//! Helpers shared by the integration tests: strings, temp dirs, metrics files and exact
//! comparison of loss curves.
#![allow(dead_code)]

use std::fs;
use std::path::Path;

use serde_json::{Map, Value};

/// Metrics keys that must be a pure function of (config, seed, data); wall-clock ones
/// (`tokens_per_s`, `step_ms`) are left out.
pub const DETERMINISTIC_KEYS: &[&str] = &[
    "step",
    "loss",
    "ce",
    "ce_language",
    "ce_action",
    "ce_vision",
    "latent_mse",
    "action_loss",
    "grad_norm",
    "lr",
    "samples_seen",
];

pub const CHECKPOINT_FILES: &[&str] =
    &["model.safetensors", "optimizer.safetensors", "state-rank-00000.json", "config.toml", "MANIFEST.json"];

pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

pub type Metrics = Vec<Map<String, Value>>;

pub fn read_metrics(path: &Path) -> Metrics {
    let text = fs::read_to_string(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    parse_metrics(&text, &path.display().to_string())
}

pub fn number(line: &Map<String, Value>, key: &str) -> f64 {
    line.get(key).and_then(Value::as_f64).unwrap_or_else(|| panic!("metrics line has no number `{key}`: {line:?}"))
}

pub fn steps(metrics: &Metrics) -> Vec<u64> {
    metrics.iter().map(|m| number(m, "step") as u64).collect()
}

/// Lines for steps `from..=to`, in order.
pub fn step_range(metrics: &Metrics, from: u64, to: u64) -> Metrics {
    metrics.iter().filter(|m| (from..=to).contains(&(number(m, "step") as u64))).cloned().collect()
}

/// Exact comparison of two curves: every deterministic key equal as f64 bits. serde_json parsing
/// is a function of the text, so equal bits here means the trainer wrote the same numbers.
pub fn assert_same_curve(what: &str, a: &Metrics, b: &Metrics) {
    assert_eq!(steps(a), steps(b), "{what}: the two curves cover different steps");
    let mut mismatches = Vec::new();
    for (la, lb) in a.iter().zip(b) {
        for &key in DETERMINISTIC_KEYS {
            let (x, y) = (number(la, key), number(lb, key));
            if x.to_bits() != y.to_bits() {
                let rel = (x - y).abs() / x.abs().max(y.abs()).max(f64::MIN_POSITIVE);
                mismatches.push(format!("step {} {key}: {x:?} vs {y:?} (rel {rel:.1e})", number(la, "step")));
            }
        }
    }
    assert!(
        mismatches.is_empty(),
        "{what}: {} values differ; first ones:\n  {}",
        mismatches.len(),
        mismatches.iter().take(8).cloned().collect::<Vec<_>>().join("\n  ")
    );
}

/// The value of a `key: value` line of the train command's stdout.
pub fn stdout_field<'a>(stdout: &'a str, key: &str) -> &'a str {
    stdout
        .lines()
        .find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix(':')).map(str::trim))
        .unwrap_or_else(|| panic!("train stdout has no `{key}:` line:\n{stdout}"))
}

pub fn strings(parts: &[&str]) -> Vec<String> {
    parts.iter().map(|s| s.to_string()).collect()
}

pub fn parse_metrics(text: &str, source: &str) -> Metrics {
    text.lines()
        .enumerate()
        .map(|(i, line)| match serde_json::from_str::<Value>(line) {
            Ok(Value::Object(map)) => map,
            other => panic!("{source}:{}: not a JSON object: {other:?}", i + 1),
        })
        .collect()
}

/// `--set` flags that put a job's runs, checkpoints and data under `root`, with the data in
/// `data` (shared by several jobs of a test) and 8 clips, then `extra`.
pub fn dir_sets(root: &Path, data: &Path, extra: &[&str]) -> Vec<String> {
    let mut kvs = vec![
        format!("job.run_dir={}", root.join("runs").display()),
        format!("checkpoint.url={}", root.join("ckpt").display()),
        format!("data.url={}", data.join("tokens").display()),
        format!("data.raw_url={}", data.join("raw").display()),
        "data.num_clips=8".to_string(),
    ];
    kvs.extend(extra.iter().map(|s| s.to_string()));
    kvs.into_iter().flat_map(|kv| ["--set".to_string(), kv]).collect()
}

/// Runs the `hyworld` binary at `bin` and requires success; returns stdout (the stderr tail in
/// the panic message otherwise).
pub fn run_ok(bin: &str, args: &[String]) -> String {
    let out = std::process::Command::new(bin)
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .env_remove("HYWORLD_TOKEN")
        .output()
        .unwrap_or_else(|e| panic!("cannot start {bin}: {e}"));
    assert!(
        out.status.success(),
        "`hyworld {}` failed:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr).lines().rev().take(20).collect::<Vec<_>>().join("\n")
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}
