//! The policy's plans: 8 future poses per scene from a co-fine-tuned model (`flow_steps` Euler
//! steps of the flow head from seeded noise scaled by `flow_start_noise`, projected on a
//! polynomial in time when `plan_degree` is set, or the best-scored anchor of the selection
//! head), next to the log and NAVSIM's constant-velocity baseline.

use burn::tensor::backend::Backend;

use super::objective::{BackboneInputs, CofinetuneBatch, CofinetuneObjective, TAU_MAX_PERIOD, TAU_MIN_PERIOD};
use crate::Result;
use crate::data::shards::{Sample, TokenDataset};
use crate::flow;
use crate::model::params::{float_tensor, tensor_to_vec};
use crate::model::vla::VlaModel;
use crate::rng::Rng;
use crate::tokenize::actions::cumulate;

impl CofinetuneObjective {
    /// Predicted trajectories (8 poses in the ego frame, flattened x, y, heading) of a batch:
    /// `flow_steps` Euler steps from seeded noise for the flow head (the backbone runs once),
    /// then [`smooth_plan`] of `plan_degree`; the best-scored anchor for the selection head (an
    /// anchor is a k-means mean of logged plans, smooth already, and stays one of the anchors).
    pub fn predict<B: Backend>(
        &self,
        model: &VlaModel<B>,
        batch: &CofinetuneBatch,
        noise_seed: u64,
        device: &B::Device,
    ) -> Vec<Vec<f32>> {
        let (b, steps, d_e) = (batch.batch, self.dims.action_steps, self.dims.expert.hidden_size);
        let ctx = BackboneInputs::new(batch, device).run(model, batch);
        let state = float_tensor::<B, 2>(batch.state.clone(), [b, self.dims.expert.state_dim], device);
        if let Some(anchors) = &self.anchors {
            let k = anchors.k;
            let encoding = self.encoding_tensor::<B>(device);
            let logits = tensor_to_vec(model.anchor_logits(&ctx, state, encoding));
            return logits
                .chunks(k)
                .map(|row| {
                    let best = (0..k).fold(0, |best, a| if row[a] > row[best] { a } else { best });
                    anchors.anchor(best).to_vec()
                })
                .collect();
        }
        let mut rng = Rng::derive(noise_seed, "predict-noise", 0);
        let scale = self.cfg.flow_start_noise as f32;
        let start: Vec<f32> = (0..b * steps * 3).map(|_| scale * rng.normal() as f32).collect();
        let deltas = flow::euler_sample(start, self.cfg.flow_steps, |x, tau| {
            let emb: Vec<f32> =
                (0..b).flat_map(|_| flow::sincos_embedding(tau as f64, d_e, TAU_MIN_PERIOD, TAU_MAX_PERIOD)).collect();
            let x = float_tensor::<B, 3>(x.to_vec(), [b, steps, 3], device);
            let emb = float_tensor::<B, 2>(emb, [b, d_e], device);
            tensor_to_vec(model.velocity(&ctx, state.clone(), x, emb))
        });
        deltas
            .chunks(steps * 3)
            .map(|row| match &self.pose_stats {
                Some(p) => p.denormalize(row),
                None => {
                    let d: Vec<[f32; 3]> =
                        row.chunks(3).map(|c| self.normalizer.denormalize([c[0], c[1], c[2]])).collect();
                    cumulate(&d).into_iter().flatten().collect()
                }
            })
            .map(|poses| smooth_plan(&poses, self.cfg.plan_degree))
            .collect()
    }
}

/// The plan (poses 0.5 s apart, flattened x, y, heading) projected on polynomials of `degree`
/// in time with no constant term, so every coordinate starts at the ego's (0, 0, 0) at t = 0:
/// each of x, y and heading is replaced by its least-squares fit `Σ_{p=1..degree} c_p t^p`.
/// Degree 0 returns the plan unchanged; a degree of at least the number of poses interpolates
/// it. A sampled plan's scatter about its trend is what fails comfort: jerk is a third
/// difference, so a few centimetres of independent error per waypoint break its bound, while
/// low-degree polynomials move with bounded jerk.
pub fn smooth_plan(plan: &[f32], degree: usize) -> Vec<f32> {
    let n = plan.len() / 3;
    if degree == 0 || n == 0 {
        return plan.to_vec();
    }
    let degree = degree.min(n);
    // Time in units of the whole plan keeps the normal equations well conditioned.
    let basis = |j: usize, p: usize| ((j + 1) as f64 / n as f64).powi(p as i32 + 1);
    let mut gram = vec![0f64; degree * degree];
    for j in 0..n {
        for p in 0..degree {
            for q in 0..degree {
                gram[p * degree + q] += basis(j, p) * basis(j, q);
            }
        }
    }
    let mut out = plan.to_vec();
    for c in 0..3 {
        let rhs: Vec<f64> = (0..degree).map(|p| (0..n).map(|j| basis(j, p) * plan[j * 3 + c] as f64).sum()).collect();
        let coef = solve(gram.clone(), rhs);
        for j in 0..n {
            out[j * 3 + c] = (0..degree).map(|p| coef[p] * basis(j, p)).sum::<f64>() as f32;
        }
    }
    out
}

/// Solve the symmetric positive definite system `a x = b` (row-major, n × n) by Gaussian
/// elimination with partial pivoting.
fn solve(mut a: Vec<f64>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for col in 0..n {
        let pivot = (col..n).fold(col, |best, r| if a[r * n + col].abs() > a[best * n + col].abs() { r } else { best });
        for k in 0..n {
            a.swap(col * n + k, pivot * n + k);
        }
        b.swap(col, pivot);
        for r in col + 1..n {
            let f = a[r * n + col] / a[col * n + col];
            for k in col..n {
                a[r * n + k] -= f * a[col * n + k];
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = vec![0f64; n];
    for r in (0..n).rev() {
        let tail: f64 = (r + 1..n).map(|k| a[r * n + k] * x[k]).sum();
        x[r] = (b[r] - tail) / a[r * n + r];
    }
    x
}

/// One scene's prediction next to the log and the constant-velocity baseline.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ScenePrediction {
    /// Dataset index of the sample.
    pub sample: usize,
    /// (clip, frame) of the scene, when the shards record it.
    pub origin: Option<(u32, u32)>,
    /// 8 × (x, y, heading) in the ego frame.
    pub predicted: Vec<f32>,
    pub logged: Vec<f32>,
    pub constant_velocity: Vec<f32>,
    pub ade: f64,
    pub ade_constant_velocity: f64,
}

/// Predict the trajectory of every sample in `indices` (micro-batches of `batch`).
pub fn predict_scenes<B: Backend>(
    objective: &CofinetuneObjective,
    model: &VlaModel<B>,
    dataset: &TokenDataset,
    indices: &[usize],
    batch: usize,
    device: &B::Device,
) -> Result<Vec<ScenePrediction>> {
    let steps = objective.dims.action_steps;
    let mut out = Vec::with_capacity(indices.len());
    for (n, chunk) in indices.chunks(batch.max(1)).enumerate() {
        let samples = chunk.iter().map(|&i| dataset.get(i)).collect::<Result<Vec<_>>>()?;
        let refs: Vec<&Sample> = samples.iter().collect();
        let host = objective.make_batch(&refs, chunk, 0)?;
        let predicted = objective.predict(model, &host, objective.seed.wrapping_add(n as u64), device);
        for ((&i, s), p) in chunk.iter().zip(&samples).zip(predicted) {
            let logged: Vec<f32> = s.future_poses.iter().flatten().copied().collect();
            let cv = constant_velocity(s, steps);
            out.push(ScenePrediction {
                sample: i,
                origin: s.origin,
                ade: ade(&p, &logged),
                ade_constant_velocity: ade(&cv, &logged),
                predicted: p,
                logged,
                constant_velocity: cv,
            });
        }
    }
    Ok(out)
}

/// Average displacement error (mean xy distance over the poses) of `pred` against `gt`.
pub fn ade(pred: &[f32], gt: &[f32]) -> f64 {
    let n = (gt.len() / 3).max(1);
    pred.chunks(3)
        .zip(gt.chunks(3))
        .map(|(p, g)| (((p[0] - g[0]).powi(2) + (p[1] - g[1]).powi(2)) as f64).sqrt())
        .sum::<f64>()
        / n as f64
}

/// NAVSIM's constant-velocity baseline: straight ahead at the current speed (from the last
/// history delta), `steps` poses 0.5 s apart.
pub fn constant_velocity(sample: &Sample, steps: usize) -> Vec<f32> {
    let last = sample.history.last().copied().unwrap_or([0.0; 3]);
    let step = (last[0].powi(2) + last[1].powi(2)).sqrt();
    (1..=steps).flat_map(|j| [step * j as f32, 0.0, 0.0]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ade_and_the_constant_velocity_baseline() {
        assert!((ade(&[1.0, 0.0, 0.0, 2.0, 0.0, 0.0], &[1.0, 3.0, 0.0, 2.0, 4.0, 9.0]) - 3.5).abs() < 1e-12);
        let sample = Sample {
            input_ids: vec![],
            modality: vec![],
            q_pos: 0,
            length: 0,
            z2: vec![],
            history: vec![[0.0; 3], [3.0, 4.0, 0.1]],
            future: vec![],
            future_poses: vec![],
            command: 1,
            origin: None,
        };
        assert_eq!(constant_velocity(&sample, 2), vec![5.0, 0.0, 0.0, 10.0, 0.0, 0.0]);
    }

    /// 8 poses 0.5 s apart of x = 5t + 0.4t², y = 0.1t³, heading = 0.05t².
    fn cubic_plan() -> Vec<f32> {
        (1..=8)
            .flat_map(|j| {
                let t = j as f32 * 0.5;
                [5.0 * t + 0.4 * t * t, 0.1 * t * t * t, 0.05 * t * t]
            })
            .collect()
    }

    #[test]
    fn smoothing_keeps_a_polynomial_plan_and_removes_waypoint_scatter() {
        let plan = cubic_plan();
        assert_eq!(smooth_plan(&plan, 0), plan);
        for degree in [3, 5] {
            let s = smooth_plan(&plan, degree);
            assert!(s.iter().zip(&plan).all(|(a, b)| (a - b).abs() < 1e-3), "degree {degree}: {s:?}");
        }
        // Degree 2 cannot follow the cubic y: the fit differs.
        assert!(smooth_plan(&plan, 2).iter().zip(&plan).any(|(a, b)| (a - b).abs() > 1e-2));
        // Alternating ±0.2 m scatter along x: the cubic fit takes most of it out.
        let noisy: Vec<f32> = plan
            .iter()
            .enumerate()
            .map(|(i, v)| if i % 3 == 0 { v + 0.2 * (-1f32).powi(i as i32 / 3) } else { *v })
            .collect();
        let fitted = smooth_plan(&noisy, 3);
        let err = |p: &[f32]| p.iter().zip(&plan).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        assert!(err(&fitted) < 0.5 * err(&noisy), "{} vs {}", err(&fitted), err(&noisy));
    }
}
