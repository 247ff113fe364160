//! Driving actions as SE(2) relative deltas, and their q01/q99 normalisation.
//!
//! The model predicts, for each future step, the motion `(dx, dy, dθ)` of the next pose seen
//! from the current one (DriveVLA-W0's `convert_absolute_to_relative_se2`), so actions do not
//! depend on where the car is in the world. The FAST tokenizer wants values in about `[−1, 1]`;
//! [`ActionNormalizer`] maps the 1st..99th percentile of each component there, as openpi does.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Wrap an angle to `(−π, π]`.
fn wrap(theta: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let w = theta - TAU * ((theta - PI) / TAU).ceil();
    // Rounding can land a hair outside the interval at the two ends.
    if w <= -PI { w + TAU } else { w }
}

/// `pose` expressed in the frame of `origin`, in f64 to keep long trajectories accurate.
fn relative(origin: [f32; 3], pose: [f32; 3]) -> [f32; 3] {
    let (x0, y0, t0) = (f64::from(origin[0]), f64::from(origin[1]), f64::from(origin[2]));
    let (dxw, dyw) = (f64::from(pose[0]) - x0, f64::from(pose[1]) - y0);
    let (s, c) = t0.sin_cos();
    [(c * dxw + s * dyw) as f32, (-s * dxw + c * dyw) as f32, wrap(f64::from(pose[2]) - t0) as f32]
}

/// `(dx, dy, dθ)` of pose `k+1` expressed in the frame of pose `k`, `dθ` wrapped to `(−π, π]`.
/// Poses are `(x, y, yaw)`; the result has `poses.len() − 1` entries (none for < 2 poses).
pub fn relative_deltas(poses: &[[f32; 3]]) -> Vec<[f32; 3]> {
    poses.windows(2).map(|w| relative(w[0], w[1])).collect()
}

/// Inverse of [`relative_deltas`]: integrate deltas from the identity pose. Returns one pose per
/// delta (the origin itself is not included), i.e. the trajectory in the first pose's frame.
pub fn cumulate(deltas: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let (mut x, mut y, mut yaw) = (0f64, 0f64, 0f64);
    deltas
        .iter()
        .map(|d| {
            let (dx, dy) = (f64::from(d[0]), f64::from(d[1]));
            let (s, c) = yaw.sin_cos();
            x += c * dx - s * dy;
            y += s * dx + c * dy;
            yaw = wrap(yaw + f64::from(d[2]));
            [x as f32, y as f32, yaw as f32]
        })
        .collect()
}

/// World poses expressed in the frame of `origin` (ego-relative coordinates, yaw wrapped).
pub fn to_frame(origin: [f32; 3], poses: &[[f32; 3]]) -> Vec<[f32; 3]> {
    poses.iter().map(|&p| relative(origin, p)).collect()
}

/// Per-component 1% / 99% quantiles of the training deltas; maps that range to `[−1, 1]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionNormalizer {
    pub q01: [f32; 3],
    pub q99: [f32; 3],
}

/// numpy's default (linear) quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

impl ActionNormalizer {
    /// Fit the 1% and 99% quantiles of each component (linear interpolation, numpy default).
    pub fn fit(deltas: &[[f32; 3]]) -> Result<Self> {
        if deltas.is_empty() {
            return Err(Error::Invalid("action normalizer: no deltas to fit on".into()));
        }
        let mut q01 = [0f32; 3];
        let mut q99 = [0f32; 3];
        for dim in 0..3 {
            let mut v: Vec<f64> = deltas.iter().map(|d| f64::from(d[dim])).collect();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::Invalid(format!("action normalizer: delta {i} component {dim} is {}", v[i])));
            }
            v.sort_unstable_by(f64::total_cmp);
            q01[dim] = quantile(&v, 0.01) as f32;
            q99[dim] = quantile(&v, 0.99) as f32;
        }
        Ok(ActionNormalizer { q01, q99 })
    }

    /// `clip(2(a − q01)/(q99 − q01 + 1e-8) − 1, −1, 1)` per component.
    pub fn normalize(&self, d: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| {
            let (lo, hi) = (f64::from(self.q01[i]), f64::from(self.q99[i]));
            (2.0 * (f64::from(d[i]) - lo) / (hi - lo + 1e-8) - 1.0).clamp(-1.0, 1.0) as f32
        })
    }

    /// `0.5(n + 1)(q99 − q01) + q01` per component.
    pub fn denormalize(&self, n: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| {
            let (lo, hi) = (f64::from(self.q01[i]), f64::from(self.q99[i]));
            (0.5 * (f64::from(n[i]) + 1.0) * (hi - lo) + lo) as f32
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use std::f32::consts::{FRAC_PI_2, PI};

    fn close(a: [f32; 3], b: [f32; 3], tol: f32) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn pure_forward_motion_gives_speed_times_dt() {
        let (v, dt, yaw) = (5.0f32, 0.5f32, 0.7f32);
        let poses: Vec<[f32; 3]> = (0..4)
            .map(|k| {
                let s = v * dt * k as f32;
                [1.0 + s * yaw.cos(), -2.0 + s * yaw.sin(), yaw]
            })
            .collect();
        for d in relative_deltas(&poses) {
            assert!(close(d, [v * dt, 0.0, 0.0], 1e-5), "{d:?}");
        }
    }

    #[test]
    fn known_rotation_case() {
        // Facing +y at (1, 1); the next pose at (1, 3) facing −x is 2 m straight ahead and a
        // quarter turn to the left.
        let d = relative_deltas(&[[1.0, 1.0, FRAC_PI_2], [1.0, 3.0, PI]]);
        assert!(close(d[0], [2.0, 0.0, FRAC_PI_2], 1e-6), "{d:?}");
        // Facing +x; a point 1 m to the left (+y) has dy = +1.
        let d = relative_deltas(&[[0.0, 0.0, 0.0], [0.0, 1.0, -0.5]]);
        assert!(close(d[0], [0.0, 1.0, -0.5], 1e-6), "{d:?}");
    }

    #[test]
    fn yaw_delta_wraps_to_half_open_interval() {
        let d = relative_deltas(&[[0.0, 0.0, 3.0], [0.0, 0.0, -3.0]]);
        assert!((d[0][2] - (2.0 * PI - 6.0)).abs() < 1e-5, "{d:?}");
        assert!((wrap(std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-15);
        assert!((wrap(-std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-15);
        assert!((wrap(7.0) - (7.0 - std::f64::consts::TAU)).abs() < 1e-12);
    }

    #[test]
    fn cumulate_inverts_relative_deltas() {
        let mut rng = Rng::new(4);
        let mut poses = vec![[3.0f32, -1.0, 2.5]];
        for _ in 0..30 {
            let &[x, y, t] = poses.last().unwrap();
            let (step, turn) = (rng.range(0.0, 2.0) as f32, rng.range(-0.4, 0.4) as f32);
            poses.push([x + step * t.cos(), y + step * t.sin(), (t + turn)]);
        }
        let deltas = relative_deltas(&poses);
        assert_eq!(deltas.len(), poses.len() - 1);
        let rebuilt = cumulate(&deltas);
        let expected = to_frame(poses[0], &poses[1..]);
        for (a, b) in rebuilt.iter().zip(&expected) {
            assert!(close(*a, *b, 1e-3), "{a:?} vs {b:?}");
        }
        // And back again.
        let mut with_origin = vec![[0.0f32, 0.0, 0.0]];
        with_origin.extend_from_slice(&rebuilt);
        for (a, b) in relative_deltas(&with_origin).iter().zip(&deltas) {
            assert!(close(*a, *b, 1e-4), "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn to_frame_of_origin_is_identity() {
        let o = [4.0, 5.0, 1.0];
        assert!(close(to_frame(o, &[o])[0], [0.0, 0.0, 0.0], 1e-6));
    }

    #[test]
    fn quantiles_match_numpy_linear_interpolation() {
        // numpy.quantile(range(101), [0.01, 0.99]) = [1, 99]; for 0..=10, 0.01 → 0.1, 0.99 → 9.9.
        let deltas: Vec<[f32; 3]> = (0..=100).map(|i| [i as f32, (100 - i) as f32 * 2.0, (i % 11) as f32]).collect();
        let n = ActionNormalizer::fit(&deltas).unwrap();
        assert!(close(n.q01, [1.0, 2.0, 0.0], 1e-5), "{n:?}");
        assert!(close(n.q99, [99.0, 198.0, 10.0], 1e-5), "{n:?}");
        let small: Vec<[f32; 3]> = (0..=10).map(|i| [i as f32; 3]).collect();
        let n = ActionNormalizer::fit(&small).unwrap();
        assert!(close(n.q01, [0.1; 3], 1e-6) && close(n.q99, [9.9; 3], 1e-6), "{n:?}");
    }

    #[test]
    fn normalize_and_denormalize_invert_inside_range_and_clip_outside() {
        let n = ActionNormalizer { q01: [-1.0, 0.0, -0.2], q99: [3.0, 10.0, 0.2] };
        for a in [[0.0, 5.0, 0.0], [-1.0, 0.0, -0.2], [2.9, 9.0, 0.19]] {
            let z = n.normalize(a);
            assert!(z.iter().all(|v| (-1.0..=1.0).contains(v)));
            assert!(close(n.denormalize(z), a, 1e-5), "{a:?}");
        }
        assert!(close(n.normalize([1.0, 5.0, 0.0]), [0.0, 0.0, 0.0], 1e-6));
        assert_eq!(n.normalize([100.0, -100.0, 1.0]), [1.0, -1.0, 1.0]);
    }

    #[test]
    fn fit_rejects_empty_and_non_finite() {
        assert!(ActionNormalizer::fit(&[]).is_err());
        assert!(ActionNormalizer::fit(&[[0.0, f32::NAN, 0.0]]).is_err());
    }
}
