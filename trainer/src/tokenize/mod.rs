//! Tokenizers: the shared vocabulary layout, words, FAST actions (DCT + BPE), the image
//! tokenizers (the interim k-means codebook and the learned VQGAN), the video VAE whose
//! posterior mean is z2, and the SE(2) action conventions they share. The trained encoders and
//! their checkpoint loaders live here, so the data pipeline can tokenize with them without
//! knowing the stages that train them; those stages import this module, never the reverse.

pub mod actions;
pub mod bpe;
pub mod fast;
pub mod frames;
pub mod language;
pub mod latent_encoder;
pub mod video_vae;
pub mod vocab;
pub mod vq;
pub mod vqgan;
pub mod words;
