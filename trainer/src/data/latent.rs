//! The interim z2 target: a fixed, documented encoding of the future frames with the shape the
//! video VAE's latent will have, c′ × T/4 × H/8 × W/8 (c′ = 4).
//!
//! The T future frames are cut into T/4 groups of 4 consecutive frames; for every group and
//! every 8×8 patch: channels 0–2 are the mean R, G, B over the group's pixels mapped to
//! `4·(v/255 − 0.5)`, channel 3 is the mean absolute luma change between consecutive frames of
//! the group, `4·mean|ΔY|/255` (Y = 0.299 R + 0.587 G + 0.114 B). Layout C-order (c, t, h, w).
//! It carries where things are and how they move in the next seconds, which is what the world
//! model must predict at Q; the learned VAE replaces it later (issue "data fidelity").

use crate::{Error, Result};

/// Channels of the interim encoding.
pub const CHANNELS: usize = 4;

/// Encode `frames` (each [h, w, 3] u8; count a multiple of 4) into z2.
pub fn encode_future_frames(frames: &[&[u8]], height: usize, width: usize) -> Result<Vec<f32>> {
    if frames.is_empty() || frames.len() % 4 != 0 {
        return Err(Error::Invalid(format!("z2 needs a multiple of 4 future frames, got {}", frames.len())));
    }
    if height % 8 != 0 || width % 8 != 0 || frames.iter().any(|f| f.len() != height * width * 3) {
        return Err(Error::Invalid(format!("z2 frames must be {height}×{width}×3 with sides multiple of 8")));
    }
    let (groups, ph, pw) = (frames.len() / 4, height / 8, width / 8);
    let mut z = vec![0.0f32; CHANNELS * groups * ph * pw];
    let at = |c: usize, t: usize, y: usize, x: usize| ((c * groups + t) * ph + y) * pw + x;
    let luma = |f: &[u8], i: usize| 0.299 * f[i] as f64 + 0.587 * f[i + 1] as f64 + 0.114 * f[i + 2] as f64;
    for t in 0..groups {
        let group = &frames[t * 4..t * 4 + 4];
        for py in 0..ph {
            for px in 0..pw {
                let mut rgb = [0.0f64; 3];
                let mut motion = 0.0f64;
                for y in py * 8..py * 8 + 8 {
                    for x in px * 8..px * 8 + 8 {
                        let i = (y * width + x) * 3;
                        for (k, f) in group.iter().enumerate() {
                            for (c, acc) in rgb.iter_mut().enumerate() {
                                *acc += f[i + c] as f64;
                            }
                            if k > 0 {
                                motion += (luma(f, i) - luma(group[k - 1], i)).abs();
                            }
                        }
                    }
                }
                for (c, acc) in rgb.iter().enumerate() {
                    z[at(c, t, py, px)] = (4.0 * (acc / (64.0 * 4.0) / 255.0 - 0.5)) as f32;
                }
                z[at(3, t, py, px)] = (4.0 * motion / (64.0 * 3.0) / 255.0) as f32;
            }
        }
    }
    Ok(z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_frames_give_their_colour_and_no_motion() {
        let (h, w) = (8, 16);
        let frame: Vec<u8> = (0..h * w).flat_map(|_| [255u8, 0, 128]).collect();
        let frames: Vec<&[u8]> = (0..8).map(|_| frame.as_slice()).collect();
        let z = encode_future_frames(&frames, h, w).unwrap();
        assert_eq!(z.len(), 4 * 2 * 1 * 2);
        // (c, t, y, x) with t ∈ {0,1}, x ∈ {0,1}: channel 0 is red = 2.0, channel 3 is 0.
        assert!((z[0] - 2.0).abs() < 1e-6);
        assert!((z[4] + 2.0).abs() < 1e-6);
        assert!(z[12..16].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn motion_channel_sees_change_inside_a_group() {
        let (h, w) = (8, 8);
        let black = vec![0u8; h * w * 3];
        let white = vec![255u8; h * w * 3];
        let frames: Vec<&[u8]> = vec![&black, &white, &black, &white];
        let z = encode_future_frames(&frames, h, w).unwrap();
        assert!((z[3] - 4.0).abs() < 1e-3, "{}", z[3]);
        assert!(encode_future_frames(&frames[..3], h, w).is_err());
    }
}
