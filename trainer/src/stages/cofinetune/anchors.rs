//! The trajectory vocabulary of the selection head (Hydra-MDP style): K anchor trajectories —
//! each the future poses (x, y, heading) in the current ego frame, 0.5 s apart — found by
//! k-means over the training set's future trajectories. Written by `hyworld data anchors` as
//! safetensors: tensor `anchors` F32 `[K, steps, 3]`, metadata `format = "hyworld-anchors-v1"`,
//! and, once scored, tensor `scores` F32 `[samples, K, 5]`: every anchor's PDM sub-scores
//! (NC, DAC, TTC, C, EP) in every training sample's scene (the NAVSIM teacher scores the
//! selection head's target is built from), with metadata `num_samples`.

use std::collections::BTreeMap;

use crate::config::{ActionHead, CofinetuneConfig, JobConfig};
use crate::data::raw::read_raw;
use crate::data::shards::TokenDataset;
use crate::data::split::training_indices;
use crate::kmeans;
use crate::rng::Rng;
use crate::sim::clip::Clip;
use crate::sim::pdms;
use crate::sim::scene::{plan_poses, progress_of, scene_at};
use crate::storage::Storage;
use crate::tensorfile::{NamedTensor, TensorFile, write_tensors};
use crate::{Error, Result};

pub const FORMAT: &str = "hyworld-anchors-v1";

/// K anchor trajectories of `steps` poses each.
#[derive(Clone, Debug, PartialEq)]
pub struct Anchors {
    pub k: usize,
    pub steps: usize,
    /// `k × steps × 3` values: x, y (metres), heading (radians) per pose.
    pub poses: Vec<f32>,
    /// Mean squared distance of the training trajectories to their nearest anchor, after each
    /// Lloyd iteration (non-increasing).
    pub distortion: Vec<f64>,
    /// `[samples, K, 5]` sub-scores (NC, DAC, TTC, C, EP) of each anchor in each sample's scene.
    pub scores: Option<Vec<f32>>,
}

/// Sub-scores stored per (sample, anchor), in this order.
pub const SUBSCORES: [&str; 5] = ["nc", "dac", "ttc", "c", "ep"];

impl Anchors {
    /// Fit to the future poses of the samples at `indices` (the training samples).
    pub fn fit(dataset: &TokenDataset, indices: &[usize], k: usize, iters: usize, seed: u64) -> Result<Self> {
        let steps = dataset.index.future_steps;
        let mut points = Vec::with_capacity(indices.len() * steps * 3);
        for &i in indices {
            let sample = dataset.get(i)?;
            points.extend(sample.future_poses.iter().flatten());
        }
        Self::fit_points(&points, steps, k, iters, seed)
    }

    /// Fit to `points` (`n × steps × 3` values).
    pub fn fit_points(points: &[f32], steps: usize, k: usize, iters: usize, seed: u64) -> Result<Self> {
        let dim = steps * 3;
        let n = kmeans::check(points, dim, "anchors: training trajectories")?;
        if k == 0 || k > n {
            return Err(Error::Invalid(format!(
                "anchors: --k {k} must be between 1 and the {n} training trajectories"
            )));
        }
        let mut rng = Rng::derive(seed, "anchors-kmeans", 0);
        let (poses, distortion) = kmeans::fit(points, dim, k, iters, &mut rng);
        Ok(Anchors { k, steps, poses, distortion, scores: None })
    }

    /// Anchor `i`'s poses.
    pub fn anchor(&self, i: usize) -> &[f32] {
        &self.poses[i * self.steps * 3..(i + 1) * self.steps * 3]
    }

    /// The anchor nearest to a trajectory (squared L2 over all poses) and that distance.
    pub fn nearest(&self, trajectory: &[f32]) -> (usize, f32) {
        let (i, d) = kmeans::nearest(&self.poses, self.steps * 3, trajectory);
        (i as usize, d)
    }

    /// Score every anchor in every sample's scene (the clips are the raw clips the dataset was
    /// tokenized from). EP is relative to the logged (human) future's progress.
    pub fn score_samples(
        &mut self,
        dataset: &TokenDataset,
        clips: &[Clip],
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<()> {
        let mut scores = Vec::with_capacity(dataset.len() * self.k * SUBSCORES.len());
        for i in 0..dataset.len() {
            let sample = dataset.get(i)?;
            let (clip, frame) = sample.origin.ok_or_else(|| {
                Error::Invalid(format!(
                    "{}: samples carry no clip origin (tokenized by an older version); re-run `hyworld data tokenize`",
                    dataset.storage().url()
                ))
            })?;
            let clip = clips.get(clip as usize).ok_or_else(|| {
                Error::Invalid(format!("sample {i} comes from clip {clip}, but the raw index has {}", clips.len()))
            })?;
            let scene = scene_at(clip, frame as usize, self.steps)?;
            let logged: Vec<f32> = sample.future_poses.iter().flatten().copied().collect();
            let reference = progress_of(&scene, &plan_poses(&logged));
            for a in 0..self.k {
                let pdm = pdms::score(&scene, &plan_poses(self.anchor(a)), reference);
                scores.extend([pdm.nc, pdm.dac, pdm.ttc, pdm.c, pdm.ep].map(|x| x as f32));
            }
            progress(i + 1, dataset.len());
        }
        self.scores = Some(scores);
        Ok(())
    }

    /// Sub-scores of every anchor in sample `i`'s scene: `K × 5` values.
    pub fn sample_scores(&self, i: usize) -> Option<&[f32]> {
        let per = self.k * SUBSCORES.len();
        self.scores.as_ref().and_then(|s| s.get(i * per..(i + 1) * per))
    }

    /// Samples scored (0 when unscored).
    pub fn scored_samples(&self) -> usize {
        self.scores.as_ref().map_or(0, |s| s.len() / (self.k * SUBSCORES.len()))
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let mut meta = BTreeMap::from([("format".to_string(), FORMAT.to_string())]);
        let mut tensors = vec![NamedTensor::f32("anchors", vec![self.k, self.steps, 3], self.poses.clone())];
        if let Some(scores) = &self.scores {
            let n = self.scored_samples();
            meta.insert("num_samples".into(), n.to_string());
            tensors.push(NamedTensor::f32("scores", vec![n, self.k, SUBSCORES.len()], scores.clone()));
        }
        write_tensors(&tensors, &meta)
    }

    /// Read what [`Anchors::to_safetensors`] wrote; `location` names the file in errors.
    pub fn from_safetensors(bytes: &[u8], location: &str) -> Result<Self> {
        let file = TensorFile::parse(bytes, location)?;
        if file.meta("format")? != FORMAT {
            return Err(Error::format(location, format!("metadata format is not {FORMAT:?}")));
        }
        let (shape, poses) = file.f32("anchors")?;
        if shape.len() != 3 || shape[2] != 3 || shape[0] == 0 {
            return Err(Error::format(
                format!("{location}: anchors"),
                format!("shape {shape:?}, expected [K > 0, steps, 3]"),
            ));
        }
        let scores = if file.contains("scores") {
            let (ss, scores) = file.f32("scores")?;
            if ss.len() != 3 || ss[1] != shape[0] || ss[2] != SUBSCORES.len() {
                return Err(Error::format(
                    format!("{location}: scores"),
                    format!("shape {ss:?}, expected [samples, {}, {}]", shape[0], SUBSCORES.len()),
                ));
            }
            Some(scores)
        } else {
            None
        };
        Ok(Anchors { k: shape[0], steps: shape[1], poses, distortion: Vec::new(), scores })
    }
}

/// Lloyd iterations when the anchors are fitted at the start of training.
const ANCHOR_KMEANS_ITERS: usize = 25;

/// The anchors file of a job: (its directory, its name).
pub(super) fn anchors_location(cfg: &CofinetuneConfig) -> Result<(Storage, String)> {
    let url = cfg.anchors_url.trim_end_matches('/');
    let (dir, name) = url.rsplit_once('/').unwrap_or((".", url));
    Ok((Storage::open(dir)?, name.to_string()))
}

/// Fit `k` anchors on the dataset's trajectories and score them in every sample's scene (from
/// the raw clips at `data.raw_url`); written to `cofinetune.anchors_url`.
pub fn fit_and_score_anchors(
    cfg: &JobConfig,
    dataset: &TokenDataset,
    k: usize,
    iters: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Anchors, String)> {
    // Fitted on the training samples only; scored in every scene (held-out ones included, for
    // evaluation).
    let train = training_indices(cfg, dataset)?;
    let mut anchors = Anchors::fit(dataset, &train, k, iters, cfg.job.seed)?;
    let clips = read_raw(&Storage::open(&cfg.data.raw_url)?, &mut |_, _, _| {})?;
    anchors.score_samples(dataset, &clips, progress)?;
    let (dir, name) = anchors_location(&cfg.cofinetune)?;
    dir.put(&name, anchors.to_safetensors()?)?;
    Ok((anchors, dir.url_of(&name)))
}

/// Make sure the selection head's anchors exist (fitted and scored when the file is missing).
pub fn ensure_anchors(cfg: &JobConfig, dataset: &TokenDataset, progress: &mut dyn FnMut(usize, usize)) -> Result<()> {
    if cfg.cofinetune.head != ActionHead::Selection {
        return Ok(());
    }
    let (dir, name) = anchors_location(&cfg.cofinetune)?;
    if dir.exists(&name)? {
        return Ok(());
    }
    tracing::info!(anchors = %dir.url_of(&name), k = cfg.cofinetune.num_anchors, "fitting and scoring anchors");
    fit_and_score_anchors(cfg, dataset, cfg.cofinetune.num_anchors, ANCHOR_KMEANS_ITERS, progress).map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two families of 8-pose trajectories: straight ahead at 5 m/s, and a left curve.
    fn families(per: usize, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        let mut out = Vec::new();
        for i in 0..2 * per {
            let left = i % 2 == 1;
            for t in 1..=8 {
                let s = 2.5 * t as f32;
                let heading = if left { 0.08 * t as f32 } else { 0.0 };
                let (x, y) = if left { (s * (1.0 - heading / 4.0), s * heading / 2.0) } else { (s, 0.0) };
                let mut jitter = || (rng.normal() * 0.05) as f32;
                out.extend([x + jitter(), y + jitter(), heading]);
            }
        }
        out
    }

    #[test]
    fn two_families_give_their_means_and_every_trajectory_its_own_anchor() {
        let points = families(50, 1);
        let a = Anchors::fit_points(&points, 8, 2, 20, 7).unwrap();
        assert!(a.distortion.windows(2).all(|w| w[1] <= w[0] + 1e-9), "{:?}", a.distortion);
        let straight = (0..a.k).find(|&i| a.anchor(i)[23] == 0.0).expect("a straight anchor");
        let last = a.anchor(straight);
        assert!((last[21] - 20.0).abs() < 0.05 && last[22].abs() < 0.05, "{last:?}");
        for (i, traj) in points.chunks(24).enumerate() {
            let (nearest, _) = a.nearest(traj);
            assert_eq!(nearest == straight, i % 2 == 0, "trajectory {i}");
        }
        assert_eq!(Anchors::fit_points(&points, 8, 2, 20, 7).unwrap(), a, "deterministic");
    }

    #[test]
    fn safetensors_round_trip_and_bad_input_is_refused() {
        let a = Anchors::fit_points(&families(5, 2), 8, 3, 10, 1).unwrap();
        let back = Anchors::from_safetensors(&a.to_safetensors().unwrap(), "a.safetensors").unwrap();
        assert_eq!((back.k, back.steps, &back.poses), (3, 8, &a.poses));
        let err = Anchors::fit_points(&families(1, 2), 8, 3, 10, 1).unwrap_err().to_string();
        assert!(err.contains("--k 3 must be between 1 and the 2 training trajectories"), "{err}");
        assert!(Anchors::fit_points(&[1.0; 5], 8, 1, 1, 1).is_err());
    }
}
