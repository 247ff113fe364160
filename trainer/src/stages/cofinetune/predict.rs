//! The policy's plans: 8 future poses per scene from a co-fine-tuned model (`flow_steps` Euler
//! steps of the flow head from seeded noise, or the best-scored anchor of the selection head),
//! next to the log and NAVSIM's constant-velocity baseline.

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
    /// the best-scored anchor for the selection head.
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
        let start: Vec<f32> = (0..b * steps * 3).map(|_| rng.normal() as f32).collect();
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
            .collect()
    }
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
}
