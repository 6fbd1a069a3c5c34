//! # facecompose
//!
//! Component-based face re-synthesis on live video. On every frame an Active Appearance
//! Model tracks the face; the face is cut into left eye, right eye, nose, mouth and bare
//! face; each component takes the geometry of a donor identity of the model bundle
//! while keeping the tracked expression; and the frame's own texture is warped onto the
//! new shape, in place, fading into the untouched background through a ring of fixed
//! anchors.
//!
//! With no properties set the element uses the bundle embedded in the plugin
//! (`models/default.fcb`) and the default donors documented on each property.
//!
//! ## Example pipelines
//!
//! ```text
//! gst-launch-1.0 v4l2src ! videoconvert ! facecompose ! videoconvert ! autovideosink
//! gst-launch-1.0 filesrc location=in.webm ! decodebin ! videoconvert ! \
//!     facecompose donor=imm-20 strength=0.8 ! videoconvert ! x264enc ! mp4mux ! \
//!     filesink location=out.mp4
//! ```
//!
//! ## Properties
//!
//! All can be changed while playing; changes take effect at the next frame.
//!
//! - `model`: path to a bundle built by `facecompose build`; unset means the embedded
//!   default. A bundle that cannot be loaded is an element error at start, and a warning
//!   (keeping the bundle in use) while playing.
//! - `identity`: whose AAM tracks: an identity of the bundle, `generic`, or `auto`.
//! - `left-eye`, `right-eye`, `nose`, `mouth`, `bare-face`: the donor of each component
//!   (an identity of the bundle; empty: the tracked person's own). `donor` sets all five.
//!   The upper nose bridge, smooth skin between the eyes, keeps its tracked place against
//!   the eyes' inner corners and the nose tip, wherever their donors put them.
//! - `texture` (flags, default none): the components drawn with their donor's mean
//!   texture as well as their geometry, e.g. `nose+mouth`, or all five for a donor's
//!   whole skin (the paper's future work, its Fig. 7). Only the donor's fine detail is
//!   taken, over the frame's own light, shade and colour; each component's mask fades to
//!   nothing at its edge and at the face's outline, and leaves out the eyes' openings
//!   and the inner mouth. A component of the tracked person's own keeps its own.
//! - `strength`, and `left-eye-strength` … `bare-face-strength`: blend of tracked (0) and
//!   synthesized (1) geometry, overall and per component, from −1 (away from the donor)
//!   to 2 (the difference exaggerated). Whatever the strength, a composition beyond the
//!   plausibility bound (the generic shape model's Mahalanobis distance at its 99.9 % χ²
//!   point) is moved back toward the tracked shape until it is inside.
//! - `overlay`: `none`, `tracked`, `synthesized` (landmarks), `mesh`.
//! - `post-messages`: post a `facecompose` element message on every frame, not only when
//!   a face is found or lost.
//! - `detection-interval`, `redetection-interval`, `loss-threshold`, `smoothing`:
//!   tracker tuning (while tracking, a detection every `redetection-interval` checks the
//!   track for drift and re-acquires a track that left the face). Detection runs on a
//!   thread of its own; where upstream is not live (a file transcode) the frame that
//!   asked waits for it, so that a transcode changes every frame a live run would, and in
//!   a live pipeline no frame waits.
//! - `max-faces` (1 to 16, default 16): every face found is tracked and changed, each
//!   with its own track (tracker, retargeters, neutral estimate, self-enrolment) and id,
//!   up to this many. While fewer are tracked, every fourth of the detections
//!   that check the tracked faces (one each `redetection-interval`) looks at the whole
//!   frame for new faces; two tracks that meet on one face become one.
//! - `threads` (0 to 2, default 1): with 2, a helper thread (one per process) copies and
//!   warps the lower half of each face's rows while the streaming thread does the upper
//!   half, and so for a large face's luma and the tracker's first pyramid reductions;
//!   the output is the same bytes. When the helper is busy (another element's frame) or
//!   has not started the half when the streaming thread's own half is done, the
//!   streaming thread does that half too: a frame waits only for a half the helper has
//!   started. 1: the streaming thread alone. 0: 2 in a live pipeline, where a frame's
//!   latency counts, and 1 in one that is not (a transcode, whose other threads use the
//!   cores). On a machine with two shared cores, 2 measured 15–18 % faster a 1080p
//!   RGBx frame, as fast to 7 % slower an I420 one (and in earlier runs up to 40 %
//!   slower, I420 with the generic model: a started half then waits for a core the
//!   detection thread and others share), so it is not the default; where cores are free
//!   it is the lower latency.
//! - `enrol` (off by default; with `identity=auto`): self-enrolment. While the generic
//!   model tracks a person confidently, up to 60 varied frames of them are kept; their
//!   AAM and component models are then trained on a low-priority thread and the new
//!   identity (`enrolled`) scores the track and gives the tracked `S^tr_0` of eq. 7. A
//!   track lost for 2 s, a new stream, a seek, or a face that another model tracks for
//!   2 s (a different person) is a new person: it starts again.
//! - Read-only `tracking`, `residual`, `confidence` and `enrolment`: the tracker of the
//!   lead face (the first of those tracked) after the last frame (`confidence`, 0 to 1:
//!   the residual against `loss-threshold`, times how well the last drift check's
//!   independent estimate agreed with the track; `enrolment`: `off`, `collecting`,
//!   `training`, `enrolled`).
//!
//! ## Signals
//!
//! - `calibrate` (action): start estimating the tracked person's neutral face again
//!   (used when the generic model tracks).
//!
//! ## Messages and metas
//!
//! Every buffer carries one `GstVideoRegionOfInterestMeta` of type `face` per tracked
//! face, its `id` the face's (stable over its track; a face found anew gets a new one),
//! its rectangle the region the warp may touch, and its `facecompose` parameter `id`,
//! `identity` (who tracks the face: the landmarks are in that identity's markup),
//! `landmarks` and `synthesized` (flat arrays of x, y in frame pixels), `pulled` (points
//! fold prevention pulled back) and `kept` (the share of the composition the plausibility
//! bound kept). The element posts a `facecompose` element message when the tracked
//! faces change (one found or lost), and on every frame with `post-messages=true`; it
//! holds the lead face's `id`, `state` (`searching`, `tracking`, `lost`), `residual`,
//! `confidence`, `identity`, `enrolment`, `landmarks` and `synthesized`, then `faces`
//! (an array of `face` structures with those fields, one per tracked face) and
//! `running-time`. The message is posted from the streaming thread before the frame
//! goes on, so a synchronous bus handler has a frame's face ids before the frame reaches
//! a probe downstream (`pipelines/landmarks.py` reads both from Python). Self-enrolment
//! posts a `facecompose-enrolment` message at each step, with the face's `id`: `event`
//! `training` (`frames`), `enrolled` (`identity`, `frames`, `seconds`), `new-person`, or
//! `failed` (`reason`; also a warning).

use gst::glib;
use gst::prelude::*;

mod detection;
mod imp;
mod planes;

pub use imp::{DEFAULT_DONORS, default_bundle};

glib::wrapper! {
    pub struct FaceCompose(ObjectSubclass<imp::FaceCompose>)
        @extends gst_video::VideoFilter, gst_base::BaseTransform, gst::Element, gst::Object;
}

/// What the `overlay` property draws.
#[derive(Debug, Eq, PartialEq, Ord, PartialOrd, Hash, Clone, Copy, glib::Enum, Default)]
#[repr(u32)]
#[enum_type(name = "GstFaceComposeOverlay")]
pub enum Overlay {
    #[default]
    #[enum_value(name = "Nothing", nick = "none")]
    None = 0,
    #[enum_value(name = "The tracked landmarks", nick = "tracked")]
    Tracked = 1,
    #[enum_value(name = "The synthesized landmarks", nick = "synthesized")]
    Synthesized = 2,
    #[enum_value(name = "The render mesh on the synthesized shape", nick = "mesh")]
    Mesh = 3,
}

/// How the `resampling` property has the warp sample between pixels.
#[derive(Debug, Eq, PartialEq, Ord, PartialOrd, Hash, Clone, Copy, glib::Enum, Default)]
#[repr(u32)]
#[enum_type(name = "GstFaceComposeResampling")]
pub enum Resampling {
    #[default]
    #[enum_value(
        name = "Shifted linear: the warped face keeps the frame's fine detail",
        nick = "sharp"
    )]
    Sharp = 0,
    #[enum_value(name = "Bilinear: softer between pixels, cheaper", nick = "bilinear")]
    Bilinear = 1,
}

impl From<Resampling> for crate::engine::warp::Resampling {
    fn from(r: Resampling) -> Self {
        match r {
            Resampling::Sharp => Self::Sharp,
            Resampling::Bilinear => Self::Bilinear,
        }
    }
}

impl From<crate::engine::warp::Resampling> for Resampling {
    fn from(r: crate::engine::warp::Resampling) -> Self {
        use crate::engine::warp::Resampling as Engine;
        match r {
            Engine::Sharp => Self::Sharp,
            Engine::Bilinear => Self::Bilinear,
        }
    }
}

/// Which components the `texture` property draws with their donor's texture, one
/// flag per component in the engine's component order.
#[glib::flags(name = "GstFaceComposeTexture")]
pub enum Texture {
    #[flags_value(name = "The left eye and its brow", nick = "left-eye")]
    LEFT_EYE = 1 << 0,
    #[flags_value(name = "The right eye and its brow", nick = "right-eye")]
    RIGHT_EYE = 1 << 1,
    #[flags_value(name = "The nose", nick = "nose")]
    NOSE = 1 << 2,
    #[flags_value(name = "The mouth", nick = "mouth")]
    MOUTH = 1 << 3,
    #[flags_value(
        name = "The bare face: the skin around the features",
        nick = "bare-face"
    )]
    BARE_FACE = 1 << 4,
}

impl Texture {
    /// Per component (in `engine::scheme::Component::ALL` order): whether it is set.
    pub fn components(self) -> [bool; 5] {
        std::array::from_fn(|i| self.bits() & (1 << i) != 0)
    }

    pub fn from_components(on: [bool; 5]) -> Texture {
        let bits = (0..5).filter(|&i| on[i]).fold(0, |b, i| b | 1 << i);
        Texture::from_bits_truncate(bits)
    }
}

pub fn register(plugin: &gst::Plugin) -> Result<(), glib::BoolError> {
    Overlay::static_type().mark_as_plugin_api(gst::PluginAPIFlags::empty());
    Texture::static_type().mark_as_plugin_api(gst::PluginAPIFlags::empty());
    Resampling::static_type().mark_as_plugin_api(gst::PluginAPIFlags::empty());
    gst::Element::register(
        Some(plugin),
        "facecompose",
        gst::Rank::NONE,
        FaceCompose::static_type(),
    )
}
