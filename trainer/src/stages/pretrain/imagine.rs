//! What the pre-trained world model has learned, measured on held-out samples (SPEC §6: "for the
//! world model, next-token accuracy and latent MSE"), and the future it imagines: greedy
//! generation of the visual tokens of the future frames, given the logged commands and actions.
//!
//! Generation is open-loop in vision and closed-loop in the rest: every future frame's tokens
//! are generated one at a time from everything before them, earlier generated frames included,
//! while commands and actions stay the log's — the world model answers "what will the camera see
//! if the car does this", the question the paper's qualitative figures ask of it.

use std::ops::Range;

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};
use serde::Serialize;

use super::loss::evaluate_batch;
use crate::data::batch::{IGNORE, PretrainBatch};
use crate::data::shards::Sample;
use crate::model::world_model::WorldModel;
use crate::tokenize::vocab::{self, Modality, VocabLayout};
use crate::{Error, Result};

/// Positions of each frame's visual tokens (between `<boi>` and `<eoi>`), in chunk order.
pub fn frame_spans(input_ids: &[u32]) -> Vec<Range<usize>> {
    let mut spans = Vec::new();
    let mut open = None;
    for (i, &id) in input_ids.iter().enumerate() {
        match id {
            vocab::BOI => open = Some(i + 1),
            vocab::EOI => {
                if let Some(start) = open.take() {
                    spans.push(start..i);
                }
            }
            _ => {}
        }
    }
    spans
}

/// The sample's sequence with the visual tokens of frames `from_frame..` replaced by the world
/// model's greedy choices (restricted to the visual range), generated left to right. Returns
/// the whole sequence and, per generated frame, its local VQ codes.
pub fn imagine_frames<B: Backend>(
    model: &WorldModel<B>,
    layout: &VocabLayout,
    sample: &Sample,
    from_frame: usize,
    device: &B::Device,
) -> Result<(Vec<u32>, Vec<Vec<u32>>)> {
    let spans = frame_spans(&sample.input_ids[..sample.length]);
    if from_frame >= spans.len() {
        return Err(Error::Invalid(format!(
            "frame {from_frame} to imagine, but the sample has {} frames",
            spans.len()
        )));
    }
    let (lo, hi) = (layout.visual_start() as usize, layout.action_start() as usize);
    let mut ids = sample.input_ids[..sample.length].to_vec();
    let mut frames = Vec::with_capacity(spans.len() - from_frame);
    for span in &spans[from_frame..] {
        let mut codes = Vec::with_capacity(span.len());
        for p in span.clone() {
            // Causal: the logits at p − 1 see ids[..p] only, so the prefix is all it needs.
            let logits = last_logits(model, &ids[..p], sample.q_pos, device);
            let code = argmax(&logits[lo..hi]);
            ids[p] = layout.visual_id(code as u32);
            codes.push(code as u32);
        }
        frames.push(codes);
    }
    Ok((ids, frames))
}

/// A sample's frames as VQ codes: every frame as logged, and the frames from `first` on as the
/// world model imagined them.
pub struct ImaginedFrames {
    pub sample: Sample,
    /// Every frame's logged codes, in chunk order.
    pub logged: Vec<Vec<u32>>,
    /// The imagined codes of frames `first..`.
    pub imagined: Vec<Vec<u32>>,
    pub first: usize,
}

/// The future frames of `sample` (t + 1 s on; frames 0 and 1 are the history t − 1 s and t)
/// imagined by [`imagine_frames`], next to the logged ones.
pub fn imagine_future<B: Backend>(
    model: &WorldModel<B>,
    layout: &VocabLayout,
    sample: Sample,
    device: &B::Device,
) -> Result<ImaginedFrames> {
    let first = 2;
    let start = layout.visual_start();
    let logged = frame_spans(&sample.input_ids[..sample.length])
        .into_iter()
        .map(|r| sample.input_ids[r].iter().map(|&id| id - start).collect())
        .collect();
    let (_, imagined) = imagine_frames(model, layout, &sample, first, device)?;
    Ok(ImaginedFrames { sample, logged, imagined, first })
}

/// Next-token logits after `prefix` (Q at `q_pos` takes the latent query, as in training).
fn last_logits<B: Backend>(model: &WorldModel<B>, prefix: &[u32], q_pos: usize, device: &B::Device) -> Vec<f32> {
    let n = prefix.len();
    let ids: Vec<i32> = prefix.iter().map(|&x| x as i32).collect();
    let input = Tensor::<B, 2, Int>::from_data(TensorData::new(ids, [1, n]), device);
    let query: Vec<f32> = (0..n).map(|i| if i == q_pos { 1.0 } else { 0.0 }).collect();
    let query_mask = Tensor::<B, 2>::from_data(TensorData::new(query, [1, n]), device);
    let hidden = model.hidden_states(input, query_mask);
    let [_, _, d] = hidden.dims();
    let last = hidden.slice([0..1, n - 1..n, 0..d]);
    model.logits(last).into_data().convert::<f32>().to_vec().expect("f32 logits")
}

fn argmax(values: &[f32]) -> usize {
    values.iter().enumerate().fold(0, |best, (i, &v)| if v > values[best] { i } else { best })
}

/// Teacher-forced accuracy of one modality: correct / targets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Accuracy {
    pub correct: u64,
    pub targets: u64,
}

impl Accuracy {
    pub fn rate(&self) -> f64 {
        if self.targets == 0 { 0.0 } else { self.correct as f64 / self.targets as f64 }
    }
}

/// World-model metrics over a set of samples.
#[derive(Clone, Debug, Default, Serialize)]
pub struct WorldModelReport {
    pub samples: usize,
    pub language: Accuracy,
    pub vision: Accuracy,
    pub action: Accuracy,
    /// Per-target cross-entropy by modality (the training loss's terms, unweighted means).
    pub ce_language: f64,
    pub ce_vision: f64,
    pub ce_action: f64,
    /// Mean over samples of ‖ẑ2 − z2‖² / dim(z2).
    pub latent_mse: f64,
}

/// Next-token accuracy per modality (argmax over the whole vocabulary, as a user of the LM head
/// would take it), the cross-entropy terms and the latent MSE, in micro-batches of `batch_size`.
pub fn evaluate_world_model<B: Backend>(
    model: &WorldModel<B>,
    layout: &VocabLayout,
    samples: &[&Sample],
    batch_size: usize,
    device: &B::Device,
    progress: &mut dyn FnMut(usize, usize),
) -> WorldModelReport {
    let mut report = WorldModelReport { samples: samples.len(), ..Default::default() };
    let (mut ce, mut latent) = ([0.0f64; 3], 0.0f64);
    for (k, chunk) in samples.chunks(batch_size.max(1)).enumerate() {
        // λ_vision 1 so each CE term is a plain mean over that modality's targets.
        let batch = PretrainBatch::from_samples(chunk, layout, 1.0);
        let terms = evaluate_batch(model, &batch, 1.0, device);
        let rows = chunk.len() as f64;
        ce[0] += terms["ce_language"] * rows;
        ce[1] += terms["ce_vision"] * rows;
        ce[2] += terms["ce_action"] * rows;
        latent += terms["latent_mse"] * rows;
        let predicted = predicted_tokens(model, &batch, device);
        for (i, &label) in batch.labels.iter().enumerate() {
            if label == IGNORE {
                continue;
            }
            let slot = match Modality::from_code(batch.target_modality[i]) {
                Some(Modality::Language) => &mut report.language,
                Some(Modality::Vision) => &mut report.vision,
                Some(Modality::Action) => &mut report.action,
                _ => continue,
            };
            slot.targets += 1;
            slot.correct += (predicted[i] == label) as u64;
        }
        progress((k * batch_size + chunk.len()).min(samples.len()), samples.len());
    }
    let n = samples.len().max(1) as f64;
    (report.ce_language, report.ce_vision, report.ce_action) = (ce[0] / n, ce[1] / n, ce[2] / n);
    report.latent_mse = latent / n;
    report
}

/// Argmax of the logits at every position, [batch * seq].
fn predicted_tokens<B: Backend>(model: &WorldModel<B>, batch: &PretrainBatch, device: &B::Device) -> Vec<i32> {
    let (b, s) = (batch.batch, batch.seq_len);
    let input = Tensor::<B, 2, Int>::from_data(TensorData::new(batch.input_ids.clone(), [b, s]), device);
    let mut query = vec![0.0f32; b * s];
    for (row, &q) in batch.q_positions.iter().enumerate() {
        query[row * s + q as usize] = 1.0;
    }
    let query_mask = Tensor::<B, 2>::from_data(TensorData::new(query, [b, s]), device);
    let logits = model.logits(model.hidden_states(input, query_mask));
    logits
        .argmax(2)
        .into_data()
        .convert::<i64>()
        .to_vec::<i64>()
        .expect("argmax ids")
        .into_iter()
        .map(|x| x as i32)
        .collect()
}

#[cfg(test)]
mod tests {
    use burn::backend::NdArray;

    use super::*;
    use crate::config::ModelConfig;
    use crate::model::world_model::WorldModelDims;

    type Cpu = NdArray<f32>;

    fn layout() -> VocabLayout {
        VocabLayout { specials: 8, language: 4, visual: 6, action: 6 }
    }

    fn model() -> WorldModel<Cpu> {
        let dims = WorldModelDims {
            model: ModelConfig {
                hidden_size: 16,
                num_hidden_layers: 2,
                num_attention_heads: 2,
                num_key_value_heads: 1,
                intermediate_size: 24,
                rope_theta: 10_000.0,
                rms_norm_eps: 1e-5,
                latent_hidden_size: 8,
                // Large weights so argmax choices differ from position to position.
                initializer_range: 0.5,
            },
            vocab_size: layout().vocab_size() as usize,
            latent_dim: 3,
        };
        WorldModel::new(&dims, 7, &Default::default())
    }

    /// `[bos] (L [boi] V V V [eoi] [boa] A [eoa])×3` with Q after the second frame, padded.
    fn sample() -> Sample {
        let l = layout();
        let mut ids = vec![vocab::BOS];
        let mut q_pos = 0;
        for j in 0..3u32 {
            ids.extend([l.language_id(j % 4), vocab::BOI]);
            ids.extend((0..3).map(|k| l.visual_id((j + k) % 6)));
            ids.push(vocab::EOI);
            if j == 1 {
                q_pos = ids.len();
                ids.push(vocab::QUERY);
            }
            ids.extend([vocab::BOA, l.action_id(j), vocab::EOA]);
        }
        let length = ids.len();
        ids.resize(length + 4, vocab::PAD);
        Sample {
            modality: ids.iter().map(|&x| l.modality(x) as u8).collect(),
            input_ids: ids,
            q_pos,
            length,
            z2: vec![0.1, -0.2, 0.3],
            history: vec![],
            future: vec![],
            future_poses: vec![],
            command: 0,
            origin: None,
        }
    }

    #[test]
    fn frame_spans_find_every_frame_between_boi_and_eoi() {
        let s = sample();
        let spans = frame_spans(&s.input_ids);
        assert_eq!(spans.len(), 3);
        for span in &spans {
            assert_eq!(span.len(), 3);
            assert_eq!(s.input_ids[span.start - 1], vocab::BOI);
            assert_eq!(s.input_ids[span.end], vocab::EOI);
        }
    }

    #[test]
    fn generated_frames_are_the_model_s_own_greedy_choices_and_leave_the_rest_alone() {
        let (m, l, s) = (model(), layout(), sample());
        let device = Default::default();
        let (ids, frames) = imagine_frames(&m, &l, &s, 1, &device).unwrap();
        let spans = frame_spans(&s.input_ids);
        assert_eq!(frames.len(), 2);
        // Only the generated frames' visual positions changed.
        for (i, (&a, &b)) in ids.iter().zip(&s.input_ids[..s.length]).enumerate() {
            if !spans[1..].iter().any(|r| r.contains(&i)) {
                assert_eq!(a, b, "position {i} outside the generated frames changed");
            }
        }
        // Self-consistency of greedy causal decoding: one teacher-forced pass over the final
        // sequence picks, at every generated position, exactly the token written there.
        let mut full = s.clone();
        full.input_ids[..s.length].copy_from_slice(&ids);
        let batch = PretrainBatch::from_samples(&[&full], &l, 1.0);
        let n = full.input_ids.len();
        let input = Tensor::<Cpu, 2, Int>::from_data(TensorData::new(batch.input_ids.clone(), [1, n]), &device);
        let q: Vec<f32> = (0..n).map(|i| if i == s.q_pos { 1.0 } else { 0.0 }).collect();
        let logits = m.logits(m.hidden_states(input, Tensor::from_data(TensorData::new(q, [1, n]), &device)));
        let logits: Vec<f32> = logits.into_data().to_vec().unwrap();
        let vocab_size = l.vocab_size() as usize;
        let (lo, hi) = (l.visual_start() as usize, l.action_start() as usize);
        for (frame, span) in frames.iter().zip(&spans[1..]) {
            for (&code, p) in frame.iter().zip(span.clone()) {
                let row = &logits[(p - 1) * vocab_size..p * vocab_size];
                assert_eq!(code as usize, argmax(&row[lo..hi]), "position {p}");
                assert_eq!(ids[p], l.visual_id(code));
            }
        }
        // Deterministic.
        assert_eq!(imagine_frames(&m, &l, &s, 1, &device).unwrap().1, frames);
        // The future frames (from the third on) next to the logged codes of every frame.
        let f = imagine_future(&m, &l, s.clone(), &device).unwrap();
        assert_eq!(f.logged, vec![vec![0, 1, 2], vec![1, 2, 3], vec![2, 3, 4]]);
        assert_eq!(f.imagined, imagine_frames(&m, &l, &s, 2, &device).unwrap().1);
        assert!(imagine_frames(&m, &l, &s, 3, &device).unwrap_err().to_string().contains("3 frames"));
    }

    #[test]
    fn accuracy_counts_match_a_direct_count_over_the_targets() {
        let (m, l, s) = (model(), layout(), sample());
        let device = Default::default();
        let report = evaluate_world_model(&m, &l, &[&s, &s], 1, &device, &mut |_, _| {});
        // Targets: per chunk 1 language, 3 vision, 3 action (boa, A, eoa); the bos and specials
        // are not targets, nor is the first token.
        assert_eq!((report.language.targets, report.vision.targets, report.action.targets), (6, 18, 18));
        let batch = PretrainBatch::from_samples(&[&s], &l, 1.0);
        let predicted = predicted_tokens(&m, &batch, &device);
        let correct_vision = (0..batch.labels.len())
            .filter(|&i| batch.target_modality[i] == Modality::Vision as u8 && predicted[i] == batch.labels[i])
            .count() as u64;
        assert_eq!(report.vision.correct, 2 * correct_vision);
        assert!(report.ce_vision > 0.0 && report.latent_mse > 0.0);
    }
}
