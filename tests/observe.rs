//! Seeing a run: TensorBoard event files read back by Python's `tensorboard` (the values equal
//! the JSONL ones), `hyworld plot` drawing a PNG, and `--log-format json` lines from workers
//! carrying their rank, node, generation and step.
//!
//! The event-file test needs the venv of `tests/reference/requirements.txt` (found through
//! `HYWORLD_PYTHON`, default `/var/tmp/hyworld-venv/bin/python`); it fails rather than skips
//! when that is missing.

mod common;
use common::*;

use std::process::{Command, Output};

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const CONFIG_4W: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-4w.toml");

fn hyworld(args: &[String]) -> Output {
    let out =
        Command::new(BIN).args(args).env("RUST_BACKTRACE", "0").env_remove("HYWORLD_LOG_FORMAT").output().unwrap();
    assert!(out.status.success(), "`hyworld {}` failed:\n{}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    out
}

#[test]
fn tensorboard_reads_back_the_jsonl_values_and_plot_draws_the_curves() {
    let tmp = tempdir();
    let mut args = strings(&["train"]);
    args.extend(dir_sets(
        tmp.path(),
        &tmp.path().join("data"),
        &["job.name=tb", "train.steps=6", "checkpoint.every_steps=3"],
    ));
    let out = hyworld(&args);
    assert!(!String::from_utf8_lossy(&out.stderr).contains("{\"timestamp\""), "human logs by default");
    let run = tmp.path().join("runs/tb");
    let metrics = read_metrics(&run.join("metrics.jsonl"));

    let py = std::env::var("HYWORLD_PYTHON").unwrap_or_else(|_| "/var/tmp/hyworld-venv/bin/python".into());
    let script = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
print(json.dumps({tag: {str(e.step): e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}))
"#;
    let out = Command::new(&py)
        .args(["-c", script])
        .arg(&run)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {py} (tests/reference/requirements.txt): {e}"));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let tb: Value = serde_json::from_slice(&out.stdout).unwrap();
    for (tag, key) in [
        ("loss/total", "loss"),
        ("loss/ce_vision", "ce_vision"),
        ("loss/latent_mse", "latent_mse"),
        ("optim/lr", "lr"),
        ("optim/grad_norm", "grad_norm"),
        ("perf/tokens_per_s", "tokens_per_s"),
        ("perf/compute_ms", "compute_ms"),
        ("checkpoint/pause_ms", "checkpoint_pause_ms"),
    ] {
        for line in &metrics {
            let step = number(line, "step") as u64;
            let got = tb[tag][step.to_string()].as_f64().unwrap_or_else(|| panic!("no {tag} at step {step}: {tb}"));
            assert_eq!(got as f32, number(line, key) as f32, "{tag} at step {step}");
        }
    }
    assert_eq!(tb["rank0/straggler_score"]["6"].as_f64(), Some(1.0));
    assert!(tb["checkpoint/upload_mb_per_s"].as_object().is_some_and(|m| !m.is_empty()), "{tb}");

    // Two runs overlaid: 5 loss terms each, plus lr and tokens/s per run.
    let mut args = strings(&["train"]);
    args.extend(dir_sets(tmp.path(), &tmp.path().join("data"), &["job.name=tb2", "train.steps=4", "optim.lr=0.001"]));
    hyworld(&args);
    let png = tmp.path().join("curves.png");
    let out = hyworld(&[
        "plot".into(),
        run.display().to_string(),
        tmp.path().join("runs/tb2").display().to_string(),
        "--out".into(),
        png.display().to_string(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("drew 14 series from 2 runs"), "{stdout}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(&bytes[12..16], b"IHDR");
    let (w, h) =
        (u32::from_be_bytes(bytes[16..20].try_into().unwrap()), u32::from_be_bytes(bytes[20..24].try_into().unwrap()));
    assert_eq!((w, h), (1200, 1000));
}

#[test]
fn json_logs_of_workers_carry_rank_node_generation_and_step() {
    let tmp = tempdir();
    let mut args = strings(&["launch", CONFIG_4W, "--log-format", "json"]);
    args.extend(dir_sets(tmp.path(), &tmp.path().join("data"), &["train.steps=4", "checkpoint.every_steps=2"]));
    hyworld(&args);
    let logs = tmp.path().join("runs/tiny-cpu-4w/logs");
    let mut seen = std::collections::BTreeSet::new();
    for entry in std::fs::read_dir(&logs).unwrap().flatten() {
        let text = std::fs::read_to_string(entry.path()).unwrap();
        let lines: Vec<Value> = text
            .lines()
            .map(|l| {
                serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: not JSON ({e}): {l}", entry.path().display()))
            })
            .collect();
        let trained: Vec<&Value> = lines.iter().filter(|v| v["target"] == "trainer::train").collect();
        assert!(!trained.is_empty(), "{}: no trainer lines", entry.path().display());
        for v in lines.iter().filter(|v| v["span"]["name"] == "worker") {
            for field in ["rank", "node", "generation"] {
                assert!(!v["span"][field].is_null(), "{field} missing: {v}");
            }
            seen.insert((v["span"]["node"].as_str().unwrap().to_string(), v["span"]["rank"].as_u64().unwrap()));
        }
        assert!(
            trained.iter().all(|v| v["span"]["step"].as_u64().is_some()),
            "every training line names its step: {trained:?}"
        );
    }
    assert_eq!(seen.len(), 4, "four workers, each with its own rank: {seen:?}");
}
