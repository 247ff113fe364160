//! The `vae` stage end to end with real processes and files: train the video VAE on the tiny
//! world's future clips (the GAN switching on mid-run), resume it bit for bit, score it on the
//! held-out clips (`hyworld eval`), re-tokenize the dataset with its z2
//! (`hyworld data tokenize --vae`), and pre-train on those shards.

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

const STAGE: &[&str] = &[
    "job.name=vae",
    "job.stage=vae",
    "vae.channels=4",
    "vae.temporal_channels=8",
    "vae.text_dim=8",
    "vae.disc_channels=4",
    "vae.gan_start_step=20",
    "train.steps=40",
    "train.micro_batch=2",
    "train.log_every=1",
    "optim.lr=0.003",
    "optim.warmup_steps=5",
    "checkpoint.every_steps=40",
];

/// The VAE's own report keys, compared bit for bit on top of the common ones.
const VAE_KEYS: &[&str] = &["recon_loss", "kl_loss", "gan_g_loss", "gan_d_loss"];

#[test]
fn the_vae_stage_learns_to_reconstruct_resumes_bit_for_bit_and_its_z2_feeds_pretraining() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let root = tmp.path().join("vae");
    let stdout = ok(&args(&["train"], &root, &data, STAGE));
    assert!(stdout.contains("recon L1"), "{stdout}");
    let m = read_metrics(&root.join("runs/vae/metrics.jsonl"));
    assert_eq!(m.len(), 40);
    let mean =
        |r: std::ops::Range<usize>| m[r.clone()].iter().map(|l| number(l, "recon_loss")).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(0..5), mean(35..40));
    assert!(last < 0.8 * first, "reconstruction did not improve: {first:.4} → {last:.4}");
    for (i, l) in m.iter().enumerate() {
        assert!(number(l, "kl_loss") > 0.0 && number(l, "ce") == 0.0, "step {}: {l:?}", i + 1);
        // The GAN terms are off for the first vae.gan_start_step steps, on after.
        let gan = number(l, "gan_d_loss");
        assert_eq!(gan != 0.0, i >= 20, "step {}: gan_d_loss {gan}", i + 1);
    }

    // Interrupted before the GAN starts, resumed past it: the same curve, bit for bit.
    let resumed = tmp.path().join("resumed");
    let base = args(&["train"], &resumed, &data, STAGE);
    ok(&[base.clone(), strings(&["--stop-after", "15"])].concat());
    ok(&[base, strings(&["--resume", "latest"])].concat());
    let r = read_metrics(&resumed.join("runs/vae/metrics.jsonl"));
    assert_same_curve("resumed vae vs uninterrupted", &r, &m);
    for (a, b) in r.iter().zip(&m) {
        for key in VAE_KEYS {
            assert_eq!(number(a, key).to_bits(), number(b, key).to_bits(), "step {} {key}", number(a, "step"));
        }
    }

    // Held-out clips: reconstruction PSNR through the z2 posterior mean.
    let checkpoint = root.join("ckpt/vae/step-000000040");
    let checkpoint = checkpoint.to_str().unwrap();
    let report: Value = serde_json::from_str(
        ok(&strings(&["eval", "--checkpoint", checkpoint])).lines().last().unwrap_or_default().trim(),
    )
    .unwrap();
    let vae = &report["vae"];
    assert!(vae["frames"].as_u64().unwrap() > 0, "{report}");
    assert!(vae["psnr_db"].as_f64().unwrap() > 10.0, "{report}");
    assert!(vae["interim_z2_psnr_db"].as_f64().unwrap() > 0.0, "{report}");

    // Re-tokenize with the VAE's z2 and pre-train on it.
    let tokens = tmp.path().join("tokens-vae");
    let url = format!("data.url={}", tokens.display());
    let stdout = ok(&[args(&["data", "tokenize"], &root, &data, &[&url]), strings(&["--vae", checkpoint])].concat());
    assert!(stdout.contains("wrote"), "{stdout}");
    let index: Value = serde_json::from_slice(&std::fs::read(tokens.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["latent_file"], "video_vae.safetensors");
    assert_eq!(index["latent_shape"], serde_json::json!([4, 2, 4, 8]));
    assert!(tokens.join("video_vae.safetensors").exists());
    ok(&args(
        &["train"],
        &tmp.path().join("pt"),
        &data,
        &[&url, "job.name=pt", "train.steps=3", "checkpoint.every_steps=3"],
    ));
    let pt = read_metrics(&tmp.path().join("pt/runs/pt/metrics.jsonl"));
    assert!(pt.iter().all(|l| number(l, "latent_mse").is_finite() && number(l, "latent_mse") > 0.0));
}
