//! hyworld's training library: config, data and tokenizers, the HyWorldVLA models, the training
//! steps, the optimizer, checkpoints and storage. It knows nothing about gRPC; the coordinator and
//! worker processes are thin layers around it.

pub mod checkpoint;
pub mod cofinetune;
pub mod collective;
pub mod config;
pub mod control;
#[cfg(feature = "cuda")]
pub mod cuda;
pub mod data;
pub mod error;
pub mod eval;
pub mod flow;
pub mod imagine;
pub mod kmeans;
pub mod model;
pub mod objective;
pub mod optim;
pub mod pdms;
pub mod rng;
pub mod step;
pub mod storage;
pub mod straggler;
pub mod tensorfile;
pub mod tfevents;
pub mod tokenize;
pub mod train;
pub mod vae_stage;
pub mod vq_stage;

pub use error::{Error, Result};
