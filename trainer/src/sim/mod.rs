//! The driving simulator: the procedural road world and its front camera, the clips it records
//! (the raw format every dataset starts from), a clip's scene as the PDM scorer sees it, the
//! scorer itself (NAVSIM's PDMS), and the image corruptions of robustness evaluation.
//!
//! Nothing here knows about datasets, tokens or training; `data` builds datasets from clips and
//! the stages score plans in scenes.

pub mod camera;
pub mod clip;
pub mod corrupt;
pub mod pdms;
pub mod scene;
pub mod world;
