//! `hyworld viz`: one scene as a PNG, like the paper's qualitative figures — the front camera
//! the policy saw (corrupted if asked), the same frame decoded from its VQ tokens, and a
//! bird's-eye view of the road, the other vehicles at t = 0 and the trajectories of the log, the
//! policy and the baselines over 4 s. With a pre-trained world model (`--world-model`, or as the
//! checkpoint itself), a strip of the frames t … t + 4 s: the log's camera, its tokens decoded, and
//! the frames the world model imagines from the history and the logged actions, decoded through
//! the same image tokenizer.

use std::path::Path;

use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use trainer::config::Stage;
use trainer::sim::clip::Clip;
use trainer::sim::scene::scene_at;
use trainer::stages::cofinetune::eval::{PLANNERS, corrupted_clip};
use trainer::stages::cofinetune::policy::{Policy, SceneData};
use trainer::stages::pretrain::WorldModelRun;
use trainer::stages::pretrain::imagine::ImaginedFrames;
use trainer::tokenize::frames::FrameTokenizer;

/// Pixels per camera pixel in the picture.
const SCALE: u32 = 6;
/// Pixels per camera pixel in the frame strip.
const STRIP_SCALE: u32 = 3;

pub fn draw(
    checkpoint: &str,
    world_model: Option<&str>,
    scene: Option<usize>,
    corrupt: Option<&str>,
    overrides: &[String],
    out: &Path,
) -> Result<()> {
    let loaded = trainer::checkpoint::load(checkpoint)?;
    if loaded.stage(checkpoint)? != Stage::Cofinetune {
        if world_model.is_some() {
            bail!("--world-model goes with a co-fine-tuned --checkpoint; {checkpoint} is not one");
        }
        return draw_world_model_only(
            &WorldModelRun::from_checkpoint(&loaded, checkpoint, overrides)?,
            checkpoint,
            scene,
            out,
        );
    }
    let policy = Policy::from_checkpoint(&loaded, checkpoint, overrides)?;
    let index = match scene {
        Some(i) => i,
        None => *policy.scenes_or_held_out(&[])?.first().context("no held-out scenes: pass --scene I")?,
    };
    let data = SceneData::of(&policy)?;
    let corruption = corrupt.map(str::parse).transpose()?;
    let mut bar = crate::progress::DataBar::default();
    let (scores, scenes) =
        policy.evaluate(&data, &[index], corruption, &mut |d, t| bar.update("evaluate scenes", d, t))?;
    bar.finish();
    let Some(eval) = scenes.first() else { bail!("scene {index} was not evaluated") };
    let (ci, k) = (eval.origin.0 as usize, eval.origin.1 as usize);
    let clip = match corruption {
        Some(kind) => corrupted_clip(policy.cfg.job.seed, &data.clips[ci], ci, kind),
        None => data.clips[ci].clone(),
    };
    let geometry = scene_at(&clip, k, policy.objective.dims.action_steps)?;
    let (h, w) = (clip.height, clip.width);
    let camera = clip.frame(k).to_vec();
    let decoded = data.images.decode(&data.images.codes(&camera, h, w)?, h, w);

    let imagined = match world_model {
        Some(url) => {
            let run = WorldModelRun::from_checkpoint(&trainer::checkpoint::load(url)?, url, &[])?;
            if run.cfg.data.url != policy.cfg.data.url {
                bail!("--world-model {url} trained on {}, the policy on {}", run.cfg.data.url, policy.cfg.data.url);
            }
            Some(run.imagine(index)?)
        }
        None => None,
    };

    crate::plot::register_font()?;
    let (cam_w, cam_h) = (w as u32 * SCALE, h as u32 * SCALE);
    let top_h = (2 * cam_h + 80).max(640);
    let strip_h = if imagined.is_some() { strip_height(h) } else { 0 };
    let root = BitMapBackend::new(out, (cam_w + 760, top_h + strip_h)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(top_h);
    if let Some(f) = &imagined {
        draw_strip(&bottom, f, &data.images, Some(&data.clips[ci]), frames_per_chunk(&policy.cfg), h, w)?;
    }
    let (left, right) = top.split_horizontally(cam_w + 20);
    let title = format!("clip {ci} frame {k}{}", corrupt.map(|c| format!(" ({c})")).unwrap_or_default());
    left.draw(&Text::new(title, (10, 8), ("sans-serif", 18)))?;
    for (panel, (image, label)) in [(&camera, "front camera"), (&decoded, "its VQ tokens, decoded")].iter().enumerate()
    {
        let top = 36 + panel as i32 * (cam_h as i32 + 30);
        left.draw(&Text::new(label.to_string(), (10, top - 2), ("sans-serif", 14)))?;
        draw_image(&left, image, h, w, (10, top + 16), SCALE)?;
    }

    // Bird's-eye view: x forward (up the picture), y to the left.
    let pdms: Vec<String> = PLANNERS.iter().zip(&eval.pdms).map(|(p, s)| format!("{p} {s:.2}")).collect();
    let (ahead, side) = view_extent(&eval.plans);
    let mut chart = ChartBuilder::on(&right)
        .caption(format!("bird's-eye view, PDMS: {}", pdms.join(", ")), ("sans-serif", 15))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(side..-side, -10.0f64..ahead)?;
    chart.configure_mesh().x_desc("y (m, left)").y_desc("x (m, forward)").draw()?;
    for poly in &geometry.drivable {
        let mut ring: Vec<(f64, f64)> = poly.iter().map(|p| (p[1], p[0])).collect();
        ring.extend(ring.first().copied());
        chart.draw_series(std::iter::once(Polygon::new(ring.clone(), RGBColor(225, 225, 225).filled())))?;
        chart.draw_series(LineSeries::new(ring, BLACK.stroke_width(1)))?;
    }
    chart.draw_series(LineSeries::new(geometry.centerline.iter().map(|p| (p[1], p[0])), RGBColor(150, 150, 150)))?;
    let boxes = std::iter::once(([0.0, 0.0, 0.0], geometry.ego, BLACK))
        // An agent that is not in the scene at t = 0 (it enters later) is not drawn.
        .chain(
            geometry
                .objects
                .iter()
                .filter(|o| o.present.first().copied().unwrap_or(true))
                .map(|o| (o.poses[0], o.footprint, RGBColor(120, 60, 160))),
        );
    for (pose, fp, color) in boxes {
        let (c, s) = (pose[2].cos(), pose[2].sin());
        let corners: Vec<(f64, f64)> = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)]
            .iter()
            .map(|(a, b)| {
                let (dx, dy) = (a * fp.length / 2.0, b * fp.width / 2.0);
                (pose[1] + s * dx + c * dy, pose[0] + c * dx - s * dy)
            })
            .collect();
        chart.draw_series(LineSeries::new(corners, color.stroke_width(2)))?;
    }
    let colors = [RED, BLUE, RGBColor(230, 140, 0), RGBColor(0, 150, 0)];
    for ((name, plan), color) in PLANNERS.iter().zip(&eval.plans).zip(colors) {
        let points: Vec<(f64, f64)> =
            std::iter::once((0.0, 0.0)).chain(plan.chunks(3).map(|p| (p[1] as f64, p[0] as f64))).collect();
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))?
            .label(name.to_string())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        chart.draw_series(points.into_iter().skip(1).map(|p| Circle::new(p, 3, color.filled())))?;
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present().with_context(|| format!("writing {}", out.display()))?;
    let policy_score = scores.first().map_or(0.0, |s| s.mean.pdms);
    println!("wrote {} (scene {index}: policy PDMS {policy_score:.3})", out.display());
    Ok(())
}

/// How far the bird's-eye view reaches (metres ahead, metres to each side): 70 and 25, or
/// further with a margin when a plan goes further (a 4 s plan at 21 m/s ends ~85 m ahead).
fn view_extent(plans: &[Vec<f32>]) -> (f64, f64) {
    let (mut ahead, mut side) = (70.0f64, 25.0f64);
    for p in plans.iter().flat_map(|p| p.chunks_exact(3)) {
        ahead = ahead.max(p[0] as f64 + 10.0);
        side = side.max(p[1].abs() as f64 + 5.0);
    }
    (ahead, side)
}

/// Pixels of an [h, w, 3] image at `scale`, top-left corner at `at`.
fn draw_image<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    image: &[u8],
    h: usize,
    w: usize,
    at: (i32, i32),
    scale: u32,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let s = scale as i32;
    for y in 0..h {
        for x in 0..w {
            let p = &image[(y * w + x) * 3..][..3];
            let (x0, y0) = (at.0 + x as i32 * s, at.1 + y as i32 * s);
            area.draw(&Rectangle::new([(x0, y0), (x0 + s, y0 + s)], RGBColor(p[0], p[1], p[2]).filled()))?;
        }
    }
    Ok(())
}

/// Log frames between consecutive chunks' first frames.
fn frames_per_chunk(cfg: &trainer::config::JobConfig) -> usize {
    (cfg.data.chunk_seconds * cfg.data.hz).round() as usize
}

/// Rows of the strip: the camera (when the clip is known), the logged tokens, the imagined ones.
const STRIP_ROWS: u32 = 3;

fn strip_height(h: usize) -> u32 {
    40 + STRIP_ROWS * (h as u32 * STRIP_SCALE + 24)
}

/// The frames t (the current one) to the last chunk's, one column each: the log's camera, its
/// tokens decoded, and (from t + 1 s on) what the world model imagined, decoded.
fn draw_strip<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    f: &ImaginedFrames,
    images: &FrameTokenizer,
    clip: Option<&Clip>,
    frames_per_chunk: usize,
    h: usize,
    w: usize,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (col_w, row_h) = ((w as u32 * STRIP_SCALE + 12) as i32, (h as u32 * STRIP_SCALE + 24) as i32);
    area.draw(&Text::new(
        "world model: camera, its tokens decoded, and the imagined frames (open loop, logged actions)".to_string(),
        (10, 8),
        ("sans-serif", 16),
    ))?;
    let current = f.first - 1;
    for (col, j) in (current..f.logged.len()).enumerate() {
        let x = 10 + col as i32 * col_w;
        let label = if j == current { "t".to_string() } else { format!("t + {} s", j - current) };
        let mut rows: Vec<(&str, Vec<u8>)> = Vec::new();
        if let (Some(c), Some((_, k))) = (clip, f.sample.origin) {
            let frame = k as usize + (j - current) * frames_per_chunk;
            rows.push(("camera", if frame < c.num_frames() { c.frame(frame).to_vec() } else { vec![255; h * w * 3] }));
        }
        rows.push(("logged tokens", images.decode(&f.logged[j], h, w)));
        if j >= f.first {
            rows.push(("imagined", images.decode(&f.imagined[j - f.first], h, w)));
        }
        for (r, (name, image)) in rows.iter().enumerate() {
            let y = 36 + r as i32 * row_h;
            area.draw(&Text::new(format!("{label}: {name}"), (x, y), ("sans-serif", 12)))?;
            draw_image(area, image, h, w, (x, y + 14), STRIP_SCALE)?;
        }
    }
    Ok(())
}

/// `hyworld viz` of a pre-training checkpoint: the frame strip of one sample.
fn draw_world_model_only(run: &WorldModelRun, checkpoint: &str, scene: Option<usize>, out: &Path) -> Result<()> {
    let index = match scene {
        Some(i) => i,
        None => *run.scenes_or_held_out(&[])?.first().context("no held-out scenes: pass --scene I")?,
    };
    let f = run.imagine(index)?;
    let (_, images) = trainer::data::pipeline::read_tokenizers(run.dataset.storage())?;
    let clip = match f.sample.origin {
        Some((ci, _)) => {
            let raw = trainer::storage::Storage::open(&run.cfg.data.raw_url)?;
            trainer::data::raw::read_raw(&raw, &mut |_, _, _| {})?.into_iter().nth(ci as usize)
        }
        None => None,
    };
    let (h, w) = (run.cfg.data.image_height, run.cfg.data.image_width);
    crate::plot::register_font()?;
    let columns = (f.logged.len() - f.first + 1) as u32;
    let width = 20 + columns * (w as u32 * STRIP_SCALE + 12);
    let root = BitMapBackend::new(out, (width.max(640), strip_height(h))).into_drawing_area();
    root.fill(&WHITE)?;
    draw_strip(&root, &f, &images, clip.as_ref(), frames_per_chunk(&run.cfg), h, w)?;
    root.present().with_context(|| format!("writing {}", out.display()))?;
    let correct: usize =
        f.logged[f.first..].iter().zip(&f.imagined).map(|(a, b)| a.iter().zip(b).filter(|(x, y)| x == y).count()).sum();
    let total: usize = f.imagined.iter().map(Vec::len).sum();
    println!(
        "wrote {} (scene {index} of {checkpoint}: {correct}/{total} imagined tokens equal the log's)",
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_view_reaches_past_the_furthest_plan() {
        assert_eq!(view_extent(&[vec![10.0, 1.0, 0.0]]), (70.0, 25.0));
        let fast: Vec<f32> = (1..=8).flat_map(|i| [i as f32 * 10.6, -0.1 * i as f32, 0.0]).collect();
        let (ahead, side) = view_extent(&[vec![5.0, 0.0, 0.0], fast]);
        assert!(ahead >= 84.8 + 10.0 - 1e-3 && side == 25.0, "{ahead} {side}");
    }
}
