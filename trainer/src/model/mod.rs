//! The models: the Llama-style world model with its latent head, the layers it is built from,
//! deterministic initialisation, and parameters by name.

pub mod init;
pub mod layers;
pub mod params;
pub mod world_model;

#[cfg(test)]
mod tests;
