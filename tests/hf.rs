//! Hugging Face interop end to end, with HF's own Python packages on the other side
//! (tests/reference/hf_interop.py): a tokenizer.json trained by `tokenizers` tokenizes the
//! language; a Llama directory (config.json from `transformers`, three shards in f32/bf16/f16,
//! a bigger, differently ordered vocabulary and its map) starts pre-training at exactly the loss
//! the numpy reference computes from the same files; `export` is read back by
//! `transformers.AutoConfig` and `safetensors` bit for bit, and starting from the export gives
//! the same first step as starting from the checkpoint; broken directories are refused by name.

mod common;
use common::*;

use std::path::{Path, PathBuf};
use std::process::Command;

use safetensors::SafeTensors;
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_hyworld");
const MANIFEST_DIR: &str = env!("CARGO_MANIFEST_DIR");
const VENV: &str = "/var/tmp/hyworld-venv";

fn python() -> String {
    std::env::var("HYWORLD_PYTHON").unwrap_or_else(|_| format!("{VENV}/bin/python"))
}

fn script(name: &str) -> String {
    Path::new(MANIFEST_DIR).join("tests/reference").join(name).display().to_string()
}

/// Run a reference script; its last JSON line.
fn py(script_name: &str, args: &[String]) -> Value {
    let out = Command::new(python())
        .arg(script(script_name))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (HYWORLD_PYTHON, or ops/test.sh sets up {VENV}): {e}", python()));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{script_name} {} failed:\n{stdout}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    let line =
        stdout.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no JSON from {script_name}"));
    serde_json::from_str(line).unwrap()
}

fn hyworld_fails(args: &[String]) -> String {
    let out = Command::new(BIN).args(args).env("RUST_BACKTRACE", "0").output().unwrap();
    assert!(!out.status.success(), "`hyworld {}` succeeded", args.join(" "));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

/// A tiny job's flags: data under `data`, runs and checkpoints under `root`, the HF tokenizer.
struct Job {
    sets: Vec<String>,
    root: PathBuf,
    /// `hyworld config print` of the job, run once.
    printed: std::cell::OnceCell<String>,
}

impl Job {
    fn new(root: &Path, data: &Path, tokenizer: &Path, language_vocab: u64, name: &str) -> Job {
        let sets = dir_sets(
            root,
            data,
            &[
                &format!("job.name={name}"),
                &format!("tokens.language_tokenizer={}", tokenizer.display()),
                &format!("tokens.language_vocab={language_vocab}"),
                "train.steps=1",
                "checkpoint.every_steps=1",
                // BPE pieces of the command texts outnumber the word list's words.
                "data.seq_len=320",
            ],
        );
        Job { sets, root: root.to_path_buf(), printed: Default::default() }
    }

    fn args(&self, command: &[&str], extra: &[String]) -> Vec<String> {
        [strings(command), self.sets.clone(), extra.to_vec()].concat()
    }

    fn metrics(&self, name: &str) -> Metrics {
        read_metrics(&self.root.join("runs").join(name).join("metrics.jsonl"))
    }

    fn checkpoint(&self, name: &str) -> PathBuf {
        self.root.join("ckpt").join(name).join("step-000000001")
    }

    /// `flag value` pairs with the values of this job's effective config.
    fn flags(&self, pairs: &[(&str, &str)]) -> Vec<String> {
        pairs.iter().flat_map(|(flag, key)| [flag.to_string(), self.config_value(key).to_string()]).collect()
    }

    fn config_value(&self, key: &str) -> u64 {
        let stdout = self.printed.get_or_init(|| run_ok(BIN, &self.args(&["config", "print"], &[])));
        let (section, field) = key.split_once('.').unwrap();
        if section == "derived" {
            let line = stdout.lines().find(|l| l.starts_with("# derived:")).unwrap();
            let part = line.split([',', ':']).find(|p| p.trim().starts_with(field)).unwrap();
            return part.split('=').nth(1).unwrap().trim().parse().unwrap();
        }
        let value: toml::Table = toml::from_str(stdout).unwrap();
        value[section][field].as_integer().unwrap() as u64
    }
}

/// The reference scripts' flags for the model's shape (all but the MLP width, which the tests
/// vary) and for the vocabulary ranges, with the config keys they come from.
const MODEL_FLAGS: &[(&str, &str)] = &[
    ("--hidden", "model.hidden_size"),
    ("--layers", "model.num_hidden_layers"),
    ("--heads", "model.num_attention_heads"),
    ("--kv", "model.num_key_value_heads"),
    ("--latent-dim", "derived.latent_dim"),
    ("--latent-hidden", "model.latent_hidden_size"),
];
const VOCAB_FLAGS: &[(&str, &str)] = &[
    ("--specials", "tokens.specials"),
    ("--language", "tokens.language_vocab"),
    ("--visual", "tokens.visual_codebook"),
    ("--action", "tokens.action_vocab"),
];

fn f32s(bytes: &[u8], name: &str) -> (Vec<usize>, Vec<f32>) {
    let file = SafeTensors::deserialize(bytes).unwrap();
    let t = file.tensor(name).unwrap();
    (t.shape().to_vec(), t.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

#[test]
fn an_hf_llama_directory_starts_pretraining_at_the_reference_loss_and_exports_back_bit_for_bit() {
    let tmp = tempdir();
    let t = tmp.path();
    let tokenizer = t.join("tokenizer.json");
    let tok = py("hf_interop.py", &strings(&["tokenizer", "--out", &path(&tokenizer), "--vocab-size", "300"]));
    let language = tok["vocab_size"].as_u64().unwrap();
    let data = t.join("data");
    let job = Job::new(&t.join("a"), &data, &tokenizer, language, "from-hf");

    // The HF directory, shaped like the job's model, with a bigger vocabulary in another order.
    let hf = t.join("hf");
    let made = py(
        "hf_interop.py",
        &[
            strings(&["make", "--out", &path(&hf)]),
            job.flags(MODEL_FLAGS),
            job.flags(&[("--inter", "model.intermediate_size")]),
            job.flags(VOCAB_FLAGS),
            strings(&["--extra", "37", "--seed", "1"]),
        ]
        .concat(),
    );
    let vocab_map = hf.join("vocab_map.json");
    let init =
        [strings(&["--init", &path(&hf), "--set"]), vec![format!("init.vocab_map={}", vocab_map.display())]].concat();
    run_ok(BIN, &job.args(&["train"], &init));
    let first = &job.metrics("from-hf")[0];

    // The same first batch through the numpy reference, reading the HF files itself.
    let batch = t.join("batch.safetensors");
    run_ok(BIN, &job.args(&["debug", "dump-batch"], &strings(&["--out", &path(&batch)])));
    let mut args = strings(&["--hf-dir", &path(&hf), "--vocab-map", &path(&vocab_map), "--batch", &path(&batch)]);
    args.extend(job.flags(VOCAB_FLAGS));
    args.extend(strings(&["--lambda-latent", "0.1"]));
    let reference = py("world_model_numpy.py", &args);
    for (ours, theirs) in [
        ("loss", "total"),
        ("ce", "ce"),
        ("ce_language", "ce_language"),
        ("ce_vision", "ce_vision"),
        ("latent_mse", "latent_mse"),
    ] {
        let (a, b) = (number(first, ours), reference[theirs].as_f64().unwrap());
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1e-12), "{ours}: hyworld {a} vs numpy {b}");
    }
    // The language tokens are the HF tokenizer's: ids past the 32 words the word list has.
    let bytes = std::fs::read(&batch).unwrap();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let ids: Vec<i32> = file
        .tensor("input_ids")
        .unwrap()
        .data()
        .chunks(4)
        .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let specials = job.config_value("tokens.specials") as i32;
    assert!(
        ids.iter().any(|&i| i >= specials + 32 && i < specials + language as i32),
        "no BPE language id in the batch"
    );
    assert_eq!(made["source_vocab_size"].as_u64().unwrap(), job.config_value("derived.vocab_size") + 37);

    // Export: several shards, read back by transformers and safetensors, every tensor equal.
    let checkpoint = job.checkpoint("from-hf");
    let exported = t.join("export");
    let stdout = run_ok(
        BIN,
        &strings(&["export", "--checkpoint", &path(&checkpoint), "--out", &path(&exported), "--max-shard-mib", "0.1"]),
    );
    assert!(stdout.contains("exported"), "{stdout}");
    let check = py(
        "hf_interop.py",
        &strings(&[
            "check-export",
            "--dir",
            &path(&exported),
            "--model",
            &path(&checkpoint.join("model.safetensors")),
            "--tokenizer",
            &path(&tokenizer),
        ]),
    );
    assert_eq!(check["model_type"], "llama");
    assert!(check["files"].as_u64().unwrap() >= 3, "{check}");

    // Export → --init gives the first step that --init of the checkpoint itself gives.
    let via_export = Job::new(&t.join("b"), &data, &tokenizer, language, "via-export");
    run_ok(BIN, &via_export.args(&["train"], &strings(&["--init", &path(&exported)])));
    let via_checkpoint = Job::new(&t.join("c"), &data, &tokenizer, language, "via-checkpoint");
    run_ok(BIN, &via_checkpoint.args(&["train"], &strings(&["--init", &path(&checkpoint)])));
    assert_same_curve(
        "export round trip",
        &via_export.metrics("via-export"),
        &via_checkpoint.metrics("via-checkpoint"),
    );

    // In source order the rows go back to the source ids the map took them from.
    let source_order = t.join("export-source");
    run_ok(
        BIN,
        &strings(&["export", "--checkpoint", &path(&checkpoint), "--out", &path(&source_order), "--vocab", "source"]),
    );
    let index: Value =
        serde_json::from_slice(&std::fs::read(source_order.join("model.safetensors.index.json")).unwrap()).unwrap();
    let embed_file = index["weight_map"]["model.embed_tokens.weight"].as_str().unwrap();
    let (shape, rows) = f32s(&std::fs::read(source_order.join(embed_file)).unwrap(), "model.embed_tokens.weight");
    let (our_shape, our_rows) =
        f32s(&std::fs::read(checkpoint.join("model.safetensors")).unwrap(), "model.embed_tokens.weight");
    let d = our_shape[1];
    assert_eq!(shape, vec![made["source_vocab_size"].as_u64().unwrap() as usize, d]);
    let map: Value = serde_json::from_slice(&std::fs::read(&vocab_map).unwrap()).unwrap();
    let language_span = map["spans"].as_array().unwrap().iter().find(|s| s["range"] == "language").unwrap();
    let source_start = language_span["source_start"].as_u64().unwrap() as usize;
    let ours = specials as usize;
    assert_eq!(&rows[source_start * d..(source_start + 1) * d], &our_rows[ours * d..(ours + 1) * d]);

    // A resumed run takes its weights from its checkpoint: the starting weights are not read
    // again (their shards may be gone by then).
    for i in 1..=3 {
        std::fs::remove_file(hf.join(format!("model-{i:05}-of-00003.safetensors"))).unwrap();
    }
    let resumed = run_ok(
        BIN,
        &job.args(&["train"], &[init, strings(&["--resume", "latest", "--set", "train.steps=2"])].concat()),
    );
    assert!(resumed.contains("trained steps 2..2"), "{resumed}");
}

#[test]
fn broken_hf_directories_are_refused_naming_the_file_the_tensor_or_the_field() {
    let tmp = tempdir();
    let t = tmp.path();
    let tokenizer = t.join("tokenizer.json");
    let tok = py("hf_interop.py", &strings(&["tokenizer", "--out", &path(&tokenizer), "--vocab-size", "300"]));
    let language = tok["vocab_size"].as_u64().unwrap();
    let job = Job::new(&t.join("a"), &t.join("data"), &tokenizer, language, "bad");
    let make = |dir: &Path, inter: u64| {
        let extra = strings(&["--inter", &inter.to_string(), "--extra", "5", "--seed", "2"]);
        let make = strings(&["make", "--out", &path(dir)]);
        py("hf_interop.py", &[make, job.flags(MODEL_FLAGS), job.flags(VOCAB_FLAGS), extra].concat());
    };
    let init = |dir: &Path| {
        [
            strings(&["--init", &path(dir), "--set"]),
            vec![format!("init.vocab_map={}", dir.join("vocab_map.json").display())],
        ]
        .concat()
    };
    let inter = job.config_value("model.intermediate_size");

    // A shard the index lists is gone.
    let missing = t.join("missing");
    make(&missing, inter);
    std::fs::remove_file(missing.join("model-00002-of-00003.safetensors")).unwrap();
    let e = hyworld_fails(&job.args(&["train"], &init(&missing)));
    assert!(e.contains("model-00002-of-00003.safetensors") && e.contains("not there"), "{e}");

    // config.json says one width, the tensors have another.
    let shape = t.join("shape");
    make(&shape, inter + 8);
    let config_path = shape.join("config.json");
    let mut config: Value = serde_json::from_slice(&std::fs::read(&config_path).unwrap()).unwrap();
    config["intermediate_size"] = inter.into();
    std::fs::write(&config_path, config.to_string()).unwrap();
    let e = hyworld_fails(&job.args(&["train"], &init(&shape)));
    assert!(e.contains("model-0000") && e.contains("mlp.") && e.contains(&format!("{}", inter + 8)), "{e}");

    // The job's [model] differs from config.json.
    let good = t.join("good");
    make(&good, inter);
    let e = hyworld_fails(
        &job.args(&["train"], &[init(&good), strings(&["--set", "model.intermediate_size=96"])].concat()),
    );
    assert!(
        e.contains("config.json")
            && e.contains("`intermediate_size` is")
            && e.contains("model.intermediate_size is 96"),
        "{e}"
    );

    // A bigger vocabulary without a map.
    let e = hyworld_fails(&job.args(&["train"], &strings(&["--init", &path(&good)])));
    assert!(e.contains("vocab_size") && e.contains("init.vocab_map"), "{e}");

    // Data tokenized by the tokenizer.json is refused by a job naming the word list.
    let e = hyworld_fails(&job.args(&["train"], &strings(&["--set", "tokens.language_tokenizer=words"])));
    assert!(e.contains("tokens.language_tokenizer") && e.contains("another tokenizer.json"), "{e}");
}
