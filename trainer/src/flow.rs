//! Flow matching for the action expert's flow head (openpi's pi0 recipe), on the host: the
//! noise level τ, the noisy trajectory and its velocity target, the sinusoidal τ embedding, and
//! the Euler integration that turns a velocity model into a trajectory.
//!
//! Conventions (SPEC §3): x_τ = τ ε + (1 − τ) a, so τ = 1 is pure noise and τ = 0 the data; the
//! model predicts v̂ ≈ u = ε − a = dx_τ/dτ; inference starts at x_1 = ε and steps τ down to 0.

use crate::rng::Rng;

/// How τ is drawn in training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TauSampling {
    /// openpi: τ = 0.999 · Beta(α, β) + 0.001 (default α = 1.5, β = 1: more weight on noisy τ).
    Beta { alpha: f64, beta: f64 },
    /// DriveVLA-W0's flipped variant: 1 − (0.999 · Beta(α, β) + 0.001), more weight near the data.
    FlippedBeta { alpha: f64, beta: f64 },
}

impl Default for TauSampling {
    fn default() -> Self {
        TauSampling::Beta { alpha: 1.5, beta: 1.0 }
    }
}

/// Gamma(shape, 1) by Marsaglia–Tsang (shape < 1 through the boost u^(1/shape)).
fn gamma(rng: &mut Rng, shape: f64) -> f64 {
    if shape < 1.0 {
        let u = 1.0 - rng.uniform();
        return gamma(rng, shape + 1.0) * u.powf(1.0 / shape);
    }
    let d = shape - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x = rng.normal();
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u = 1.0 - rng.uniform();
        if u.ln() < 0.5 * x * x + d - d * v + d * v.ln() {
            return d * v;
        }
    }
}

/// Beta(α, β) as Γ(α) / (Γ(α) + Γ(β)).
pub fn beta(rng: &mut Rng, alpha: f64, beta: f64) -> f64 {
    let x = gamma(rng, alpha);
    let y = gamma(rng, beta);
    x / (x + y)
}

impl TauSampling {
    pub fn sample(&self, rng: &mut Rng) -> f64 {
        match *self {
            TauSampling::Beta { alpha, beta: b } => 0.999 * beta(rng, alpha, b) + 0.001,
            TauSampling::FlippedBeta { alpha, beta: b } => 1.0 - (0.999 * beta(rng, alpha, b) + 0.001),
        }
    }
}

/// x_τ = τ ε + (1 − τ) a.
pub fn noisy(actions: &[f32], noise: &[f32], tau: f32) -> Vec<f32> {
    actions.iter().zip(noise).map(|(&a, &e)| tau * e + (1.0 - tau) * a).collect()
}

/// The velocity target u = ε − a.
pub fn velocity_target(actions: &[f32], noise: &[f32]) -> Vec<f32> {
    actions.iter().zip(noise).map(|(&a, &e)| e - a).collect()
}

/// openpi's `posemb_sincos`: `dim` values, sin then cos of τ · 2π / period for periods spaced
/// geometrically from `min_period` to `max_period` (defaults 4e-3 and 4.0).
pub fn sincos_embedding(tau: f64, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let mut out = vec![0f32; dim];
    for i in 0..half {
        let fraction = if half > 1 { i as f64 / (half - 1) as f64 } else { 0.0 };
        let period = min_period * (max_period / min_period).powf(fraction);
        let angle = tau * 2.0 * std::f64::consts::PI / period;
        out[i] = angle.sin() as f32;
        out[half + i] = angle.cos() as f32;
    }
    out
}

/// Integrate dx/dτ = v(x, τ) from x_1 = `start` down to τ = 0 in `steps` Euler steps
/// (x ← x − v(x, τ)/steps, τ ← τ − 1/steps).
pub fn euler_sample(start: Vec<f32>, steps: usize, mut velocity: impl FnMut(&[f32], f32) -> Vec<f32>) -> Vec<f32> {
    let dt = 1.0 / steps.max(1) as f32;
    let mut x = start;
    for i in 0..steps.max(1) {
        let tau = 1.0 - i as f32 * dt;
        let v = velocity(&x, tau);
        for (xi, vi) in x.iter_mut().zip(v) {
            *xi -= dt * vi;
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moments(samples: &[f64]) -> (f64, f64) {
        let n = samples.len() as f64;
        let mean = samples.iter().sum::<f64>() / n;
        (mean, samples.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n)
    }

    #[test]
    fn beta_and_tau_samples_have_the_closed_form_moments() {
        let mut rng = Rng::new(3);
        let n = 200_000;
        for (a, b) in [(1.5, 1.0), (2.0, 5.0), (0.5, 0.5)] {
            let s: Vec<f64> = (0..n).map(|_| beta(&mut rng, a, b)).collect();
            let (mean, var) = moments(&s);
            let (m, v) = (a / (a + b), a * b / ((a + b) * (a + b) * (a + b + 1.0)));
            assert!((mean - m).abs() < 0.004 && (var - v).abs() < 0.003, "Beta({a},{b}): {mean} {var} vs {m} {v}");
        }
        let s: Vec<f64> = (0..n).map(|_| TauSampling::default().sample(&mut rng)).collect();
        assert!(s.iter().all(|&t| (0.001..=1.0).contains(&t)));
        // E[τ] = 0.999 · 0.6 + 0.001; the flipped variant mirrors it.
        assert!((moments(&s).0 - 0.6004).abs() < 0.004);
        let flipped = TauSampling::FlippedBeta { alpha: 1.5, beta: 1.0 };
        let f: Vec<f64> = (0..n).map(|_| flipped.sample(&mut rng)).collect();
        assert!((moments(&f).0 - 0.3996).abs() < 0.004);
    }

    #[test]
    fn the_straight_path_is_recovered_exactly_by_its_own_velocity() {
        let (a, e) = (vec![1.0f32, -2.0, 0.5], vec![0.3f32, 0.7, -1.1]);
        assert_eq!(noisy(&a, &e, 1.0), e);
        assert_eq!(noisy(&a, &e, 0.0), a);
        // The exact velocity of x_τ is constant: u = ε − a; ten Euler steps from ε land on a.
        let u = velocity_target(&a, &e);
        let x0 = euler_sample(e.clone(), 10, |_, _| u.clone());
        for (x, want) in x0.iter().zip(&a) {
            assert!((x - want).abs() < 1e-6, "{x0:?} vs {a:?}");
        }
        // dx/dτ = x: each step multiplies by (1 − 1/10).
        let x = euler_sample(vec![1.0], 10, |x, _| x.to_vec());
        assert!((x[0] - 0.9f32.powi(10)).abs() < 1e-6, "{x:?}");
    }

    #[test]
    fn euler_with_the_exact_field_of_a_point_mass_lands_on_it() {
        // Data = a point mass at `a`: the marginal velocity is v(x, τ) = (x − a)/τ, which the
        // sampler sees without knowing the noise it started from.
        let a = vec![3.0f32, -1.5, 0.25];
        let start = vec![-0.8f32, 2.2, 1.3];
        let x = euler_sample(start, 10, |x, tau| x.iter().zip(&a).map(|(xi, ai)| (xi - ai) / tau).collect());
        for (xi, ai) in x.iter().zip(&a) {
            assert!((xi - ai).abs() < 1e-5, "{x:?} vs {a:?}");
        }
    }

    #[test]
    fn the_tau_embedding_is_sin_then_cos_over_geometric_periods() {
        let e = sincos_embedding(0.0, 8, 4e-3, 4.0);
        assert_eq!(e, vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        let e = sincos_embedding(1.0, 4, 4e-3, 4.0);
        // Periods 4e-3 and 4.0: angles 2π·250 (a whole number of turns) and π/2.
        assert!(
            e[0].abs() < 1e-4 && (e[1] - 1.0).abs() < 1e-6 && (e[2] - 1.0).abs() < 1e-4 && e[3].abs() < 1e-6,
            "{e:?}"
        );
    }
}
