//! facecompose: component-based face re-synthesis.
//!
//! The face engine ([`engine`]) holds the models, training, and geometry; it carries no
//! GStreamer types, so the trainer, the benches and the plugin share it.

pub mod engine;
pub mod facecompose;
pub mod trainer;

fn plugin_init(plugin: &gst::Plugin) -> Result<(), gst::glib::BoolError> {
    facecompose::register(plugin)
}

gst::plugin_define!(
    facecompose,
    env!("CARGO_PKG_DESCRIPTION"),
    plugin_init,
    concat!(env!("CARGO_PKG_VERSION"), "-", env!("COMMIT_ID")),
    "MIT/X11",
    env!("CARGO_PKG_NAME"),
    env!("CARGO_PKG_NAME"),
    env!("CARGO_PKG_REPOSITORY"),
    env!("BUILD_REL_DATE")
);
