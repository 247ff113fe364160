//! Tokenizers: the shared vocabulary layout, words, FAST actions (DCT + BPE), the VQ image
//! codebook, the video VAE, and the SE(2) action conventions they share.

pub mod actions;
pub mod bpe;
pub mod fast;
pub mod frames;
pub mod video_vae;
pub mod vocab;
pub mod vq;
pub mod vqgan;
pub mod words;
