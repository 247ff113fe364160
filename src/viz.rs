//! `hyworld viz`: one scene as a PNG, like the paper's qualitative figures — the front camera
//! the policy saw (corrupted if asked), the same frame decoded from its VQ tokens, and a
//! bird's-eye view of the road, the other vehicles at t = 0 and the trajectories of the log, the
//! policy and the baselines over 4 s.

use std::path::Path;

use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use trainer::data::scene::scene_at;

use crate::commands::{evaluate_policy, load_policy, scene_data};

/// Pixels per camera pixel in the picture.
const SCALE: u32 = 6;

pub fn draw(
    checkpoint: &str,
    scene: Option<usize>,
    corrupt: Option<&str>,
    overrides: &[String],
    out: &Path,
) -> Result<()> {
    let policy = load_policy(checkpoint, overrides)?;
    let index = match scene {
        Some(i) => i,
        None => *trainer::train::split_holdout(&policy.cfg, &policy.dataset)?
            .1
            .first()
            .context("no held-out scenes (data.holdout_clips = 0): pass --scene I")?,
    };
    let data = scene_data(&policy)?;
    let (scores, scenes) = evaluate_policy(&policy, &data, &[index], corrupt)?;
    let Some(eval) = scenes.first() else { bail!("scene {index} was not evaluated") };
    let (ci, k) = (eval.origin.0 as usize, eval.origin.1 as usize);
    let clip = match corrupt {
        Some(kind) => trainer::eval::corrupted_clip(policy.cfg.job.seed, &data.clips[ci], ci, kind.parse()?),
        None => data.clips[ci].clone(),
    };
    let geometry = scene_at(&clip, k, policy.objective.dims.action_steps)?;
    let (h, w) = (clip.height, clip.width);
    let camera = clip.frame(k).to_vec();
    let decoded = data.images.decode(&data.images.codes(&camera, h, w)?, h, w);

    crate::plot::register_font()?;
    let (cam_w, cam_h) = (w as u32 * SCALE, h as u32 * SCALE);
    let root = BitMapBackend::new(out, (cam_w + 760, (2 * cam_h + 80).max(640))).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(cam_w + 20);
    let title = format!("clip {ci} frame {k}{}", corrupt.map(|c| format!(" ({c})")).unwrap_or_default());
    left.draw(&Text::new(title, (10, 8), ("sans-serif", 18)))?;
    for (panel, (image, label)) in [(&camera, "front camera"), (&decoded, "its VQ tokens, decoded")].iter().enumerate()
    {
        let top = 36 + panel as i32 * (cam_h as i32 + 30);
        left.draw(&Text::new(label.to_string(), (10, top - 2), ("sans-serif", 14)))?;
        for y in 0..h {
            for x in 0..w {
                let p = &image[(y * w + x) * 3..][..3];
                let (x0, y0) = (10 + (x as u32 * SCALE) as i32, top + 16 + (y as u32 * SCALE) as i32);
                left.draw(&Rectangle::new(
                    [(x0, y0), (x0 + SCALE as i32, y0 + SCALE as i32)],
                    RGBColor(p[0], p[1], p[2]).filled(),
                ))?;
            }
        }
    }

    // Bird's-eye view: x forward (up the picture), y to the left.
    let pdms: Vec<String> =
        trainer::eval::PLANNERS.iter().zip(&eval.pdms).map(|(p, s)| format!("{p} {s:.2}")).collect();
    let mut chart = ChartBuilder::on(&right)
        .caption(format!("bird's-eye view, PDMS: {}", pdms.join(", ")), ("sans-serif", 15))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(25.0f64..-25.0f64, -10.0f64..70.0f64)?;
    chart.configure_mesh().x_desc("y (m, left)").y_desc("x (m, forward)").draw()?;
    for poly in &geometry.drivable {
        let mut ring: Vec<(f64, f64)> = poly.iter().map(|p| (p[1], p[0])).collect();
        ring.extend(ring.first().copied());
        chart.draw_series(std::iter::once(Polygon::new(ring.clone(), RGBColor(225, 225, 225).filled())))?;
        chart.draw_series(LineSeries::new(ring, BLACK.stroke_width(1)))?;
    }
    chart.draw_series(LineSeries::new(geometry.centerline.iter().map(|p| (p[1], p[0])), RGBColor(150, 150, 150)))?;
    let boxes = std::iter::once(([0.0, 0.0, 0.0], geometry.ego, BLACK))
        .chain(geometry.objects.iter().map(|o| (o.poses[0], o.footprint, RGBColor(120, 60, 160))));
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
    for ((name, plan), color) in trainer::eval::PLANNERS.iter().zip(&eval.plans).zip(colors) {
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
    let policy_score = scores.first().map_or(0.0, |s| s.pdms);
    println!("wrote {} (scene {index}: policy PDMS {policy_score:.3})", out.display());
    Ok(())
}
