//! Vocabulary remapping: which rows of a source model's `embed_tokens` and `lm_head` become
//! which of our ids `[specials | language | visual | action]`, and how the rows nothing maps to
//! start (the source rows' mean plus N(0, initializer_range²) noise, seeded by the job).
//!
//! The map is a JSON file (`init.vocab_map`; docs/hf.md):
//! ```json
//! { "source_vocab_size": 184622,
//!   "spans": [ { "range": "language", "source_start": 0,      "len": 151643 },
//!              { "range": "visual",   "source_start": 151854, "len": 32768 },
//!              { "range": "specials", "source_start": 151849, "len": 2, "offset": 1 } ] }
//! ```
//! A span puts `len` consecutive source ids from `source_start` at our ids from `offset`
//! (default 0) inside `range`. It is stored in every checkpoint of a run that started from it
//! (the model config's `hyworld_vocab_map`), so an export can give rows back their source ids.

use serde::{Deserialize, Serialize};

use crate::model::params::HostTensor;
use crate::rng::Rng;
use crate::tokenize::vocab::VocabLayout;
use crate::{Error, Result};

/// Our vocabulary ranges, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VocabRange {
    Specials,
    Language,
    Visual,
    Action,
}

/// Consecutive source ids placed in one of our ranges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Span {
    pub range: VocabRange,
    pub source_start: u32,
    pub len: u32,
    /// Where in `range` the first id goes.
    #[serde(default)]
    pub offset: u32,
}

/// A source vocabulary's ids mapped onto ours.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VocabMap {
    pub source_vocab_size: u32,
    pub spans: Vec<Span>,
}

impl VocabMap {
    pub fn parse(text: &str, location: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::format(location, format!("not a vocabulary map: {e}")))
    }

    /// The identity map of a source whose vocabulary is ours.
    pub fn identity(layout: &VocabLayout) -> Self {
        VocabMap {
            source_vocab_size: layout.vocab_size(),
            spans: vec![Span { range: VocabRange::Specials, source_start: 0, len: layout.vocab_size(), offset: 0 }],
        }
    }

    /// For every one of our ids, the source id it takes its rows from (None: a new row).
    /// Refuses spans outside either vocabulary and our ids mapped twice, naming the span. An
    /// identity-sized span in `specials` may run on past it (the identity map does).
    pub fn resolve(&self, layout: &VocabLayout, location: &str) -> Result<Vec<Option<u32>>> {
        let mut ours = vec![None; layout.vocab_size() as usize];
        for (i, span) in self.spans.iter().enumerate() {
            let bad = |what: String| Error::format(location, format!("spans[{i}]: {what}"));
            let (start, size) = match span.range {
                VocabRange::Specials => (0, layout.specials),
                VocabRange::Language => (layout.language_start(), layout.language),
                VocabRange::Visual => (layout.visual_start(), layout.visual),
                VocabRange::Action => (layout.action_start(), layout.action),
            };
            let whole = span.range == VocabRange::Specials && start + span.offset + span.len <= layout.vocab_size();
            if span.offset.checked_add(span.len).is_none_or(|end| end > size) && !whole {
                return Err(bad(format!(
                    "offset {} + len {} runs past our {:?} range of {size} ids",
                    span.offset, span.len, span.range
                )));
            }
            if span.source_start.checked_add(span.len).is_none_or(|end| end > self.source_vocab_size) {
                return Err(bad(format!(
                    "source ids {}..{} run past source_vocab_size {}",
                    span.source_start,
                    span.source_start as u64 + span.len as u64,
                    self.source_vocab_size
                )));
            }
            for k in 0..span.len {
                let id = (start + span.offset + k) as usize;
                if let Some(prev) = ours[id] {
                    return Err(bad(format!("our id {id} is already mapped (from source id {prev})")));
                }
                ours[id] = Some(span.source_start + k);
            }
        }
        Ok(ours)
    }
}

/// The mean of the `d`-wide rows of `data` (f64 sums): what rows no token maps to start from.
pub fn mean_row(data: &[f32], d: usize) -> Vec<f64> {
    let rows = (data.len() / d.max(1)).max(1) as f64;
    let mut mean = vec![0f64; d];
    for row in data.chunks_exact(d) {
        mean.iter_mut().zip(row).for_each(|(m, &x)| *m += x as f64);
    }
    mean.iter_mut().for_each(|m| *m /= rows);
    mean
}

/// Rows of a [V_source, d] tensor (file layout: embed_tokens and lm_head both keep a row per
/// token) rearranged into our vocabulary: mapped rows copied, the others the mean of all
/// source rows plus N(0, std²) noise from `rng`.
pub fn remap_rows(
    tensor: &HostTensor,
    ours: &[Option<u32>],
    std: f64,
    rng: &mut Rng,
    location: &str,
) -> Result<HostTensor> {
    let [v, d] = tensor.shape[..] else {
        return Err(Error::format(location, format!("tensor `{}` is not 2-D: {:?}", tensor.name, tensor.shape)));
    };
    if let Some(&Some(max)) = ours.iter().filter(|s| s.is_some()).max()
        && max as usize >= v
    {
        return Err(Error::format(
            location,
            format!("tensor `{}` has {v} rows; the vocabulary map reads source id {max}", tensor.name),
        ));
    }
    let mean = mean_row(&tensor.data, d);
    let mut data = Vec::with_capacity(ours.len() * d);
    for source in ours {
        match source {
            Some(s) => data.extend_from_slice(&tensor.data[*s as usize * d..(*s as usize + 1) * d]),
            None => data.extend(mean.iter().map(|m| (m + std * rng.normal()) as f32)),
        }
    }
    Ok(HostTensor { name: tensor.name.clone(), shape: vec![ours.len(), d], data })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> VocabLayout {
        VocabLayout { specials: 2, language: 3, visual: 2, action: 1 }
    }

    #[test]
    fn a_bigger_differently_ordered_source_maps_by_range_and_new_rows_start_at_the_mean() {
        // Source: 10 ids; its text at 6..9, its visual codes at 0..2, its bos at 9.
        let map = VocabMap::parse(
            r#"{"source_vocab_size": 10, "spans": [
                {"range": "language", "source_start": 6, "len": 3},
                {"range": "visual", "source_start": 0, "len": 2},
                {"range": "specials", "source_start": 9, "len": 1, "offset": 1}]}"#,
            "map.json",
        )
        .unwrap();
        let ours = map.resolve(&layout(), "map.json").unwrap();
        assert_eq!(ours, vec![None, Some(9), Some(6), Some(7), Some(8), Some(0), Some(1), None]);
        let source = HostTensor {
            name: "model.embed_tokens.weight".into(),
            shape: vec![10, 2],
            data: (0..20).map(|i| i as f32).collect(),
        };
        let mut rng = Rng::new(1);
        let out = remap_rows(&source, &ours, 0.0, &mut rng, "x").unwrap();
        assert_eq!(out.shape, vec![8, 2]);
        assert_eq!(&out.data[2..4], &[18.0, 19.0], "our bos is source id 9");
        assert_eq!(&out.data[4..6], &[12.0, 13.0], "our first language id is source id 6");
        assert_eq!(&out.data[10..12], &[0.0, 1.0], "our first visual id is source id 0");
        assert_eq!(&out.data[0..2], &[9.0, 10.0], "a new row is the mean of the source rows");
        assert_eq!(&out.data[14..16], &[9.0, 10.0]);
        // With noise: seeded, so the same seed gives the same rows.
        let a = remap_rows(&source, &ours, 0.02, &mut Rng::new(7), "x").unwrap();
        let b = remap_rows(&source, &ours, 0.02, &mut Rng::new(7), "x").unwrap();
        assert_eq!(a, b);
        assert_ne!(&a.data[0..2], &[9.0, 10.0]);
        assert!((a.data[0] - 9.0).abs() < 0.2);
    }

    #[test]
    fn overlapping_or_out_of_range_spans_are_named() {
        for (spans, want) in [
            (r#"[{"range": "language", "source_start": 0, "len": 4}]"#, "spans[0]"),
            (r#"[{"range": "visual", "source_start": 8, "len": 2, "offset": 0}]"#, "source_vocab_size"),
            (
                r#"[{"range": "language", "source_start": 0, "len": 2}, {"range": "language", "source_start": 3, "len": 1, "offset": 1}]"#,
                "spans[1]: our id 3 is already mapped",
            ),
        ] {
            let map = VocabMap::parse(&format!(r#"{{"source_vocab_size": 9, "spans": {spans}}}"#), "m").unwrap();
            let e = map.resolve(&layout(), "m").unwrap_err().to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
        assert!(VocabMap::parse(r#"{"source_vocab_size": 9, "spans": [], "extra": 1}"#, "m.json").is_err());
        let id = VocabMap::identity(&layout()).resolve(&layout(), "m").unwrap();
        assert_eq!(id, (0..8).map(Some).collect::<Vec<_>>());
    }
}
