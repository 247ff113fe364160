//! Word-level language tokenizer for driving instructions and captions.
//!
//! The instruction vocabulary of a driving data set is small and closed ("turn left at the next
//! intersection"), so a plain word list is enough until a subword tokenizer is needed: id 0 is
//! `<unk>`, then the sorted unique lowercase words. Sorting makes the ids a pure function of the
//! word set, independent of the order the texts were seen in.

use serde::{Deserialize, Serialize};

/// The id every word outside the vocabulary maps to.
pub const UNK: u32 = 0;
const UNK_TEXT: &str = "<unk>";
const PUNCTUATION: &[char] = &['.', ',', ';', ':', '!', '?'];

/// Vocabulary: `words[0]` is `"<unk>"`, `words[1..]` is sorted and unique.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WordTokenizer {
    pub words: Vec<String>,
}

/// Whitespace split, lowercased, with `.,;:!?` stripped from both ends of each word (so "3.5"
/// and "e.g" keep their inner dots); words that were only punctuation vanish.
fn normalised_words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split_whitespace().map(|w| w.trim_matches(PUNCTUATION).to_lowercase()).filter(|w| !w.is_empty())
}

impl WordTokenizer {
    /// Build the vocabulary from every word in `texts`.
    pub fn fit<'a>(texts: impl IntoIterator<Item = &'a str>) -> Self {
        Self::from_words(texts.into_iter().flat_map(normalised_words))
    }

    /// Build the vocabulary from a word list (normalised like text; `<unk>` and duplicates are
    /// dropped, order does not matter).
    pub fn from_words<S: AsRef<str>>(words: impl IntoIterator<Item = S>) -> Self {
        let mut list: Vec<String> = words
            .into_iter()
            .flat_map(|w| normalised_words(w.as_ref()).collect::<Vec<_>>())
            .filter(|w| w != UNK_TEXT)
            .collect();
        list.sort_unstable();
        list.dedup();
        let mut all = Vec::with_capacity(list.len() + 1);
        all.push(UNK_TEXT.to_string());
        all.extend(list);
        WordTokenizer { words: all }
    }

    /// Number of ids, `<unk>` included.
    pub fn vocab_size(&self) -> u32 {
        self.words.len() as u32
    }

    /// Ids of the words of `text`; unknown words map to [`UNK`].
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let known = self.words.get(1..).unwrap_or_default();
        normalised_words(text)
            .map(|w| match known.binary_search(&w) {
                Ok(i) => i as u32 + 1,
                Err(_) => UNK,
            })
            .collect()
    }

    /// Words of `ids` joined by single spaces; ids outside the vocabulary read as `<unk>`.
    pub fn decode(&self, ids: &[u32]) -> String {
        ids.iter().map(|&i| self.words.get(i as usize).map_or(UNK_TEXT, String::as_str)).collect::<Vec<_>>().join(" ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vocabulary_is_unk_then_sorted_unique_lowercase_words() {
        let tok = WordTokenizer::fit(["Turn left.", "turn RIGHT, then stop!"]);
        assert_eq!(tok.words, vec!["<unk>", "left", "right", "stop", "then", "turn"]);
        assert_eq!(tok.vocab_size(), 6);
    }

    #[test]
    fn encode_strips_punctuation_and_maps_unknown_to_zero() {
        let tok = WordTokenizer::fit(["turn left at the light"]);
        let ids = tok.encode("Turn LEFT; at the bridge?!");
        assert_eq!(tok.decode(&ids), "turn left at the <unk>");
        assert_eq!(ids[4], UNK);
        assert!(tok.encode(" ... , ").is_empty());
    }

    #[test]
    fn decode_of_encode_is_normalised_text_and_bad_ids_are_unk() {
        let tok = WordTokenizer::fit(["keep lane at 3.5 m/s"]);
        assert_eq!(tok.decode(&tok.encode("Keep lane at 3.5 m/s.")), "keep lane at 3.5 m/s");
        assert_eq!(tok.decode(&[99]), "<unk>");
    }

    #[test]
    fn from_words_ignores_order_duplicates_and_unk() {
        let a = WordTokenizer::from_words(["b", "A", "<unk>", "a"]);
        let b = WordTokenizer::fit(["a b"]);
        assert_eq!(a, b);
        let json = serde_json::to_string(&a).unwrap();
        assert_eq!(serde_json::from_str::<WordTokenizer>(&json).unwrap(), a);
    }
}
