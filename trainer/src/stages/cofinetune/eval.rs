//! NAVSIM-style evaluation of a co-fine-tuned policy: each held-out scene is rebuilt from its
//! raw clip (optionally corrupted: fog, rain, dark, blur), the policy plans 8 poses from the
//! (re-)tokenized history, and the PDM scorer rates it next to three baselines — constant
//! velocity, a PDM-Closed-style reference planner, and the human log. EP of every planner is
//! relative to the reference planner's progress in that scene, as in NAVSIM.

use burn::tensor::backend::Backend;
use serde::Serialize;

use super::objective::CofinetuneObjective;
use super::predict::constant_velocity;
use crate::config::JobConfig;
use crate::data::pipeline::{SampleBuilder, Tokenizers};
use crate::data::shards::{Sample, TokenDataset};
use crate::model::vla::VlaModel;
use crate::rng::Rng;
use crate::sim::clip::Clip;
use crate::sim::corrupt::{self, Corruption};
use crate::sim::pdms::{self, Pdm, Pose, Scene};
use crate::sim::scene::{plan_poses, progress_of, scene_at};
use crate::tokenize::actions::relative_deltas;
use crate::tokenize::frames::FrameTokenizer;
use crate::tokenize::latent_encoder::VideoLatentEncoder;
use crate::{Error, Result};

/// The planners scored, in report order.
pub const PLANNERS: [&str; 4] = ["policy", "constant_velocity", "reference", "human"];

/// Mean sub-scores of one planner over the scenes.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PlannerScore {
    pub planner: String,
    pub scenes: usize,
    #[serde(flatten)]
    pub mean: Pdm,
}

impl PlannerScore {
    fn add(&mut self, p: &Pdm) {
        self.scenes += 1;
        self.mean.add(p);
    }

    fn mean(self) -> Self {
        let n = self.scenes.max(1) as f64;
        PlannerScore { mean: self.mean.divided(n), ..self }
    }
}

/// Accelerations (m/s²) the reference planner may hold to reach each target speed.
const REFERENCE_ACCEL: f64 = 1.5;
const REFERENCE_DECEL: f64 = 3.0;
/// Target speeds as fractions of the current speed (and a stop).
const REFERENCE_SPEEDS: [f64; 6] = [0.0, 0.5, 0.75, 1.0, 1.15, 1.3];

/// The PDM-Closed-style reference: follow the route centreline at the ego's current lateral
/// offset with a few speed profiles, score each, keep the best PDMS (more progress on ties).
/// Returns its 2 Hz plan and its progress.
pub fn reference_plan(scene: &Scene, steps: usize) -> (Vec<Pose>, f64) {
    let line = &scene.centerline;
    let (start, lateral) = pdms::project(line, [0.0, 0.0]);
    let v0 = scene.start_speed.max(0.0);
    let candidates: Vec<Vec<Pose>> = REFERENCE_SPEEDS
        .iter()
        .map(|f| {
            let target = f * v0.max(1.0);
            let (mut s, mut v) = (start, v0);
            (0..steps)
                .map(|_| {
                    advance(&mut s, &mut v, target);
                    point_at(line, s, lateral)
                })
                .collect()
        })
        .collect();
    let best_progress = candidates.iter().map(|c| progress_of(scene, c)).fold(0.0, f64::max);
    let mut best: Option<(f64, f64, Vec<Pose>)> = None;
    for c in candidates {
        let (p, progress) = pdms::score_with_progress(scene, &c, best_progress);
        if best
            .as_ref()
            .is_none_or(|(bp, bprog, _)| p.pdms > *bp + 1e-12 || (p.pdms >= *bp - 1e-12 && progress > *bprog))
        {
            best = Some((p.pdms, progress, c));
        }
    }
    let (_, progress, plan) = best.unwrap_or((0.0, 0.0, Vec::new()));
    (plan, progress)
}

/// Advance (station, speed) by one 0.5 s plan step, the speed moving towards `target` within
/// the acceleration limits.
fn advance(s: &mut f64, v: &mut f64, target: f64) {
    let dt = 0.05;
    for _ in 0..(pdms::PLAN_DT / dt).round() as usize {
        *v += (target - *v).clamp(-REFERENCE_DECEL * dt, REFERENCE_ACCEL * dt);
        *s += *v * dt;
    }
}

/// The pose at arc length `s` along the polyline (extended past its end along the last
/// segment), shifted `lateral` to its left.
fn point_at(line: &[[f64; 2]], s: f64, lateral: f64) -> Pose {
    let segments = line.len().saturating_sub(1);
    let mut run = 0.0;
    for (i, w) in line.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if run + len >= s || i + 1 == segments {
            let t = if len > 0.0 { ((s - run) / len).max(0.0) } else { 0.0 };
            let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
            let (x, y) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
            return [x - lateral * heading.sin(), y + lateral * heading.cos(), heading];
        }
        run += len;
    }
    [0.0, 0.0, 0.0]
}

/// What `evaluate` needs besides the policy.
pub struct EvalInputs<'a> {
    pub cfg: &'a JobConfig,
    pub dataset: &'a TokenDataset,
    pub clips: &'a [Clip],
    pub tokenizers: &'a Tokenizers,
    pub images: &'a FrameTokenizer,
    /// The dataset's video VAE (z2 of re-tokenized scenes); `None`: the interim encoding.
    pub latent: Option<&'a VideoLatentEncoder>,
    pub corruption: Option<Corruption>,
}

/// One scene's plans and scores.
#[derive(Clone, Debug, Serialize)]
pub struct SceneEval {
    pub sample: usize,
    pub origin: (u32, u32),
    /// Per planner (order of [`PLANNERS`]): the plan and its PDMS.
    pub plans: Vec<Vec<f32>>,
    pub pdms: Vec<f64>,
}

/// Score the policy and the baselines on the samples at `indices`.
pub fn evaluate<B: Backend>(
    inputs: &EvalInputs<'_>,
    objective: &CofinetuneObjective,
    model: &VlaModel<B>,
    indices: &[usize],
    device: &B::Device,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Vec<PlannerScore>, Vec<SceneEval>)> {
    let steps = objective.dims.action_steps;
    let builder = SampleBuilder::new(inputs.cfg, inputs.tokenizers)?.with_latent(inputs.latent);
    let mut totals: Vec<PlannerScore> =
        PLANNERS.iter().map(|p| PlannerScore { planner: p.to_string(), ..PlannerScore::default() }).collect();
    let mut scenes = Vec::with_capacity(indices.len());
    for (n, chunk) in indices.chunks(inputs.cfg.train.micro_batch.max(1)).enumerate() {
        let mut samples = Vec::with_capacity(chunk.len());
        for &i in chunk {
            let stored = inputs.dataset.get(i)?;
            let (ci, k) = stored.origin.ok_or_else(|| Error::Invalid(format!("sample {i} has no clip origin")))?;
            let clip =
                inputs.clips.get(ci as usize).ok_or_else(|| Error::Invalid(format!("sample {i}: no clip {ci}")))?;
            samples.push(match inputs.corruption {
                None => stored,
                Some(kind) => corrupted_sample(&builder, inputs, clip, ci as usize, k as usize, kind)?,
            });
        }
        let refs: Vec<&Sample> = samples.iter().collect();
        let batch = objective.make_batch(&refs, chunk, 0)?;
        let policy = objective.predict(model, &batch, objective.seed.wrapping_add(n as u64), device);
        for ((&i, sample), plan) in chunk.iter().zip(&samples).zip(policy) {
            let (ci, k) = sample.origin.unwrap_or_default();
            let scene = scene_at(&inputs.clips[ci as usize], k as usize, steps)?;
            let (reference, reference_progress) = reference_plan(&scene, steps);
            let logged: Vec<f32> = sample.future_poses.iter().flatten().copied().collect();
            let plans: Vec<Vec<f32>> = vec![
                plan,
                constant_velocity(sample, steps),
                reference.iter().flat_map(|p| p.map(|x| x as f32)).collect(),
                logged,
            ];
            let pdm: Vec<Pdm> = plans.iter().map(|p| pdms::score(&scene, &plan_poses(p), reference_progress)).collect();
            for (t, p) in totals.iter_mut().zip(&pdm) {
                t.add(p);
            }
            scenes.push(SceneEval { sample: i, origin: (ci, k), plans, pdms: pdm.iter().map(|p| p.pdms).collect() });
        }
        progress(scenes.len(), indices.len());
    }
    Ok((totals.into_iter().map(PlannerScore::mean).collect(), scenes))
}

/// Clip number `ci` with every frame corrupted (seeded by the job seed, the clip and the frame).
pub fn corrupted_clip(seed: u64, clip: &Clip, ci: usize, kind: Corruption) -> Clip {
    let (h, w) = (clip.height, clip.width);
    let mut frames = clip.frames.clone();
    for (f, frame) in frames.chunks_mut(h * w * 3).enumerate() {
        let frame_seed = Rng::derive(seed, "eval-corruption", (ci * 1_000_000 + f) as u64).next_u64();
        corrupt::apply(frame, h, w, kind, frame_seed);
    }
    Clip { frames, ..clip.clone() }
}

/// The sample of frame `k` re-tokenized from the corrupted clip.
fn corrupted_sample(
    builder: &SampleBuilder<'_>,
    inputs: &EvalInputs<'_>,
    clip: &Clip,
    ci: usize,
    k: usize,
    kind: Corruption,
) -> Result<Sample> {
    let (h, w) = (clip.height, clip.width);
    let corrupted = corrupted_clip(inputs.cfg.job.seed, clip, ci, kind);
    let deltas = relative_deltas(&corrupted.poses);
    builder.build(&corrupted, ci, k, &deltas, &|f| inputs.images.codes(corrupted.frame(f), h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{WorldConfig, synth_clip};
    use crate::tokenize::actions::cumulate;

    #[test]
    fn the_reference_planner_stays_on_the_road_and_makes_progress() {
        let clip = synth_clip(&WorldConfig::default(), 9, "c");
        for k in [3, 6, 9] {
            let scene = scene_at(&clip, k, 8).unwrap();
            let (plan, progress) = reference_plan(&scene, 8);
            assert_eq!(plan.len(), 8);
            let pdm = pdms::score(&scene, &plan, progress);
            assert_eq!(pdm.dac, 1.0, "frame {k}: {pdm:?}");
            assert!(progress > 5.0 && (pdm.ep - 1.0).abs() < 1e-9, "frame {k}: {pdm:?}");
            // The human log of the same scene is scored against the same reference.
            let deltas = relative_deltas(&clip.poses);
            let logged: Vec<Pose> =
                cumulate(&deltas[k..k + 8]).iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect();
            let human = pdms::score(&scene, &logged, progress);
            assert!(human.ep <= 1.0 && human.nc == 1.0, "{human:?}");
        }
    }
}
