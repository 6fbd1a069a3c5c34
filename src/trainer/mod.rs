//! The trainer's parts beyond the engine: the manifest and its images, the pictures of
//! `render`, and the shape-model evaluation.

pub mod composition;
pub mod enrol;
pub mod eval;
pub mod manifest;
pub mod render;
pub mod transcode;
pub mod video;
