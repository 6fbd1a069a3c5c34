//! The tracker on real frames: searching → tracking → lost → tracking on a clip whose
//! face leaves and comes back, and the video evaluation end to end.

mod common;

use facecompose::engine::annotation::read_pts;
use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
use facecompose::engine::image::OwnedImage;
use facecompose::engine::track::{TrackState, Tracker, TrackerOptions};

/// The top-left corner of a frame (background only), scaled up to the frame's size.
fn background_of(frame: &OwnedImage) -> OwnedImage {
    let mut out = OwnedImage::new(frame.width(), frame.height(), 1);
    for y in 0..frame.height() {
        for x in 0..frame.width() {
            out.data_mut()[y * frame.width() + x] = frame.data()[(y / 4) * frame.width() + x / 4];
        }
    }
    out
}

#[test]
fn searching_tracking_lost_tracking_on_a_cut_clip() {
    let data = require_data!();
    let b = common::default_bundle();
    let mut tracker = Tracker::new(&b, "franck", TrackerOptions::default()).unwrap();
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let frame = |n: usize| data.join(format!("talking-face/images/franck_{n:05}.jpg"));
    // 20 frames of the face, 8 of background, 20 of the face again (later frames).
    let mut clip: Vec<(Option<usize>, OwnedImage)> = (0..20)
        .map(|n| (Some(n), common::grey(&frame(n))))
        .collect();
    let empty = background_of(&clip[0].1);
    clip.extend((0..8).map(|_| (None, empty.clone())));
    clip.extend((200..220).map(|n| (Some(n), common::grey(&frame(n)))));
    assert!(tracker.state() == TrackState::Searching);
    let mut states = Vec::new();
    let mut errors = Vec::new();
    for (k, (n, img)) in clip.iter().enumerate() {
        let boxes = tracker
            .needs_detection()
            .then(|| detector.detect(&img.view()));
        let state = tracker.step(&img.view(), k as f64 / 25.0, boxes.as_deref());
        states.push(state);
        if let (Some(n), TrackState::Tracking) = (n, state) {
            let truth = read_pts(
                &data.join(format!("talking-face/points/franck_{n:05}.pts")),
                false,
            )
            .unwrap();
            let truth = facecompose::engine::annotation::fgnet_to_ibug68(&truth).unwrap();
            errors.push(facecompose::trainer::eval::normalized_error(
                &b.scheme,
                tracker.shape(),
                &truth,
            ));
        }
    }
    let names: Vec<&str> = states.iter().map(|s| s.name()).collect();
    // Found on the first frame, followed while the face is there.
    assert!(
        states[..20].iter().all(|s| *s == TrackState::Tracking),
        "{names:?}"
    );
    // Lost when it leaves, searching while it is away.
    assert_eq!(states[20], TrackState::Lost, "{names:?}");
    assert!(
        states[21..28].iter().all(|s| *s == TrackState::Searching),
        "{names:?}"
    );
    // Found again on its first frame back.
    assert!(
        states[28..].iter().all(|s| *s == TrackState::Tracking),
        "{names:?}"
    );
    let worst = errors.iter().cloned().fold(0.0, f64::max);
    assert!(worst < 0.05, "tracked NME up to {worst:.3}");
}

#[test]
fn reset_forgets_the_track() {
    let data = require_data!();
    let b = common::default_bundle();
    let mut tracker = Tracker::new(&b, "auto", TrackerOptions::default()).unwrap();
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let img = common::grey(&data.join("talking-face/images/franck_00000.jpg"));
    let boxes = detector.detect(&img.view());
    assert_eq!(
        tracker.step(&img.view(), 0.0, Some(&boxes)),
        TrackState::Tracking
    );
    // Auto picks the identity whose AAM fits best: the person's own.
    assert_eq!(tracker.identity(), "franck");
    tracker.reset();
    assert_eq!(tracker.state(), TrackState::Searching);
    assert!(tracker.needs_detection());
    // Without boxes it stays searching.
    assert_eq!(tracker.step(&img.view(), 0.04, None), TrackState::Searching);
    let e = Tracker::new(&b, "nobody", TrackerOptions::default()).unwrap_err();
    assert!(e.contains("franck") && e.contains("auto"), "{e}");
}

/// A frame without contrast (a covered lens, a blank frame) has no face: whatever model
/// tracks, the track is lost on it rather than held at a residual of nothing to explain.
#[test]
fn a_blank_frame_loses_the_track() {
    let data = require_data!();
    let b = common::default_bundle();
    let img = common::grey(&data.join("talking-face/images/franck_00000.jpg"));
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&img.view());
    for identity in ["franck", "generic"] {
        for level in [0u8, 16, 128] {
            let mut tracker = Tracker::new(&b, identity, TrackerOptions::default()).unwrap();
            assert_eq!(
                tracker.step(&img.view(), 0.0, Some(&boxes)),
                TrackState::Tracking
            );
            let mut blank = img.clone();
            blank.data_mut().fill(level);
            assert_eq!(
                tracker.step(&blank.view(), 0.04, None),
                TrackState::Lost,
                "{identity} on a frame of grey {level}: residual {}",
                tracker.fit().residual
            );
        }
    }
}

/// NME of the tracked shape on talking-face frame `n` (its FGNet points converted).
fn frame_error(
    data: &std::path::Path,
    b: &facecompose::engine::model::Bundle,
    tracker: &Tracker,
    n: usize,
) -> f64 {
    let truth = read_pts(
        &data.join(format!("talking-face/points/franck_{n:05}.pts")),
        false,
    )
    .unwrap();
    let truth = facecompose::engine::annotation::fgnet_to_ibug68(&truth).unwrap();
    facecompose::trainer::eval::normalized_error(&b.scheme, tracker.shape(), &truth)
}

/// A generic track started off the face (from a detection box moved by two fifths of
/// its width and grown by a fifth) comes back onto it without any detection after the first
/// frame (each frame's regressor runs from the mean laid on the last shape, so the error
/// is not carried over): within a few frames it is as close to the truth as a track
/// acquired from the true detection. With the periodic drift check, the checks agree
/// with the track once it is back.
#[test]
fn a_track_started_off_the_face_comes_back() {
    let data = require_data!();
    let b = common::default_bundle();
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let frame =
        |n: usize| common::grey(&data.join(format!("talking-face/images/franck_{n:05}.jpg")));
    let first = frame(0);
    let found = detector.detect(&first.view());
    let face = *found.first().expect("the detector finds the face");
    let mut off = face;
    off.x += off.width * 0.4;
    off.y -= off.height / 10.0;
    off.width *= 1.2;
    off.height *= 1.2;
    let frames: Vec<OwnedImage> = (1..40).map(frame).collect();
    let mut run = |start: FaceBox, check: bool| {
        let mut tracker = Tracker::new(&b, "generic", TrackerOptions::default()).unwrap();
        assert_eq!(
            tracker.step(&first.view(), 0.0, Some(&[start])),
            TrackState::Tracking
        );
        let mut errors = vec![frame_error(&data, &b, &tracker, 0)];
        let mut agreements = Vec::new();
        for (k, img) in frames.iter().enumerate() {
            let n = k + 1;
            // The drift check every half second, as the element does.
            let boxes = (check && n % 12 == 0).then(|| detector.detect(&img.view()));
            let checks = tracker.shape_checks();
            assert_eq!(
                tracker.step(&img.view(), n as f64 / 25.0, boxes.as_deref()),
                TrackState::Tracking,
                "frame {n}"
            );
            if tracker.shape_checks() > checks {
                agreements.extend(tracker.disagreement());
            }
            errors.push(frame_error(&data, &b, &tracker, n));
        }
        (errors, agreements)
    };
    let (clean, _) = run(face, false);
    let (off_track, _) = run(off, false);
    let (checked, disagreements) = run(off, true);
    let show = |e: &[f64]| {
        e.iter()
            .map(|e| format!("{e:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    eprintln!("from the detection: {}", show(&clean));
    eprintln!("started off:        {}", show(&off_track));
    eprintln!(
        "with drift checks:  {} (disagreements {disagreements:?})",
        show(&checked)
    );
    assert!(
        off_track[0] > 0.2,
        "the track did not start off the face: NME {:.3}",
        off_track[0]
    );
    let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len() as f64;
    // From the fifth frame on, as close as the clean track (within 0.005 on average).
    for e in [&off_track, &checked] {
        assert!(
            mean(&e[5..]) <= mean(&clean[5..]) + 0.005,
            "off: {:.4}, clean: {:.4}",
            mean(&e[5..]),
            mean(&clean[5..])
        );
    }
    assert!(!disagreements.is_empty());
    assert!(
        disagreements
            .iter()
            .all(|&d| d < facecompose::engine::track::DRIFT_DISTANCE),
        "{disagreements:?}"
    );
}
