//! Deterministic parameter initialisation from the job seed.
//!
//! Weights are drawn on the host from [`crate::rng::Rng`] rather than from the backend's RNG, so
//! the same seed gives the same weights on ndarray and cuda, and cloning never re-initialises.

use burn::module::Param;
use burn::nn::{Embedding, Linear};
use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use super::params::{float_tensor, float_zeros};

use crate::rng::Rng;

/// Draws N(0, std²) weights from one seeded stream, in construction order.
pub struct Initializer {
    rng: Rng,
    std: f64,
}

impl Initializer {
    pub fn new(seed: u64, std: f64) -> Self {
        Self::derived(seed, "init", std)
    }

    /// A stream of its own for a part built after others (adding it leaves their weights alone).
    pub fn derived(seed: u64, purpose: &str, std: f64) -> Self {
        Initializer { rng: Rng::derive(seed, purpose, 0), std }
    }

    /// `n` normal draws.
    pub fn normal(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| (self.rng.normal() * self.std) as f32).collect()
    }

    /// `n` draws of N(0, std²) from the same stream (layers with their own init scale).
    pub fn normal_std(&mut self, n: usize, std: f64) -> Vec<f32> {
        (0..n).map(|_| (self.rng.normal() * std) as f32).collect()
    }

    /// A normal-initialised parameter of the given shape.
    pub fn param<B: Backend, const D: usize>(&mut self, shape: [usize; D], device: &B::Device) -> Param<Tensor<B, D>> {
        let n = shape.iter().product();
        Param::from_tensor(float_tensor(self.normal(n), shape, device))
    }

    /// A linear layer; burn stores the weight as [d_in, d_out]; bias starts at zero.
    pub fn linear<B: Backend>(&mut self, d_in: usize, d_out: usize, bias: bool, device: &B::Device) -> Linear<B> {
        Linear {
            weight: self.param([d_in, d_out], device),
            bias: bias.then(|| Param::from_tensor(float_zeros([d_out], device))),
        }
    }

    /// An embedding table [rows, d].
    pub fn embedding<B: Backend>(&mut self, rows: usize, d: usize, device: &B::Device) -> Embedding<B> {
        Embedding { weight: self.param([rows, d], device) }
    }
}
