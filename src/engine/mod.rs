//! The face engine: plain Rust, no GStreamer types. Models, training, geometry and
//! image warps, shared by the trainer, the benches and the element.

pub mod annotation;
pub mod bundle;
pub mod component;
pub mod compose;
pub(crate) mod cpu;
pub mod detect;
pub(crate) mod displacement;
pub mod enrolment;
pub mod face;
pub mod faces;
pub mod fit;
pub(crate) mod half;
pub mod image;
pub mod mesh;
pub mod model;
pub mod morph;
pub(crate) mod parallel;
pub mod pca;
pub mod plausibility;
pub mod regress;
pub mod retarget;
pub mod scheme;
pub mod shape;
pub mod texture;
pub mod track;
pub mod train;
pub mod warp;
