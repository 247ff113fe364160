//! `hyworld sweep` as a user runs it: the three pre-training variants really switch their terms
//! and tokens off, a killed sweep reruns only its unfinished cells, a cut-off stage resumes bit
//! for bit, and a sweep file changed under finished cells is refused naming the cell.

mod common;

use common::*;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use safetensors::SafeTensors;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const PRETRAIN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-pretrain-192.toml");
const COFINETUNE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-cofinetune.toml");
/// The ids of Q and [boi] (`tokenize::vocab`).
const QUERY: i32 = 7;
const BOI: i32 = 3;

/// Sets shared by both stages: a 12-clip world (the last 3 held out) in `data`.
fn data_sets(data: &Path) -> Vec<String> {
    vec![
        format!("data.url={:?}", data.join("tokens").display().to_string()),
        format!("data.raw_url={:?}", data.join("raw").display().to_string()),
        "data.num_clips=12".into(),
        "data.holdout_clips=3".into(),
        "train.log_every=1".into(),
    ]
}

/// A sweep of the three variants × one seed, each stage 4 steps with checkpoints at 2 and 4,
/// scored clean and under fog; `lr` is the co-fine-tuning's learning rate.
fn sweep_file(root: &Path, data: &Path, lr: &str) -> PathBuf {
    let list = |v: Vec<String>| v.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ");
    let steps = vec!["train.steps=4".to_string(), "checkpoint.every_steps=2".into(), "checkpoint.keep_last=0".into()];
    let pretrain = list([data_sets(data), steps.clone()].concat());
    let cofinetune =
        list([data_sets(data), steps, vec![format!("optim.lr={lr}"), format!("optim.min_lr={lr}")]].concat());
    let text = format!(
        r#"[sweep]
name = "t"
dir = {dir:?}
pretrain = {PRETRAIN:?}
cofinetune = {COFINETUNE:?}
seeds = [1]
corruptions = ["fog"]
pretrain_set = [{pretrain}]
cofinetune_set = [{cofinetune}]

[[variant]]
name = "hybrid"
[[variant]]
name = "wam"
pretrain = ["loss.lambda_latent=0", "pretrain.query_token=false"]
[[variant]]
name = "lwm"
pretrain = ["loss.lambda_vision=0", "pretrain.future_vision=false"]
"#,
        dir = root.join("sweep").display().to_string()
    );
    let path = root.join("sweep.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn sweep(path: &Path) -> std::process::Output {
    Command::new(BIN)
        .args(["sweep", path.to_str().unwrap()])
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap_or_else(|e| panic!("cannot start {BIN}: {e}"))
}

fn sweep_ok(path: &Path) -> String {
    let out = sweep(path);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sweep failed:\n{}", stderr.lines().rev().take(20).collect::<Vec<_>>().join("\n"));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The stdout line of `cell`.
fn outcome<'a>(stdout: &'a str, cell: &str) -> &'a str {
    let prefix = format!("cell {cell}: ");
    stdout.lines().find_map(|l| l.strip_prefix(&prefix)).unwrap_or_else(|| panic!("no line for {cell}:\n{stdout}"))
}

fn metrics(root: &Path, job: &str) -> Metrics {
    read_metrics(&root.join("sweep/runs").join(job).join("metrics.jsonl"))
}

/// The first global batch of the sweep's pre-training under `sets`: its input ids, rows of
/// `data.seq_len`.
fn first_batch(root: &Path, data: &Path, sets: &[&str]) -> Vec<Vec<i32>> {
    let out = root.join(format!("batch-{}.safetensors", sets.len()));
    let mut args = strings(&["debug", "dump-batch", "--config", PRETRAIN, "--out", out.to_str().unwrap()]);
    for s in data_sets(data).iter().map(String::as_str).chain(sets.iter().copied()) {
        args.extend(strings(&["--set", s]));
    }
    run_ok(BIN, &args);
    let bytes = std::fs::read(&out).unwrap();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let ids = file.tensor("input_ids").unwrap();
    let s = ids.shape()[1];
    let v: Vec<i32> = ids.data().chunks(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    v.chunks(s).map(<[i32]>::to_vec).collect()
}

#[test]
fn each_variant_drops_its_tokens_and_switches_its_loss_terms_off() {
    let tmp = tempdir();
    let (root, data) = (tmp.path(), tmp.path().join("data"));
    let path = sweep_file(root, &data, "0.002");
    let stdout = sweep_ok(&path);
    for cell in ["hybrid-s1", "wam-s1", "lwm-s1"] {
        assert_eq!(outcome(&stdout, cell), "ran (pre-training trained, co-fine-tuning trained)", "{stdout}");
    }
    // The logged terms: λ2 = 0 logs no latent MSE, λ1 = 0 no vision CE, in every step.
    let all =
        |job: &str, key: &str, pred: &dyn Fn(f64) -> bool| metrics(root, job).iter().all(|l| pred(number(l, key)));
    assert!(
        all("t-hybrid-s1-pretrain", "latent_mse", &|x| x > 0.0)
            && all("t-hybrid-s1-pretrain", "ce_vision", &|x| x > 0.0)
    );
    assert!(
        all("t-wam-s1-pretrain", "latent_mse", &|x| x == 0.0) && all("t-wam-s1-pretrain", "ce_vision", &|x| x > 0.0)
    );
    assert!(
        all("t-lwm-s1-pretrain", "ce_vision", &|x| x == 0.0) && all("t-lwm-s1-pretrain", "latent_mse", &|x| x > 0.0)
    );
    // Same first batch, three ways: without Q one token fewer per row; without the future
    // frames only the two history frames are left.
    let full = first_batch(root, &data, &[]);
    let no_q = first_batch(root, &data, &["loss.lambda_latent=0", "pretrain.query_token=false"]);
    let no_future = first_batch(root, &data, &["loss.lambda_vision=0", "pretrain.future_vision=false"]);
    let count = |row: &[i32], id: i32| row.iter().filter(|&&x| x == id).count();
    let real = |row: &[i32]| row.iter().filter(|&&x| x != 0).count();
    for ((f, q), v) in full.iter().zip(&no_q).zip(&no_future) {
        assert_eq!((count(f, QUERY), count(q, QUERY), count(v, QUERY)), (1, 0, 1));
        assert_eq!(real(q), real(f) - 1);
        assert_eq!((count(f, BOI), count(v, BOI)), (6, 2), "the tiny layout has 2 history and 4 future frames");
        assert!(real(v) < real(f) - 4 * 32, "each future frame has 32 codes: {} vs {}", real(v), real(f));
    }
    // The table has a row per variant and both baselines.
    let table = std::fs::read_to_string(root.join("sweep/results.md")).unwrap();
    for row in ["| hybrid |", "| wam |", "| lwm |", "| constant_velocity", "| reference"] {
        assert!(table.contains(row), "{row} missing:\n{table}");
    }
    assert!(table.contains("fog"), "{table}");

    // A cut-off stage resumes bit for bit: drop the last cell's result and its co-fine-tuning's
    // final checkpoint, as a kill after step 2 would leave it.
    let cell = root.join("sweep/cells/lwm-s1.json");
    let before = std::fs::read_to_string(&cell).unwrap();
    let curve = metrics(root, "t-lwm-s1-cofinetune");
    std::fs::remove_file(&cell).unwrap();
    std::fs::remove_dir_all(root.join("sweep/checkpoints/t-lwm-s1-cofinetune/step-000000004")).unwrap();
    // A cell killed while it was being evaluated trains nothing again.
    std::fs::remove_file(root.join("sweep/cells/wam-s1.json")).unwrap();
    let stdout = sweep_ok(&path);
    assert_eq!(outcome(&stdout, "hybrid-s1"), "finished earlier, reused");
    assert_eq!(outcome(&stdout, "wam-s1"), "ran (pre-training done earlier, co-fine-tuning done earlier)");
    assert_eq!(outcome(&stdout, "lwm-s1"), "ran (pre-training done earlier, co-fine-tuning resumed from step 2)");
    assert_same_curve("resumed co-fine-tuning", &curve, &metrics(root, "t-lwm-s1-cofinetune"));
    let scores = |text: &str| serde_json::from_str::<serde_json::Value>(text).unwrap()["conditions"].clone();
    assert_eq!(
        scores(&std::fs::read_to_string(&cell).unwrap()),
        scores(&before),
        "the resumed cell scores differently"
    );

    // A sweep file changed under finished cells is refused, naming the cell and what changed.
    let changed = sweep_file(root, &data, "0.001");
    let out = sweep(&changed);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a changed sweep reused its old cells");
    assert!(stderr.contains("cell hybrid-s1") && stderr.contains("co-fine-tuning config"), "{stderr}");
}

#[test]
fn a_killed_sweep_reruns_only_its_unfinished_cells() {
    let tmp = tempdir();
    let (root, data) = (tmp.path(), tmp.path().join("data"));
    let path = sweep_file(root, &data, "0.002");
    let first = root.join("sweep/cells/hybrid-s1.json");
    let mut child = Command::new(BIN)
        .args(["sweep", path.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !first.exists() {
        assert!(child.try_wait().unwrap().is_none(), "the sweep ended before its first cell finished");
        assert!(start.elapsed() < Duration::from_secs(300), "no cell finished in 5 minutes");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!root.join("sweep/cells/lwm-s1.json").exists(), "the sweep finished before it was killed");
    let kept = std::fs::read(&first).unwrap();
    let stdout = sweep_ok(&path);
    assert_eq!(outcome(&stdout, "hybrid-s1"), "finished earlier, reused");
    assert!(outcome(&stdout, "wam-s1").starts_with("ran ("), "{stdout}");
    assert_eq!(outcome(&stdout, "lwm-s1"), "ran (pre-training trained, co-fine-tuning trained)");
    assert_eq!(std::fs::read(&first).unwrap(), kept, "a finished cell was rewritten");
    // Nothing is left to do: a third run trains nothing.
    let stdout = sweep_ok(&path);
    assert_eq!(stdout.matches("finished earlier, reused").count(), 3, "{stdout}");
}
