//! A tracked frame allocates nothing: the tracker, the fitter and the pyramid, the
//! retargeter and the compositor reuse their buffers from frame to frame, and so does
//! self-enrolment's collection of frames (its buffers are made with it).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use facecompose::engine::compose::Compositor;
use facecompose::engine::texture::ColourMap;
use facecompose::engine::warp::Plane;
use std::sync::Arc;

use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceDetector};
use facecompose::engine::enrolment::{Enrolment, EnrolmentOptions};
use facecompose::engine::face::FaceTrack;
use facecompose::engine::faces::Faces;
use facecompose::engine::image::OwnedImage;
use facecompose::engine::retarget::{Donors, Retargeter};
use facecompose::engine::scheme::Component;
use facecompose::engine::track::{TrackState, Tracker, TrackerOptions};
use facecompose::facecompose::DEFAULT_DONORS;

/// Counts the allocations of the thread that switched counting on.
struct Counting;

thread_local! {
    static ON: Cell<bool> = const { Cell::new(false) };
    /// This thread's count: the tests run side by side.
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ON.with(|c| c.get()) {
            ALLOCATIONS.with(|n| n.set(n.get() + 1));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ON.with(|c| c.get()) {
            ALLOCATIONS.with(|n| n.set(n.get() + 1));
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn tracked_frames_allocate_nothing() {
    let data = require_data!();
    let b = common::default_bundle();
    for identity in ["franck", "generic"] {
        let mut tracker = Tracker::new(&b, identity, TrackerOptions::default()).unwrap();
        let frames: Vec<OwnedImage> = (0..30)
            .map(|n| common::grey(&data.join(format!("talking-face/images/franck_{n:05}.jpg"))))
            .collect();
        let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
        assert_eq!(
            tracker.step(&frames[0].view(), 0.0, Some(&boxes)),
            TrackState::Tracking
        );
        // Warm-up: buffers grow to their sizes.
        for (k, f) in frames[1..5].iter().enumerate() {
            tracker.step(&f.view(), (k + 1) as f64 / 25.0, None);
        }
        let donors: Donors = Component::ALL.map(|c| {
            Some(["imm-15", "imm-15", "imm-08", "imm-20", "imm-40"][c.index()].to_string())
        });
        let mut retargeter = Retargeter::new(&b, identity, &donors).unwrap();
        let mut compositor = Compositor::new(&b.reference).unwrap();
        let mut synthesized = Vec::new();
        let mut rendered: Vec<OwnedImage> = frames.clone();
        // Self-enrolment collects while the generic model tracks.
        let mut enrolment =
            Enrolment::new(Arc::new(b.clone()), EnrolmentOptions::default()).unwrap();
        // The frame as the element does it: track, (collect), retarget, prevent folds,
        // warp.
        let mut frame = |k: usize, tracker: &mut Tracker, out: &mut OwnedImage| {
            let time = k as f64 / 25.0;
            let s = tracker.step(&frames[k].view(), time, None);
            assert!(
                enrolment
                    .observe(tracker, &frames[k].view(), time)
                    .is_none()
            );
            retargeter.retarget(tracker.shape(), true, &mut synthesized);
            compositor.prepare(tracker.shape(), &mut synthesized);
            let (w, h) = (out.width(), out.height());
            compositor.warp(&mut Plane::grey(out.data_mut(), w, h));
            s
        };
        frame(5, &mut tracker, &mut rendered[5]);
        ALLOCATIONS.with(|n| n.set(0));
        ON.with(|c| c.set(true));
        for (k, out) in rendered.iter_mut().enumerate().skip(6) {
            let s = frame(k, &mut tracker, out);
            assert_eq!(s, TrackState::Tracking);
        }
        ON.with(|c| c.set(false));
        if identity == "generic" {
            assert!(
                enrolment.frames() >= 2,
                "enrolment kept {} frames of a second of talking",
                enrolment.frames()
            );
        }
        let n = ALLOCATIONS.with(Cell::get);
        assert_eq!(
            n, 0,
            "{identity}: {n} allocations over 24 tracked, retargeted and rendered frames"
        );
    }
}

/// The element's per-face step as it runs it (`FaceTrack`: track, retarget, prevent
/// folds, then the warp and the donors' textures) allocates nothing once its buffers
/// have grown, for the person's own model and for the generic one.
#[test]
fn face_track_steps_allocate_nothing() {
    let data = require_data!();
    let b = Arc::new(common::default_bundle());
    let frames: Vec<OwnedImage> = (0..30)
        .map(|n| common::grey(&data.join(format!("talking-face/images/franck_{n:05}.jpg"))))
        .collect();
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
    // The person's own model, the generic one, and a whole donor whose texture is
    // drawn on every component.
    let cases = [
        ("franck", DEFAULT_DONORS, [false; 5]),
        ("generic", DEFAULT_DONORS, [false; 5]),
        ("generic", ["imm-20"; 5], [true; 5]),
    ];
    for (identity, donors, texture) in cases {
        let mut face = common::face_track_with(&b, identity, donors, texture);
        let mut rendered: Vec<OwnedImage> = frames.clone();
        // Two chroma planes, warped and textured together as an I420 frame's are.
        let (w, h) = (frames[0].width(), frames[0].height());
        let mut chroma = [128u8, 128].map(|v| vec![v; w.div_ceil(2) * h.div_ceil(2)]);
        let mut frame = |k: usize, face: &mut FaceTrack, out: &mut OwnedImage| {
            let first = (k == 0).then_some(&boxes[..]);
            let s = face.step(&frames[k].view(), k as f64 / 25.0, first);
            let (w, h) = (out.width(), out.height());
            face.warp(&mut Plane::grey(out.data_mut(), w, h), &ColourMap::GREY);
            let [u, v] = &mut chroma;
            face.warp_pair(
                (&mut common::chroma_plane(u, w, h), &ColourMap::GREY),
                (&mut common::chroma_plane(v, w, h), &ColourMap::GREY),
            );
            s.state
        };
        for (k, out) in rendered.iter_mut().enumerate().take(6) {
            frame(k, &mut face, out);
        }
        ALLOCATIONS.with(|n| n.set(0));
        ON.with(|c| c.set(true));
        for (k, out) in rendered.iter_mut().enumerate().skip(6) {
            assert_eq!(frame(k, &mut face, out), TrackState::Tracking);
        }
        ON.with(|c| c.set(false));
        let n = ALLOCATIONS.with(Cell::get);
        assert_eq!(
            n, 0,
            "{identity} (texture {texture:?}): {n} allocations over 24 face-track steps"
        );
    }
}

/// Every face of a frame stepped together (`Faces`, two people side by side) allocates
/// nothing between detections either.
#[test]
fn faces_steps_allocate_nothing() {
    let data = require_data!();
    let b = Arc::new(common::default_bundle());
    let frames: Vec<OwnedImage> = (0..20).map(|k| common::two_people(&data, k)).collect();
    let mut faces = Faces::new(common::face_track(&b, "auto", DEFAULT_DONORS), 4);
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
    let mut events = Vec::new();
    let mut rendered = frames.clone();
    for (k, out) in rendered.iter_mut().enumerate() {
        if k == 6 {
            ALLOCATIONS.with(|n| n.set(0));
            ON.with(|c| c.set(true));
        }
        let first = (k == 0).then_some(&boxes[..]);
        faces.step(&frames[k].view(), k as f64 / 25.0, first, &mut events);
        let (w, h) = (out.width(), out.height());
        for face in faces.tracked_mut() {
            face.track
                .warp(&mut Plane::grey(out.data_mut(), w, h), &ColourMap::GREY);
        }
    }
    ON.with(|c| c.set(false));
    assert_eq!(faces.tracked().count(), 2);
    let n = ALLOCATIONS.with(Cell::get);
    assert_eq!(n, 0, "{n} allocations over 14 frames of two faces");
}
