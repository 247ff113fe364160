//! The crate's import rules, checked on its own source: dependencies point one way — the
//! simulator and the tokenizers below the datasets, the datasets below the stages, the stages
//! below the loop — and the loop knows no stage by name. (Test code is exempt: a file's part
//! from its first `#[cfg(test)]` on, and whole test files.)

use std::path::{Path, PathBuf};

/// (folder or file under `src/`, imports its non-test code must not contain).
const RULES: &[(&str, &[&str])] = &[
    ("sim", &["crate::data", "crate::model", "crate::stages", "crate::train"]),
    ("tokenize", &["crate::data", "crate::stages", "crate::train"]),
    ("data", &["crate::stages", "crate::train"]),
    ("checkpoint", &["crate::data", "crate::stages", "crate::train"]),
    ("model", &["crate::data", "crate::stages", "crate::train"]),
    ("config.rs", &["crate::data", "crate::stages", "crate::train"]),
    ("metrics.rs", &["crate::stages", "crate::train"]),
    ("stages", &["crate::train"]),
    ("train", &["stages::pretrain", "stages::cofinetune", "stages::vq", "stages::vae"]),
];

fn rust_files(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> =
            std::fs::read_dir(path).expect("readable source dir").filter_map(|e| e.ok().map(|e| e.path())).collect();
        entries.sort();
        for entry in entries {
            rust_files(&entry, out);
        }
    } else if path.extension().is_some_and(|e| e == "rs") {
        out.push(path.to_path_buf());
    }
}

/// `(file, line number, forbidden import)` of every rule broken under `src`.
fn violations(src: &Path) -> Vec<(PathBuf, usize, &'static str)> {
    let mut found = Vec::new();
    for &(place, forbidden) in RULES {
        let mut files = Vec::new();
        rust_files(&src.join(place), &mut files);
        assert!(!files.is_empty(), "no sources under {place}");
        for file in files {
            let name = file.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if name == "tests.rs" || name.ends_with("_tests.rs") {
                continue;
            }
            let text = std::fs::read_to_string(&file).expect("readable source");
            for (i, line) in text.lines().enumerate().take_while(|(_, l)| !l.contains("#[cfg(test)]")) {
                if line.trim_start().starts_with("//") {
                    continue;
                }
                for &f in forbidden {
                    if line.contains(f) {
                        found.push((file.clone(), i + 1, f));
                    }
                }
            }
        }
    }
    found
}

#[test]
fn data_tokenizers_and_the_simulator_never_import_a_stage_or_the_loop() {
    let bad = violations(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"));
    assert!(bad.is_empty(), "imports against the layering: {bad:#?}");
}

#[test]
fn the_check_finds_a_stage_imported_by_the_data_pipeline() {
    let dir = tempfile::tempdir().unwrap();
    for (place, _) in RULES {
        let path = dir.path().join(place);
        let file = if place.ends_with(".rs") { path } else { path.join("mod.rs") };
        std::fs::create_dir_all(file.parent().unwrap()).unwrap();
        std::fs::write(&file, "//! fine\n").unwrap();
    }
    std::fs::write(
        dir.path().join("data/pipeline.rs"),
        "use crate::stages::vae::VaeModel;\n#[cfg(test)]\nuse crate::train;\n",
    )
    .unwrap();
    let bad = violations(dir.path());
    assert_eq!(bad.len(), 1, "{bad:?}");
    assert!(bad[0].0.ends_with("data/pipeline.rs") && bad[0].1 == 1 && bad[0].2 == "crate::stages");
}
