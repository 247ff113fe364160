//! What the loop reports: a [`StepReport`] per step to its [`TrainObserver`] (the CLI's progress
//! bar, a worker's heartbeats), and rank 0's `metrics.jsonl` (one JSON object per step) with the
//! same numbers as TensorBoard scalars next to it.
//!
//! Every metrics line carries every stage's loss terms (0 for another stage's,
//! [`crate::stages::logged_terms`]), so runs of any stage share one schema and the keys and tags
//! stay those existing runs and tools know.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::ser::SerializeMap;

use crate::metrics::tag;
use crate::stages::logged_terms;
use crate::tfevents::EventWriter;
use crate::{Error, Result};

/// Facts about the run, once set up.
#[derive(Clone, Debug, Serialize)]
pub struct RunInfo {
    pub job: String,
    pub start_step: u64,
    pub total_steps: u64,
    pub parameters: usize,
    pub dataset_samples: usize,
    pub global_batch: usize,
    pub metrics_path: PathBuf,
}

/// What the loop tells its caller (the CLI draws a progress bar from it).
pub trait TrainObserver {
    /// Data preparation progress.
    fn on_data_progress(&mut self, _stage: &str, _done: usize, _total: usize) {}
    /// Training is about to start at `start_step` of `total_steps`.
    fn on_start(&mut self, _info: &RunInfo) {}
    fn on_step(&mut self, _report: &StepReport) {}
    fn on_checkpoint(&mut self, _url: &str, _step: u64) {}
}

/// An observer that ignores everything.
pub struct Silent;
impl TrainObserver for Silent {}

/// One completed optimizer step (one metrics JSONL line).
#[derive(Clone, Debug, PartialEq)]
pub struct StepReport {
    /// Steps completed, 1-based.
    pub step: u64,
    /// The stage's total loss.
    pub loss: f64,
    /// The stage's loss terms by their metrics keys (each a mean over the global batch), in the
    /// stage's order.
    pub terms: Vec<(&'static str, f64)>,
    pub lr: f64,
    pub grad_norm: f64,
    pub tokens_per_s: f64,
    pub step_ms: f64,
    /// Part of the step spent computing (everything but waiting in collectives).
    pub compute_ms: f64,
    /// Part of the step spent waiting for other ranks in collectives.
    pub collective_ms: f64,
    /// Samples consumed after this step.
    pub samples_seen: u64,
    /// Training pause for a checkpoint at this step (copy to host), 0 when none.
    pub checkpoint_pause_ms: f64,
    /// Upload rate of a checkpoint whose save finished during this step (this rank's share),
    /// 0 when none.
    pub checkpoint_upload_mb_per_s: f64,
    /// Bus bandwidth of this step's gradient all-reduce, GB/s (algbw·2(n−1)/n; waits included).
    pub allreduce_busbw_gbps: f64,
    /// Every rank's compute time of this step (forward and backward, before the gradient
    /// exchange), in rank order.
    pub rank_compute_ms: Vec<f64>,
    /// Every rank's compute time over the median rank's, averaged over `cluster.straggler_window`.
    pub straggler_scores: Vec<f64>,
}

impl StepReport {
    /// The value of loss term `key` (0 when the stage has no such term); `"loss"` is the total.
    pub fn term(&self, key: &str) -> f64 {
        if key == "loss" {
            return self.loss;
        }
        self.terms.iter().find(|(k, _)| *k == key).map_or(0.0, |&(_, v)| v)
    }

    /// The TensorBoard tags and values of this step (the JSONL keys, grouped).
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut out = vec![("loss/total".to_string(), self.loss)];
        out.extend(logged_terms().into_iter().map(|key| (tag(key), self.term(key))));
        out.extend(
            [
                ("optim/lr", self.lr),
                ("optim/grad_norm", self.grad_norm),
                ("perf/tokens_per_s", self.tokens_per_s),
                ("perf/step_ms", self.step_ms),
                ("perf/compute_ms", self.compute_ms),
                ("perf/collective_ms", self.collective_ms),
                ("comm/allreduce_busbw_gbps", self.allreduce_busbw_gbps),
                ("checkpoint/pause_ms", self.checkpoint_pause_ms),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v)),
        );
        if self.checkpoint_upload_mb_per_s > 0.0 {
            out.push(("checkpoint/upload_mb_per_s".into(), self.checkpoint_upload_mb_per_s));
        }
        for (r, (&t, &s)) in self.rank_compute_ms.iter().zip(&self.straggler_scores).enumerate() {
            out.push((format!("rank{r}/compute_ms"), t));
            out.push((format!("rank{r}/straggler_score"), s));
        }
        out
    }
}

/// The metrics line: `step`, `loss`, every stage's terms, then the step's figures.
impl Serialize for StepReport {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        let terms = logged_terms();
        let mut map = serializer.serialize_map(Some(terms.len() + 15))?;
        map.serialize_entry("step", &self.step)?;
        map.serialize_entry("loss", &self.loss)?;
        for key in terms {
            map.serialize_entry(key, &self.term(key))?;
        }
        map.serialize_entry("lr", &self.lr)?;
        map.serialize_entry("grad_norm", &self.grad_norm)?;
        map.serialize_entry("tokens_per_s", &self.tokens_per_s)?;
        map.serialize_entry("step_ms", &self.step_ms)?;
        map.serialize_entry("compute_ms", &self.compute_ms)?;
        map.serialize_entry("collective_ms", &self.collective_ms)?;
        map.serialize_entry("samples_seen", &self.samples_seen)?;
        map.serialize_entry("checkpoint_pause_ms", &self.checkpoint_pause_ms)?;
        map.serialize_entry("checkpoint_upload_mb_per_s", &self.checkpoint_upload_mb_per_s)?;
        map.serialize_entry("allreduce_busbw_gbps", &self.allreduce_busbw_gbps)?;
        map.serialize_entry("rank_compute_ms", &self.rank_compute_ms)?;
        map.serialize_entry("straggler_scores", &self.straggler_scores)?;
        map.end()
    }
}

/// Appends one JSON object per step to `metrics.jsonl`, and the same numbers as TensorBoard
/// scalars to an event file next to it.
pub struct MetricsLog {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    events: EventWriter,
}

impl MetricsLog {
    /// Open for a run starting at `start_step`: a fresh run truncates, a resumed run keeps the
    /// lines up to `start_step` so the file stays one consistent curve.
    pub fn open(path: &Path, start_step: u64) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let kept: Vec<String> = if start_step > 0 {
            std::fs::read_to_string(path)
                .unwrap_or_default()
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                        .is_some_and(|s| s <= start_step)
                })
                .map(str::to_string)
                .collect()
        } else {
            Vec::new()
        };
        let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let events = EventWriter::create(path.parent().unwrap_or(Path::new(".")))?;
        let mut log = MetricsLog { file: std::io::BufWriter::new(file), path: path.to_path_buf(), events };
        for line in kept {
            writeln!(log.file, "{line}").map_err(|e| Error::io(&log.path, e))?;
        }
        Ok(log)
    }

    pub fn write(&mut self, report: &StepReport) -> Result<()> {
        let line = serde_json::to_string(report).map_err(|e| Error::Invalid(e.to_string()))?;
        writeln!(self.file, "{line}").map_err(|e| Error::io(&self.path, e))?;
        self.file.flush().map_err(|e| Error::io(&self.path, e))?;
        self.scalars(report.step, &report.scalars())
    }

    /// Scalars outside a step's line (an upload that finished after the last step).
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> Result<()> {
        self.events.scalars(step, values)?;
        self.events.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report() -> StepReport {
        StepReport {
            step: 3,
            loss: 1.5,
            terms: vec![("recon_loss", 0.25), ("quant_loss", 1.25)],
            lr: 1e-3,
            grad_norm: 2.0,
            tokens_per_s: 10.0,
            step_ms: 5.0,
            compute_ms: 4.0,
            collective_ms: 1.0,
            samples_seen: 24,
            checkpoint_pause_ms: 0.0,
            checkpoint_upload_mb_per_s: 0.0,
            allreduce_busbw_gbps: 0.0,
            rank_compute_ms: vec![4.0],
            straggler_scores: vec![1.0],
        }
    }

    #[test]
    fn a_metrics_line_carries_every_stages_terms_in_one_schema() {
        let line = serde_json::to_string(&report()).unwrap();
        assert!(line.starts_with(r#"{"step":3,"loss":1.5,"ce":0.0,"ce_language":0.0,"ce_action":0.0,"ce_vision":0.0,"latent_mse":0.0,"action_loss":0.0,"recon_loss":0.25,"quant_loss":1.25,"kl_loss":0.0,"gan_g_loss":0.0,"gan_d_loss":0.0,"lr":0.001,"#), "{line}");
        let tags: Vec<String> = report().scalars().into_iter().map(|(t, _)| t).collect();
        assert_eq!(
            tags[..13],
            [
                "loss/total",
                "loss/ce",
                "loss/ce_language",
                "loss/ce_action",
                "loss/ce_vision",
                "loss/latent_mse",
                "loss/action",
                "loss/recon",
                "loss/quant",
                "loss/kl",
                "loss/gan_g",
                "loss/gan_d",
                "optim/lr"
            ]
        );
    }
}
