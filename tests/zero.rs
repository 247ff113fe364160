//! The sharded optimizer (`cluster.zero_stage` 1 and 2) with real processes and files: on the
//! same global batch it follows the replicated run's curve bit for bit (2, 3 and 4 ranks, local
//! threads and TCP processes), and a run resumed on another world size and another stage
//! continues exactly as one that kept its stage.

mod common;
use common::*;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
/// Every world size below sees the same 12 samples per step.
const GLOBAL_BATCH: usize = 12;

struct Job {
    root: PathBuf,
    data: PathBuf,
    sets: Vec<String>,
}

impl Job {
    /// `ranks` local threads (micro-batch 12 / ranks) at ZeRO `stage`, in `root`.
    fn new(root: &Path, data: &Path, ranks: usize, stage: u8) -> Job {
        let sets = [
            "job.name=z".to_string(),
            "train.steps=8".to_string(),
            "checkpoint.every_steps=4".to_string(),
            // Small buckets, so every parameter spans several and every rank owns pieces of many.
            "cluster.bucket_mib=0.004".to_string(),
            format!("cluster.workers_per_node={ranks}"),
            format!("train.micro_batch={}", GLOBAL_BATCH / ranks),
            format!("cluster.zero_stage={stage}"),
        ]
        .to_vec();
        Job { root: root.to_path_buf(), data: data.to_path_buf(), sets }
    }

    fn with(mut self, kv: &str) -> Job {
        self.sets.push(kv.to_string());
        self
    }

    fn args(&self, extra: &[&str]) -> Vec<String> {
        let sets: Vec<&str> = self.sets.iter().map(String::as_str).collect();
        let mut args = strings(&["train"]);
        args.extend(dir_sets(&self.root, &self.data, &sets));
        args.extend(strings(extra));
        args
    }

    fn run(&self, extra: &[&str]) {
        run_ok(BIN, &self.args(extra));
    }

    /// The same job as `ranks` TCP processes of a static ring.
    fn run_tcp(&self, ranks: usize) {
        let listeners: Vec<std::net::TcpListener> =
            (0..ranks).map(|_| std::net::TcpListener::bind("127.0.0.1:0").unwrap()).collect();
        let peers = listeners.iter().map(|l| l.local_addr().unwrap().to_string()).collect::<Vec<_>>().join(",");
        drop(listeners);
        let job = Job { sets: [self.sets.clone(), vec!["cluster.collective=tcp".into()]].concat(), ..self.clone() };
        let children: Vec<_> = (0..ranks)
            .map(|rank| {
                Command::new(BIN)
                    .args(job.args(&["--rank", &rank.to_string(), "--peers", &peers, "--token", "z3r0"]))
                    .env("RUST_BACKTRACE", "0")
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        for (rank, child) in children.into_iter().enumerate() {
            let out = child.wait_with_output().unwrap();
            assert!(out.status.success(), "tcp rank {rank}: {}", String::from_utf8_lossy(&out.stderr));
        }
    }

    fn metrics(&self) -> Metrics {
        read_metrics(&self.root.join("runs/z/metrics.jsonl"))
    }

    fn checkpoint(&self, step: u64) -> PathBuf {
        self.root.join("ckpt/z").join(format!("step-{step:09}"))
    }
}

impl Clone for Job {
    fn clone(&self) -> Job {
        Job { root: self.root.clone(), data: self.data.clone(), sets: self.sets.clone() }
    }
}

#[test]
fn sharded_stages_follow_the_replicated_curve_bit_for_bit() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    for ranks in [2, 3, 4] {
        let replicated = Job::new(&tmp.path().join(format!("r{ranks}-0")), &data, ranks, 0);
        replicated.run(&[]);
        let reference = replicated.metrics();
        assert_eq!(steps(&reference), (1..=8).collect::<Vec<_>>());
        for stage in [1, 2] {
            let sharded = Job::new(&tmp.path().join(format!("r{ranks}-{stage}")), &data, ranks, stage);
            sharded.run(&[]);
            assert_same_curve(&format!("{ranks} ranks, stage {stage} vs replicated"), &sharded.metrics(), &reference);
            // Each rank saved its slice of the optimizer, in pieces.
            let shard = std::fs::read(sharded.checkpoint(8).join(format!("optimizer-00001-of-{ranks:05}.safetensors")))
                .unwrap();
            let header =
                String::from_utf8_lossy(&shard[8..8 + u64::from_le_bytes(shard[..8].try_into().unwrap()) as usize])
                    .into_owned();
            assert!(header.contains("exp_avg.model.embed_tokens.weight@"), "{header}");
        }
        // TCP processes run the ring local threads run.
        if ranks == 3 {
            let tcp = Job::new(&tmp.path().join("tcp3-2"), &data, 3, 2);
            tcp.run_tcp(3);
            assert_same_curve("3 tcp ranks, stage 2 vs 3 local replicated", &tcp.metrics(), &reference);
        }
    }
}

#[test]
fn a_resume_reslices_the_optimizer_for_another_world_and_stage() {
    // 4 ranks at stage 2 for 4 steps; then 2 ranks for steps 5–6 at stage 1, and the same from
    // the same checkpoint at stage 0: both rebuild exactly the state the checkpoint holds, so
    // their curves agree bit for bit. Then 3 ranks unsharded (from the stage-1 run's step 6)
    // against 3 ranks at stage 2 (from the same checkpoint).
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let at = |name: &str, ranks: usize, stage: u8| Job::new(&tmp.path().join(name), &data, ranks, stage);
    let first = at("first", 4, 2);
    first.run(&["--stop-after", "4"]);
    let from = first.checkpoint(4);
    let from = from.to_str().unwrap();
    let two_sharded = at("two-1", 2, 1).with("checkpoint.every_steps=2");
    let two_replicated = at("two-0", 2, 0).with("checkpoint.every_steps=2");
    two_sharded.run(&["--resume", from, "--stop-after", "2"]);
    two_replicated.run(&["--resume", from, "--stop-after", "2"]);
    let (a, b) = (two_sharded.metrics(), two_replicated.metrics());
    assert_eq!(steps(&a), vec![5, 6], "the resumed run continues at step 5");
    assert_same_curve("2 ranks from a 4-rank stage-2 checkpoint: stage 1 vs stage 0", &a, &b);

    let from = two_sharded.checkpoint(6);
    let from = from.to_str().unwrap();
    let three_replicated = at("three-0", 3, 0);
    let three_sharded = at("three-2", 3, 2);
    three_replicated.run(&["--resume", from]);
    three_sharded.run(&["--resume", from]);
    let (c, d) = (three_replicated.metrics(), three_sharded.metrics());
    assert_eq!(steps(&c), vec![7, 8]);
    assert_same_curve("3 ranks from a 2-rank stage-1 checkpoint: stage 0 vs stage 2", &c, &d);
    for line in a.iter().chain(&c) {
        assert!(
            number(line, "loss").is_finite()
                && number(line, "samples_seen") == (GLOBAL_BATCH as f64) * number(line, "step")
        );
    }
}
