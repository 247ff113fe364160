//! The pre-training token sequence (SPEC §2):
//! `S = [bos] L1 [boi] V1 [eoi] [boa] A1 [eoa]  L2 [boi] V2 [eoi] Q [boa] A2 [eoa] … LN VN AN`,
//! right-padded to a fixed length; the query Q sits right after the current frame V2. The
//! paper's ablation variants drop parts of it at batch time ([`drop_parts`], `[pretrain]`).

use crate::config::PretrainConfig;
use crate::tokenize::vocab::{self, VocabLayout};
use crate::{Error, Result};

/// Tokens of one chunk, as *local* ids of each tokenizer (word id, VQ code, FAST id).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ChunkTokens {
    pub language: Vec<u32>,
    pub visual: Vec<u32>,
    pub action: Vec<u32>,
}

/// A built, padded sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct BuiltSequence {
    /// Global ids, `seq_len` long.
    pub input_ids: Vec<u32>,
    /// Modality code of every token (by its id range).
    pub modality: Vec<u8>,
    /// Index of the Q token.
    pub q_pos: usize,
    /// Tokens before padding.
    pub length: usize,
}

/// Assemble the sequence; `query_chunk` is the 0-based chunk after whose frame Q goes (1 = V2).
pub fn build_pretrain_sequence(
    layout: &VocabLayout,
    chunks: &[ChunkTokens],
    query_chunk: usize,
    seq_len: usize,
) -> Result<BuiltSequence> {
    if query_chunk >= chunks.len() {
        return Err(Error::Invalid(format!("query chunk {query_chunk} but only {} chunks", chunks.len())));
    }
    let mut ids = vec![vocab::BOS];
    let mut q_pos = 0;
    for (j, chunk) in chunks.iter().enumerate() {
        ids.extend(chunk.language.iter().map(|&w| layout.language_id(w)));
        ids.push(vocab::BOI);
        ids.extend(chunk.visual.iter().map(|&c| layout.visual_id(c)));
        ids.push(vocab::EOI);
        if j == query_chunk {
            q_pos = ids.len();
            ids.push(vocab::QUERY);
        }
        ids.push(vocab::BOA);
        ids.extend(chunk.action.iter().map(|&a| layout.action_id(a)));
        ids.push(vocab::EOA);
    }
    let length = ids.len();
    if length > seq_len {
        return Err(Error::config(
            "data.seq_len",
            format!("is {seq_len} but a sample needs {length} tokens; raise it"),
        ));
    }
    ids.resize(seq_len, vocab::PAD);
    let modality = ids.iter().map(|&id| layout.modality(id) as u8).collect();
    Ok(BuiltSequence { input_ids: ids, modality, q_pos, length })
}

/// A built sequence (`ids`, padded, Q at `q_pos`) without the parts `parts` switches off,
/// padded again to its length; the new Q position, `None` without Q.
pub fn drop_parts(ids: &[u32], q_pos: usize, parts: &PretrainConfig) -> (Vec<u32>, Option<usize>) {
    let mut out = Vec::with_capacity(ids.len());
    let mut new_q = None;
    let mut in_future_frame = false;
    for (i, &id) in ids.iter().enumerate().take_while(|&(_, &id)| id != vocab::PAD) {
        if i == q_pos && id == vocab::QUERY {
            if parts.query_token {
                new_q = Some(out.len());
                out.push(id);
            }
            continue;
        }
        // Frames after Q are the future ones (Q follows the current frame's [eoi]).
        if !parts.future_vision && i > q_pos {
            in_future_frame |= id == vocab::BOI;
            if in_future_frame {
                in_future_frame = id != vocab::EOI;
                continue;
            }
        }
        out.push(id);
    }
    out.resize(ids.len(), vocab::PAD);
    (out, new_q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenize::vocab::Modality;

    fn layout() -> VocabLayout {
        VocabLayout { specials: 16, language: 8, visual: 10, action: 12 }
    }

    fn chunks(n: usize) -> Vec<ChunkTokens> {
        (0..n)
            .map(|j| ChunkTokens {
                language: vec![j as u32 % 8],
                visual: vec![1, 2, 3, 4],
                action: vec![5, (j % 12) as u32],
            })
            .collect()
    }

    #[test]
    fn query_sits_right_after_the_current_frame_and_before_its_actions() {
        let l = layout();
        let s = build_pretrain_sequence(&l, &chunks(6), 1, 80).unwrap();
        // [bos] + chunk (1 + 1 + 4 + 1 + 1 + 2 + 1 = 11) → V2's eoi at 1 + 11 + 6 = 18.
        assert_eq!(s.input_ids[0], vocab::BOS);
        assert_eq!(s.input_ids[s.q_pos - 1], vocab::EOI);
        assert_eq!(s.input_ids[s.q_pos], vocab::QUERY);
        assert_eq!(s.input_ids[s.q_pos + 1], vocab::BOA);
        assert_eq!(s.q_pos, 19);
        // Exactly two frames before Q.
        assert_eq!(s.input_ids[..s.q_pos].iter().filter(|&&x| x == vocab::BOI).count(), 2);
        assert_eq!(s.length, 1 + 6 * 11 + 1);
        assert!(s.input_ids[s.length..].iter().all(|&x| x == vocab::PAD));
        assert_eq!(s.modality[s.q_pos], Modality::None as u8);
        assert_eq!(s.modality[2], Modality::None as u8); // boi
        assert_eq!(s.modality[1], Modality::Language as u8);
        assert_eq!(s.modality[3], Modality::Vision as u8);
    }

    #[test]
    fn too_long_a_sample_names_the_seq_len_field() {
        let err = build_pretrain_sequence(&layout(), &chunks(6), 1, 20).unwrap_err().to_string();
        assert!(err.starts_with("data.seq_len"), "{err}");
    }

    #[test]
    fn dropping_q_or_the_future_frames_keeps_everything_else_in_order() {
        let l = layout();
        let s = build_pretrain_sequence(&l, &chunks(6), 1, 80).unwrap();
        let count = |ids: &[u32], x: u32| ids.iter().filter(|&&t| t == x).count();
        let (full, q) = drop_parts(&s.input_ids, s.q_pos, &PretrainConfig::default());
        assert_eq!((full.as_slice(), q), (s.input_ids.as_slice(), Some(s.q_pos)));

        let (no_q, q) = drop_parts(&s.input_ids, s.q_pos, &PretrainConfig { query_token: false, future_vision: true });
        assert_eq!(q, None);
        assert_eq!(count(&no_q, vocab::QUERY), 0);
        let mut expected = s.input_ids.clone();
        expected.remove(s.q_pos);
        expected.push(vocab::PAD);
        assert_eq!(no_q, expected);

        let (no_future, q) =
            drop_parts(&s.input_ids, s.q_pos, &PretrainConfig { query_token: true, future_vision: false });
        let q = q.unwrap();
        assert_eq!((q, no_future[q]), (s.q_pos, vocab::QUERY));
        // Only the history's two frames are left; every chunk keeps its language and actions.
        assert_eq!(count(&no_future, vocab::BOI), 2);
        assert_eq!(count(&no_future, vocab::EOI), 2);
        assert_eq!(count(&no_future, vocab::EOA), 6);
        let vision = |ids: &[u32]| ids.iter().filter(|&&t| l.modality(t) == Modality::Vision).count();
        assert_eq!(vision(&no_future), 2 * 4);
        assert_eq!(no_future[..=q], s.input_ids[..=s.q_pos]);
        assert_eq!(no_future.len(), s.input_ids.len());
        // Each future chunk lost [boi] + 4 codes + [eoi].
        assert_eq!(no_future.iter().filter(|&&t| t != vocab::PAD).count(), s.length - 4 * 6);

        let (neither, q) =
            drop_parts(&s.input_ids, s.q_pos, &PretrainConfig { query_token: false, future_vision: false });
        assert_eq!(q, None);
        assert_eq!(neither.iter().filter(|&&t| t != vocab::PAD).count(), s.length - 4 * 6 - 1);
    }
}
