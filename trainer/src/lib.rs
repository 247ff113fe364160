//! hyworld's training library: config, the driving simulator, data and tokenizers, the
//! HyWorldVLA models, the training stages and the one loop that runs them, the optimizer,
//! checkpoints, collectives and storage. It knows nothing about gRPC; the coordinator and
//! worker processes are thin layers around it.
//!
//! Dependencies point one way: `sim` ← `tokenize` ← `data` ← `stages` ← `train` (with `model`,
//! `checkpoint`, `collective`, `optim` and `metrics` beside them); data and the tokenizers never
//! import a stage or the loop (`ops/check-layers.sh` checks it).

pub mod checkpoint;
pub mod collective;
pub mod config;
pub mod control;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
pub mod cuda;
pub mod data;
pub mod error;
pub mod flow;
pub mod hf;
pub mod init;
pub mod kmeans;
pub mod metrics;
pub mod model;
pub mod optim;
pub mod plan;
pub mod rng;
pub mod secret;
pub mod sim;
pub mod stages;
pub mod storage;
pub mod straggler;
pub mod sweep;
pub mod tensorfile;
pub mod tfevents;
pub mod tokenize;
pub mod train;

pub use error::{Error, Result};
#[cfg(test)]
mod layering;
