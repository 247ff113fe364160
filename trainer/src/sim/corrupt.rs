//! Image corruptions for the robustness study: fog, rain streaks, darkening, blur. Each is a
//! function of (frame, seed) only, so a scene is corrupted the same way on every run.

use crate::rng::Rng;
use crate::{Error, Result};

/// One corruption kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Corruption {
    /// Blend towards a grey-white haze, denser towards the top of the image (farther away).
    Fog,
    /// Bright slanted streaks over a slightly dimmed image.
    Rain,
    /// Lower illumination: a gamma curve and a gain below 1, with sensor noise.
    Dark,
    /// A separable box blur (defocus / motion).
    Blur,
}

impl std::str::FromStr for Corruption {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "fog" => Ok(Corruption::Fog),
            "rain" => Ok(Corruption::Rain),
            "dark" => Ok(Corruption::Dark),
            "blur" => Ok(Corruption::Blur),
            other => Err(Error::Invalid(format!("--corrupt {other}: expected fog, rain, dark or blur"))),
        }
    }
}

/// Corrupt an RGB frame (`height × width × 3`, row-major) in place.
pub fn apply(frame: &mut [u8], height: usize, width: usize, kind: Corruption, seed: u64) {
    let mut rng = Rng::derive(seed, "corruption", kind as u64);
    match kind {
        Corruption::Fog => {
            let density = rng.range(0.45, 0.7);
            let haze = [rng.range(200.0, 225.0), rng.range(205.0, 228.0), rng.range(210.0, 235.0)];
            for y in 0..height {
                // Denser near the horizon (top rows) than under the ego.
                let a = density * (1.0 - 0.6 * y as f64 / height.max(1) as f64);
                for x in 0..width {
                    for c in 0..3 {
                        let i = (y * width + x) * 3 + c;
                        frame[i] = blend(frame[i] as f64, haze[c], a);
                    }
                }
            }
        }
        Corruption::Rain => {
            for v in frame.iter_mut() {
                *v = (*v as f64 * 0.8).round() as u8;
            }
            let streaks = (height * width / 24).max(1);
            let slant = rng.range(-0.5, 0.5);
            for _ in 0..streaks {
                let (x0, y0) = (rng.range(0.0, width as f64), rng.range(0.0, height as f64));
                let length = rng.range(3.0, 7.0);
                for t in 0..length as usize {
                    let (x, y) = ((x0 + slant * t as f64) as isize, y0 as isize + t as isize);
                    if x >= 0 && (x as usize) < width && y >= 0 && (y as usize) < height {
                        let i = (y as usize * width + x as usize) * 3;
                        for c in 0..3 {
                            frame[i + c] = blend(frame[i + c] as f64, 235.0, 0.7);
                        }
                    }
                }
            }
        }
        Corruption::Dark => {
            let gain = rng.range(0.25, 0.45);
            for v in frame.iter_mut() {
                let x = (*v as f64 / 255.0).powf(1.5) * gain * 255.0 + rng.normal() * 3.0;
                *v = x.round().clamp(0.0, 255.0) as u8;
            }
        }
        Corruption::Blur => {
            let radius = 1 + rng.below(2) as usize;
            box_blur(frame, height, width, radius);
        }
    }
}

fn blend(v: f64, towards: f64, a: f64) -> u8 {
    ((1.0 - a) * v + a * towards).round().clamp(0.0, 255.0) as u8
}

/// Box blur of `radius` along rows, then columns (edges clamp).
fn box_blur(frame: &mut [u8], height: usize, width: usize, radius: usize) {
    let pass = |src: &[u8], along_rows: bool| -> Vec<u8> {
        let mut out = vec![0u8; src.len()];
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    let mut sum = 0u32;
                    let mut n = 0u32;
                    for o in -(radius as isize)..=radius as isize {
                        let (xx, yy) =
                            if along_rows { (x as isize + o, y as isize) } else { (x as isize, y as isize + o) };
                        let xx = xx.clamp(0, width as isize - 1) as usize;
                        let yy = yy.clamp(0, height as isize - 1) as usize;
                        sum += src[(yy * width + xx) * 3 + c] as u32;
                        n += 1;
                    }
                    out[(y * width + x) * 3 + c] = ((sum + n / 2) / n) as u8;
                }
            }
        }
        out
    };
    let rows = pass(frame, true);
    frame.copy_from_slice(&pass(&rows, false));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{WorldConfig, synth_clip};

    #[test]
    fn corruptions_are_deterministic_for_a_seed_and_change_the_frame_as_named() {
        let clip = synth_clip(&WorldConfig::default(), 3, "c");
        let (h, w) = (clip.height, clip.width);
        let frame = clip.frame(2).to_vec();
        let mean = |f: &[u8]| f.iter().map(|&v| v as f64).sum::<f64>() / f.len() as f64;
        // Mean absolute difference between horizontally adjacent pixels: blur lowers it.
        let roughness = |f: &[u8]| {
            let mut s = 0.0;
            for y in 0..h {
                for x in 1..w {
                    for c in 0..3 {
                        s += (f[(y * w + x) * 3 + c] as f64 - f[(y * w + x - 1) * 3 + c] as f64).abs();
                    }
                }
            }
            s
        };
        for kind in [Corruption::Fog, Corruption::Rain, Corruption::Dark, Corruption::Blur] {
            let (mut a, mut b, mut c) = (frame.clone(), frame.clone(), frame.clone());
            apply(&mut a, h, w, kind, 11);
            apply(&mut b, h, w, kind, 11);
            apply(&mut c, h, w, kind, 12);
            assert_eq!(a, b, "{kind:?} with one seed");
            assert_ne!(a, frame, "{kind:?} changes the frame");
            if kind != Corruption::Blur {
                assert_ne!(a, c, "{kind:?} depends on the seed");
            }
            match kind {
                Corruption::Dark => assert!(mean(&a) < 0.6 * mean(&frame)),
                Corruption::Blur => assert!(roughness(&a) < 0.9 * roughness(&frame)),
                Corruption::Fog => {
                    // Contrast falls: the spread of the top rows shrinks towards the haze.
                    let spread = |f: &[u8]| {
                        let top = &f[..w * 3 * (h / 2)];
                        let m = mean(top);
                        top.iter().map(|&v| (v as f64 - m).abs()).sum::<f64>() / top.len() as f64
                    };
                    assert!(spread(&a) < 0.7 * spread(&frame));
                }
                Corruption::Rain => assert!(a.iter().zip(&frame).any(|(x, y)| *x > *y)),
            }
        }
        assert!("snow".parse::<Corruption>().is_err());
    }
}
