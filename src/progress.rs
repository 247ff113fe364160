//! Progress display: an indicatif bar on a terminal, plain log lines otherwise.

use indicatif::{ProgressBar, ProgressStyle};
use trainer::train::{RunInfo, StepReport, TrainObserver};

/// Shows data preparation and training progress.
pub struct BarObserver {
    data: DataBar,
    bar: Option<ProgressBar>,
    log_every: u64,
}

impl BarObserver {
    pub fn new(log_every: u64) -> Self {
        BarObserver { data: DataBar::default(), bar: None, log_every: log_every.max(1) }
    }

    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish();
        }
    }
}

/// The bar's message: the total, the stage's terms by name, lr, gradient norm, throughput.
fn step_line(r: &StepReport) -> String {
    let terms: Vec<String> = r.terms.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
    format!(
        "loss {:.4} | {} | lr {:.2e} | gn {:.2} | {:.0} tok/s",
        r.loss,
        terms.join(" "),
        r.lr,
        r.grad_norm,
        r.tokens_per_s
    )
}

impl TrainObserver for BarObserver {
    fn on_data_progress(&mut self, stage: &str, done: usize, total: usize) {
        self.data.update(stage, done, total);
    }

    fn on_start(&mut self, info: &RunInfo) {
        self.data.finish();
        tracing::info!(
            job = %info.job,
            parameters = info.parameters,
            samples = info.dataset_samples,
            global_batch = info.global_batch,
            start = info.start_step,
            steps = info.total_steps,
            metrics = %info.metrics_path.display(),
            "training"
        );
        let bar = ProgressBar::new(info.total_steps);
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] step {pos}/{len} {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_position(info.start_step);
        self.bar = Some(bar);
    }

    fn on_step(&mut self, r: &StepReport) {
        let line = step_line(r);
        if let Some(bar) = &self.bar {
            bar.set_position(r.step);
            bar.set_message(line.clone());
            if bar.is_hidden() && (r.step % self.log_every == 0 || r.step == 1) {
                tracing::info!(step = r.step, "{line}");
            }
        }
    }

    fn on_checkpoint(&mut self, url: &str, step: u64) {
        match &self.bar {
            Some(bar) if !bar.is_hidden() => bar.println(format!("checkpoint at step {step}: {url}")),
            _ => tracing::info!(step, checkpoint = url, "checkpoint"),
        }
    }
}

/// One bar per data-preparation stage.
#[derive(Default)]
pub struct DataBar {
    stage: String,
    bar: Option<ProgressBar>,
}

impl DataBar {
    pub fn update(&mut self, stage: &str, done: usize, total: usize) {
        if self.stage != stage {
            self.finish();
            let bar = ProgressBar::new(total as u64);
            bar.set_style(
                ProgressStyle::with_template("{msg:>20} [{bar:30}] {pos}/{len}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            bar.set_message(stage.to_string());
            if bar.is_hidden() {
                tracing::info!("{stage}");
            }
            self.stage = stage.to_string();
            self.bar = Some(bar);
        }
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
        }
    }

    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish();
        }
        self.stage.clear();
    }
}
