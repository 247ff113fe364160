//! The `vq` stage end to end with real processes and files: train the learned image tokenizer
//! on the tiny world's frames, score it on the held-out clips (`hyworld eval`), re-tokenize the
//! dataset with it (`hyworld data tokenize --vq`), and pre-train on those tokens.

mod common;
use common::*;

use std::path::Path;

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");

fn ok(args: &[String]) -> String {
    run_ok(BIN, args)
}

fn args(command: &[&str], root: &Path, data: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = strings(command);
    a.extend(dir_sets(root, data, &[&["data.num_clips=12", "data.holdout_clips=3"][..], extra].concat()));
    a
}

#[test]
fn the_vq_stage_learns_a_tokenizer_that_reconstructs_held_out_frames_and_tokenizes_the_dataset() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let root = tmp.path().join("vq");
    let stage = [
        "job.name=vq",
        "job.stage=vq",
        "vq.channels=8",
        "train.steps=60",
        "train.log_every=1",
        "optim.lr=0.003",
        "checkpoint.every_steps=60",
    ];
    let stdout = ok(&args(&["train"], &root, &data, &stage));
    assert!(stdout.contains("recon L1"), "{stdout}");
    let m = read_metrics(&root.join("runs/vq/metrics.jsonl"));
    let mean =
        |r: std::ops::Range<usize>| m[r.clone()].iter().map(|l| number(l, "recon_loss")).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(0..5), mean(55..60));
    assert!(last < 0.7 * first, "reconstruction did not improve: {first:.4} → {last:.4}");
    assert!(
        m.iter()
            .all(|l| number(l, "quant_loss").is_finite() && number(l, "quant_loss") != 0.0 && number(l, "ce") == 0.0)
    );

    // Held-out frames: reconstruction PSNR and how much of the codebook is in use.
    let checkpoint = root.join("ckpt/vq/step-000000060");
    let checkpoint = checkpoint.to_str().unwrap();
    let report: Value = serde_json::from_str(ok(&strings(&["eval", "--checkpoint", checkpoint])).trim()).unwrap();
    let vq = &report["vq"];
    assert!(vq["frames"].as_u64().unwrap() > 0, "{report}");
    assert!(vq["psnr_db"].as_f64().unwrap() > 15.0, "{report}");
    assert!(vq["codebook_usage"].as_f64().unwrap() > 0.5, "{report}");

    // Re-tokenize with the learned tokenizer and pre-train on it.
    let tokens = tmp.path().join("tokens-vq");
    let url = format!("data.url={}", tokens.display());
    let stdout = ok(&[args(&["data", "tokenize"], &root, &data, &[&url]), strings(&["--vq", checkpoint])].concat());
    assert!(stdout.contains("wrote"), "{stdout}");
    let index: Value = serde_json::from_slice(&std::fs::read(tokens.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["vq_codebook_file"], "vqgan.safetensors");
    assert!(tokens.join("vqgan.safetensors").exists());
    ok(&args(
        &["train"],
        &tmp.path().join("pt"),
        &data,
        &[&url, "job.name=pt", "train.steps=3", "checkpoint.every_steps=3"],
    ));
}
