//! The co-fine-tuning stage end to end, with real processes and files: a short pre-training run,
//! then the flow and the selection head started from its checkpoint with `--init`, resumed bit
//! for bit, run under `hyworld launch` with 4 worker processes, and `hyworld predict`, `eval`
//! (clean and corrupted) and `viz` on the held-out clips, and `eval`/`viz` of the world model. Runs are tiny (12 clips, 3 held out) because CI has 2 cores.

mod common;
use common::*;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use safetensors::SafeTensors;
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const FT_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-cofinetune.toml");
const CONFIG_4W: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny-cpu-4w.toml");

/// 12 clips, the last 3 held out of both stages.
const DATA: [&str; 2] = ["data.num_clips=12", "data.holdout_clips=3"];

fn hyworld(args: &[String]) -> Output {
    Command::new(BIN)
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .env_remove("HYWORLD_TOKEN")
        .output()
        .unwrap_or_else(|e| panic!("cannot start {BIN}: {e}"))
}

fn ok(args: &[String]) -> String {
    run_ok(BIN, args)
}

fn fails(args: &[String]) -> String {
    let out = hyworld(args);
    assert!(!out.status.success(), "`hyworld {}` should have failed", args.join(" "));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `hyworld <command…>` with the job's dirs under `root`, the shared data, and `extra` sets.
fn args(command: &[&str], root: &Path, data: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = strings(command);
    a.extend(dir_sets(root, data, &[&DATA[..], extra].concat()));
    a
}

/// Pre-train 10 steps; returns the checkpoint directory.
fn pretrain(root: &Path, data: &Path) -> PathBuf {
    ok(&args(&["train"], root, data, &["job.name=pt", "train.steps=10", "checkpoint.every_steps=10"]));
    root.join("ckpt/pt/step-000000010")
}

fn metrics(root: &Path, job: &str) -> Metrics {
    read_metrics(&root.join("runs").join(job).join("metrics.jsonl"))
}

fn mean_of(m: &Metrics, key: &str, range: std::ops::Range<usize>) -> f64 {
    let xs: Vec<f64> = m[range].iter().map(|l| number(l, key)).collect();
    xs.iter().sum::<f64>() / xs.len() as f64
}

fn predict(checkpoint: &Path, out: &Path) -> Value {
    let stdout =
        ok(&strings(&["predict", "--checkpoint", checkpoint.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

#[test]
fn the_flow_head_trains_from_a_pretraining_checkpoint_resumes_bit_for_bit_and_predicts() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let init = pretrain(&tmp.path().join("pt"), &data);
    let init = init.to_str().unwrap();
    let ft = tmp.path().join("ft");
    let schedule = ["job.name=ft", "train.steps=60", "checkpoint.every_steps=30", "train.log_every=1"];
    let stdout =
        ok(&[args(&["train", "--config", FT_CONFIG], &ft, &data, &schedule), strings(&["--init", init])].concat());
    assert!(stdout.contains("Flow head"), "{stdout}");
    let m = metrics(&ft, "ft");
    assert_eq!(m.len(), 60);
    let (first, last) = (mean_of(&m, "action_loss", 0..10), mean_of(&m, "action_loss", 50..60));
    assert!(last < 0.9 * first, "flow loss did not fall: {first:.4} → {last:.4}");
    assert!(m.iter().all(|l| number(l, "ce") == 0.0 && number(l, "latent_mse") > 0.0));
    // λ3 = 0.1: total = action + 0.1 · latent.
    let l = &m[7];
    assert!((number(l, "loss") - number(l, "action_loss") - 0.1 * number(l, "latent_mse")).abs() < 1e-9);

    // Interrupted at 30 and resumed: the same curve, bit for bit.
    let resumed = tmp.path().join("resumed");
    let base =
        [args(&["train", "--config", FT_CONFIG], &resumed, &data, &schedule), strings(&["--init", init])].concat();
    ok(&[base.clone(), strings(&["--stop-after", "30"])].concat());
    ok(&[base, strings(&["--resume", "latest"])].concat());
    assert_same_curve("resumed co-fine-tuning vs uninterrupted", &metrics(&resumed, "ft"), &m);

    // Held-out scenes: one 8 × 3 trajectory each, ADE against the log and the CV baseline.
    let out = tmp.path().join("pred.json");
    let summary = predict(&ft.join("ckpt/ft/step-000000060"), &out);
    let scenes = summary["scenes"].as_u64().unwrap();
    assert!(scenes > 0 && summary["ade_m"].as_f64().unwrap().is_finite(), "{summary}");
    assert!(summary["ade_constant_velocity_m"].as_f64().unwrap() > 0.0, "{summary}");
    let all: Vec<Value> = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(all.len() as u64, scenes);
    assert!(
        all.iter().all(|p| p["predicted"].as_array().unwrap().len() == 24 && p["origin"][0].as_u64().unwrap() >= 9)
    );

    // The tiny config starts the sampler at the noise mean (`flow_start_noise = 0`): the plan
    // does not depend on the noise seed (job.seed); at the recipe's unit noise it does.
    let checkpoint_dir = ft.join("ckpt/ft/step-000000060");
    let plans = |sets: &[&str]| -> Vec<Value> {
        let out = tmp.path().join("pred-seeded.json");
        let mut a =
            strings(&["predict", "--checkpoint", checkpoint_dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        a.extend(sets.iter().flat_map(|kv| ["--set".to_string(), kv.to_string()]));
        ok(&a);
        let all: Vec<Value> = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
        all.iter().map(|p| p["predicted"].clone()).collect()
    };
    assert_eq!(plans(&["job.seed=1"]), plans(&["job.seed=2"]), "zero start noise: one plan per scene");
    let noisy = |seed: &str| plans(&["cofinetune.flow_start_noise=1", seed]);
    assert_ne!(noisy("job.seed=1"), noisy("job.seed=2"), "unit start noise: seeded plans");
    // Eight waypoints determine at most a degree-8 fit.
    let checkpoint_arg = checkpoint_dir.to_str().unwrap();
    let too_high = fails(&strings(&["predict", "--checkpoint", checkpoint_arg, "--set", "cofinetune.plan_degree=9"]));
    assert!(too_high.contains("cofinetune.plan_degree"), "{too_high}");

    // NAVSIM-style scores of the policy and the three baselines, clean and in fog; a picture.
    let checkpoint = ft.join("ckpt/ft/step-000000060");
    let checkpoint = checkpoint.to_str().unwrap();
    for corrupt in [&[][..], &["--corrupt", "fog"][..]] {
        let stdout = ok(&[strings(&["eval", "--checkpoint", checkpoint]), strings(corrupt)].concat());
        let report: Value =
            serde_json::from_str(stdout.lines().last().unwrap()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
        let scores = report["scores"].as_array().unwrap();
        let planners: Vec<&str> = scores.iter().map(|s| s["planner"].as_str().unwrap()).collect();
        assert_eq!(planners, ["policy", "constant_velocity", "reference", "human"]);
        for s in scores {
            assert_eq!(s["scenes"].as_u64(), Some(scenes), "{s}");
            let pdms = s["pdms"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&pdms), "{s}");
        }
        // The reference planner defines EP = 1 and stays on the road.
        assert!((scores[2]["ep"].as_f64().unwrap() - 1.0).abs() < 1e-6, "{}", scores[2]);
        assert_eq!(scores[2]["dac"].as_f64(), Some(1.0), "{}", scores[2]);
    }
    let png = tmp.path().join("scene.png");
    ok(&strings(&["viz", "--checkpoint", checkpoint, "--corrupt", "rain", "--out", png.to_str().unwrap()]));
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");

    // The world model itself: teacher-forced accuracy and latent error on the held-out samples,
    // its open-loop imagined frames against the log's and the copy-the-current-frame baseline.
    let stdout = ok(&strings(&["eval", "--checkpoint", init]));
    let report: Value =
        serde_json::from_str(stdout.lines().last().unwrap()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(report["samples"].as_u64(), Some(scenes), "{report}");
    for m in ["language", "vision", "action"] {
        let a = report["next_token_accuracy"][m].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&a) && report["ce"][m].as_f64().unwrap() > 0.0, "{report}");
    }
    let imagined = &report["imagined"];
    // Four future frames (t + 1 … t + 4 s) per rolled-out scene.
    assert_eq!(imagined["frames"].as_u64(), Some(4 * imagined["scenes"].as_u64().unwrap()), "{report}");
    assert!(imagined["copy_current_frame"]["token_accuracy"].as_f64().unwrap() > 0.0, "{report}");
    let png_height = |p: &Path| {
        let bytes = std::fs::read(p).unwrap();
        assert_eq!(&bytes[..4], b"\x89PNG");
        u32::from_be_bytes(bytes[20..24].try_into().unwrap())
    };
    let with_world = tmp.path().join("world.png");
    ok(&strings(&["viz", "--checkpoint", checkpoint, "--world-model", init, "--out", with_world.to_str().unwrap()]));
    assert!(png_height(&with_world) > png_height(&png), "the frame strip is missing");
    let strip = tmp.path().join("strip.png");
    let stdout = ok(&strings(&["viz", "--checkpoint", init, "--out", strip.to_str().unwrap()]));
    assert!(stdout.contains("imagined tokens equal the log's"), "{stdout}");
    assert!(png_height(&strip) < png_height(&with_world));

    // Wrong starting points are refused with the reason.
    let wrong_shape = fails(
        &[
            args(&["train", "--config", FT_CONFIG], &tmp.path().join("x"), &data, &["model.intermediate_size=100"]),
            strings(&["--init", init]),
        ]
        .concat(),
    );
    assert!(wrong_shape.contains("is not this job's"), "{wrong_shape}");
    let not_cofinetune = fails(
        &[args(&["train", "--config", FT_CONFIG], &tmp.path().join("y"), &data, &[]), strings(&["--resume", init])]
            .concat(),
    );
    assert!(not_cofinetune.contains("--init"), "{not_cofinetune}");
}

#[test]
fn the_selection_head_scores_anchors_in_each_scene_trains_and_picks_an_anchor() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let init = pretrain(&tmp.path().join("pt"), &data);
    let anchors = tmp.path().join("anchors-8.safetensors");
    let anchors_set = format!("cofinetune.anchors_url={}", anchors.display());
    let stdout = ok(&args(&["data", "anchors", "--k", "8"], tmp.path(), &data, &[&anchors_set]));
    assert!(stdout.contains("wrote 8 anchors"), "{stdout}");
    let bytes = std::fs::read(&anchors).unwrap();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let poses = file.tensor("anchors").unwrap();
    assert_eq!(poses.shape(), &[8, 8, 3]);
    let scores = file.tensor("scores").unwrap();
    assert_eq!(&scores.shape()[1..], &[8, 5]);
    let values: Vec<f32> = scores.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    assert!(values.iter().all(|v| (0.0..=1.0).contains(v)));
    // Every sample's scene is scored and the scores tell anchors apart.
    assert!(values.iter().any(|&v| v < 1.0) && values.iter().any(|&v| v == 1.0));

    let ft = tmp.path().join("ft");
    let schedule =
        ["job.name=sel", "train.steps=40", "checkpoint.every_steps=40", "cofinetune.head=selection", &anchors_set];
    ok(&[args(&["train", "--config", FT_CONFIG], &ft, &data, &schedule), strings(&["--init", init.to_str().unwrap()])]
        .concat());
    let m = metrics(&ft, "sel");
    let (first, last) = (mean_of(&m, "action_loss", 0..5), mean_of(&m, "action_loss", 35..40));
    assert!(last < 0.9 * first, "selection KL did not fall: {first:.4} → {last:.4}");

    let out = tmp.path().join("pred.json");
    let summary = predict(&ft.join("ckpt/sel/step-000000040"), &out);
    assert_eq!(summary["head"], "selection");
    let anchor_set: Vec<f32> = poses.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let all: Vec<Value> = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    for p in &all {
        let traj: Vec<f32> = p["predicted"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        assert!(anchor_set.chunks(24).any(|a| a == traj.as_slice()), "the plan is one of the anchors");
    }
}

#[test]
fn the_cofinetune_step_runs_under_the_launcher_as_in_one_process() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let init = pretrain(&tmp.path().join("pt"), &data);
    let init_set = format!("cofinetune.init={}", init.display());
    let stage = ["job.stage=cofinetune", "train.steps=12", "checkpoint.every_steps=6", &init_set];
    let threads = tmp.path().join("threads");
    ok(&args(
        &["train", "--config", CONFIG_4W],
        &threads,
        &data,
        &[&stage[..], &["cluster.collective=local"]].concat(),
    ));
    let launched = tmp.path().join("launched");
    let stdout = ok(&args(&["launch", CONFIG_4W], &launched, &data, &stage));
    assert!(stdout.contains("on 4 workers"), "{stdout}");
    let m = metrics(&launched, "tiny-cpu-4w");
    assert!(m.iter().all(|l| number(l, "action_loss") > 0.0));
    assert_same_curve("4 launched workers vs 4 threads", &m, &metrics(&threads, "tiny-cpu-4w"));
}

/// Co-fine-tuning with every backbone layer recomputed in the backward (the expert's gradient
/// entering each layer through its keys/values) trains exactly as the one-graph backward: the
/// same curve and the same final weights, bit for bit, for both heads.
#[test]
fn layer_checkpointing_keeps_the_cofinetune_curve_and_weights_bit_for_bit() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let init = pretrain(&tmp.path().join("pt"), &data);
    let init = init.to_str().unwrap();
    for head in ["flow", "selection"] {
        let run = |name: &str, extra: &[&str]| {
            let root = tmp.path().join(format!("{head}-{name}"));
            let head_set = format!("cofinetune.head={head:?}");
            let anchors =
                format!("cofinetune.anchors_url={:?}", data.join("anchors.safetensors").display().to_string());
            let sets = [
                &[
                    "job.name=ft",
                    "train.steps=3",
                    "train.grad_accum=2",
                    "checkpoint.every_steps=3",
                    "cofinetune.num_anchors=8",
                    &head_set,
                    &anchors,
                ][..],
                extra,
            ]
            .concat();
            ok(&[args(&["train", "--config", FT_CONFIG], &root, &data, &sets), strings(&["--init", init])].concat());
            (metrics(&root, "ft"), std::fs::read(root.join("ckpt/ft/step-000000003/model.safetensors")).unwrap())
        };
        let (plain, plain_weights) = run("plain", &[]);
        let (recomputed, recomputed_weights) = run("recomputed", &["train.activation_checkpointing=layer"]);
        assert_same_curve(&format!("{head} head, checkpointed"), &plain, &recomputed);
        assert!(plain_weights == recomputed_weights, "{head} head: the final weights differ");
    }
}
