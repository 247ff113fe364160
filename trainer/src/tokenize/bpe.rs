//! Byte-pair encoding over integer symbol sequences.
//!
//! The FAST action tokenizer quantises DCT coefficients into small integer symbols and then
//! compresses the symbol stream with BPE, exactly like a text tokenizer compresses bytes. This
//! module is that BPE: training (most frequent adjacent pair, deterministic tie-break), encoding
//! by merge rank (the Hugging Face convention, so a trained merge list means the same thing here
//! and there) and decoding by recursive expansion.
//!
//! Token ids: `0..alphabet` are the base symbols; merge `i` creates id `alphabet + i`.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// A trained merge list over an alphabet of `alphabet` base symbols.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bpe {
    pub alphabet: u32,
    pub merges: Vec<(u32, u32)>,
}

/// Multiply-rotate hash for small integer keys. Training does millions of pair look-ups and the
/// keys are not attacker-controlled, so SipHash's cost buys nothing here.
#[derive(Default, Clone, Copy)]
struct IntHasher(u64);

impl Hasher for IntHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_u32(&mut self, i: u32) {
        self.write_u64(u64::from(i));
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x517C_C1B7_2722_0A95);
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type FastMap<K, V> = HashMap<K, V, BuildHasherDefault<IntHasher>>;
type FastSet<K> = HashSet<K, BuildHasherDefault<IntHasher>>;

/// Non-overlapping adjacent pairs of `seq`, left to right. In a run `a a a` the pair `(a, a)` is
/// counted once, because merging can only ever replace one of the two overlapping occurrences;
/// counting both would make training prefer merges that do not shorten the data as claimed.
fn pairs_of(seq: &[u32], mut visit: impl FnMut((u32, u32))) {
    let mut i = 0;
    while i + 1 < seq.len() {
        let pair = (seq[i], seq[i + 1]);
        visit(pair);
        if pair.0 == pair.1 && i + 2 < seq.len() && seq[i + 2] == pair.0 {
            // The next position would overlap the occurrence just counted.
            i += 2;
        } else {
            i += 1;
        }
    }
}

/// Replace every non-overlapping occurrence of `pair`, left to right, by `new_id`.
fn merge_in_place(seq: &mut Vec<u32>, pair: (u32, u32), new_id: u32) -> bool {
    let mut changed = false;
    let mut out = 0;
    let mut i = 0;
    while i < seq.len() {
        if i + 1 < seq.len() && seq[i] == pair.0 && seq[i + 1] == pair.1 {
            seq[out] = new_id;
            i += 2;
            changed = true;
        } else {
            seq[out] = seq[i];
            i += 1;
        }
        out += 1;
    }
    seq.truncate(out);
    changed
}

impl Bpe {
    /// A tokenizer with no merges: every symbol is its own token.
    pub fn identity(alphabet: u32) -> Self {
        Bpe { alphabet, merges: Vec::new() }
    }

    /// Number of token ids: base symbols plus one per merge.
    pub fn vocab_size(&self) -> u32 {
        self.alphabet + self.merges.len() as u32
    }

    /// Learn merges until the vocabulary reaches `vocab_size` or the most frequent pair occurs
    /// fewer than `min_frequency` times. Ties between equally frequent pairs go to the smallest
    /// `(a, b)`, so training is a pure function of its inputs. Merges never cross sequences.
    pub fn train(sequences: &[Vec<u32>], alphabet: u32, vocab_size: u32, min_frequency: u32) -> Result<Bpe> {
        if vocab_size < alphabet {
            return Err(Error::config(
                "vocab_size",
                format!("({vocab_size}) must be at least the alphabet of {alphabet} base symbols"),
            ));
        }
        // Identical sequences behave identically, so train on unique ones weighted by count;
        // quantised action chunks repeat a lot, which makes this the main saving.
        let mut unique: HashMap<&[u32], u64> = HashMap::new();
        for (index, seq) in sequences.iter().enumerate() {
            if let Some(&bad) = seq.iter().find(|&&s| s >= alphabet) {
                return Err(Error::Invalid(format!(
                    "bpe training sequence {index}: symbol {bad} is outside the alphabet of {alphabet}"
                )));
            }
            *unique.entry(seq.as_slice()).or_insert(0) += 1;
        }
        let mut words: Vec<(Vec<u32>, u64)> = unique.into_iter().map(|(s, c)| (s.to_vec(), c)).collect();
        // Sorting makes the internal state independent of hash order (the result already is).
        words.sort_unstable();

        let mut counts: FastMap<(u32, u32), u64> = FastMap::default();
        // Words that contained each pair at some point; may hold stale or repeated entries,
        // which only cost a skipped scan.
        let mut holders: FastMap<(u32, u32), Vec<usize>> = FastMap::default();
        for (w, (seq, freq)) in words.iter().enumerate() {
            pairs_of(seq, |p| {
                *counts.entry(p).or_insert(0) += freq;
                holders.entry(p).or_default().push(w);
            });
        }
        // Max-heap on (count, smallest pair); entries go stale when counts change and are
        // skipped on pop, so every live count always has a matching entry.
        let mut heap: BinaryHeap<(u64, Reverse<(u32, u32)>)> = counts.iter().map(|(&p, &c)| (c, Reverse(p))).collect();

        let mut merges = Vec::new();
        let min_frequency = u64::from(min_frequency.max(1));
        let mut touched: FastSet<(u32, u32)> = FastSet::default();
        while alphabet + (merges.len() as u32) < vocab_size {
            let Some((count, Reverse(pair))) = heap.pop() else {
                break;
            };
            if counts.get(&pair).copied().unwrap_or(0) != count {
                continue;
            }
            if count < min_frequency {
                break;
            }
            let new_id = alphabet + merges.len() as u32;
            merges.push(pair);

            let mut affected = holders.remove(&pair).unwrap_or_default();
            affected.sort_unstable();
            affected.dedup();
            touched.clear();
            for w in affected {
                let (seq, freq) = &mut words[w];
                let freq = *freq;
                if !seq.windows(2).any(|x| x[0] == pair.0 && x[1] == pair.1) {
                    continue;
                }
                pairs_of(seq, |p| {
                    if let Some(c) = counts.get_mut(&p) {
                        *c -= freq;
                    }
                    touched.insert(p);
                });
                merge_in_place(seq, pair, new_id);
                pairs_of(seq, |p| {
                    *counts.entry(p).or_insert(0) += freq;
                    if p.0 == new_id || p.1 == new_id {
                        holders.entry(p).or_default().push(w);
                    }
                    touched.insert(p);
                });
            }
            counts.remove(&pair);
            for p in touched.iter() {
                match counts.get(p).copied() {
                    Some(0) => {
                        counts.remove(p);
                    }
                    Some(c) => heap.push((c, Reverse(*p))),
                    None => {}
                }
            }
        }
        Ok(Bpe { alphabet, merges })
    }

    /// Encode base symbols: the merge list applied in order, which equals HF-style lowest-rank-
    /// first merging because a merge can only form pairs containing its own, newer id. A bitset
    /// of the ids present skips merges that cannot apply, so no per-call look-up table is built.
    /// Symbols outside the alphabet are passed through unchanged (callers clamp beforehand).
    pub fn encode(&self, symbols: &[u32]) -> Vec<u32> {
        let mut seq = symbols.to_vec();
        if self.merges.is_empty() || seq.len() < 2 {
            return seq;
        }
        let vocab = self.vocab_size() as usize;
        let mut present = vec![0u64; vocab.div_ceil(64)];
        let has = |bits: &[u64], id: u32| {
            let id = id as usize;
            id < vocab && bits[id / 64] & (1 << (id % 64)) != 0
        };
        for &s in &seq {
            if (s as usize) < vocab {
                present[s as usize / 64] |= 1 << (s % 64);
            }
        }
        for (i, &(a, b)) in self.merges.iter().enumerate() {
            if seq.len() < 2 {
                break;
            }
            if has(&present, a) && has(&present, b) {
                let id = self.alphabet + i as u32;
                if merge_in_place(&mut seq, (a, b), id) {
                    present[id as usize / 64] |= 1 << (id % 64);
                }
            }
        }
        seq
    }

    /// Expand token ids back into base symbols.
    pub fn decode(&self, ids: &[u32]) -> Result<Vec<u32>> {
        let vocab = self.vocab_size();
        let mut out = Vec::with_capacity(ids.len() * 2);
        let mut stack = Vec::new();
        for &id in ids {
            if id >= vocab {
                return Err(Error::Invalid(format!("bpe token id {id} is outside the vocabulary of {vocab}")));
            }
            stack.push(id);
            while let Some(t) = stack.pop() {
                if t < self.alphabet {
                    out.push(t);
                    continue;
                }
                let (a, b) = self.merges[(t - self.alphabet) as usize];
                // A merge may only refer to older ids; otherwise a hand-edited or corrupt
                // merge list could expand forever.
                if a >= t || b >= t {
                    return Err(Error::Invalid(format!("bpe merge for token {t} refers to a newer token ({a}, {b})")));
                }
                stack.push(b);
                stack.push(a);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random_sequences(n: usize, len: usize, alphabet: u32, seed: u64) -> Vec<Vec<u32>> {
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|_| {
                (0..len)
                    .map(|_| {
                        // Skewed so that some pairs are clearly more frequent than others.
                        let u = rng.uniform();
                        ((u * u) * alphabet as f64) as u32
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn merges_most_frequent_pair_first() {
        let seqs = vec![vec![1, 2, 1, 2, 3], vec![1, 2, 4], vec![3, 4]];
        let bpe = Bpe::train(&seqs, 5, 6, 2).unwrap();
        assert_eq!(bpe.merges, vec![(1, 2)]);
        assert_eq!(bpe.encode(&[1, 2, 1, 2, 3]), vec![5, 5, 3]);
    }

    #[test]
    fn ties_break_towards_smallest_pair() {
        let seqs = vec![vec![3, 4], vec![3, 4], vec![1, 2], vec![1, 2]];
        let bpe = Bpe::train(&seqs, 5, 7, 2).unwrap();
        assert_eq!(bpe.merges, vec![(1, 2), (3, 4)]);
    }

    #[test]
    fn overlapping_runs_are_counted_once() {
        // `0 0 0` holds one mergeable (0, 0); `1 2` twice beats it.
        let seqs = vec![vec![0, 0, 0], vec![1, 2, 9, 1, 2]];
        let bpe = Bpe::train(&seqs, 10, 11, 1).unwrap();
        assert_eq!(bpe.merges, vec![(1, 2)]);
        let runs = vec![vec![0, 0, 0, 0]];
        let bpe = Bpe::train(&runs, 10, 12, 1).unwrap();
        assert_eq!(bpe.merges, vec![(0, 0), (10, 10)]);
        assert_eq!(bpe.encode(&[0, 0, 0, 0]), vec![11]);
    }

    #[test]
    fn merges_never_cross_sequence_boundaries() {
        let seqs = vec![vec![1], vec![2], vec![1], vec![2], vec![1], vec![2]];
        let bpe = Bpe::train(&seqs, 3, 10, 1).unwrap();
        assert!(bpe.merges.is_empty());
    }

    #[test]
    fn stops_below_min_frequency() {
        let seqs = vec![vec![1, 2, 1, 2], vec![3, 4]];
        let bpe = Bpe::train(&seqs, 5, 100, 2).unwrap();
        assert_eq!(bpe.merges, vec![(1, 2)]);
        assert_eq!(bpe.vocab_size(), 6);
    }

    #[test]
    fn vocab_smaller_than_alphabet_is_an_error_naming_vocab_size() {
        let err = Bpe::train(&[vec![0, 1]], 10, 5, 2).unwrap_err();
        assert!(err.to_string().contains("vocab_size"), "{err}");
    }

    #[test]
    fn out_of_alphabet_training_symbol_is_an_error() {
        assert!(Bpe::train(&[vec![0, 10]], 10, 20, 2).is_err());
    }

    #[test]
    fn round_trip_is_exact_and_encoding_matches_training() {
        let seqs = random_sequences(2000, 12, 16, 3);
        let bpe = Bpe::train(&seqs, 16, 200, 2).unwrap();
        assert!(bpe.merges.len() > 50);
        for s in &seqs {
            let ids = bpe.encode(s);
            assert!(ids.iter().all(|&t| t < bpe.vocab_size()));
            assert_eq!(&bpe.decode(&ids).unwrap(), s);
        }
        // HF-style encoding (repeatedly merge the lowest-rank pair present) gives the same ids.
        let ranks: HashMap<(u32, u32), usize> = bpe.merges.iter().enumerate().map(|(i, &p)| (p, i)).collect();
        for s in seqs.iter().take(300) {
            let mut seq = s.clone();
            while let Some(r) = seq.windows(2).filter_map(|w| ranks.get(&(w[0], w[1]))).min() {
                merge_in_place(&mut seq, bpe.merges[*r], bpe.alphabet + *r as u32);
            }
            assert_eq!(seq, bpe.encode(s));
        }
    }

    #[test]
    fn training_matches_naive_recount_reference() {
        let seqs = random_sequences(300, 9, 6, 11);
        let bpe = Bpe::train(&seqs, 6, 60, 2).unwrap();
        // Reference: recount everything after each merge.
        let mut work = seqs.clone();
        let mut merges = Vec::new();
        while 6 + (merges.len() as u32) < 60 {
            let mut counts: HashMap<(u32, u32), u64> = HashMap::new();
            for s in &work {
                pairs_of(s, |p| *counts.entry(p).or_insert(0) += 1);
            }
            let Some((&p, &c)) = counts.iter().max_by_key(|&(&p, &c)| (c, Reverse(p))) else {
                break;
            };
            if c < 2 {
                break;
            }
            let id = 6 + merges.len() as u32;
            merges.push(p);
            for s in &mut work {
                merge_in_place(s, p, id);
            }
        }
        assert_eq!(bpe.merges, merges);
    }

    #[test]
    fn reduces_length_on_repetitive_data() {
        let seqs: Vec<Vec<u32>> = (0..500).map(|i| vec![3, 1, 4, 1, 5, 9, (i % 3) as u32]).collect();
        let bpe = Bpe::train(&seqs, 10, 40, 2).unwrap();
        let before: usize = seqs.iter().map(Vec::len).sum();
        let after: usize = seqs.iter().map(|s| bpe.encode(s).len()).sum();
        assert!(after * 3 < before, "{after} vs {before}");
    }

    #[test]
    fn training_twice_gives_identical_merges() {
        let seqs = random_sequences(1000, 10, 12, 5);
        let a = Bpe::train(&seqs, 12, 150, 2).unwrap();
        let b = Bpe::train(&seqs, 12, 150, 2).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn decode_rejects_ids_outside_vocab_and_self_referential_merges() {
        let bpe = Bpe { alphabet: 4, merges: vec![(0, 1)] };
        assert_eq!(bpe.decode(&[4, 2]).unwrap(), vec![0, 1, 2]);
        assert!(bpe.decode(&[5]).is_err());
        let bad = Bpe { alphabet: 4, merges: vec![(4, 1)] };
        assert!(bad.decode(&[4]).is_err());
    }

    #[test]
    fn serde_round_trip() {
        let bpe = Bpe { alphabet: 7, merges: vec![(1, 2), (7, 3)] };
        let json = serde_json::to_string(&bpe).unwrap();
        assert_eq!(serde_json::from_str::<Bpe>(&json).unwrap(), bpe);
    }
}
