//! Data: the procedural driving world and its camera, raw clips, the z2 encoding, the token
//! sequence, tokenized shards, the sampler and batches.

pub mod anchors;
pub mod batch;
pub mod camera;
pub mod clip;
pub mod corrupt;
pub mod latent;
pub mod pipeline;
pub mod sampler;
pub mod scene;
pub mod sequence;
pub mod shards;
pub mod world;
