//! The sweep's table: per variant, the policy's held-out sub-scores and PDMS as mean ± sample
//! standard deviation over the seeds, clean and under each corruption (the analogue of the
//! paper's Tables 3 and 5), and the baselines of the same scenes.

use serde::Serialize;

use super::config::Sweep;
use super::{CellResult, ConditionResult};
use crate::sim::pdms::Pdm;

/// Mean and sample standard deviation (n − 1; 0 for one value) of some values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl MeanStd {
    pub fn of(values: &[f64]) -> MeanStd {
        let n = values.len();
        if n == 0 {
            return MeanStd::default();
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = if n > 1 { values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
        MeanStd { mean, std: var.sqrt(), n }
    }

    fn show(&self) -> String {
        if self.n > 1 { format!("{:.3} ± {:.3}", self.mean, self.std) } else { format!("{:.3}", self.mean) }
    }
}

/// One row: a variant's policy (or a baseline) over the cells that finished.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub name: String,
    pub label: String,
    pub seeds: Vec<u64>,
    /// NC, DAC, TTC, C, EP, PDMS on the clean scenes.
    pub clean: [MeanStd; 6],
    /// PDMS under each corruption of the sweep, in its order.
    pub corrupted: Vec<(String, MeanStd)>,
    /// The mean over the corruptions of each seed's PDMS.
    pub corrupted_mean: MeanStd,
}

/// A row from each cell's scores of one planner (`pick`).
fn row(name: &str, label: &str, cells: &[&CellResult], pick: &dyn Fn(&ConditionResult) -> Pdm) -> Row {
    let clean: Vec<[f64; 6]> = cells.iter().map(|c| pick(&c.conditions[0]).fields()).collect();
    let column = |i: usize| MeanStd::of(&clean.iter().map(|f| f[i]).collect::<Vec<_>>());
    let names: Vec<String> =
        cells.first().map(|c| c.conditions[1..].iter().map(|k| k.condition.clone()).collect()).unwrap_or_default();
    let corrupted = names
        .iter()
        .enumerate()
        .map(|(k, n)| {
            (n.clone(), MeanStd::of(&cells.iter().map(|c| pick(&c.conditions[k + 1]).pdms).collect::<Vec<_>>()))
        })
        .collect();
    let per_seed: Vec<f64> = cells
        .iter()
        .filter(|c| c.conditions.len() > 1)
        .map(|c| c.conditions[1..].iter().map(|k| pick(k).pdms).sum::<f64>() / (c.conditions.len() - 1) as f64)
        .collect();
    Row {
        name: name.to_string(),
        label: label.to_string(),
        seeds: cells.iter().map(|c| c.seed).collect(),
        clean: [column(0), column(1), column(2), column(3), column(4), column(5)],
        corrupted,
        corrupted_mean: MeanStd::of(&per_seed),
    }
}

/// One row per variant (its policy), then constant velocity and the reference planner over
/// every cell (the same scenes: their spread is 0 unless the scenes differ).
pub fn aggregate(sweep: &Sweep, results: &[CellResult]) -> Vec<Row> {
    let mut rows: Vec<Row> = sweep
        .file
        .variants
        .iter()
        .map(|v| {
            let cells: Vec<&CellResult> = results.iter().filter(|r| r.variant == v.name).collect();
            row(&v.name, &v.label, &cells, &|c| c.policy)
        })
        .collect();
    let all: Vec<&CellResult> = results.iter().collect();
    rows.push(row("constant_velocity", "straight on at the current speed", &all, &|c| c.constant_velocity));
    rows.push(row("reference", "PDM-Closed-style route follower", &all, &|c| c.reference));
    rows
}

/// The rows as a Markdown table, with the sweep's name and scene count above it.
pub fn markdown(sweep: &Sweep, rows: &[Row]) -> Vec<String> {
    let corruptions: Vec<&str> = sweep.corruptions.iter().map(|(n, _)| n.as_str()).collect();
    let mut header = vec!["variant", "seeds", "NC", "DAC", "TTC", "C", "EP", "**PDMS**"];
    header.extend(corruptions.iter().map(|n| *n));
    if !corruptions.is_empty() {
        header.push("corrupted mean");
    }
    let mut out = vec![
        format!(
            "Sweep {} ({} variants × seeds {:?}; held-out scenes; policy PDMS as mean ± std over seeds)",
            sweep.file.sweep.name,
            sweep.file.variants.len(),
            sweep.file.sweep.seeds
        ),
        String::new(),
        format!("| {} |", header.join(" | ")),
        format!("|{}", "---|".repeat(header.len())),
    ];
    for r in rows {
        let mut cells = vec![
            if r.label.is_empty() { r.name.clone() } else { format!("{} ({})", r.name, r.label) },
            r.seeds.len().to_string(),
        ];
        cells.extend(
            r.clean.iter().enumerate().map(|(i, m)| if i == 5 { format!("**{}**", m.show()) } else { m.show() }),
        );
        cells.extend(r.corrupted.iter().map(|(_, m)| m.show()));
        if !corruptions.is_empty() {
            cells.push(r.corrupted_mean.show());
        }
        out.push(format!("| {} |", cells.join(" | ")));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_standard_deviation() {
        let m = MeanStd::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.mean, 2.5);
        // Σ(x − 2.5)² = 5, / (n − 1) = 5/3.
        assert!((m.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert_eq!(MeanStd::of(&[0.7]).std, 0.0);
        assert_eq!(MeanStd::of(&[]).n, 0);
    }
}
