//! One face's track on plain grey images, without GStreamer: what the element runs for
//! each face (track, retarget, compose).

mod common;

use std::sync::Arc;

use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceDetector};
use facecompose::engine::face::{FaceNames, FaceTrack};
use facecompose::engine::faces::Faces;
use facecompose::engine::image::OwnedImage;
use facecompose::engine::scheme::Component;
use facecompose::engine::texture::ColourMap;
use facecompose::engine::track::TrackState;
use facecompose::engine::warp::Plane;
use facecompose::facecompose::DEFAULT_DONORS;

fn names(identity: &str, donors: [&str; 5]) -> FaceNames {
    FaceNames {
        identity: identity.to_string(),
        donors: donors.map(String::from),
        texture: [false; 5],
    }
}

/// Steps `face` over talking-face frames `0..n` (detecting on the first) and composes
/// each; returns the inputs and the outputs.
fn run(
    face: &mut FaceTrack,
    data: &std::path::Path,
    n: usize,
) -> (Vec<OwnedImage>, Vec<OwnedImage>) {
    let frames: Vec<OwnedImage> = (0..n)
        .map(|k| common::grey(&data.join(format!("talking-face/images/franck_{k:05}.jpg"))))
        .collect();
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
    let mut outputs = Vec::new();
    for (k, f) in frames.iter().enumerate() {
        let step = face.step(&f.view(), k as f64 / 25.0, (k == 0).then_some(&boxes[..]));
        assert_eq!(step.state, TrackState::Tracking, "frame {k}");
        let mut out = f.clone();
        let (w, h) = (out.width(), out.height());
        face.warp(&mut Plane::grey(out.data_mut(), w, h), &ColourMap::GREY);
        outputs.push(out);
    }
    (frames, outputs)
}

/// With the default donors the eyes, nose and mouth take the donors' geometry and the
/// bare face stays the person's own; the pixels change inside the warp's region only.
#[test]
fn a_face_track_composes_the_face_on_plain_images() {
    let data = require_data!();
    let bundle = Arc::new(common::default_bundle());
    let mut face = common::face_track(&bundle, "auto", DEFAULT_DONORS);
    let (inputs, outputs) = run(&mut face, &data, 30);
    // `auto` finds the bundle's own model of this person.
    assert_eq!(face.identity(), "franck");
    let (tracked, synthesized) = (face.shape(), face.synthesized());
    let eyes = bundle.scheme.outer_eye_corners;
    let iod = tracked[eyes.0].distance(tracked[eyes.1]);
    for c in Component::ALL {
        let idx = bundle.scheme.points(c);
        let moved = idx
            .iter()
            .map(|&i| tracked[i].distance(synthesized[i]))
            .sum::<f32>()
            / idx.len() as f32
            / iod;
        if c == Component::BareFace {
            assert!(moved < 1e-4, "the bare face is the person's own: {moved}");
        } else {
            assert!(moved > 0.01, "{} moved {moved}", c.name());
        }
    }
    let (input, output) = (&inputs[29], &outputs[29]);
    let (w, h) = (input.width(), input.height());
    let (x0, y0, x1, y1) = face.compositor().region(w, h);
    let mut changed_inside = 0;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if input.data()[i] != output.data()[i] {
                assert!(
                    (x0..x1).contains(&x) && (y0..y1).contains(&y),
                    "pixel ({x}, {y}) changed outside the region {:?}",
                    (x0, y0, x1, y1)
                );
                changed_inside += 1;
            }
        }
    }
    assert!(changed_inside > 500, "{changed_inside} pixels changed");
}

/// With every component the person's own the output is the input (PSNR ≥ 40 dB); new
/// donors keep the track, a new identity starts it again.
#[test]
fn own_components_leave_the_face_and_names_change_as_said() {
    let data = require_data!();
    let bundle = Arc::new(common::default_bundle());
    let mut face = common::face_track(&bundle, "generic", [""; 5]);
    let (inputs, outputs) = run(&mut face, &data, 10);
    for (a, b) in inputs.iter().zip(&outputs) {
        let mse = a
            .data()
            .iter()
            .zip(b.data())
            .map(|(&p, &q)| (p as f64 - q as f64).powi(2))
            .sum::<f64>()
            / a.data().len() as f64;
        let psnr = 10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10();
        assert!(psnr >= 40.0, "PSNR {psnr:.1} dB");
    }
    assert!(
        !face
            .rename(
                bundle.clone(),
                &names("generic", DEFAULT_DONORS),
                &common::face_tuning()
            )
            .unwrap()
    );
    assert_eq!(face.state(), TrackState::Tracking);
    assert_eq!(face.names().donors[2], DEFAULT_DONORS[2]);
    assert!(
        face.rename(
            bundle.clone(),
            &names("franck", DEFAULT_DONORS),
            &common::face_tuning()
        )
        .unwrap()
    );
    assert_eq!(face.state(), TrackState::Searching);
    assert!(face.needs_detection());
    // A name the bundle lacks is refused and the names in use stay.
    let err = face
        .rename(
            bundle,
            &names("franck", ["nobody"; 5]),
            &common::face_tuning(),
        )
        .unwrap_err();
    assert!(err.contains("unknown donor"), "{err}");
    assert_eq!(face.names().donors[0], DEFAULT_DONORS[0]);
}

/// Two people in one frame (two talking-face frames side by side, on plain images):
/// `Faces` tracks both from one detection, each with its own id kept over the frames;
/// with room for one, one.
#[test]
fn every_face_of_a_frame_gets_a_track_and_an_id() {
    let data = require_data!();
    let bundle = Arc::new(common::default_bundle());
    let frame = |k: usize| common::two_people(&data, k);
    let faces_of =
        |max: usize| Faces::new(common::face_track(&bundle, "auto", DEFAULT_DONORS), max);
    for max in [4, 1] {
        let mut faces = faces_of(max);
        let mut events = Vec::new();
        let first = frame(0);
        let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&first.view());
        assert_eq!(boxes.len(), 2, "{boxes:?}");
        faces.step(&first.view(), 0.0, Some(&boxes), &mut events);
        let ids: Vec<u32> = faces.tracked().map(|f| f.id).collect();
        assert_eq!(ids.len(), max.min(2), "{ids:?}");
        for k in 1..10 {
            faces.step(&frame(k).view(), k as f64 / 25.0, None, &mut events);
            let now: Vec<u32> = faces.tracked().map(|f| f.id).collect();
            assert_eq!(now, ids, "frame {k}");
        }
        if max > 1 {
            let x: Vec<f32> = faces.tracked().map(|f| f.track.shape()[30].x).collect();
            assert!(x[0].min(x[1]) < 720.0 && x[0].max(x[1]) > 720.0, "{x:?}");
            // A detection of the faces already tracked starts no other track.
            let again = frame(10);
            let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&again.view());
            faces.step(&again.view(), 0.4, Some(&boxes), &mut events);
            assert_eq!(faces.tracked().map(|f| f.id).collect::<Vec<_>>(), ids);
            // A face that comes later gets a track beside the one tracked.
            let mut later = faces_of(max);
            let first_box = boxes.iter().copied().take(1).collect::<Vec<_>>();
            later.step(&again.view(), 0.0, Some(&first_box), &mut events);
            assert_eq!(later.tracked().count(), 1);
            let id = later.tracked().next().unwrap().id;
            let next = frame(11);
            let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&next.view());
            later.step(&next.view(), 0.04, Some(&boxes), &mut events);
            let now: Vec<u32> = later.tracked().map(|f| f.id).collect();
            assert_eq!(now.len(), 2, "{now:?}");
            assert_eq!(now[0], id, "the face tracked keeps its id");
        }
    }
}

/// The helper thread's half of a warp (`threads=2`) writes the bytes the streaming
/// thread alone writes: a grey plane, a four-byte RGBx-like one and a pair of planes, on
/// talking-face frames with the default donors.
#[test]
fn a_warp_shared_with_the_helper_writes_the_same_bytes() {
    let data = require_data!();
    let bundle = Arc::new(common::default_bundle());
    let mut face = common::face_track(&bundle, "franck", DEFAULT_DONORS);
    let frames: Vec<OwnedImage> = (0..12)
        .map(|k| common::grey(&data.join(format!("talking-face/images/franck_{k:05}.jpg"))))
        .collect();
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
    let mut tuning = common::face_tuning();
    let mut changed = 0;
    for (k, f) in frames.iter().enumerate() {
        let step = face.step(&f.view(), k as f64 / 25.0, (k == 0).then_some(&boxes[..]));
        assert_eq!(step.state, TrackState::Tracking, "frame {k}");
        let (w, h) = (f.width(), f.height());
        let rgbx: Vec<u8> = f
            .data()
            .iter()
            .flat_map(|&v| [v, v / 2, 255 - v, 7])
            .collect();
        let mut outputs = Vec::new();
        for parallel in [false, true] {
            tuning.parallel = parallel;
            face.set_tuning(&tuning).unwrap();
            let mut grey = f.data().to_vec();
            face.warp(&mut Plane::grey(&mut grey, w, h), &ColourMap::GREY);
            let mut packed = rgbx.clone();
            face.warp(
                &mut common::rgbx_plane(&mut packed, w, h, 3),
                &ColourMap::RGB,
            );
            let (mut a, mut b): (Vec<u8>, Vec<u8>) =
                (f.data().to_vec(), f.data().iter().map(|v| !v).collect());
            face.warp_pair(
                (&mut Plane::grey(&mut a, w, h), &ColourMap::GREY),
                (&mut Plane::grey(&mut b, w, h), &ColourMap::GREY),
            );
            outputs.push((grey, packed, a, b));
        }
        changed += (outputs[0].0 != f.data()) as usize;
        assert!(
            outputs[0] == outputs[1],
            "frame {k}: the shared warp differs"
        );
    }
    assert!(
        changed >= 10,
        "the warps change the frames ({changed} of 12)"
    );
}

/// With the helper thread (`threads=2`) a track follows the face exactly as without it:
/// on talking-face frames scaled 2× (so that the pyramid's first reduction of the face
/// is large enough to be shared), the tracked and synthesized shapes are the same.
#[test]
fn a_track_with_the_helper_is_the_track_without_it() {
    let data = require_data!();
    let bundle = Arc::new(common::default_bundle());
    let frames: Vec<OwnedImage> = (0..12)
        .map(|k| {
            let g = common::grey(&data.join(format!("talking-face/images/franck_{k:05}.jpg")));
            let (w, h) = (g.width(), g.height());
            let big: Vec<u8> = (0..4 * w * h)
                .map(|i| g.data()[(i / (2 * w) / 2) * w + (i % (2 * w)) / 2])
                .collect();
            OwnedImage::from_raw(big, 2 * w, 2 * h, 1).unwrap()
        })
        .collect();
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
    let mut tracks = [false, true].map(|parallel| {
        let mut face = common::face_track(&bundle, "generic", DEFAULT_DONORS);
        let mut tuning = common::face_tuning();
        tuning.parallel = parallel;
        face.set_tuning(&tuning).unwrap();
        face
    });
    for (k, f) in frames.iter().enumerate() {
        for face in &mut tracks {
            let step = face.step(&f.view(), k as f64 / 25.0, (k == 0).then_some(&boxes[..]));
            assert_eq!(step.state, TrackState::Tracking, "frame {k}");
        }
        let [serial, shared] = &tracks;
        assert_eq!(serial.shape(), shared.shape(), "frame {k}: tracked");
        assert_eq!(serial.synthesized(), shared.synthesized(), "frame {k}");
    }
}
