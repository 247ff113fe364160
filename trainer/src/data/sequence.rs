//! The pre-training token sequence (SPEC §2):
//! `S = [bos] L1 [boi] V1 [eoi] [boa] A1 [eoa]  L2 [boi] V2 [eoi] Q [boa] A2 [eoa] … LN VN AN`,
//! right-padded to a fixed length; the query Q sits right after the current frame V2.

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
}
