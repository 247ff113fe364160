//! `hyworld plot`: PNG curves from one or more runs' `metrics.jsonl` — the loss terms on a log
//! axis, the learning rate, and throughput — with runs overlaid for comparison (an ablation).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use serde_json::Value;

/// Loss terms drawn in the first panel.
const TERMS: &[&str] = &["loss", "ce_language", "ce_action", "ce_vision", "latent_mse", "action_loss"];

/// One run: its label and (step, metrics line) pairs.
struct Run {
    label: String,
    lines: Vec<(f64, Value)>,
}

fn read_run(path: &Path) -> Result<Run> {
    let file = if path.is_dir() {
        // A run dir (`runs/<job>`) or its parent with one job in it.
        let direct = path.join("metrics.jsonl");
        if direct.exists() {
            direct
        } else {
            bail!("{}: no metrics.jsonl (give a run directory such as runs/<job>)", path.display())
        }
    } else {
        path.to_path_buf()
    };
    let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let lines: Vec<(f64, Value)> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|v| v["step"].as_f64().map(|s| (s, v)))
        .collect();
    if lines.is_empty() {
        bail!("{}: no metrics lines", file.display());
    }
    let label = file
        .parent()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| file.display().to_string());
    Ok(Run { label, lines })
}

/// A TrueType font for the labels: `HYWORLD_FONT`, else a common system font.
fn load_font() -> Result<&'static [u8]> {
    let candidates: Vec<PathBuf> = std::env::var_os("HYWORLD_FONT")
        .map(PathBuf::from)
        .into_iter()
        .chain(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
                "/System/Library/Fonts/Supplemental/Arial.ttf",
            ]
            .map(PathBuf::from),
        )
        .collect();
    for path in &candidates {
        if let Ok(bytes) = std::fs::read(path) {
            return Ok(Box::leak(bytes.into_boxed_slice()));
        }
    }
    bail!("no TrueType font found for the plot labels (tried {candidates:?}); set HYWORLD_FONT=path/to/font.ttf")
}

/// Make the label font available to plotters as "sans-serif".
pub fn register_font() -> Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, load_font()?)
        .map_err(|_| anyhow::anyhow!("the font file is not a usable TrueType font"))
}

/// What was drawn.
pub struct Drawn {
    pub series: usize,
    pub runs: usize,
}

fn series_of(run: &Run, key: &str) -> Vec<(f64, f64)> {
    run.lines.iter().filter_map(|(s, v)| v[key].as_f64().map(|y| (*s, y))).collect()
}

pub fn plot(inputs: &[PathBuf], out: &Path) -> Result<Drawn> {
    if inputs.is_empty() {
        bail!("give at least one run directory (runs/<job>) or metrics.jsonl");
    }
    let runs = inputs.iter().map(|p| read_run(p)).collect::<Result<Vec<_>>>()?;
    register_font()?;
    let root = BitMapBackend::new(out, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_by_breakpoints([] as [u32; 0], [520, 760]);
    let max_step = runs.iter().flat_map(|r| r.lines.iter().map(|(s, _)| *s)).fold(1.0, f64::max);
    let palette = |i: usize| Palette99::pick(i).to_rgba();
    let mut series = 0;

    // Loss terms, log axis.
    let (lo, hi) = runs
        .iter()
        .flat_map(|r| TERMS.iter().flat_map(move |t| series_of(r, t)))
        .map(|(_, y)| y)
        .filter(|y| *y > 0.0 && y.is_finite())
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), y| (lo.min(y), hi.max(y)));
    if !lo.is_finite() {
        bail!("no positive loss values to draw");
    }
    let mut chart = ChartBuilder::on(&panels[0])
        .caption("loss terms (log scale)", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..max_step, (lo * 0.8..hi * 1.25).log_scale())?;
    chart.configure_mesh().x_desc("step").draw()?;
    for (ri, run) in runs.iter().enumerate() {
        for (ti, term) in TERMS.iter().enumerate() {
            let points: Vec<(f64, f64)> = series_of(run, term).into_iter().filter(|(_, y)| *y > 0.0).collect();
            if points.is_empty() {
                continue;
            }
            let color = palette(ti + ri * TERMS.len());
            let label = if runs.len() > 1 { format!("{}: {term}", run.label) } else { term.to_string() };
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            series += 1;
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;

    // Learning rate and throughput, one series per run each.
    for (panel, key, caption) in [(&panels[1], "lr", "learning rate"), (&panels[2], "tokens_per_s", "tokens/s")] {
        let hi = runs.iter().flat_map(|r| series_of(r, key)).map(|(_, y)| y).fold(0.0f64, f64::max).max(1e-12);
        let mut chart = ChartBuilder::on(panel)
            .caption(caption, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..max_step, 0.0..hi * 1.1)?;
        chart.configure_mesh().x_desc("step").draw()?;
        for (ri, run) in runs.iter().enumerate() {
            let color = palette(ri);
            chart
                .draw_series(LineSeries::new(series_of(run, key), color.stroke_width(2)))?
                .label(run.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            series += 1;
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    }
    root.present().with_context(|| format!("writing {}", out.display()))?;
    Ok(Drawn { series, runs: runs.len() })
}
