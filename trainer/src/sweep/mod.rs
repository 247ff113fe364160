//! `hyworld sweep`: the paper's ablation as one resumable command. Every (variant, seed) cell
//! pre-trains, co-fine-tunes from that checkpoint and scores the policy on the held-out scenes,
//! clean and corrupted; the cells' results make one table of means ± standard deviations over
//! the seeds (`table`).
//!
//! Resuming is by what is on disk: a cell whose result file exists is not rerun (unless its
//! configs changed, which is refused, naming the cell); a stage whose checkpoint reached its last
//! step is not retrained; a stage that was cut off resumes from its newest checkpoint, so the
//! curve continues bit for bit.

pub mod config;
pub mod table;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

pub use self::config::{Cell, Sweep};
use crate::checkpoint;
use crate::collective::Solo;
use crate::config::JobConfig;
use crate::data::pipeline::ensure_dataset;
use crate::sim::pdms::Pdm;
use crate::stages::cofinetune::policy::{Policy, SceneData};
use crate::storage::Storage;
use crate::train::{CpuBackend, Resume, TrainObserver, TrainOptions};
use crate::{Error, Result};

/// One condition's evaluation: `clean` or a corruption, the planners' scores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConditionResult {
    pub condition: String,
    pub scenes: usize,
    /// Each planner's mean scores over the scenes.
    pub policy: Pdm,
    pub constant_velocity: Pdm,
    pub reference: Pdm,
    pub human: Pdm,
}

/// A finished cell, as `<dir>/cells/<cell>.json` holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub cell: String,
    pub variant: String,
    pub seed: u64,
    pub pretrain_checkpoint: String,
    pub cofinetune_checkpoint: String,
    /// `JobConfig::hash` of the two jobs: a finished cell is only reused for the same configs.
    pub pretrain_config_hash: String,
    pub cofinetune_config_hash: String,
    /// The last logged pre-training terms (the switched-off ones are 0).
    pub pretrain_terms: Vec<(String, f64)>,
    /// Wall seconds of each part in the invocation that ran it (0 when it was done earlier).
    pub pretrain_s: f64,
    pub cofinetune_s: f64,
    pub eval_s: f64,
    /// `clean` first, then the sweep's corruptions in order.
    pub conditions: Vec<ConditionResult>,
}

/// What happened to a cell in this invocation.
#[derive(Clone, Debug, PartialEq)]
pub enum CellOutcome {
    /// Its result file was there: nothing rerun.
    Reused,
    /// Ran now; each stage `Trained`, `Resumed` from step N, or `Done` before.
    Ran { pretrain: StageRun, cofinetune: StageRun },
}

/// How a cell's stage was brought to its last step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StageRun {
    Trained,
    Resumed(u64),
    Done,
}

/// Cell-level progress, for the CLI.
pub trait SweepObserver: TrainObserver {
    fn on_cell(&mut self, _cell: &Cell, _message: &str) {}
}

/// Every cell's result, in the sweep's order, and what this invocation did with each.
pub struct SweepReport {
    pub results: Vec<CellResult>,
    pub outcomes: Vec<(String, CellOutcome)>,
    pub table_path: PathBuf,
    pub table: Vec<String>,
}

/// Run (or finish) the sweep: the dataset once, then every cell not finished yet, then the table
/// (`<dir>/results.md`, `<dir>/results.json`).
pub fn run(sweep: &Sweep, observer: &mut dyn SweepObserver) -> Result<SweepReport> {
    let dir = sweep.dir();
    let cells_dir = dir.join("cells");
    std::fs::create_dir_all(&cells_dir).map_err(|e| Error::io(&cells_dir, e))?;
    // The data is the base config's (its own seed), before any cell's seed could synthesize it.
    let base = JobConfig::from_toml_with_overrides(
        &sweep.pretrain.0,
        &sweep.pretrain.1.display().to_string(),
        &sweep.file.sweep.pretrain_set,
    )?;
    ensure_dataset(&base, &mut |s, d, t| observer.on_data_progress(s, d, t))?;
    let mut results = Vec::new();
    let mut outcomes = Vec::new();
    for cell in sweep.cells() {
        let path = cells_dir.join(format!("{}.json", cell.name));
        let (result, outcome) = match read_cell(&path)? {
            Some(done) => {
                check_reusable(sweep, &cell, &done, &path)?;
                observer.on_cell(&cell, "finished earlier: reused");
                (done, CellOutcome::Reused)
            }
            None => {
                let (result, pretrain, cofinetune) = run_cell(sweep, &cell, observer)?;
                write_atomically(&path, &serde_json::to_vec_pretty(&result).map_err(json_error)?)?;
                observer
                    .on_cell(&cell, &format!("finished: policy PDMS {:.4} clean", result.conditions[0].policy.pdms));
                (result, CellOutcome::Ran { pretrain, cofinetune })
            }
        };
        outcomes.push((cell.name.clone(), outcome));
        results.push(result);
    }
    let rows = table::aggregate(sweep, &results);
    let table = table::markdown(sweep, &rows);
    let table_path = dir.join("results.md");
    write_atomically(&table_path, (table.join("\n") + "\n").as_bytes())?;
    let json = serde_json::json!({ "sweep": sweep.file.sweep.name, "rows": rows, "cells": results });
    write_atomically(&dir.join("results.json"), &serde_json::to_vec_pretty(&json).map_err(json_error)?)?;
    Ok(SweepReport { results, outcomes, table_path, table })
}

/// Pre-train, co-fine-tune and evaluate one cell.
fn run_cell(sweep: &Sweep, cell: &Cell, observer: &mut dyn SweepObserver) -> Result<(CellResult, StageRun, StageRun)> {
    let pretrain_cfg = sweep.pretrain_config(cell)?;
    observer.on_cell(cell, "pre-training");
    let t = Instant::now();
    let (pretrain_url, pretrain_run) = train_stage(&pretrain_cfg, observer)?;
    let pretrain_s = t.elapsed().as_secs_f64();

    let cofinetune_cfg = sweep.cofinetune_config(cell, &pretrain_url)?;
    observer.on_cell(cell, "co-fine-tuning");
    let t = Instant::now();
    let (cofinetune_url, cofinetune_run) = train_stage(&cofinetune_cfg, observer)?;
    let cofinetune_s = t.elapsed().as_secs_f64();

    observer.on_cell(cell, "evaluating");
    let t = Instant::now();
    let conditions = evaluate_policy(sweep, &cofinetune_url, observer)?;
    let result = CellResult {
        cell: cell.name.clone(),
        variant: sweep.file.variants[cell.variant].name.clone(),
        seed: cell.seed,
        pretrain_terms: last_terms(&pretrain_cfg)?,
        pretrain_checkpoint: pretrain_url,
        cofinetune_checkpoint: cofinetune_url,
        pretrain_config_hash: pretrain_cfg.hash(),
        cofinetune_config_hash: cofinetune_cfg.hash(),
        pretrain_s: if pretrain_run == StageRun::Done { 0.0 } else { pretrain_s },
        cofinetune_s: if cofinetune_run == StageRun::Done { 0.0 } else { cofinetune_s },
        eval_s: t.elapsed().as_secs_f64(),
        conditions,
    };
    Ok((result, pretrain_run, cofinetune_run))
}

/// Bring the job of `cfg` to its last step: nothing if its newest checkpoint is there already
/// (with this config), a resume from it if it stopped short, else a fresh run. The last
/// checkpoint's URL.
fn train_stage(cfg: &JobConfig, observer: &mut dyn SweepObserver) -> Result<(String, StageRun)> {
    let base = Storage::open(&cfg.checkpoint.url)?;
    let (resume, run) = match checkpoint::latest_verified(&base, &cfg.job.name)? {
        Some((url, manifest)) => {
            if manifest.step >= cfg.train.steps {
                if manifest.config_hash != cfg.hash() {
                    return Err(changed_config(&url, cfg));
                }
                return Ok((url, StageRun::Done));
            }
            (Some(Resume::Latest), StageRun::Resumed(manifest.step))
        }
        None => (None, StageRun::Trained),
    };
    let opts = TrainOptions { resume, ..Default::default() };
    let summary = crate::train::train::<CpuBackend>(cfg, &opts, &Default::default(), &mut Solo::default(), observer)?;
    let url = summary.last_checkpoint.ok_or_else(|| {
        Error::Invalid(format!(
            "job {}: training ended without a checkpoint to start the next stage from",
            cfg.job.name
        ))
    })?;
    Ok((url, run))
}

/// A finished stage's checkpoint holds another config than the sweep now asks for.
fn changed_config(url: &str, cfg: &JobConfig) -> Error {
    let fields = checkpoint::load(url)
        .and_then(|data| data.job_config(url, &[]))
        .map(|saved| cfg.changed_fields(&saved).join(", "))
        .unwrap_or_else(|e| format!("unreadable: {e}"));
    Error::Invalid(format!(
        "{url} finished job {} with another config than the sweep's now (changed: {fields}); restore the sweep \
         file or delete that job's checkpoints to retrain it",
        cfg.job.name
    ))
}

/// The policy of `url` on the held-out scenes, clean and under each of the sweep's corruptions.
fn evaluate_policy(sweep: &Sweep, url: &str, observer: &mut dyn SweepObserver) -> Result<Vec<ConditionResult>> {
    let policy = Policy::load(url, &[])?;
    let indices = policy.scenes_or_held_out(&[])?;
    let scenes = SceneData::of(&policy)?;
    let conditions = std::iter::once(("clean".to_string(), None))
        .chain(sweep.corruptions.iter().map(|(name, kind)| (name.clone(), Some(*kind))));
    let mut out = Vec::new();
    for (condition, corruption) in conditions {
        let stage = format!("evaluate {condition}");
        let (scores, _) =
            policy.evaluate(&scenes, &indices, corruption, &mut |d, t| observer.on_data_progress(&stage, d, t))?;
        let of = |planner: &str| scores.iter().find(|s| s.planner == planner).map(|s| s.mean);
        let missing = || Error::Invalid(format!("{url}: the evaluation has no score of a planner"));
        out.push(ConditionResult {
            condition,
            scenes: indices.len(),
            policy: of("policy").ok_or_else(missing)?,
            constant_velocity: of("constant_velocity").ok_or_else(missing)?,
            reference: of("reference").ok_or_else(missing)?,
            human: of("human").ok_or_else(missing)?,
        });
    }
    Ok(out)
}

/// The last metrics line's loss terms of the job (what shows which terms were switched off).
fn last_terms(cfg: &JobConfig) -> Result<Vec<(String, f64)>> {
    let path = Path::new(&cfg.job.run_dir).join(&cfg.job.name).join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let last = text.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("{}");
    let value: serde_json::Value =
        serde_json::from_str(last).map_err(|e| Error::format(path.display().to_string(), e.to_string()))?;
    Ok(crate::stages::pretrain::TERMS
        .iter()
        .map(|&k| (k.to_string(), value.get(k).and_then(|v| v.as_f64()).unwrap_or(0.0)))
        .collect())
}

fn read_cell(path: &Path) -> Result<Option<CellResult>> {
    match std::fs::read(path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| Error::format(path.display().to_string(), format!("{e} (delete the file to rerun the cell)"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// A finished cell is reused only if the sweep still asks for the same two jobs.
fn check_reusable(sweep: &Sweep, cell: &Cell, done: &CellResult, path: &Path) -> Result<()> {
    let pretrain = sweep.pretrain_config(cell)?;
    let cofinetune = sweep.cofinetune_config(cell, &done.pretrain_checkpoint)?;
    let expected = sweep.corruptions.len() + 1;
    let stale = if pretrain.hash() != done.pretrain_config_hash {
        Some("its pre-training config")
    } else if cofinetune.hash() != done.cofinetune_config_hash {
        Some("its co-fine-tuning config")
    } else if done.conditions.len() != expected {
        Some("the corruptions it was evaluated under")
    } else {
        None
    };
    match stale {
        Some(what) => Err(Error::Invalid(format!(
            "{}: cell {} finished with another {what} than the sweep asks for now; restore the sweep file, or delete the \
             file (and the cell's checkpoints under {}) to rerun it",
            path.display(),
            cell.name,
            sweep.dir().join("checkpoints").display()
        ))),
        None => Ok(()),
    }
}

/// Write `bytes` to `path` through a temporary file and a rename: a killed sweep leaves either
/// the whole result or none.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

fn json_error(e: serde_json::Error) -> Error {
    Error::Invalid(format!("serialising sweep results: {e}"))
}
