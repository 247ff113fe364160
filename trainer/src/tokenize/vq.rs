//! Interim visual tokenizer: a k-means vector quantiser over 8×8-patch colour features.
//!
//! Until a learned VQGAN exists, each 8×8 patch of a frame is summarised by its average colour in
//! 2×2 cells (12 numbers) and replaced by the index of the nearest of K codebook vectors learned
//! with k-means. This gives the world model a real, data-fitted discrete image vocabulary with the
//! same token layout (one token per 8×8 patch, row-major) that a VQGAN would produce, and its
//! reconstructions can be looked at.
//!
//! Codebook size vs. data: fitting needs at least `k` feature vectors (fewer is a config error
//! naming `tokens.visual_codebook`); if there are fewer *distinct* vectors than `k`, duplicate
//! codes are allowed — quantisation breaks ties towards the lowest index, so the duplicates are
//! simply never used, and the token layout stays the configured size.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::kmeans;
use crate::rng::Rng;
use crate::{Error, Result};

/// Side of the square patch that becomes one token.
pub const PATCH: usize = 8;
/// Values per patch feature: 2×2 cells × RGB.
pub const FEATURE_DIM: usize = 12;

/// File name of the codebook next to the shards whose visual tokens it gave.
pub const VQ_FILE: &str = "vq_codebook.safetensors";

const CELL: usize = PATCH / 2;
const FORMAT: &str = "hyworld-vq-kmeans-v1";

fn check_frame_shape(height: usize, width: usize) -> Result<()> {
    if height == 0 || width == 0 || !height.is_multiple_of(PATCH) || !width.is_multiple_of(PATCH) {
        return Err(Error::Invalid(format!(
            "vq: frame {height}×{width} must be a non-empty multiple of {PATCH} on both sides"
        )));
    }
    Ok(())
}

/// Feature of every 8×8 patch of an RGB `u8` frame `[h, w, 3]` (h, w multiples of 8): the patch
/// average-pooled to 2×2 cells × 3 channels in `[0, 1]`, laid out `[cell_row][cell_col][rgb]`.
/// Patches are row-major; the result has `(h/8)·(w/8)·FEATURE_DIM` values.
pub fn patch_features(frame: &[u8], height: usize, width: usize) -> Result<Vec<f32>> {
    check_frame_shape(height, width)?;
    if frame.len() != height * width * 3 {
        return Err(Error::Invalid(format!(
            "vq: frame has {} bytes, expected {height}×{width}×3 = {}",
            frame.len(),
            height * width * 3
        )));
    }
    let (ph, pw) = (height / PATCH, width / PATCH);
    let mut out = vec![0f32; ph * pw * FEATURE_DIM];
    let norm = 1.0 / (CELL * CELL * 255) as f32;
    for py in 0..ph {
        for px in 0..pw {
            let feature = &mut out[(py * pw + px) * FEATURE_DIM..][..FEATURE_DIM];
            for cy in 0..2 {
                for cx in 0..2 {
                    let mut sum = [0u32; 3];
                    for y in 0..CELL {
                        let row = py * PATCH + cy * CELL + y;
                        let start = (row * width + px * PATCH + cx * CELL) * 3;
                        for pixel in frame[start..start + CELL * 3].chunks_exact(3) {
                            for ch in 0..3 {
                                sum[ch] += u32::from(pixel[ch]);
                            }
                        }
                    }
                    for ch in 0..3 {
                        feature[(cy * 2 + cx) * 3 + ch] = sum[ch] as f32 * norm;
                    }
                }
            }
        }
    }
    Ok(out)
}

/// A k-means codebook of `size` vectors of `FEATURE_DIM` values.
#[derive(Clone, Debug, PartialEq)]
pub struct VqCodebook {
    /// `[size, FEATURE_DIM]` row-major.
    pub codes: Vec<f32>,
    pub size: usize,
}

impl VqCodebook {
    /// k-means: k-means++ seeding from `Rng::derive(seed, "vq-kmeans", 0)`, then Lloyd
    /// iterations until `iters` or no assignment changes. A cluster that empties is re-seeded
    /// with the point currently farthest from its code (lowest index on ties), which can only
    /// lower the distortion.
    pub fn fit(features: &[f32], k: usize, iters: usize, seed: u64) -> Result<Self> {
        Ok(Self::fit_traced(features, k, iters, seed)?.0)
    }

    /// [`fit`](Self::fit), also returning the distortion after seeding and after each Lloyd
    /// iteration (non-increasing), for logging.
    pub fn fit_traced(features: &[f32], k: usize, iters: usize, seed: u64) -> Result<(Self, Vec<f64>)> {
        let n = kmeans::check(features, FEATURE_DIM, "vq features")?;
        if k == 0 || k > n {
            return Err(Error::config(
                "tokens.visual_codebook",
                format!("({k}) must be between 1 and the {n} feature vectors available"),
            ));
        }
        let mut rng = Rng::derive(seed, "vq-kmeans", 0);
        let (codes, trace) = kmeans::fit(features, FEATURE_DIM, k, iters, &mut rng);
        Ok((VqCodebook { codes, size: k }, trace))
    }

    /// Index of the nearest code (squared L2) of every `FEATURE_DIM`-value feature; ties go to
    /// the lowest index. A trailing partial feature is ignored.
    pub fn quantize(&self, features: &[f32]) -> Vec<u32> {
        let n = features.len() / FEATURE_DIM;
        let mut labels = vec![0u32; n];
        let mut dists = vec![0f32; n];
        kmeans::assign(&self.codes, FEATURE_DIM, &features[..n * FEATURE_DIM], &mut labels, &mut dists);
        labels
    }

    /// Mean over feature vectors of the squared L2 distance to their nearest code (the k-means
    /// objective), in units of `[0, 1]` colour squared summed over the 12 values.
    pub fn distortion(&self, features: &[f32]) -> f64 {
        let n = features.len() / FEATURE_DIM;
        let mut labels = vec![0u32; n];
        let mut dists = vec![0f32; n];
        kmeans::assign(&self.codes, FEATURE_DIM, &features[..n * FEATURE_DIM], &mut labels, &mut dists);
        kmeans::mean(&dists)
    }

    /// Paint a `height × width` RGB frame from patch codes (row-major patches, each patch drawn
    /// as its code's 2×2 cells), for looking at what the tokens keep. Codes outside the
    /// codebook, and patches with no code, are painted black.
    pub fn decode_frame(&self, codes: &[u32], height: usize, width: usize) -> Vec<u8> {
        let mut frame = vec![0u8; height * width * 3];
        let pw = width / PATCH;
        for (p, &code) in codes.iter().enumerate().take((height / PATCH) * pw) {
            let code = code as usize;
            if code >= self.size {
                continue;
            }
            let feature = &self.codes[code * FEATURE_DIM..][..FEATURE_DIM];
            let (py, px) = (p / pw, p % pw);
            for y in 0..PATCH {
                for x in 0..PATCH {
                    let cell = (y / CELL) * 2 + x / CELL;
                    let at = ((py * PATCH + y) * width + px * PATCH + x) * 3;
                    for ch in 0..3 {
                        frame[at + ch] = (feature[cell * 3 + ch] * 255.0).round().clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
        frame
    }

    /// Serialise as safetensors: tensor `codebook` F32 `[K, 12]`, metadata
    /// `format = "hyworld-vq-kmeans-v1"`, `patch = "8"`.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let bytes: Vec<u8> = self.codes.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = TensorView::new(Dtype::F32, vec![self.size, FEATURE_DIM], &bytes)
            .map_err(|e| Error::format("codebook", e.to_string()))?;
        let metadata =
            HashMap::from([("format".to_string(), FORMAT.to_string()), ("patch".to_string(), PATCH.to_string())]);
        safetensors::serialize([("codebook", view)], Some(metadata))
            .map_err(|e| Error::format("codebook", e.to_string()))
    }

    /// Read what [`to_safetensors`](Self::to_safetensors) wrote; `location` names the file or
    /// object in errors.
    pub fn from_safetensors(bytes: &[u8], location: &str) -> Result<Self> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| Error::format(location, e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        match meta.get("format").map(String::as_str) {
            Some(FORMAT) => {}
            other => {
                return Err(Error::format(location, format!("metadata format is {other:?}, expected {FORMAT:?}")));
            }
        }
        if meta.get("patch").map(String::as_str) != Some("8") {
            return Err(Error::format(
                location,
                format!("metadata patch is {:?}, this build uses {PATCH}", meta.get("patch")),
            ));
        }
        let tensors = SafeTensors::deserialize(bytes).map_err(|e| Error::format(location, e.to_string()))?;
        let view =
            tensors.tensor("codebook").map_err(|e| Error::format(format!("{location}: codebook"), e.to_string()))?;
        if view.dtype() != Dtype::F32 {
            return Err(Error::format(
                format!("{location}: codebook"),
                format!("dtype {:?}, expected F32", view.dtype()),
            ));
        }
        let shape = view.shape();
        if shape.len() != 2 || shape[1] != FEATURE_DIM || shape[0] == 0 {
            return Err(Error::format(
                format!("{location}: codebook"),
                format!("shape {shape:?}, expected [K > 0, {FEATURE_DIM}]"),
            ));
        }
        let codes: Vec<f32> =
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok(VqCodebook { codes, size: shape[0] })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs(centres: &[[f32; FEATURE_DIM]], per: usize, spread: f64, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        let mut out = Vec::new();
        for _ in 0..per {
            for c in centres {
                out.extend(c.iter().map(|&v| v + (rng.range(-spread, spread)) as f32));
            }
        }
        out
    }

    #[test]
    fn two_separated_clusters_are_found_exactly() {
        let a = [0.1; FEATURE_DIM];
        let b = [0.9; FEATURE_DIM];
        let features = blobs(&[a, b], 200, 0.05, 1);
        let book = VqCodebook::fit(&features, 2, 20, 3).unwrap();
        let labels = book.quantize(&features);
        // Points alternate a, b; both clusters get one consistent label each.
        assert_ne!(labels[0], labels[1]);
        for (i, &l) in labels.iter().enumerate() {
            assert_eq!(l, labels[i % 2]);
        }
        for (c, centre) in [(labels[0], a), (labels[1], b)] {
            let code = &book.codes[c as usize * FEATURE_DIM..][..FEATURE_DIM];
            assert!(code.iter().zip(&centre).all(|(x, y)| (x - y).abs() < 0.02), "{code:?}");
        }
    }

    #[test]
    fn quantize_picks_nearest_code_and_lowest_index_on_ties() {
        let mut codes = vec![0.0; 3 * FEATURE_DIM];
        codes[FEATURE_DIM..2 * FEATURE_DIM].fill(1.0);
        codes[2 * FEATURE_DIM..].fill(0.0); // duplicate of code 0
        let book = VqCodebook { codes, size: 3 };
        let mut features = vec![0.2f32; FEATURE_DIM];
        features.extend([0.7f32; FEATURE_DIM]);
        features.extend([0.5f32; FEATURE_DIM]);
        assert_eq!(book.quantize(&features), vec![0, 1, 0]);
    }

    #[test]
    fn kmeans_distortion_never_increases_and_beats_seeding() {
        let mut rng = Rng::new(9);
        let features: Vec<f32> = (0..3000 * FEATURE_DIM).map(|_| rng.uniform() as f32).collect();
        let (book, trace) = VqCodebook::fit_traced(&features, 16, 15, 2).unwrap();
        assert!(trace.len() >= 2);
        for w in trace.windows(2) {
            assert!(w[1] <= w[0] * (1.0 + 1e-6), "{trace:?}");
        }
        assert!(trace.last().unwrap() < &trace[0]);
        assert!((book.distortion(&features) - trace.last().unwrap()).abs() < 1e-9);
    }

    #[test]
    fn fit_is_deterministic_given_seed() {
        let mut rng = Rng::new(5);
        let features: Vec<f32> = (0..2000 * FEATURE_DIM).map(|_| rng.uniform() as f32).collect();
        let a = VqCodebook::fit(&features, 8, 10, 42).unwrap();
        let b = VqCodebook::fit(&features, 8, 10, 42).unwrap();
        assert_eq!(a, b);
        let c = VqCodebook::fit(&features, 8, 10, 43).unwrap();
        assert_ne!(a, c);
    }

    #[test]
    fn duplicate_points_fill_codebook_and_too_few_points_is_a_config_error() {
        let features = blobs(&[[0.3; FEATURE_DIM]], 10, 0.0, 1);
        let book = VqCodebook::fit(&features, 4, 5, 1).unwrap();
        assert_eq!(book.size, 4);
        assert!(book.quantize(&features).iter().all(|&l| l == 0));
        let err = VqCodebook::fit(&features, 11, 5, 1).unwrap_err();
        assert!(err.to_string().contains("tokens.visual_codebook"), "{err}");
    }

    #[test]
    fn empty_cluster_is_reseeded_from_farthest_point() {
        let features = blobs(&[[0.0; FEATURE_DIM], [1.0; FEATURE_DIM]], 50, 0.01, 3);
        // Code 1 starts far from every point, so it gets no members in the first iteration.
        let mut codes = vec![0.5f32; FEATURE_DIM];
        codes.extend([50.0f32; FEATURE_DIM]);
        let trace = kmeans::lloyd(&features, FEATURE_DIM, &mut codes, 10);
        let book = VqCodebook { codes, size: 2 };
        let labels = book.quantize(&features);
        assert_ne!(labels[0], labels[1]);
        assert!(trace.last().unwrap() < &0.01, "{trace:?}");
    }

    #[test]
    fn safetensors_round_trip_and_bad_metadata_is_rejected() {
        let mut rng = Rng::new(2);
        let codes: Vec<f32> = (0..5 * FEATURE_DIM).map(|_| rng.uniform() as f32).collect();
        let book = VqCodebook { codes, size: 5 };
        let bytes = book.to_safetensors().unwrap();
        assert_eq!(VqCodebook::from_safetensors(&bytes, "vq.safetensors").unwrap(), book);
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap();
        assert_eq!(meta["format"], "hyworld-vq-kmeans-v1");
        assert_eq!(meta["patch"], "8");

        let raw: Vec<u8> = book.codes.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = TensorView::new(Dtype::F32, vec![5, FEATURE_DIM], &raw).unwrap();
        let other = safetensors::serialize([("codebook", view)], None).unwrap();
        let err = VqCodebook::from_safetensors(&other, "vq.safetensors").unwrap_err();
        assert!(err.to_string().contains("vq.safetensors"), "{err}");
        assert!(VqCodebook::from_safetensors(b"junk", "x").is_err());
    }

    #[test]
    fn constant_frame_has_constant_features_and_decodes_back() {
        let (h, w) = (16, 24);
        let frame: Vec<u8> = (0..h * w).flat_map(|_| [255u8, 128, 0]).collect();
        let f = patch_features(&frame, h, w).unwrap();
        assert_eq!(f.len(), (h / 8) * (w / 8) * FEATURE_DIM);
        for cell in f.chunks_exact(3) {
            assert_eq!(cell[0], 1.0);
            assert!((cell[1] - 128.0 / 255.0).abs() < 1e-6);
            assert_eq!(cell[2], 0.0);
        }
        let book = VqCodebook { codes: f[..FEATURE_DIM].to_vec(), size: 1 };
        let codes = book.quantize(&f);
        assert_eq!(book.decode_frame(&codes, h, w), frame);
    }

    #[test]
    fn patch_features_pool_each_quadrant_separately() {
        // One 8×8 patch whose top-left 4×4 cell is white and the rest black.
        let mut frame = vec![0u8; 8 * 8 * 3];
        for y in 0..4 {
            for x in 0..4 {
                frame[(y * 8 + x) * 3..][..3].fill(255);
            }
        }
        let f = patch_features(&frame, 8, 8).unwrap();
        assert_eq!(&f[..3], &[1.0, 1.0, 1.0]);
        assert!(f[3..].iter().all(|&v| v == 0.0));
        assert!(patch_features(&frame, 8, 9).is_err());
        assert!(patch_features(&frame[1..], 8, 8).is_err());
    }
}
