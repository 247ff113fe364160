//! The FAST action tokenizer (Pertsch et al., physical-intelligence/fast as used by openpi).
//!
//! An action chunk `a ∈ R^{T×D}` (row-major `[T][D]`, values already normalised to about
//! `[−1, 1]`) becomes discrete tokens by: an orthonormal DCT-II along time per dimension, scaling
//! and rounding the coefficients, flattening them frequency-major (all dimensions of frequency 0,
//! then frequency 1, …) so that the large low-frequency coefficients come first, shifting them to
//! non-negative symbols and compressing the symbol stream with BPE. Decoding inverts each step;
//! because the DCT is orthonormal the rounding error does not grow on the way back.

use serde::{Deserialize, Serialize};

use super::bpe::Bpe;
use crate::{Error, Result};

/// Orthonormal DCT-II (scipy `dct(x, type=2, norm="ortho")`).
pub fn dct2_ortho(x: &[f64]) -> Vec<f64> {
    let n = x.len();
    let nf = n as f64;
    (0..n)
        .map(|k| {
            let s = if k == 0 { (1.0 / nf).sqrt() } else { (2.0 / nf).sqrt() };
            let sum: f64 = x
                .iter()
                .enumerate()
                .map(|(i, &v)| v * (std::f64::consts::PI * k as f64 * (2 * i + 1) as f64 / (2.0 * nf)).cos())
                .sum();
            s * sum
        })
        .collect()
}

/// Inverse of [`dct2_ortho`]: the orthonormal DCT-III (scipy `idct(c, type=2, norm="ortho")`).
pub fn idct2_ortho(c: &[f64]) -> Vec<f64> {
    let n = c.len();
    let nf = n as f64;
    (0..n)
        .map(|i| {
            c.iter()
                .enumerate()
                .map(|(k, &v)| {
                    let s = if k == 0 { (1.0 / nf).sqrt() } else { (2.0 / nf).sqrt() };
                    s * v * (std::f64::consts::PI * k as f64 * (2 * i + 1) as f64 / (2.0 * nf)).cos()
                })
                .sum()
        })
        .collect()
}

/// A fitted FAST tokenizer: DCT/quantisation parameters plus the BPE over the symbols.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FastTokenizer {
    pub time_steps: usize,
    pub dims: usize,
    pub scale: f64,
    /// The smallest quantised coefficient seen in training; symbol = q − min_token.
    pub min_token: i32,
    /// Number of distinct symbols, `max_q − min_q + 1` over the training data.
    pub alphabet: u32,
    pub bpe: Bpe,
}

/// What [`FastTokenizer::decode_checked`] produced, with the length repair made visible.
#[derive(Clone, Debug, PartialEq)]
pub struct FastDecoded {
    /// The decoded chunk, `T·D` values row-major `[T][D]`.
    pub actions: Vec<f32>,
    /// How many coefficients the tokens expanded to before padding/truncation to `T·D`.
    pub coefficients: usize,
}

impl FastDecoded {
    /// Whether the token stream had the wrong number of coefficients (zero-padded or truncated,
    /// as DriveVLA-W0 does), i.e. the model produced a malformed action sequence.
    pub fn was_repaired(&self, time_steps: usize, dims: usize) -> bool {
        self.coefficients != time_steps * dims
    }
}

impl FastTokenizer {
    /// Scaled, rounded DCT coefficients of one chunk, flattened frequency-major.
    fn quantised(&self, chunk: &[f32], what: &str) -> Result<Vec<i64>> {
        quantise(chunk, self.time_steps, self.dims, self.scale, what)
    }

    /// Fit on training chunks (each `T·D` values, row-major `[T][D]`). `min_token` and the
    /// alphabet come from the range of the data's quantised coefficients; BPE merges fill the
    /// rest of `vocab_size` (fewer if pairs run out below frequency 2).
    pub fn fit(chunks: &[Vec<f32>], time_steps: usize, dims: usize, scale: f64, vocab_size: u32) -> Result<Self> {
        if time_steps == 0 || dims == 0 {
            return Err(Error::Invalid(format!("fast tokenizer: chunk shape {time_steps}×{dims} must be non-empty")));
        }
        if !(scale.is_finite() && scale > 0.0) {
            return Err(Error::config("tokens.fast_scale", format!("({scale}) must be positive")));
        }
        if chunks.is_empty() {
            return Err(Error::Invalid("fast tokenizer: no training chunks to fit on".into()));
        }
        let mut all = Vec::with_capacity(chunks.len());
        for (i, chunk) in chunks.iter().enumerate() {
            all.push(quantise(chunk, time_steps, dims, scale, &format!("training chunk {i}"))?);
        }
        let min_q = all.iter().flatten().copied().min().unwrap_or(0);
        let max_q = all.iter().flatten().copied().max().unwrap_or(0);
        let range = (max_q - min_q + 1) as u64;
        if range > u64::from(vocab_size) {
            return Err(Error::config(
                "tokens.action_vocab",
                format!(
                    "({vocab_size}) must hold the {range} distinct quantised DCT coefficients \
                     ({min_q}..={max_q} at scale {scale}); raise it or lower tokens.fast_scale"
                ),
            ));
        }
        let min_token = i32::try_from(min_q)
            .map_err(|_| Error::Invalid(format!("fast tokenizer: coefficient {min_q} does not fit in i32")))?;
        let alphabet = range as u32;
        let symbols: Vec<Vec<u32>> = all.iter().map(|q| q.iter().map(|&v| (v - min_q) as u32).collect()).collect();
        let bpe = Bpe::train(&symbols, alphabet, vocab_size, 2)
            .map_err(|e| Error::config("tokens.action_vocab", e.to_string()))?;
        Ok(FastTokenizer { time_steps, dims, scale, min_token, alphabet, bpe })
    }

    /// Number of token ids; every id from [`encode`](Self::encode) is below this.
    pub fn vocab_size(&self) -> u32 {
        self.bpe.vocab_size()
    }

    /// Tokens of one chunk (`T·D` values, row-major). Coefficients outside the training range
    /// are clamped to the nearest symbol, which only costs precision on unusual actions.
    pub fn encode(&self, chunk: &[f32]) -> Result<Vec<u32>> {
        let top = i64::from(self.alphabet.max(1) - 1);
        let symbols: Vec<u32> = self
            .quantised(chunk, "chunk")?
            .into_iter()
            .map(|q| (q - i64::from(self.min_token)).clamp(0, top) as u32)
            .collect();
        Ok(self.bpe.encode(&symbols))
    }

    /// Decode tokens to a `T·D` chunk (row-major). Wrong-length token streams are repaired
    /// silently; use [`decode_checked`](Self::decode_checked) to count them.
    pub fn decode(&self, ids: &[u32]) -> Result<Vec<f32>> {
        Ok(self.decode_checked(ids)?.actions)
    }

    /// Decode and also report how many coefficients the tokens held before the repair.
    pub fn decode_checked(&self, ids: &[u32]) -> Result<FastDecoded> {
        let (t, d) = (self.time_steps, self.dims);
        let symbols = self.bpe.decode(ids)?;
        let coefficients = symbols.len();
        let mut q: Vec<f64> =
            symbols.iter().map(|&s| (i64::from(s) + i64::from(self.min_token)) as f64 / self.scale).collect();
        q.resize(t * d, 0.0);
        let mut actions = vec![0f32; t * d];
        let mut column = vec![0f64; t];
        for dim in 0..d {
            for (k, c) in column.iter_mut().enumerate() {
                *c = q[k * d + dim];
            }
            for (step, v) in idct2_ortho(&column).into_iter().enumerate() {
                actions[step * d + dim] = v as f32;
            }
        }
        Ok(FastDecoded { actions, coefficients })
    }
}

fn quantise(chunk: &[f32], t: usize, d: usize, scale: f64, what: &str) -> Result<Vec<i64>> {
    if chunk.len() != t * d {
        return Err(Error::Invalid(format!(
            "fast tokenizer: {what} has {} values, expected {t}×{d} = {}",
            chunk.len(),
            t * d
        )));
    }
    if let Some(bad) = chunk.iter().find(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!("fast tokenizer: {what} contains {bad}")));
    }
    let mut out = vec![0i64; t * d];
    let mut column = vec![0f64; t];
    for dim in 0..d {
        for (step, c) in column.iter_mut().enumerate() {
            *c = f64::from(chunk[step * d + dim]);
        }
        for (k, c) in dct2_ortho(&column).into_iter().enumerate() {
            out[k * d + dim] = (c * scale).round() as i64;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random_chunks(n: usize, t: usize, d: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = Rng::new(seed);
        (0..n).map(|_| (0..t * d).map(|_| rng.range(-1.0, 1.0) as f32).collect()).collect()
    }

    /// Smooth trajectories, like real normalised actions: a random line plus a slow wiggle.
    fn smooth_chunks(n: usize, t: usize, d: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|_| {
                let params: Vec<(f64, f64, f64)> =
                    (0..d).map(|_| (rng.range(-0.5, 0.5), rng.range(-0.4, 0.4), rng.range(-0.1, 0.1))).collect();
                let mut chunk = vec![0f32; t * d];
                for step in 0..t {
                    let s = step as f64 / t as f64;
                    for (dim, &(a, b, c)) in params.iter().enumerate() {
                        chunk[step * d + dim] = (a + b * s + c * (3.0 * s).sin()) as f32;
                    }
                }
                chunk
            })
            .collect()
    }

    #[test]
    fn dct_inverts_and_preserves_norm() {
        let mut rng = Rng::new(1);
        for n in [1, 2, 5, 10, 16] {
            let x: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
            let c = dct2_ortho(&x);
            let back = idct2_ortho(&c);
            for (a, b) in x.iter().zip(&back) {
                assert!((a - b).abs() < 1e-12);
            }
            let nx: f64 = x.iter().map(|v| v * v).sum::<f64>().sqrt();
            let nc: f64 = c.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!((nx - nc).abs() < 1e-12);
        }
    }

    #[test]
    fn dct_matrix_is_orthonormal() {
        let n = 8;
        let rows: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                let mut e = vec![0.0; n];
                e[i] = 1.0;
                dct2_ortho(&e)
            })
            .collect();
        for i in 0..n {
            for j in 0..n {
                let dot: f64 = rows[i].iter().zip(&rows[j]).map(|(a, b)| a * b).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "({i},{j}) {dot}");
            }
        }
    }

    #[test]
    fn dct_of_constant_is_only_dc_term() {
        let t = 10;
        let c = dct2_ortho(&vec![0.3; t]);
        assert!((c[0] - (t as f64).sqrt() * 0.3).abs() < 1e-12);
        assert!(c[1..].iter().all(|v| v.abs() < 1e-12));
    }

    #[test]
    fn dct_matches_scipy_reference_values() {
        // scipy.fft.dct([1, 2, 3, 4], norm="ortho")
        let c = dct2_ortho(&[1.0, 2.0, 3.0, 4.0]);
        let want = [5.0, -2.230_442_497_387_663_4, 0.0, -0.158_512_667_781_108_2];
        for (a, b) in c.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{c:?}");
        }
    }

    #[test]
    fn round_trip_error_is_within_quantisation_bound() {
        // Each coefficient is off by at most 0.5/scale, so the error vector per dimension has
        // L2 norm ≤ 0.5/scale·√T; the inverse DCT is orthonormal, so no single element can be
        // off by more than that norm.
        let (t, d) = (10, 3);
        for scale in [10.0, 100.0] {
            let chunks = random_chunks(500, t, d, 7);
            let tok = FastTokenizer::fit(&chunks, t, d, scale, 4096).unwrap();
            let bound = 0.5 / scale * (t as f64).sqrt();
            let mut worst = 0f64;
            let mut sq = 0f64;
            for c in &chunks {
                let ids = tok.encode(c).unwrap();
                assert!(ids.iter().all(|&i| i < tok.vocab_size()));
                let back = tok.decode(&ids).unwrap();
                for (a, b) in c.iter().zip(&back) {
                    let e = f64::from(a - b).abs();
                    worst = worst.max(e);
                    sq += e * e;
                }
            }
            let rms = (sq / (chunks.len() * t * d) as f64).sqrt();
            assert!(worst <= bound + 1e-6, "scale {scale}: worst {worst} > bound {bound}");
            // Uniform rounding noise has RMS 1/(scale·√12) per element.
            assert!(rms < 0.5 / scale, "scale {scale}: rms {rms}");
            if scale == 10.0 {
                assert!(rms < 0.05, "rms {rms}");
            } else {
                assert!(bound < 0.02 && worst < 0.02, "bound {bound} worst {worst}");
            }
        }
    }

    #[test]
    fn bpe_compresses_smooth_actions_and_round_trip_is_exact_in_tokens() {
        let (t, d) = (10, 2);
        let chunks = smooth_chunks(3000, t, d, 3);
        let tok = FastTokenizer::fit(&chunks, t, d, 10.0, 512).unwrap();
        assert!(tok.vocab_size() > tok.alphabet);
        let mut total = 0;
        for c in &chunks {
            let ids = tok.encode(c).unwrap();
            total += ids.len();
            // Re-encoding the decoded chunk reproduces the same tokens.
            let back = tok.decode(&ids).unwrap();
            assert_eq!(tok.encode(&back).unwrap(), ids);
        }
        assert!(total < chunks.len() * t * d / 2, "{total} tokens");
    }

    #[test]
    fn fitting_twice_is_identical() {
        let chunks = smooth_chunks(500, 6, 3, 9);
        let a = FastTokenizer::fit(&chunks, 6, 3, 10.0, 300).unwrap();
        let b = FastTokenizer::fit(&chunks, 6, 3, 10.0, 300).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn coefficients_are_flattened_frequency_major() {
        // A chunk constant in time has only frequency-0 terms: the first D symbols carry it.
        let tok =
            FastTokenizer { time_steps: 4, dims: 2, scale: 10.0, min_token: -40, alphabet: 81, bpe: Bpe::identity(81) };
        let chunk = [0.5f32, -0.25, 0.5, -0.25, 0.5, -0.25, 0.5, -0.25];
        let ids = tok.encode(&chunk).unwrap();
        // 0.5·√4·10 = 10, −0.25·√4·10 = −5
        assert_eq!(ids, vec![50, 35, 40, 40, 40, 40, 40, 40]);
    }

    #[test]
    fn alphabet_larger_than_vocab_names_action_vocab() {
        let chunks = random_chunks(50, 10, 3, 1);
        let err = FastTokenizer::fit(&chunks, 10, 3, 100.0, 64).unwrap_err();
        assert!(err.to_string().contains("tokens.action_vocab"), "{err}");
    }

    #[test]
    fn wrong_length_token_streams_are_padded_or_truncated_and_counted() {
        let chunks = smooth_chunks(200, 5, 2, 4);
        let tok = FastTokenizer::fit(&chunks, 5, 2, 10.0, 64).unwrap();
        let ids = tok.encode(&chunks[0]).unwrap();
        let good = tok.decode_checked(&ids).unwrap();
        assert!(!good.was_repaired(5, 2));
        let short = tok.decode_checked(&ids[..1]).unwrap();
        assert_eq!(short.actions.len(), 10);
        assert!(short.was_repaired(5, 2));
        let mut long = ids.clone();
        long.extend_from_slice(&ids);
        let long = tok.decode_checked(&long).unwrap();
        assert_eq!(long.actions.len(), 10);
        assert!(long.coefficients > 10);
        assert!(tok.decode(&[tok.vocab_size()]).is_err());
    }

    #[test]
    fn out_of_range_values_are_clamped_not_rejected() {
        let chunks = smooth_chunks(100, 4, 1, 2);
        let tok = FastTokenizer::fit(&chunks, 4, 1, 10.0, 64).unwrap();
        let ids = tok.encode(&[50.0, -50.0, 50.0, -50.0]).unwrap();
        assert!(ids.iter().all(|&i| i < tok.vocab_size()));
        assert!(tok.encode(&[0.0; 3]).is_err());
        assert!(tok.encode(&[f32::NAN, 0.0, 0.0, 0.0]).is_err());
    }
}
