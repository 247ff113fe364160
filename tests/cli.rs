//! End-to-end tests of the `hyworld` binary, run as a real process.
//!
//! Every test works in its own temp dir: `job.run_dir`, `checkpoint.url`, `data.url` and
//! `data.raw_url` are all overridden, so tests never see each other's (or a developer's) runs and
//! can run in parallel. Runs are kept tiny (8 clips, a handful of steps) because CI has 2 cores.
//!
//! `eval_loss_matches_the_independent_numpy_reference` needs a Python with numpy and safetensors
//! (`tests/reference/requirements.txt`), found through `HYWORLD_PYTHON` (default
//! `/var/tmp/hyworld-venv/bin/python`). It fails rather than skips when that is missing, so a CI
//! without the venv cannot pass silently.

mod common;
use common::*;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use safetensors::{Dtype, SafeTensors};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const MANIFEST_DIR: &str = env!("CARGO_MANIFEST_DIR");
const VENV: &str = "/var/tmp/hyworld-venv";
const DEFAULT_PYTHON: &str = "/var/tmp/hyworld-venv/bin/python";

/// Job name for every run: explicit so the tests do not depend on the embedded default.
const JOB: &str = "it";

/// Special token ids of the sequence layout (see the model description in the reference script).
const EOI: i32 = 4;
const BOA: i32 = 5;
const Q_TOKEN: i32 = 7;
const IGNORE: i32 = -100;

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

/// Runs the binary. Backtraces are turned off so error messages (which the tests match) stay
/// readable in the panic output.
fn hyworld<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Output {
    Command::new(BIN)
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .unwrap_or_else(|e| panic!("cannot start {BIN}: {e}"))
}

fn show(args: &[String]) -> String {
    format!("hyworld {}", args.join(" "))
}

/// Last lines of a (possibly long, log-filled) stream, for panic messages.
fn tail(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(bytes);
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(30)..].join("\n")
}

/// Runs and requires success; returns stdout.
fn run(args: &[String]) -> String {
    let out = hyworld(args);
    if !out.status.success() {
        panic!(
            "`{}` failed ({}):\n--- stderr (tail) ---\n{}\n--- stdout ---\n{}",
            show(args),
            out.status,
            tail(&out.stderr),
            String::from_utf8_lossy(&out.stdout)
        );
    }
    String::from_utf8(out.stdout).expect("stdout is UTF-8")
}

/// Runs and requires failure; returns stderr.
fn run_fails(args: &[String]) -> String {
    let out = hyworld(args);
    if out.status.success() {
        panic!("`{}` succeeded but should have failed; stdout:\n{}", show(args), String::from_utf8_lossy(&out.stdout));
    }
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// One isolated job: its own run dir and checkpoint prefix, and a data dir that several jobs of
/// one test may share (data is synthesized by the first run that finds it missing).
struct Job {
    root: PathBuf,
    data: PathBuf,
    overrides: Vec<String>,
}

impl Job {
    fn new(root: &Path, data: &Path) -> Job {
        Job { root: root.to_path_buf(), data: data.to_path_buf(), overrides: Vec::new() }
    }

    /// Adds a `--set key=value` for every command of this job.
    fn with(mut self, kv: &str) -> Job {
        self.overrides.push(kv.to_string());
        self
    }

    fn sets(&self) -> Vec<String> {
        let mut kvs = vec![
            format!("job.name={JOB}"),
            format!("job.run_dir={}", self.root.join("runs").display()),
            format!("checkpoint.url={}", self.root.join("ckpt").display()),
            format!("data.url={}", self.data.join("tokens").display()),
            format!("data.raw_url={}", self.data.join("raw").display()),
            "data.num_clips=8".to_string(),
            "train.log_every=1".to_string(),
        ];
        kvs.extend(self.overrides.iter().cloned());
        kvs.into_iter().flat_map(|kv| ["--set".to_string(), kv]).collect()
    }

    /// `hyworld <command> <this job's --set flags> <extra>`.
    fn args(&self, command: &[&str], extra: &[&str]) -> Vec<String> {
        let mut args = strings(command);
        args.extend(self.sets());
        args.extend(strings(extra));
        args
    }

    fn run(&self, command: &[&str], extra: &[&str]) -> String {
        run(&self.args(command, extra))
    }

    fn metrics_path(&self) -> PathBuf {
        self.root.join("runs").join(JOB).join("metrics.jsonl")
    }

    fn checkpoint(&self, step: u64) -> PathBuf {
        self.root.join("ckpt").join(JOB).join(format!("step-{step:09}"))
    }

    /// The effective config (`hyworld config print`) as `section.key -> raw value`.
    fn config(&self) -> BTreeMap<String, String> {
        parse_config_print(&self.run(&["config", "print"], &[]))
    }
}

/// Flat view of `config print` output: `[section]` + `key = value` lines, plus the trailing
/// `# derived: a = 1, b = 2` comment as `derived.a`, `derived.b`. Enough TOML for our scalars,
/// without adding a toml dev-dependency.
fn parse_config_print(text: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut section = String::new();
    for line in text.lines().map(str::trim) {
        if let Some(derived) = line.strip_prefix("# derived:") {
            for item in derived.split(',') {
                if let Some((k, v)) = item.split_once('=') {
                    out.insert(format!("derived.{}", k.trim()), v.trim().to_string());
                }
            }
        } else if line.starts_with('[') && line.ends_with(']') {
            section = line[1..line.len() - 1].to_string();
        } else if let Some((k, v)) = line.split_once('=') {
            out.insert(format!("{section}.{}", k.trim()), v.trim().trim_matches('"').to_string());
        }
    }
    out
}

fn config_value<T: std::str::FromStr>(config: &BTreeMap<String, String>, key: &str) -> T {
    let raw = config.get(key).unwrap_or_else(|| panic!("`config print` has no {key}"));
    raw.parse().unwrap_or_else(|_| panic!("{key} = {raw} does not parse"))
}

fn losses(metrics: &Metrics) -> Vec<f64> {
    metrics.iter().map(|m| number(m, "loss")).collect()
}

fn read_safetensors(path: &Path) -> Vec<u8> {
    fs::read(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

fn tensor<'a>(file: &'a SafeTensors<'a>, name: &str) -> safetensors::tensor::TensorView<'a> {
    file.tensor(name).unwrap_or_else(|e| panic!("batch file has no tensor {name}: {e}"))
}

fn i32s(view: &safetensors::tensor::TensorView) -> Vec<i32> {
    assert_eq!(view.dtype(), Dtype::I32);
    view.data().chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().unwrap())).collect()
}

fn f32s(view: &safetensors::tensor::TensorView) -> Vec<f32> {
    assert_eq!(view.dtype(), Dtype::F32);
    view.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

fn read_json(path: &Path) -> Value {
    let text = fs::read_to_string(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

// ---------------------------------------------------------------------------------------------
// Determinism and resume
// ---------------------------------------------------------------------------------------------

#[test]
fn same_seed_gives_bit_identical_loss_curves() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job = |name: &str, seed: u64| {
        Job::new(&tmp.path().join(name), &data)
            .with("train.steps=6")
            .with("checkpoint.every_steps=1000")
            .with(&format!("job.seed={seed}"))
    };
    // Same data dirs for all three, so only the trainer's own determinism is under test.
    let (a, b, other) = (job("a", 42), job("b", 42), job("c", 7));
    for j in [&a, &b, &other] {
        j.run(&["train"], &[]);
    }
    let (ma, mb, mc) =
        (read_metrics(&a.metrics_path()), read_metrics(&b.metrics_path()), read_metrics(&other.metrics_path()));
    assert_eq!(steps(&ma), (1..=6).collect::<Vec<_>>(), "one metrics line per step");
    assert_same_curve("two runs with job.seed=42", &ma, &mb);
    // A different seed must change the run (initial weights and sample order), or the seed is
    // not wired through and the check above proves nothing.
    assert_ne!(losses(&ma), losses(&mc), "job.seed=7 gave the same loss curve as job.seed=42");
}

#[test]
fn resume_continues_the_loss_curve_bit_for_bit() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job =
        |name: &str| Job::new(&tmp.path().join(name), &data).with("train.steps=6").with("checkpoint.every_steps=3");

    // A: the reference, uninterrupted.
    let a = job("a");
    a.run(&["train"], &[]);
    let ma = read_metrics(&a.metrics_path());
    assert_eq!(steps(&ma), (1..=6).collect::<Vec<_>>());

    // B: interrupted after 3 steps, then `--resume latest` in a new process.
    let b = job("b");
    let first = b.run(&["train"], &["--stop-after", "3"]);
    assert!(first.contains("trained steps 1..3"), "stdout of the interrupted run:\n{first}");
    let step3_url = stdout_field(&first, "checkpoint").to_string();
    assert!(step3_url.ends_with("step-000000003"), "interrupted run should checkpoint step 3, printed {step3_url}");
    assert_eq!(steps(&read_metrics(&b.metrics_path())), vec![1, 2, 3]);
    assert_checkpoint_is_complete(&b.checkpoint(3), 3);

    let second = b.run(&["train"], &["--resume", "latest"]);
    assert!(second.contains("trained steps 4..6"), "stdout of the resumed run:\n{second}");
    let mb = read_metrics(&b.metrics_path());
    assert_same_curve("steps 1..3 before the interruption", &step_range(&ma, 1, 3), &step_range(&mb, 1, 3));
    assert_same_curve("steps 4..6 after --resume latest", &step_range(&ma, 4, 6), &step_range(&mb, 4, 6));
    assert_eq!(steps(&mb), (1..=6).collect::<Vec<_>>(), "resumed metrics file");
    assert_checkpoint_is_complete(&b.checkpoint(6), 6);

    // C: a fresh job resumed from B's step-3 checkpoint named explicitly (the URL that train
    // printed), into its own checkpoint prefix. Its metrics start at step 4.
    let c = job("c");
    let third = c.run(&["train"], &["--resume", &step3_url]);
    assert!(third.contains("trained steps 4..6"), "stdout of the explicit resume:\n{third}");
    assert_same_curve(
        "steps 4..6 after --resume <step-3 URL>",
        &step_range(&ma, 4, 6),
        &read_metrics(&c.metrics_path()),
    );

    // D: the same with a plain filesystem path.
    let d = job("d");
    d.run(&["train"], &["--resume", b.checkpoint(3).to_str().unwrap()]);
    assert_same_curve(
        "steps 4..6 after --resume <step-3 path>",
        &step_range(&ma, 4, 6),
        &read_metrics(&d.metrics_path()),
    );
}

/// All five checkpoint files exist, and MANIFEST.json lists every other file with its real size.
fn assert_checkpoint_is_complete(dir: &Path, step: u64) {
    for name in CHECKPOINT_FILES {
        assert!(dir.join(name).is_file(), "checkpoint {} lacks {name}", dir.display());
    }
    let manifest = read_json(&dir.join("MANIFEST.json"));
    assert_eq!(manifest["step"].as_u64(), Some(step), "MANIFEST.json step: {manifest}");
    let files = manifest["files"].as_array().unwrap_or_else(|| panic!("MANIFEST.json has no `files` list: {manifest}"));
    let listed: BTreeMap<&str, u64> = files
        .iter()
        .map(|f| {
            let name = f["name"].as_str().unwrap_or_else(|| panic!("manifest entry without name: {f}"));
            let size = f["size"].as_u64().unwrap_or_else(|| panic!("manifest entry without size: {f}"));
            (name, size)
        })
        .collect();
    for name in CHECKPOINT_FILES.iter().filter(|n| **n != "MANIFEST.json") {
        let actual = fs::metadata(dir.join(name)).unwrap().len();
        assert_eq!(listed.get(name).copied(), Some(actual), "MANIFEST.json size of {name} in {}", dir.display());
    }
}

// ---------------------------------------------------------------------------------------------
// Training makes progress
// ---------------------------------------------------------------------------------------------

#[test]
fn loss_falls_on_the_tiny_world() {
    let tmp = tempdir();
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data"))
        .with("train.steps=40")
        .with("checkpoint.every_steps=1000");
    let stdout = job.run(&["train"], &[]);
    let loss = losses(&read_metrics(&job.metrics_path()));
    assert_eq!(loss.len(), 40);
    assert!(loss.iter().all(|l| l.is_finite()), "non-finite loss: {loss:?}");
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    let (first, last) = (mean(&loss[..5]), mean(&loss[35..]));
    // Generous bound: on this data 40 steps bring the loss to ~0.35× of its start.
    assert!(last < 0.8 * first, "loss did not fall: first-5 mean {first:.4}, last-5 mean {last:.4}\n{stdout}");
}

// ---------------------------------------------------------------------------------------------
// Config errors
// ---------------------------------------------------------------------------------------------

#[test]
fn config_errors_name_the_field() {
    let tmp = tempdir();

    let err = run_fails(&strings(&["config", "validate", "--set", "model.num_key_value_heads=3"]));
    assert!(
        err.contains("model.num_key_value_heads") && err.contains("must divide model.num_attention_heads"),
        "GQA error should name both fields:\n{err}"
    );

    // Durations must be finite and convertible (nan passed the heartbeat check, 1e30 panicked).
    for (field, value) in [
        ("cluster.heartbeat_timeout_s", "nan"),
        ("cluster.heartbeat_timeout_s", "inf"),
        ("checkpoint.upload_timeout_s", "1e30"),
        ("cluster.rendezvous_timeout_s", "1e300"),
    ] {
        let err = run_fails(&strings(&["config", "validate", "--set", &format!("{field}={value}")]));
        assert!(err.contains(field), "{field}={value} must be refused by name:\n{err}");
    }

    let err = run_fails(&strings(&["config", "validate", "--set", "train.stepz=1"]));
    assert!(err.contains("train.stepz"), "unknown override should name `train.stepz`:\n{err}");

    let bad = tmp.path().join("bad.toml");
    fs::write(&bad, "[train]\nsteps = 5\nstepz = 3\n").unwrap();
    let err = run_fails(&strings(&["config", "validate", "--config", bad.to_str().unwrap()]));
    assert!(err.contains("stepz"), "unknown TOML key should be named:\n{err}");
    assert!(err.contains(bad.to_str().unwrap()), "unknown TOML key error should name the file:\n{err}");

    // `train` refuses the same config before doing anything: no run dir, no data.
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data")).with("model.num_key_value_heads=3");
    let err = run_fails(&job.args(&["train"], &[]));
    assert!(err.contains("model.num_key_value_heads"), "train should report the bad field:\n{err}");
    assert!(!tmp.path().join("run").exists() && !tmp.path().join("data").exists(), "a refused config wrote files");
}

#[test]
fn paper_config_validates() {
    let path = Path::new(MANIFEST_DIR).join("configs/pretrain-2x16.toml");
    let stdout = run(&strings(&["config", "validate", "--config", path.to_str().unwrap()]));
    assert!(stdout.contains("ok"), "validate output: {stdout}");
}

// ---------------------------------------------------------------------------------------------
// Debug contract: batch dump and loss cross-check
// ---------------------------------------------------------------------------------------------

fn python() -> String {
    std::env::var("HYWORLD_PYTHON").unwrap_or_else(|_| DEFAULT_PYTHON.to_string())
}

/// Fails (not skips) when the reference interpreter is unusable, saying how to set it up.
fn require_python(python: &str) {
    let setup = format!(
        "the numpy reference needs a Python with numpy and safetensors. Set HYWORLD_PYTHON, or run:\n  \
         python3 -m venv {VENV} && {VENV}/bin/pip install -r {MANIFEST_DIR}/tests/reference/requirements.txt"
    );
    match Command::new(python).args(["-c", "import numpy, safetensors"]).output() {
        Ok(out) if out.status.success() => {}
        Ok(out) => panic!("`{python}` cannot import numpy/safetensors:\n{}\n{setup}", tail(&out.stderr)),
        Err(e) => panic!("cannot run `{python}` (HYWORLD_PYTHON): {e}\n{setup}"),
    }
}

fn parse_loss_json(text: &str, source: &str) -> BTreeMap<String, f64> {
    let line = text.lines().rev().find(|l| l.trim_start().starts_with('{')).unwrap_or_else(|| {
        panic!("{source} printed no JSON line:\n{text}");
    });
    let value: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{source}: bad JSON {line}: {e}"));
    let map = value.as_object().unwrap_or_else(|| panic!("{source}: not an object: {line}"));
    map.iter()
        .map(|(k, v)| (k.clone(), v.as_f64().unwrap_or_else(|| panic!("{source}: {k} is not a number"))))
        .collect()
}

#[test]
fn eval_loss_matches_the_independent_numpy_reference() {
    let py = python();
    require_python(&py);
    let tmp = tempdir();
    // A wide init makes every part of the forward pass matter at 1e-4: at the default 0.02 the
    // logits are near-uniform and, e.g., dropping RoPE moves the loss by less than the tolerance.
    // A non-default λ2 checks that `loss.lambda_latent` is honoured by both sides.
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data"))
        .with("train.steps=3")
        .with("checkpoint.every_steps=1000")
        .with("model.initializer_range=0.3")
        .with("loss.lambda_latent=0.25");
    job.run(&["train"], &[]);
    let checkpoint = job.checkpoint(3);
    let batch = tmp.path().join("batch.safetensors");
    job.run(&["debug", "dump-batch"], &["--out", batch.to_str().unwrap()]);
    let ours = parse_loss_json(
        &job.run(
            &["debug", "eval-loss"],
            &["--checkpoint", checkpoint.to_str().unwrap(), "--batch", batch.to_str().unwrap()],
        ),
        "hyworld debug eval-loss",
    );

    let config = job.config();
    let script = Path::new(MANIFEST_DIR).join("tests/reference/world_model_numpy.py");
    let model = checkpoint.join("model.safetensors");
    let mut args: Vec<String> = vec![
        script.display().to_string(),
        "--model".into(),
        model.display().to_string(),
        "--batch".into(),
        batch.display().to_string(),
    ];
    for (flag, key) in [
        ("--specials", "tokens.specials"),
        ("--language", "tokens.language_vocab"),
        ("--visual", "tokens.visual_codebook"),
        ("--action", "tokens.action_vocab"),
        ("--lambda-latent", "loss.lambda_latent"),
    ] {
        args.push(flag.into());
        args.push(config.get(key).unwrap_or_else(|| panic!("`config print` has no {key}")).clone());
    }
    let out = Command::new(&py).args(&args).output().unwrap_or_else(|e| panic!("cannot run {py}: {e}"));
    assert!(out.status.success(), "numpy reference failed:\n{}", tail(&out.stderr));
    let reference = parse_loss_json(&String::from_utf8_lossy(&out.stdout), "world_model_numpy.py");

    let keys = ["ce", "ce_language", "ce_action", "ce_vision", "latent_mse", "total"];
    let mut problems = Vec::new();
    for key in keys {
        match (ours.get(key), reference.get(key)) {
            (Some(&a), Some(&b)) => {
                let rel = (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
                if !(rel <= 1e-4) {
                    problems.push(format!("{key}: hyworld {a} vs numpy {b} (rel {rel:.2e})"));
                }
            }
            (a, b) => problems.push(format!("{key}: hyworld {a:?}, numpy {b:?}")),
        }
    }
    assert!(problems.is_empty(), "eval-loss disagrees with the numpy reference:\n  {}", problems.join("\n  "));
}

#[test]
fn dump_batch_follows_the_debug_contract() {
    let tmp = tempdir();
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data"));
    let config = job.config();
    let (b, s): (usize, usize) = (config_value(&config, "derived.global_batch"), config_value(&config, "data.seq_len"));
    let z: usize = config_value(&config, "derived.latent_dim");
    let lambda_vision: f32 = config_value(&config, "loss.lambda_vision");
    let visual_lo: i32 =
        config_value::<i32>(&config, "tokens.specials") + config_value::<i32>(&config, "tokens.language_vocab");
    let visual_hi = visual_lo + config_value::<i32>(&config, "tokens.visual_codebook");

    let path = tmp.path().join("batch.safetensors");
    job.run(&["debug", "dump-batch"], &["--out", path.to_str().unwrap()]);
    let bytes = read_safetensors(&path);
    let file =
        SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{} is not safetensors: {e}", path.display()));

    for (name, dtype, shape) in [
        ("input_ids", Dtype::I32, vec![b, s]),
        ("labels", Dtype::I32, vec![b, s]),
        ("loss_weights", Dtype::F32, vec![b, s]),
        ("q_positions", Dtype::I32, vec![b]),
        ("z2", Dtype::F32, vec![b, z]),
    ] {
        let t = tensor(&file, name);
        assert_eq!((t.dtype(), t.shape().to_vec()), (dtype, shape), "dtype/shape of {name}");
    }
    let ids = i32s(&tensor(&file, "input_ids"));
    let labels = i32s(&tensor(&file, "labels"));
    let weights = f32s(&tensor(&file, "loss_weights"));
    let q_positions = i32s(&tensor(&file, "q_positions"));
    assert!(f32s(&tensor(&file, "z2")).iter().all(|v| v.is_finite()), "z2 has non-finite values");

    for row in 0..b {
        let at = |t: &[i32], i: usize| t[row * s + i];
        let q = usize::try_from(q_positions[row]).expect("q_position >= 0");
        assert!(q >= 1 && q + 1 < s, "row {row}: q_position {q} out of range");
        let qs: Vec<usize> = (0..s).filter(|&i| at(&ids, i) == Q_TOKEN).collect();
        assert_eq!(qs, vec![q], "row {row}: Q token positions vs q_positions");
        assert_eq!(at(&ids, q - 1), EOI, "row {row}: token before Q should be eoi");
        assert_eq!(at(&labels, q), BOA, "row {row}: label at Q should be boa");
        for i in 0..s {
            let (label, w) = (at(&labels, i), weights[row * s + i]);
            assert!(w == 0.0 || w == 1.0 || w == lambda_vision, "row {row} pos {i}: weight {w} not in {{0, 1, λ1}}");
            assert_eq!(label == IGNORE, w == 0.0, "row {row} pos {i}: label {label} with weight {w}");
            if label != IGNORE {
                // Labels are the next input token, and λ1 weights exactly the visual targets.
                assert!(i + 1 < s && label == at(&ids, i + 1), "row {row} pos {i}: label {label} is not the next id");
                let visual = (visual_lo..visual_hi).contains(&label);
                assert_eq!(w == lambda_vision, visual, "row {row} pos {i}: label {label} has weight {w}");
            }
        }
    }

    // The dump is a function of the config: a second one holds the same tensors.
    let again = tmp.path().join("again.safetensors");
    job.run(&["debug", "dump-batch"], &["--out", again.to_str().unwrap()]);
    let bytes2 = read_safetensors(&again);
    let file2 = SafeTensors::deserialize(&bytes2).unwrap();
    for name in ["input_ids", "labels", "loss_weights", "q_positions", "z2"] {
        assert!(tensor(&file, name).data() == tensor(&file2, name).data(), "second dump differs in {name}");
    }
}

// ---------------------------------------------------------------------------------------------
// Data commands
// ---------------------------------------------------------------------------------------------

#[test]
fn data_commands_write_readable_shards() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    // Small shards so the index has several entries to sum over.
    let job = Job::new(&tmp.path().join("run"), &data).with("data.shard_samples=32").with("train.steps=1");
    job.run(&["data", "synth"], &[]);
    let raw = read_json(&data.join("raw/index.json"));
    let clips = raw["clips"].as_array().unwrap_or_else(|| panic!("raw index has no clips: {raw}"));
    assert_eq!(clips.len(), 8, "data.num_clips=8");
    for clip in clips {
        let path = data.join("raw").join(clip.as_str().unwrap());
        SafeTensors::deserialize(&read_safetensors(&path)).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }

    job.run(&["data", "tokenize"], &[]);
    let tokens = data.join("tokens");
    for name in ["index.json", "tokenizer.json", "vq_codebook.safetensors"] {
        assert!(tokens.join(name).is_file(), "tokenize did not write {name}");
    }
    let index = read_json(&tokens.join("index.json"));
    let shards = index["shards"].as_array().unwrap_or_else(|| panic!("index has no shards: {index}"));
    assert!(shards.len() > 1, "expected several shards of 32 samples: {index}");
    let mut total = 0;
    for shard in shards {
        let (file, samples) = (shard["file"].as_str().unwrap(), shard["samples"].as_u64().unwrap() as usize);
        let bytes = read_safetensors(&tokens.join(file));
        let st = SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{file}: {e}"));
        // Every per-sample tensor of the shard has one row per sample the index claims.
        for (name, view) in st.tensors() {
            assert_eq!(view.shape().first().copied(), Some(samples), "{file}: {name} has shape {:?}", view.shape());
        }
        total += samples;
    }
    assert_eq!(index["num_samples"].as_u64(), Some(total as u64), "num_samples vs sum of shard samples");

    // The selection head's anchors: K trajectories of 8 future poses, from this dataset, scored
    // in every sample's scene.
    let anchors = tmp.path().join("anchors.safetensors");
    let out = job.run(&["data", "anchors"], &["--k", "8", "--out", anchors.to_str().unwrap()]);
    assert!(out.contains(&format!("wrote 8 anchors of 8 poses, scored in {total} scenes")), "{out}");
    let bytes = read_safetensors(&anchors);
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(tensor(&st, "anchors").shape(), &[8, 8, 3]);
    assert_eq!(tensor(&st, "scores").shape(), &[total, 8, 5]);
    let poses = f32s(&tensor(&st, "anchors"));
    assert!(poses.iter().all(|v| v.is_finite()) && poses.chunks(24).any(|a| a[21] > 1.0), "{poses:?}");

    // A truncated shard must stop training with its name, not train on a partial dataset.
    let victim = shards[1]["file"].as_str().unwrap();
    let bytes = read_safetensors(&tokens.join(victim));
    fs::write(tokens.join(victim), &bytes[..bytes.len() / 2]).unwrap();
    let err = run_fails(&job.args(&["train"], &[]));
    assert!(err.contains(victim), "error should name the corrupted shard {victim}:\n{}", tail(err.as_bytes()));
}

#[test]
fn gradient_accumulation_matches_the_whole_batch() {
    // The loss is normalised over the whole global batch, so 2 × 4 or 4 × 2 micro-batches must
    // follow the 1 × 8 curve up to float summation order.
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job = |name: &str, micro: usize, accum: usize| {
        Job::new(&tmp.path().join(name), &data)
            .with("train.steps=5")
            .with("checkpoint.every_steps=1000")
            .with(&format!("train.micro_batch={micro}"))
            .with(&format!("train.grad_accum={accum}"))
    };
    let whole = job("whole", 8, 1);
    whole.run(&["train"], &[]);
    let reference = losses(&read_metrics(&whole.metrics_path()));
    for (micro, accum) in [(4, 2), (2, 4)] {
        let j = job(&format!("m{micro}"), micro, accum);
        j.run(&["train"], &[]);
        let got = losses(&read_metrics(&j.metrics_path()));
        assert_eq!(got.len(), reference.len());
        for (step, (g, r)) in got.iter().zip(&reference).enumerate() {
            assert!((g - r).abs() <= 1e-5 * r.abs(), "micro {micro} × accum {accum}, step {}: {g} vs {r}", step + 1);
        }
    }
}

/// Free 127.0.0.1 ports for a TCP ring.
fn ring_peers(n: usize) -> String {
    let listeners: Vec<std::net::TcpListener> =
        (0..n).map(|_| std::net::TcpListener::bind("127.0.0.1:0").unwrap()).collect();
    listeners.iter().map(|l| l.local_addr().unwrap().to_string()).collect::<Vec<_>>().join(",")
}

#[test]
fn data_parallel_workers_follow_the_single_worker_curve() {
    // 4 ranks × micro-batch 2 see the same 8 samples per step as 1 rank × 8; the loss is
    // normalised over the global batch, so the curves agree up to float summation order — and
    // local threads and TCP processes run the same ring, so those two agree bit for bit.
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job =
        |name: &str| Job::new(&tmp.path().join(name), &data).with("train.steps=20").with("checkpoint.every_steps=1000");
    let single = job("single");
    single.run(&["train"], &[]);
    let reference = read_metrics(&single.metrics_path());

    let local = job("local").with("cluster.workers_per_node=4").with("train.micro_batch=2");
    local.run(&["train"], &[]);
    let local_metrics = read_metrics(&local.metrics_path());

    let tcp = job("tcp").with("cluster.workers_per_node=4").with("train.micro_batch=2").with("cluster.collective=tcp");
    let peers = ring_peers(4);
    let children: Vec<_> = (0..4)
        .map(|rank| {
            Command::new(env!("CARGO_BIN_EXE_hyworld"))
                .args(tcp.args(&["train"], &["--rank", &rank.to_string(), "--peers", &peers, "--token", "t0k"]))
                .env("RUST_BACKTRACE", "0")
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for (rank, child) in children.into_iter().enumerate() {
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "tcp rank {rank} failed:\n{}", tail(&out.stderr));
    }
    let tcp_metrics = read_metrics(&tcp.metrics_path());

    let (r, l, t) = (losses(&reference), losses(&local_metrics), losses(&tcp_metrics));
    assert_eq!((l.len(), t.len()), (20, 20));
    for step in 0..20 {
        assert!(
            (l[step] - r[step]).abs() <= 1e-4 * r[step],
            "step {}: 4 local ranks {} vs 1 rank {}",
            step + 1,
            l[step],
            r[step]
        );
    }
    assert_same_curve("4 local ranks vs 4 tcp ranks", &local_metrics, &tcp_metrics);
    assert!(number(&local_metrics[5], "collective_ms") >= 0.0 && number(&local_metrics[5], "compute_ms") > 0.0);
}

#[test]
fn bench_allreduce_reports_correct_sums_and_bandwidth() {
    let out = run(&strings(&["bench", "allreduce", "--backend", "tcp", "--ranks", "3", "--mib", "4", "--iters", "3"]));
    let line = out.lines().rev().find(|l| l.starts_with('{')).expect("a JSON line");
    let v: Value = serde_json::from_str(line).unwrap();
    assert_eq!(v["correct"], Value::Bool(true), "{v}");
    for key in ["median_ms", "algbw_gbps", "busbw_gbps", "loopback_tcp_gbps", "busbw_vs_loopback"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key} missing in {v}");
    }
    let (alg, bus) = (v["algbw_gbps"].as_f64().unwrap(), v["busbw_gbps"].as_f64().unwrap());
    assert!((bus / alg - 4.0 / 3.0).abs() < 0.01, "busbw = algbw·2(n−1)/n: {v}");
}

#[test]
fn resume_on_a_smaller_world_continues_the_data_order() {
    // 4 ranks for 3 steps, then 2 ranks (same global batch of 8) from that checkpoint: the
    // sampler position is global, so steps 4..6 see the same samples as an uninterrupted
    // 1-rank run and follow its curve up to float summation order.
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let single = Job::new(&tmp.path().join("single"), &data).with("train.steps=6").with("checkpoint.every_steps=1000");
    single.run(&["train"], &[]);
    let reference = read_metrics(&single.metrics_path());

    let base = |ranks: usize| {
        Job::new(&tmp.path().join("resized"), &data)
            .with("train.steps=6")
            .with("checkpoint.every_steps=3")
            .with(&format!("cluster.workers_per_node={ranks}"))
            .with(&format!("train.micro_batch={}", 8 / ranks))
    };
    base(4).run(&["train"], &["--stop-after", "3"]);
    // Each of the 4 ranks saved its share; rank 0 committed the whole.
    let shards = base(4).checkpoint(3);
    for rank in 0..4 {
        for name in [format!("model-{:05}-of-00004.safetensors", rank + 1), format!("state-rank-{rank:05}.json")] {
            assert!(shards.join(&name).exists(), "{} has no {name}", shards.display());
        }
    }
    assert_eq!(read_json(&shards.join("MANIFEST.json"))["world_size"], 4);
    base(2).run(&["train"], &["--resume", "latest"]);
    let resized = read_metrics(&base(2).metrics_path());
    assert_eq!(steps(&resized), (1..=6).collect::<Vec<_>>());
    for (a, b) in resized.iter().zip(&reference) {
        assert_eq!(number(a, "samples_seen"), number(b, "samples_seen"));
        let (x, y) = (number(a, "loss"), number(b, "loss"));
        assert!((x - y).abs() <= 1e-4 * y, "step {}: {x} (4 then 2 ranks) vs {y} (1 rank)", number(a, "step"));
    }
}

/// The kernels bench on the CPU: burn's ndarray ops against the f64 host reference, forward and
/// gradients, at a non-square shape (so a transposed operand or a wrong reduction axis shows).
#[test]
fn bench_kernels_checks_outputs_and_gradients_against_an_f64_reference() {
    let out = run(&strings(&[
        "bench",
        "kernels",
        "--heads",
        "2",
        "--seq",
        "48",
        "--matmul",
        "40",
        "24",
        "56",
        "--ce",
        "24",
        "300",
        "--iters",
        "2",
        "--time-matmul",
        "32",
        "16",
        "8",
        "--time-matmul",
        "8",
        "16",
        "32",
    ]));
    let line = out.lines().rev().find(|l| l.starts_with('{')).expect("a JSON line");
    let v: Value = serde_json::from_str(line).unwrap();
    for op in ["softmax", "matmul", "cross_entropy"] {
        assert_eq!(v[op]["kernel"], "burn", "{v}");
        for key in ["output_rel_err", "grad_rel_err"] {
            assert!(v[op][key].as_f64().is_some_and(|e| (0.0..1e-5).contains(&e)), "{op}.{key} in {v}");
        }
        assert!(v[op]["fwd_bwd_ms"].as_f64().is_some_and(|t| t > 0.0), "{v}");
    }
    assert_eq!(v["matmul"]["mkn"], serde_json::json!([40, 24, 56]), "{v}");
    // The timed-only shapes, each with both figures (TFLOP/s round to 0 at these sizes).
    let timed = v["matmul"]["timed"].as_array().expect("matmul.timed");
    assert_eq!(
        timed.iter().map(|t| t["mkn"].clone()).collect::<Vec<_>>(),
        [[32, 16, 8], [8, 16, 32]].map(|s| serde_json::json!(s))
    );
    assert!(
        timed.iter().all(|t| ["fwd_bwd_ms", "burn_fwd_bwd_ms"].iter().all(|k| t[*k].as_f64().is_some_and(|x| x > 0.0))
            && ["tflops", "burn_tflops"].iter().all(|k| t[*k].as_f64().is_some_and(|x| x >= 0.0))),
        "{v}"
    );
}

#[test]
fn bench_step_reports_a_timed_training_step() {
    let out = run(&strings(&["bench", "step", "--steps", "2", "--warmup", "1", "--set", "train.micro_batch=2"]));
    let line = out.lines().rev().find(|l| l.starts_with('{')).expect("a JSON line");
    let v: Value = serde_json::from_str(line).unwrap();
    for key in ["step_ms_median", "tokens_per_s", "params_m", "final_loss"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key} missing in {v}");
    }
    assert_eq!(v["tokens_per_step"].as_f64(), Some(2.0 * 256.0), "{v}");
}

#[test]
fn the_memory_plan_of_the_paper_config_fits_with_layer_checkpointing_and_validate_warns_without() {
    let path = Path::new(MANIFEST_DIR).join("configs/pretrain-2x16.toml");
    let path = path.to_str().unwrap();
    let out = run(&strings(&["plan", "--config", path, "--attention", "flash", "--ce", "fused"]));
    for term in [
        "parameters",
        "gradients",
        "f32 master weights",
        "AdamW moments",
        "activations: backbone",
        "logits and cross-entropy",
        "device total",
        "checkpointed: 32 layer inputs",
        "host total",
    ] {
        assert!(out.contains(term), "no `{term}` in the plan:\n{out}");
    }
    let gib = |term: &str| -> f64 {
        let line = out.lines().find(|l| l.starts_with(term)).unwrap_or_else(|| panic!("no {term}:\n{out}"));
        line[term.len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    // 8.53 B parameters in bf16; ZeRO-2 over 32 ranks keeps 1/32 of the 8 bytes of moments and
    // of the 4 bytes of f32 masters per parameter.
    assert!((gib("parameters") - 15.89).abs() < 0.01, "{out}");
    assert!((gib("AdamW moments") - 1.99).abs() < 0.01 && (gib("f32 master weights") - 0.99).abs() < 0.01, "{out}");
    assert!(out.contains("of 80 GiB: fits"), "{out}");
    // Without the checkpointing, the activations of 32 layers do not fit, and validate says so.
    let none = "train.activation_checkpointing=none";
    let whole = run(&strings(&["plan", "--config", path, "--set", none, "--attention", "flash", "--ce", "fused"]));
    assert!(whole.contains("exceeds cluster.device_memory_gib = 80"), "{whole}");
    assert!(whole.contains("the largest term is activations: backbone"), "{whole}");
    let validate = run(&strings(&["config", "validate", "--config", path, "--set", none]));
    assert!(validate.contains("warning: the memory plan exceeds"), "{validate}");
    // The explicit attention keeps the score matrices: far more.
    let explicit = run(&strings(&["plan", "--config", path, "--attention", "explicit"]));
    assert!(explicit.contains("scores and probabilities"), "{explicit}");
}

/// `plan --fused`: the fused norm and SwiGLU keep 2 d + 3 FFN fewer values per token per layer
/// (bench model, b 8, bf16: 22 016 → 11 520; round 19 measured 17.88 → 12.73 GiB in use after
/// the forward on an H100, and the plan says 17.62 → 12.50), and a pass it does not know fails
/// naming it.
#[test]
fn the_memory_plan_counts_what_the_fused_passes_do_not_keep() {
    let path = Path::new(MANIFEST_DIR).join("configs/bench-h100.toml");
    let plan = |fused: &str| {
        let args = ["plan", "--config", path.to_str().unwrap(), "--set", "train.micro_batch=8", "--set"];
        let more = ["cluster.precision=bf16", "--attention", "flash", "--ce", "fused", "--fused", fused];
        run(&strings(&[&args[..], &more[..]].concat()))
    };
    let gib = |out: &str, term: &str| -> f64 {
        let line = out.lines().find(|l| l.starts_with(term)).unwrap_or_else(|| panic!("no {term}:\n{out}"));
        line[term.len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    let (burn, fused) = (plan("burn"), plan("norm,swiglu"));
    assert!(burn.contains("22016 values per token + flash"), "{burn}");
    assert!(fused.contains("11520 values per token (fused norm, SwiGLU)"), "{fused}");
    assert_eq!((gib(&burn, "device total "), gib(&fused, "device total ")), (17.62, 12.50));
    assert_eq!(plan("all"), fused);
    let args = ["plan", "--config", path.to_str().unwrap(), "--fused", "norm,gelu"];
    let err = run_fails(&strings(&args));
    assert!(err.contains("--fused") && err.contains("\"gelu\""), "{err}");
}

/// `bench memory` at a small shape (2 ranks over TCP, 1 and 3 layers of width 256, 0.5 MiB
/// buckets): the streamed exchanges' peak (stages 0 and 2) stays a bucket and a parameter or two
/// whatever the model's size, the sharded optimizer is about half the replicated one, and every
/// stage gives one gradient norm (the bench itself checks that).
#[test]
fn bench_memory_shows_the_streamed_exchange_and_the_sharded_optimizer() {
    let out = run(&strings(&[
        "bench",
        "memory",
        "--ranks",
        "2",
        "--layers",
        "1,3",
        "--set",
        "model.hidden_size=256",
        "--set",
        "model.intermediate_size=1024",
        "--set",
        "model.num_attention_heads=4",
        "--set",
        "model.num_key_value_heads=2",
        "--set",
        "cluster.bucket_mib=0.5",
    ]));
    let line = out.lines().rev().find(|l| l.starts_with('{')).expect("a JSON line");
    let v: Value = serde_json::from_str(line).unwrap();
    let runs = v["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 6, "{v}");
    let get = |layers: u64, stage: u64, key: &str| -> f64 {
        let run = runs.iter().find(|r| r["layers"] == layers && r["zero_stage"] == stage).expect("a run");
        run[key].as_f64().unwrap_or_else(|| panic!("{key} in {run}"))
    };
    let (small, large) = (get(1, 0, "model_f32_mib"), get(3, 0, "model_f32_mib"));
    assert!(large > 2.0 * small, "3 layers must be the larger model: {small} vs {large} MiB");
    for stage in [0, 2] {
        let (peak_small, peak_large) =
            (get(1, stage, "exchange_peak_mib_max_rank"), get(3, stage, "exchange_peak_mib_max_rank"));
        assert!(
            peak_large < peak_small + 1.5,
            "stage {stage}: the peak grew with the model: {peak_small} → {peak_large}"
        );
        assert!(peak_large < 0.25 * large, "stage {stage}: a {peak_large} MiB peak for a {large} MiB gradient: {v}");
    }
    // Resident memory moves by a MiB or so with the heap's small blocks: judge the larger model.
    for stage in [1, 2] {
        let ratio = get(3, stage, "optimizer_vs_replicated");
        assert!((0.35..0.7).contains(&ratio), "stage {stage}: optimizer ratio {ratio} (½ expected): {v}");
    }
}

/// A run whose last checkpoint cannot be written fails, naming the checkpoint that did commit,
/// instead of ending with rc 0 and its last steps lost (a file where step 3's directory goes
/// fails only that save, as a full disk would).
#[test]
fn a_failed_final_checkpoint_fails_the_run() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("train.steps=3").with("checkpoint.every_steps=2");
    let blocked = tmp.path().join("ckpt").join(JOB).join("step-000000003");
    fs::create_dir_all(blocked.parent().unwrap()).unwrap();
    fs::write(&blocked, "not a directory").unwrap();
    let err = run_fails(&job.args(&["train"], &[]));
    assert!(err.contains("the final checkpoint failed"), "{err}");
    assert!(err.contains("step-000000002"), "the error must name the last committed checkpoint:\n{err}");
}

/// Clips logged at another rate than `data.hz` are refused by name: every chunk, future and
/// stride is counted in log steps, so they would be cut at the wrong lengths.
#[test]
fn clips_at_another_rate_than_data_hz_are_refused() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data"));
    job.run(&["data", "synth"], &[]);
    let err = run_fails(&job.args(&["data", "tokenize"], &["--set", "data.hz=4"]));
    assert!(err.contains("data.hz is 4") && err.contains("logged at 2 Hz"), "{err}");
}

/// The held-out clips are the dataset's last ones, counted in the dataset: a `data.num_clips`
/// that says another count is refused, naming both (it once held out the wrong clips silently).
#[test]
fn the_held_out_split_counts_the_datasets_clips_and_refuses_another_num_clips() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("data.holdout_clips=2").with("train.steps=1");
    job.run(&["train"], &[]);
    let err = run_fails(&job.args(&["train"], &["--set", "data.num_clips=6", "--set", "job.name=other"]));
    assert!(err.contains("data.num_clips is 6") && err.contains("holds samples of 8 clips"), "{err}");
}

/// A save that fails part-way (its optimizer file cannot be written) leaves none of its files:
/// no `model.safetensors` of an uncommitted step stays behind.
#[test]
fn a_failed_save_deletes_the_files_it_wrote() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("train.steps=3").with("checkpoint.every_steps=2");
    let step3 = tmp.path().join("ckpt").join(JOB).join("step-000000003");
    // A directory where the optimizer file goes: the model file is written, then the save fails.
    fs::create_dir_all(step3.join("optimizer.safetensors")).unwrap();
    let err = run_fails(&job.args(&["train"], &[]));
    assert!(err.contains("the final checkpoint failed"), "{err}");
    for name in ["model.safetensors", "state-rank-00000.json", "config.toml", "MANIFEST.json"] {
        assert!(!step3.join(name).exists(), "{name} of the failed save stayed");
    }
    assert_checkpoint_is_complete(&job.checkpoint(2), 2);
}

/// A corrupt newest checkpoint (a byte of its model flipped) neither blocks `--resume latest`
/// nor is overwritten blindly: the run resumes from the newest good one, names the bad one, sets
/// its manifest aside, follows the uninterrupted curve and commits its own checkpoint there.
#[test]
fn a_corrupt_newest_checkpoint_is_passed_over_and_set_aside() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job =
        |name: &str| Job::new(&tmp.path().join(name), &data).with("checkpoint.every_steps=2").with("train.steps=6");
    let reference = job("reference");
    reference.run(&["train"], &[]);
    let curve = read_metrics(&reference.metrics_path());

    let b = job("b");
    b.run(&["train"], &["--stop-after", "4"]);
    let model = b.checkpoint(4).join("model.safetensors");
    let mut bytes = fs::read(&model).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    fs::write(&model, bytes).unwrap();

    let out = hyworld(&b.args(&["train"], &["--resume", "latest"]));
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "a corrupt newest checkpoint blocked the resume:\n{}", tail(&out.stderr));
    assert!(stdout.contains("trained steps 3..6"), "resumed from step 2:\n{stdout}");
    assert!(stderr.contains("does not verify") && stderr.contains("step-000000004"), "the bad one is named:\n{stderr}");
    let aside: Vec<_> = fs::read_dir(b.checkpoint(4))
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("MANIFEST.json.corrupt-"))
        .collect();
    assert_eq!(aside.len(), 1, "the corrupt manifest is kept aside");
    assert_same_curve("steps 3..6", &step_range(&curve, 3, 6), &step_range(&read_metrics(&b.metrics_path()), 3, 6));
    assert_checkpoint_is_complete(&b.checkpoint(4), 4);
    assert_checkpoint_is_complete(&b.checkpoint(6), 6);
}

/// The hex SHA-256 of a file's bytes, by the system's sha256sum (independent of ours).
fn sha256_of(path: &Path) -> String {
    let out = Command::new("sha256sum").arg(path).output().expect("sha256sum");
    String::from_utf8_lossy(&out.stdout).split_whitespace().next().unwrap().to_string()
}

/// A resume refuses a config that changes what the curve depends on, naming the fields, unless
/// `--allow-change` says so (a field or a section); where things are stored and how long the
/// run goes may always change.
#[test]
fn a_resume_refuses_a_changed_config_unless_the_change_is_allowed() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("train.steps=4").with("checkpoint.every_steps=2");
    job.run(&["train"], &["--stop-after", "2"]);
    let err = run_fails(&job.args(&["train"], &["--resume", "latest", "--set", "optim.lr=0.5", "--set", "job.seed=7"]));
    assert!(err.contains("optim.lr") && err.contains("job.seed") && err.contains("--allow-change"), "{err}");
    let err = run_fails(
        &job.args(&["train"], &["--resume", "latest", "--set", "optim.lr=0.5", "--allow-change", "job.seed"]),
    );
    assert!(err.contains("optim.lr") && !err.contains("job.seed"), "{err}");
    let out = job.run(
        &["train"],
        &["--resume", "latest", "--set", "optim.lr=0.5", "--set", "train.steps=5", "--allow-change", "optim"],
    );
    assert!(out.contains("trained steps 3..5"), "{out}");
}

/// Verification covers the files a checkpoint must have, not only those its manifest lists,
/// and checks a state file's step against the manifest's even when the manifest was re-hashed.
#[test]
fn a_doctored_manifest_or_state_does_not_verify_or_load() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("train.steps=2").with("checkpoint.every_steps=2");
    job.run(&["train"], &[]);
    let dir = job.checkpoint(2);
    let manifest_path = dir.join("MANIFEST.json");
    let original = fs::read(&manifest_path).unwrap();
    let ckpt = dir.to_str().unwrap();

    let mut m: Value = serde_json::from_slice(&original).unwrap();
    m["files"].as_array_mut().unwrap().retain(|f| f["name"] != "model.safetensors");
    fs::write(&manifest_path, m.to_string()).unwrap();
    let err = run_fails(&strings(&["ckpt", "verify", ckpt]));
    assert!(err.contains("lists no model.safetensors"), "{err}");
    let listed = run(&strings(&["ckpt", "list", dir.parent().unwrap().to_str().unwrap()]));
    assert!(listed.contains("INCOMPLETE"), "{listed}");

    let state_path = dir.join("state-rank-00000.json");
    let mut state: Value = serde_json::from_slice(&fs::read(&state_path).unwrap()).unwrap();
    state["step"] = 999.into();
    fs::write(&state_path, state.to_string()).unwrap();
    let mut m: Value = serde_json::from_slice(&original).unwrap();
    for f in m["files"].as_array_mut().unwrap() {
        if f["name"] == "state-rank-00000.json" {
            f["size"] = fs::metadata(&state_path).unwrap().len().into();
            f["sha256"] = sha256_of(&state_path).into();
        }
    }
    fs::write(&manifest_path, m.to_string()).unwrap();
    let err = run_fails(&strings(&["ckpt", "verify", ckpt]));
    assert!(err.contains("state-rank-00000.json") && err.contains("step 999"), "{err}");
    let err = run_fails(&job.args(&["train"], &["--resume", ckpt, "--set", "train.steps=4"]));
    assert!(err.contains("step 999"), "{err}");
}

/// A static TCP ring of several ranks refuses to start without a job token (anyone reaching a
/// ring port could join with the empty default), and `--help` does not print the token that
/// HYWORLD_TOKEN holds.
#[test]
fn a_static_ring_needs_a_token_and_help_does_not_show_it() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data"))
        .with("cluster.workers_per_node=2")
        .with("cluster.collective=tcp");
    let out = Command::new(BIN)
        .args(job.args(&["train"], &["--rank", "0", "--peers", &ring_peers(2)]))
        .env("RUST_BACKTRACE", "0")
        .env_remove("HYWORLD_TOKEN")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("needs a job token"), "{stderr}");
    assert!(!tmp.path().join("data").exists(), "the refusal came after the data was made");
    for command in [&["train", "--help"][..], &["coordinator", "--help"], &["worker", "--help"]] {
        let help = Command::new(BIN).args(command).env("HYWORLD_TOKEN", "s3cr3t-t0k3n").output().unwrap();
        let text = String::from_utf8_lossy(&help.stdout);
        assert!(help.status.success() && text.contains("HYWORLD_TOKEN"), "{command:?}: {text}");
        assert!(!text.contains("s3cr3t-t0k3n"), "{command:?} --help prints the token:\n{text}");
    }
}

/// `train.activation_checkpointing = "layer"` changes what the backward keeps, not what it
/// computes: the same loss curve and the same final weights, bit for bit; and a stage that does
/// not implement it refuses it by name.
#[test]
fn layer_checkpointing_keeps_the_loss_curve_and_the_weights_bit_for_bit() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job = |name: &str| Job::new(&tmp.path().join(name), &data).with("train.steps=4").with("train.grad_accum=2");
    let plain = job("plain");
    plain.run(&["train"], &[]);
    let recomputed = job("recomputed").with("train.activation_checkpointing=layer");
    recomputed.run(&["train"], &[]);
    let (a, b) = (read_metrics(&plain.metrics_path()), read_metrics(&recomputed.metrics_path()));
    assert_eq!(steps(&a), (1..=4).collect::<Vec<_>>());
    for key in ["loss", "ce", "latent_mse", "grad_norm"] {
        let bits = |m: &Metrics| m.iter().map(|r| r[key].as_f64().unwrap().to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "{key}");
    }
    let weights = |j: &Job| read_safetensors(&j.checkpoint(4).join("model.safetensors"));
    assert!(weights(&plain) == weights(&recomputed), "the final weights differ");
    let err = run_fails(&strings(&[
        "config",
        "validate",
        "--set",
        "job.stage=vq",
        "--set",
        "train.activation_checkpointing=layer",
    ]));
    assert!(err.contains("train.activation_checkpointing"), "{err}");
}

/// An `index.json` whose sample counts outrun its shards' bytes (3e9 samples, 1e19, a shard
/// that is not there) is refused by name before anything is sized by those counts, instead of
/// aborting on a 24 GB allocation or a capacity overflow.
#[test]
fn an_index_claiming_more_samples_than_its_shards_hold_is_refused() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("train.steps=1");
    job.run(&["train"], &[]);
    let index_path = tmp.path().join("data").join("tokens").join("index.json");
    let original = read_json(&index_path);
    let shard = original["shards"][0]["file"].as_str().unwrap().to_string();
    for (samples, file, expect) in [
        (3_000_000_000u64, shard.as_str(), "hold at most"),
        (10_000_000_000_000_000_000, shard.as_str(), "hold at most"),
        (1, "shard-99999.safetensors", "which is not there"),
    ] {
        let mut index = original.clone();
        index["shards"][0]["samples"] = samples.into();
        index["shards"][0]["file"] = file.into();
        index["num_samples"] = samples.into();
        fs::write(&index_path, serde_json::to_vec(&index).unwrap()).unwrap();
        let err = run_fails(&job.args(&["train"], &[]));
        assert!(err.contains("index.json") && err.contains(expect), "{samples} samples in {file}:\n{err}");
    }
}

/// A CPU job far larger than this machine's memory (hidden size 65536: ~34 B parameters) is
/// refused with the figure before anything is made, instead of aborting on an allocation.
#[test]
fn a_model_too_large_for_this_machine_is_refused_with_the_figure() {
    let tmp = tempdir();
    let job = Job::new(tmp.path(), &tmp.path().join("data")).with("model.hidden_size=65536");
    let err = run_fails(&job.args(&["train"], &[]));
    assert!(err.contains("GiB of memory") && err.contains("GiB available") && err.contains("largest term"), "{err}");
    assert!(!tmp.path().join("data").exists(), "data was made before the refusal");
}
