//! The models: the Llama-style world model with its latent head, the co-fine-tuning model with
//! its action expert and heads, the layers they are built from, deterministic initialisation,
//! and parameters by name.

pub mod action_expert;
pub mod init;
pub mod kernels;
pub mod layers;
pub mod params;
pub mod recompute;
pub mod vla;
pub mod world_model;

#[cfg(test)]
mod joint_tests;
#[cfg(test)]
pub(crate) mod tests;
