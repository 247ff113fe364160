//! End-to-end tests of checkpoints on S3: the `hyworld` binary, run as a real process, against a
//! real S3 server (SeaweedFS, started by `ops/s3/seaweedfs.sh`).
//!
//! The server comes from the environment that `ops/test.sh` sets up: `AWS_ENDPOINT`,
//! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY` (and `AWS_REGION`, `AWS_ALLOW_HTTP`,
//! `HYWORLD_S3_BUCKET`, default `ckpt`). Without them every test fails, saying how to run them,
//! so a CI without the server cannot pass silently. By hand:
//!
//! ```text
//! S3_ENV=$(ops/s3/seaweedfs.sh start /tmp/hyworld-s3) && eval "$S3_ENV"
//! cargo test --release --test s3
//! ops/s3/seaweedfs.sh stop /tmp/hyworld-s3
//! ```
//!
//! Only checkpoints go to S3: run dir and data stay in each test's own temp dir. Every test
//! writes under its own prefix `s3://<bucket>/<test>-<pid>-<nanos>`, so tests can run in parallel
//! and again against the same server. Runs are tiny (8 clips, at most 8 steps): CI has 2 cores.

mod common;
use common::*;

use std::collections::BTreeSet;
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");

/// Job name for every run: explicit so the tests do not depend on the embedded default.
const JOB: &str = "it";

/// Bound on any one command, so a hung S3 request fails the test instead of hanging CI.
const COMMAND_DEADLINE: Duration = Duration::from_secs(300);

// ---------------------------------------------------------------------------------------------
// The server
// ---------------------------------------------------------------------------------------------

/// The S3 server the tests use, from the environment.
struct S3 {
    bucket: String,
}

const HOW_TO_RUN: &str = "tests/s3.rs needs a running S3 server, described by AWS_ENDPOINT, AWS_ACCESS_KEY_ID and \
     AWS_SECRET_ACCESS_KEY. Run the tests through `ops/test.sh` (it starts SeaweedFS with \
     `ops/s3/seaweedfs.sh start DIR` and exports these), or by hand: \
     S3_ENV=$(ops/s3/seaweedfs.sh start /tmp/hyworld-s3) && eval \"$S3_ENV\"";

/// Fails (not skips) when the server is not configured.
fn s3() -> S3 {
    for var in ["AWS_ENDPOINT", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"] {
        match std::env::var(var) {
            Ok(v) if !v.is_empty() => {}
            _ => panic!("{var} is not set. {HOW_TO_RUN}"),
        }
    }
    S3 { bucket: std::env::var("HYWORLD_S3_BUCKET").unwrap_or_else(|_| "ckpt".to_string()) }
}

impl S3 {
    /// A prefix no other test (nor an earlier run of this one) uses.
    fn unique_prefix(&self, test: &str) -> String {
        let nanos = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos();
        format!("s3://{}/{test}-{}-{nanos}", self.bucket, std::process::id())
    }
}

// ---------------------------------------------------------------------------------------------
// Running the binary
// ---------------------------------------------------------------------------------------------

/// The binary with the test environment: no backtraces (error messages are matched and shown),
/// and no ambient AWS session or profile that would change how requests are signed. The AWS_*
/// variables of the server are inherited.
fn command<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Command {
    let mut cmd = Command::new(BIN);
    cmd.args(args)
        .env("RUST_BACKTRACE", "0")
        .env_remove("RUST_LIB_BACKTRACE")
        .env_remove("AWS_SESSION_TOKEN")
        .env_remove("AWS_PROFILE");
    cmd
}

struct Finished {
    status: ExitStatus,
    stdout: String,
    stderr: String,
    elapsed: Duration,
}

/// Runs to the end, or kills the process at `deadline` and fails the test.
fn finish(mut cmd: Command, what: &str, deadline: Duration) -> Finished {
    let start = Instant::now();
    let mut child =
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("cannot start {BIN}: {e}"));
    // Both pipes are drained while waiting, so a chatty child never blocks on a full pipe.
    let drain = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut p) = pipe {
                let _ = p.read_to_end(&mut bytes);
            }
            String::from_utf8_lossy(&bytes).into_owned()
        })
    };
    let out = drain(child.stdout.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let err = drain(child.stderr.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "`{what}` still running after {deadline:?}, killed\n--- stderr (tail) ---\n{}",
                tail(&err.join().unwrap())
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Finished { status, stdout: out.join().unwrap(), stderr: err.join().unwrap(), elapsed: start.elapsed() }
}

fn show(args: &[String]) -> String {
    format!("hyworld {}", args.join(" "))
}

/// Last lines of a (possibly long, log-filled) stream, for panic messages.
fn tail(text: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(30)..].join("\n")
}

/// Runs and requires success; returns stdout.
fn run(args: &[String]) -> String {
    let out = finish(command(args), &show(args), COMMAND_DEADLINE);
    if !out.status.success() {
        panic!(
            "`{}` failed ({}):\n--- stderr (tail) ---\n{}\n--- stdout ---\n{}",
            show(args),
            out.status,
            tail(&out.stderr),
            out.stdout
        );
    }
    out.stdout
}

/// One isolated job: its own local run dir and S3 checkpoint prefix, and a local data dir that
/// several jobs of one test may share (data is synthesized by the first run that finds it missing).
struct Job {
    root: PathBuf,
    data: PathBuf,
    checkpoint_url: String,
    overrides: Vec<String>,
}

impl Job {
    fn new(root: &Path, data: &Path, checkpoint_url: &str) -> Job {
        Job {
            root: root.to_path_buf(),
            data: data.to_path_buf(),
            checkpoint_url: checkpoint_url.to_string(),
            overrides: Vec::new(),
        }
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
            format!("checkpoint.url={}", self.checkpoint_url),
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

    /// `<checkpoint.url>/<job>`, what `hyworld ckpt list` takes.
    fn job_url(&self) -> String {
        format!("{}/{JOB}", self.checkpoint_url)
    }

    fn step_url(&self, step: u64) -> String {
        format!("{}/step-{step:09}", self.job_url())
    }
}

// ---------------------------------------------------------------------------------------------
// Metrics
// ---------------------------------------------------------------------------------------------

/// `(first, last)` of the train command's `trained steps A..B` line.
fn trained_steps(stdout: &str) -> (u64, u64) {
    let rest = stdout
        .lines()
        .find_map(|l| l.split("trained steps ").nth(1))
        .unwrap_or_else(|| panic!("train stdout has no `trained steps A..B`:\n{stdout}"));
    let range = rest.split_whitespace().next().unwrap_or("");
    let parse = |s: &str| s.parse::<u64>().unwrap_or_else(|_| panic!("bad step range `{range}` in:\n{stdout}"));
    let (a, b) = range.split_once("..").unwrap_or_else(|| panic!("bad step range `{range}` in:\n{stdout}"));
    (parse(a), parse(b.trim_end_matches(':')))
}

// ---------------------------------------------------------------------------------------------
// `hyworld ckpt list` output
// ---------------------------------------------------------------------------------------------

/// Steps named `step-NNNNNNNNN` anywhere in `text`.
fn step_dirs(text: &str) -> BTreeSet<u64> {
    let mut found = BTreeSet::new();
    let mut rest = text;
    while let Some(at) = rest.find("step-") {
        rest = &rest[at + "step-".len()..];
        let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
        if digits.len() == 9 {
            found.insert(digits.parse().unwrap());
        }
    }
    found
}

/// The `ckpt list` line of one step, which must say it is complete (and not incomplete).
fn assert_listed_complete(list: &str, step: u64) {
    let name = format!("step-{step:09}");
    let line =
        list.lines().find(|l| l.contains(&name)).unwrap_or_else(|| panic!("`ckpt list` does not show {name}:\n{list}"));
    let lower = line.to_lowercase();
    assert!(lower.contains("complete") && !lower.contains("incomplete"), "{name} not listed as complete:\n{list}");
}

/// Whether `text` states the step number, as `step 6`, `step: 6`, `step=6` or `"step": 6`.
fn mentions_step(text: &str, step: u64) -> bool {
    let forms = [format!("step {step}"), format!("step: {step}"), format!("step={step}"), format!("\"step\": {step}")];
    text.lines().any(|l| {
        forms.iter().any(|f| l.match_indices(f.as_str()).any(|(i, _)| !l[i + f.len()..].starts_with(char::is_numeric)))
    })
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[test]
fn s3_checkpoint_resume_continues_bit_for_bit() {
    let s3 = s3();
    let prefix = s3.unique_prefix("resume");
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job = |name: &str| {
        Job::new(&tmp.path().join(name), &data, &format!("{prefix}-{name}"))
            .with("train.steps=6")
            .with("checkpoint.every_steps=3")
    };

    // A: the reference, uninterrupted.
    let a = job("a");
    a.run(&["train"], &[]);
    let ma = read_metrics(&a.metrics_path());
    assert_eq!(steps(&ma), (1..=6).collect::<Vec<_>>());

    // B: interrupted after 3 steps, then `--resume latest` from S3 in a new process.
    let b = job("b");
    let first = b.run(&["train"], &["--stop-after", "3"]);
    assert_eq!(trained_steps(&first), (1, 3), "stdout of the interrupted run:\n{first}");
    let step3_url = stdout_field(&first, "checkpoint").to_string();
    assert_eq!(step3_url, b.step_url(3), "the interrupted run's checkpoint should be on S3 at step 3");

    let second = b.run(&["train"], &["--resume", "latest"]);
    assert_eq!(trained_steps(&second), (4, 6), "stdout of the resumed run:\n{second}");
    let mb = read_metrics(&b.metrics_path());
    assert_eq!(steps(&mb), (1..=6).collect::<Vec<_>>(), "resumed metrics file");
    assert_same_curve("steps 1..3 before the interruption", &step_range(&ma, 1, 3), &step_range(&mb, 1, 3));
    assert_same_curve("steps 4..6 after --resume latest (S3)", &step_range(&ma, 4, 6), &step_range(&mb, 4, 6));

    // C: a fresh job resumed from B's step-3 checkpoint by its s3:// URL, into its own prefix.
    let c = job("c");
    let third = c.run(&["train"], &["--resume", &step3_url]);
    assert_eq!(trained_steps(&third), (4, 6), "stdout of the resume from {step3_url}:\n{third}");
    assert_same_curve(
        &format!("steps 4..6 after --resume {step3_url}"),
        &step_range(&ma, 4, 6),
        &read_metrics(&c.metrics_path()),
    );
}

#[test]
fn sigkill_mid_run_then_resume_equals_uninterrupted() {
    let s3 = s3();
    let prefix = s3.unique_prefix("sigkill");
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let job = |name: &str| {
        Job::new(&tmp.path().join(name), &data, &format!("{prefix}-{name}"))
            .with("train.steps=8")
            .with("checkpoint.every_steps=2")
    };

    let reference = job("reference");
    reference.run(&["train"], &[]);
    let expected = read_metrics(&reference.metrics_path());
    assert_eq!(steps(&expected), (1..=8).collect::<Vec<_>>());

    // The victim: SIGKILLed once 5 steps are logged, so a checkpoint (step 4, maybe still being
    // uploaded in the background) is at stake and steps 5.. are lost.
    let victim = job("victim");
    let stderr_path = tmp.path().join("victim.stderr");
    let mut child: Child = command(&victim.args(&["train"], &[]))
        .stdout(Stdio::null())
        .stderr(fs::File::create(&stderr_path).unwrap())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {BIN}: {e}"));
    let metrics = victim.metrics_path();
    let start = Instant::now();
    let logged = loop {
        let lines = fs::read_to_string(&metrics).map(|t| t.lines().count()).unwrap_or(0);
        if lines >= 5 {
            break lines;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "the run ended ({status}) before it could be killed at 5 logged steps ({lines} logged)\n\
                 --- stderr (tail) ---\n{}",
                tail(&fs::read_to_string(&stderr_path).unwrap_or_default())
            );
        }
        if start.elapsed() > COMMAND_DEADLINE {
            let _ = child.kill();
            panic!("the run did not log 5 steps within {COMMAND_DEADLINE:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    child.kill().expect("SIGKILL the training run");
    let status = child.wait().unwrap();
    assert!(!status.success(), "the killed run exited successfully ({status}) with {logged} steps logged");

    let resumed = victim.run(&["train"], &["--resume", "latest"]);
    let (first, last) = trained_steps(&resumed);
    eprintln!("killed with {logged} steps logged; resumed at step {first}");
    assert_eq!(last, 8, "the resumed run should train to the end:\n{resumed}");
    // Checkpoints are every 2 steps and at most 7 steps were done when it died: the resume
    // starts right after one of them, not from scratch.
    assert!([3, 5, 7].contains(&first), "resumed at step {first}, expected after checkpoint 2, 4 or 6:\n{resumed}");
    let got = read_metrics(&metrics);
    assert_eq!(steps(&got), (1..=8).collect::<Vec<_>>(), "metrics file after kill + resume (resumed at {first})");
    assert_same_curve(&format!("killed after {logged} steps, resumed at {first}, vs uninterrupted"), &expected, &got);
}

#[test]
fn ckpt_commands_list_verify_inspect() {
    let s3 = s3();
    let prefix = s3.unique_prefix("ckpt-commands");
    let tmp = tempdir();
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data"), &prefix)
        .with("train.steps=6")
        .with("checkpoint.every_steps=3")
        .with("checkpoint.keep_last=0");
    job.run(&["train"], &[]);

    let list = run(&strings(&["ckpt", "list", &job.job_url()]));
    assert_eq!(step_dirs(&list), BTreeSet::from([3, 6]), "`ckpt list {}`:\n{list}", job.job_url());
    assert_listed_complete(&list, 3);
    assert_listed_complete(&list, 6);

    let step6 = job.step_url(6);
    run(&strings(&["ckpt", "verify", &step6]));
    let missing = job.step_url(99);
    let out = finish(command(&["ckpt", "verify", missing.as_str()]), "ckpt verify <missing>", COMMAND_DEADLINE);
    assert!(!out.status.success(), "`ckpt verify {missing}` (no such checkpoint) succeeded:\n{}", out.stdout);

    let inspect = run(&strings(&["ckpt", "inspect", &step6]));
    assert!(mentions_step(&inspect, 6), "`ckpt inspect {step6}` does not state step 6:\n{inspect}");
    // The files MANIFEST.json describes (it does not list itself).
    for name in CHECKPOINT_FILES.iter().filter(|n| **n != "MANIFEST.json") {
        assert!(inspect.contains(name), "`ckpt inspect {step6}` does not name {name}:\n{inspect}");
    }
    assert!(inspect.contains("lm_head.weight"), "`ckpt inspect {step6}` does not list lm_head.weight:\n{inspect}");
}

#[test]
fn keep_last_leaves_exactly_k_checkpoints() {
    let s3 = s3();
    let prefix = s3.unique_prefix("keep-last");
    let tmp = tempdir();
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data"), &prefix)
        .with("train.steps=8")
        .with("checkpoint.every_steps=2")
        .with("checkpoint.keep_last=2");
    job.run(&["train"], &[]);

    let list = run(&strings(&["ckpt", "list", &job.job_url()]));
    assert_eq!(
        step_dirs(&list),
        BTreeSet::from([6, 8]),
        "keep_last=2 of steps 2,4,6,8: deleted checkpoints must not be listed, not even as incomplete; `ckpt list`:\n{list}"
    );
    assert_listed_complete(&list, 6);
    assert_listed_complete(&list, 8);
}

#[test]
fn wrong_credentials_fail_with_a_clear_error() {
    let s3 = s3();
    let prefix = s3.unique_prefix("wrong-credentials");
    let tmp = tempdir();
    let job = Job::new(&tmp.path().join("run"), &tmp.path().join("data"), &prefix)
        .with("train.steps=6")
        .with("checkpoint.every_steps=3")
        .with("checkpoint.upload_timeout_s=20");
    let args = job.args(&["train"], &[]);
    let mut cmd = command(&args);
    cmd.env("AWS_SECRET_ACCESS_KEY", "wrong");
    let out = finish(cmd, &format!("AWS_SECRET_ACCESS_KEY=wrong {}", show(&args)), Duration::from_secs(120));

    assert!(!out.status.success(), "training with a wrong secret key succeeded:\n{}", out.stdout);
    assert!(out.elapsed < Duration::from_secs(90), "the failure took {:?} (want < 90 s)", out.elapsed);
    let stderr = out.stderr.to_lowercase();
    let names_object = stderr.contains(&prefix.to_lowercase());
    let names_access_error =
        ["signaturedoesnotmatch", "invalidaccesskeyid", "accessdenied", "access denied", "forbidden"]
            .iter()
            .any(|s| stderr.contains(s));
    assert!(
        names_object || names_access_error,
        "stderr names neither the object ({prefix}/...) nor the access error:\n{}",
        tail(&out.stderr)
    );
}

#[test]
fn a_store_that_goes_away_fails_checkpoints_and_then_the_run_but_training_goes_on() {
    // A second server of our own, stopped mid-run: the checkpoints after that fail after a
    // bounded retry with an error naming the object, training runs to the end, and the run
    // then fails because its final checkpoint did.
    s3();
    let tmp = tempdir();
    let server_dir = tmp.path().join("server");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/ops/s3/seaweedfs.sh");
    let started = Command::new(script).args(["start", server_dir.to_str().unwrap()]).output().unwrap();
    assert!(started.status.success(), "second server: {}", String::from_utf8_lossy(&started.stderr));
    let exports = String::from_utf8_lossy(&started.stdout).to_string();
    let endpoint = exports
        .lines()
        .find_map(|l| l.strip_prefix("export AWS_ENDPOINT="))
        .map(|v| v.trim_matches(|c| c == '\'' || c == '"').to_string())
        .expect("AWS_ENDPOINT in the exports");
    let stop = || {
        let _ = Command::new(script).args(["stop", server_dir.to_str().unwrap()]).output();
    };

    let data = tmp.path().join("data");
    let job = Job::new(&tmp.path().join("run"), &data, "s3://ckpt/goes-away")
        .with("train.steps=40")
        .with("checkpoint.every_steps=5")
        .with("checkpoint.upload_timeout_s=3");
    let stderr_path = tmp.path().join("run.stderr");
    let mut child = command(&job.args(&["train"], &[]))
        .env("AWS_ENDPOINT", &endpoint)
        .stdout(Stdio::null())
        .stderr(fs::File::create(&stderr_path).unwrap())
        .spawn()
        .unwrap();
    // Stop the server once the first checkpoint is committed.
    let t = Instant::now();
    while !fs::read_to_string(&stderr_path).unwrap_or_default().contains("checkpoint committed") {
        assert!(t.elapsed() < COMMAND_DEADLINE, "no checkpoint was ever committed");
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    stop();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t.elapsed() < COMMAND_DEADLINE, "training hung after its store went away");
        std::thread::sleep(Duration::from_millis(50));
    };
    let stderr = fs::read_to_string(&stderr_path).unwrap_or_default();
    // Training goes on through the failed checkpoints (every step is logged), but the run does
    // not end with rc 0 on a final checkpoint that failed: its last steps are not saved.
    assert!(stderr.contains("checkpoint failed") && stderr.contains("s3://ckpt/goes-away"), "{}", tail(&stderr));
    assert_eq!(steps(&read_metrics(&job.metrics_path())), (1..=40).collect::<Vec<_>>());
    assert!(!status.success(), "a lost final checkpoint must fail the run:\n{}", tail(&stderr));
    assert!(stderr.contains("the final checkpoint failed"), "{}", tail(&stderr));
}

#[test]
fn four_launched_workers_checkpoint_their_shares_to_s3_and_resume_from_them() {
    // Every rank uploads its share; the coordinator writes the manifest (a conditional create on
    // the real server). A second launch resumes from that checkpoint and replays the rest of the
    // curve bit for bit.
    let s3 = s3();
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let prefix = s3.unique_prefix("launch");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-4w.toml");
    let job = |root: &str| {
        Job::new(&tmp.path().join(root), &data, &format!("{prefix}/{root}"))
            .with("train.steps=8")
            .with("checkpoint.every_steps=4")
    };
    let whole = job("whole");
    whole.run(&["launch", config], &[]);
    let four = whole.step_url(4);
    let verified = run(&strings(&["ckpt", "verify", &four]));
    assert!(verified.contains("13 files"), "4 model + 4 optimizer shards, 4 states, the config: {verified}");

    let resumed = job("resumed");
    resumed.run(&["launch", config], &["--resume", &four]);
    let all = read_metrics(&whole.metrics_path());
    assert_same_curve("steps 5..8 resumed from S3", &read_metrics(&resumed.metrics_path()), &step_range(&all, 5, 8));
}
