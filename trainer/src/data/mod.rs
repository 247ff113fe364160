//! Datasets: raw clips under a storage prefix, the tokenizing pipeline that turns them into
//! shards of pre-tokenized samples (the token sequence, the z2 target, the trajectories), the
//! held-out split, the sampler over the global sample order, and host batches.
//!
//! Data depends on the simulator (clips, synthesis) and the tokenizers, never on a training
//! stage: a stage reads what this module built.

pub mod batch;
pub mod latent;
pub mod pipeline;
pub mod raw;
pub mod sampler;
pub mod sequence;
pub mod shards;
pub mod split;

/// Progress reports: (what, done, total).
pub type Progress<'a> = &'a mut dyn FnMut(&str, usize, usize);
