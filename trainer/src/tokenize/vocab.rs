//! The one shared vocabulary, laid out in contiguous ranges `[specials | language | visual | action]`.
//!
//! The modality of a token — and so the loss weight of a target — is a function of its id range
//! alone (DriveVLA-W0's class-weight trick); `<boa>`/`<eoa>` count as action tokens.

use serde::{Deserialize, Serialize};

/// Padding (right padding; never a target).
pub const PAD: u32 = 0;
/// Start of sequence.
pub const BOS: u32 = 1;
/// End of sequence.
pub const EOS: u32 = 2;
/// Begin image.
pub const BOI: u32 = 3;
/// End image.
pub const EOI: u32 = 4;
/// Begin action chunk (an action target).
pub const BOA: u32 = 5;
/// End action chunk (an action target).
pub const EOA: u32 = 6;
/// The latent query Q (its input embedding is the learned `latent_query`).
pub const QUERY: u32 = 7;
/// Specials actually used; `tokens.specials` may reserve more.
pub const MIN_SPECIALS: u32 = 8;

/// What a token is, for the loss weight of a target.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum Modality {
    /// Specials other than boa/eoa, and padding: never a target.
    None = 0,
    Language = 1,
    Vision = 2,
    Action = 3,
}

impl Modality {
    /// From the stored `u8` code.
    pub fn from_code(code: u8) -> Option<Modality> {
        match code {
            0 => Some(Modality::None),
            1 => Some(Modality::Language),
            2 => Some(Modality::Vision),
            3 => Some(Modality::Action),
            _ => None,
        }
    }
}

/// Start offsets and sizes of the vocabulary ranges.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct VocabLayout {
    pub specials: u32,
    pub language: u32,
    pub visual: u32,
    pub action: u32,
}

impl VocabLayout {
    pub fn language_start(&self) -> u32 {
        self.specials
    }
    pub fn visual_start(&self) -> u32 {
        self.specials + self.language
    }
    pub fn action_start(&self) -> u32 {
        self.visual_start() + self.visual
    }
    pub fn vocab_size(&self) -> u32 {
        self.action_start() + self.action
    }

    /// Global id of language word `i`.
    pub fn language_id(&self, i: u32) -> u32 {
        self.language_start() + i
    }
    /// Global id of visual code `i`.
    pub fn visual_id(&self, i: u32) -> u32 {
        self.visual_start() + i
    }
    /// Global id of FAST token `i`.
    pub fn action_id(&self, i: u32) -> u32 {
        self.action_start() + i
    }

    /// Modality of a token id, from its range.
    pub fn modality(&self, id: u32) -> Modality {
        if id == BOA || id == EOA {
            Modality::Action
        } else if id < self.specials {
            Modality::None
        } else if id < self.visual_start() {
            Modality::Language
        } else if id < self.action_start() {
            Modality::Vision
        } else if id < self.vocab_size() {
            Modality::Action
        } else {
            Modality::None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_contiguous_and_modality_follows_the_range() {
        let v = VocabLayout { specials: 16, language: 10, visual: 20, action: 30 };
        assert_eq!(v.vocab_size(), 76);
        assert_eq!(v.modality(PAD), Modality::None);
        assert_eq!(v.modality(QUERY), Modality::None);
        assert_eq!(v.modality(BOI), Modality::None);
        assert_eq!(v.modality(BOA), Modality::Action);
        assert_eq!(v.modality(EOA), Modality::Action);
        assert_eq!(v.modality(15), Modality::None);
        assert_eq!(v.modality(v.language_id(0)), Modality::Language);
        assert_eq!(v.modality(v.language_id(9)), Modality::Language);
        assert_eq!(v.modality(v.visual_id(0)), Modality::Vision);
        assert_eq!(v.modality(v.visual_id(19)), Modality::Vision);
        assert_eq!(v.modality(v.action_id(0)), Modality::Action);
        assert_eq!(v.modality(v.action_id(29)), Modality::Action);
    }
}
