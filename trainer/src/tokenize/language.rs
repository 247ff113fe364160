//! The language tokens (`tokens.language_tokenizer`): the built-in word list, or a Hugging Face
//! `tokenizer.json` (Emu3's Qwen-style byte-level BPE, say) run by Hugging Face's own
//! `tokenizers` library, whose vocabulary is the whole language range.

use crate::tokenize::words::WordTokenizer;
use crate::{Error, Result};

/// A language tokenizer ready to encode.
pub enum LanguageTokenizer<'a> {
    Words(&'a WordTokenizer),
    Hf(Box<tokenizers::Tokenizer>),
}

impl<'a> LanguageTokenizer<'a> {
    /// Parse a `tokenizer.json` (its text; `location` names it in errors).
    pub fn hf(json: &str, location: &str) -> Result<Self> {
        let tokenizer: tokenizers::Tokenizer =
            json.parse().map_err(|e| Error::format(location, format!("not a Hugging Face tokenizer.json: {e}")))?;
        Ok(LanguageTokenizer::Hf(Box::new(tokenizer)))
    }

    /// Ids the tokenizer can give, added tokens included.
    pub fn vocab_size(&self) -> u32 {
        match self {
            LanguageTokenizer::Words(w) => w.vocab_size(),
            LanguageTokenizer::Hf(t) => t.get_vocab_size(true) as u32,
        }
    }

    /// Ids of `text` in the language range (0-based), without the tokenizer's own specials
    /// (our sequences have theirs).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        match self {
            LanguageTokenizer::Words(w) => Ok(w.encode(text)),
            LanguageTokenizer::Hf(t) => Ok(t
                .encode(text, false)
                .map_err(|e| Error::Invalid(format!("tokenizer.json cannot encode {text:?}: {e}")))?
                .get_ids()
                .to_vec()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A word-level tokenizer.json as the Python `tokenizers` package writes one.
    const WORD_LEVEL: &str = r#"{"version": "1.0", "truncation": null, "padding": null, "added_tokens": [],
        "normalizer": {"type": "Lowercase"}, "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null,
        "decoder": null, "model": {"type": "WordLevel", "vocab": {"[UNK]": 0, "turn": 1, "left": 2, "right": 3},
        "unk_token": "[UNK]"}}"#;

    #[test]
    fn a_tokenizer_json_encodes_through_the_hf_library_and_counts_its_vocabulary() {
        let t = LanguageTokenizer::hf(WORD_LEVEL, "tokenizer.json").unwrap();
        assert_eq!(t.vocab_size(), 4);
        assert_eq!(t.encode("Turn LEFT then right").unwrap(), vec![1, 2, 0, 3]);
        let e = LanguageTokenizer::hf("{\"model\": 3}", "dir/tokenizer.json").err().unwrap().to_string();
        assert!(e.contains("dir/tokenizer.json"), "{e}");
        let words = WordTokenizer::fit(["turn left"]);
        assert_eq!(LanguageTokenizer::Words(&words).encode("left turn").unwrap(), vec![1, 2]);
    }
}
