//! Self-enrolment on real clips: a person the bundle does not know is enrolled while the
//! generic model tracks them, tracked with their own model from then on, and forgotten
//! when the track is lost for long (a new person).

mod common;

use std::sync::Arc;

use facecompose::engine::annotation::AnnotationFormat;
use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceDetector};
use facecompose::engine::enrolment::{Enrolment, EnrolmentEvent, EnrolmentOptions, Phase};
use facecompose::engine::image::OwnedImage;
use facecompose::engine::model::GENERIC;
use facecompose::engine::track::{TrackState, Tracker, TrackerOptions};
use facecompose::trainer::video::{FrameNumbering, VideoEval, decode_grey, eval_video};
use glam::Vec2;

#[test]
fn self_enrolment_tracks_a_person_the_bundle_does_not_know() {
    let data = require_data!();
    let mut bundle = common::default_bundle();
    bundle.identities.retain(|i| i.name != "franck");
    let points = data.join("talking-face/points");
    let video = common::talking_face(&data);
    let eval = |enrol: bool| {
        eval_video(
            &bundle,
            &VideoEval {
                video: &video,
                points: &points,
                format: AnnotationFormat::Fgnet68,
                scale: 0.5,
                offset: Vec2::new(4.0, 0.0),
                identity: "auto",
                frames: Some((1000, 2999)),
                numbering: FrameNumbering::Decode,
                enrol,
            },
        )
        .unwrap()
    };
    let generic = eval(false);
    let enrolled = eval(true);
    eprintln!(
        "talking face 1000-2999, a bundle without franck: generic NME {:.4}, self-enrolled {:.4} ({:?})",
        generic.nme_mean, enrolled.nme_mean, enrolled.enrolments
    );
    assert_eq!(generic.identity, GENERIC);
    assert!(generic.enrolments.is_empty());
    assert_eq!(enrolled.enrolments.len(), 1, "{:?}", enrolled.enrolments);
    let e = &enrolled.enrolments[0];
    assert!(e.frames >= 25, "trained on {} frames", e.frames);
    assert!(
        e.adopted_at < 1000,
        "tracked with it from frame {}",
        e.adopted_at
    );
    assert_eq!(
        enrolled.identity, e.identity,
        "the enrolled identity tracks to the end"
    );
    assert_eq!(enrolled.lost, 0);
    // Measured: 0.0247 generic, 0.0246 enrolled (both bounded by the markups' different
    // landmark definitions, see the closing note of the enrolment work).
    assert!(
        enrolled.nme_mean <= generic.nme_mean + 0.003,
        "enrolled {:.4} against generic {:.4}",
        enrolled.nme_mean,
        generic.nme_mean
    );
    // Both figures are mostly the markups' difference, which the per-point offsets
    // show: FGNet's lower lip border lies above iBUG 68's (point 57 is off by about
    // 0.04 inter-ocular distances downward on every frame). Without the offsets, the
    // enrolled model is at least as precise as the generic one (measured: 0.0144
    // both, against 0.0248 with the offsets; the regressor's cascade is the track of
    // both, the enrolled AAM scores it).
    assert_eq!(enrolled.points.len(), 11, "FGNet scores eleven points");
    let lip = enrolled.points.iter().find(|p| p.index == 57).unwrap();
    assert!(
        lip.offset[1] > 0.025 && lip.offset[1] > 0.7 * lip.error,
        "the lower lip's bias: {lip:?}"
    );
    eprintln!(
        "without each point's mean offset: generic {:.4}, self-enrolled {:.4}",
        generic.nme_unbiased_mean, enrolled.nme_unbiased_mean
    );
    assert!(enrolled.nme_unbiased_mean < 0.8 * enrolled.nme_mean);
    assert!(
        enrolled.nme_unbiased_mean <= generic.nme_unbiased_mean + 0.001,
        "enrolled {:.4} against generic {:.4} without the offsets",
        enrolled.nme_unbiased_mean,
        generic.nme_unbiased_mean
    );
}

#[test]
fn a_new_person_starts_enrolment_again() {
    let data = require_data!();
    let bundle = common::default_bundle();
    let mut tracker = Tracker::new(&bundle, "auto", TrackerOptions::default()).unwrap();
    let mut enrolment = Enrolment::new(Arc::new(bundle.clone()), EnrolmentOptions::default())
        .expect("the enrolment thread starts");
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let mut blank: Option<OwnedImage> = None;
    // Frames of the face gone (3 s, longer than `new_person_after`), from 20 frames
    // after the enrolled identity took over.
    let mut gone: Option<(u64, u64)> = None;
    let mut enrolled_name = None;
    let mut new_person_at = None;
    let mut tracked_after = 0;
    decode_grey(
        &data.join("clips/webcam-talking-head.webm"),
        FrameNumbering::Decode,
        |n, view, time| {
            let b = blank.get_or_insert_with(|| OwnedImage::new(view.width(), view.height(), 1));
            let frame = if gone.is_some_and(|(a, z)| (a..z).contains(&n)) {
                b.view()
            } else {
                *view
            };
            let boxes = tracker.needs_detection().then(|| detector.detect(&frame));
            let state = tracker.step(&frame, time, boxes.as_deref());
            let event = match enrolment.observe(&tracker, &frame, time) {
                Some(EnrolmentEvent::Training { .. }) => enrolment.wait(),
                e => e,
            };
            match event {
                Some(EnrolmentEvent::Enrolled(done)) => {
                    tracker.adopt(&done.name, done.fitter.clone());
                    enrolled_name = Some(done.name);
                    gone = Some((n + 20, n + 20 + 90));
                }
                Some(EnrolmentEvent::NewPerson) => {
                    tracker.forget();
                    new_person_at = Some(n);
                }
                Some(EnrolmentEvent::Failed(e)) => panic!("training failed: {e}"),
                _ => {}
            }
            if new_person_at.is_some() && state == TrackState::Tracking {
                tracked_after += 1;
                assert_eq!(tracker.identity(), GENERIC, "frame {n}");
            }
            if let (Some(name), None) = (&enrolled_name, gone.filter(|g| n >= g.0)) {
                assert_eq!(tracker.identity(), name, "frame {n}, before the face went");
            }
        },
    )
    .unwrap();
    let (a, z) = gone.expect("the person was enrolled");
    let at = new_person_at.expect("a track lost for 3 s starts again");
    // The face went at frame a: two seconds of the clip's time later (about 48 frames)
    // it is a new person.
    assert!(
        (a + 40..z).contains(&at),
        "new person at {at}, face gone {a}..{z}"
    );
    assert!(
        tracked_after > 100,
        "{tracked_after} frames tracked after it came back"
    );
    assert_eq!(enrolment.phase(), Phase::Collecting);
    assert!(enrolment.frames() > 0, "collecting the new person again");
}

/// A different person in front of the camera, with no long loss of the track between
/// (a cut from the webcam clip to the talking face, whose person the bundle does not
/// know here): the enrolled person's model loses to the generic one on the new face, the
/// enrolment starts again and enrols the new person under a new name.
#[test]
fn a_different_face_starts_enrolment_again() {
    use gst::prelude::*;
    let data = require_data!();
    common::init_gst();
    // The cut at frame 750 (30 s), both clips as 400×300 frames, encoded as a user's
    // recording would be.
    let clip = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("different-face.webm");
    let launch = format!(
        "concat name=c ! videoconvert ! vp8enc deadline=1 target-bitrate=2000000 ! webmmux ! \
         filesink location=\"{}\" \
         filesrc location=\"{}\" ! decodebin ! identity eos-after=750 ! videoscale ! \
         video/x-raw,width=400,height=300 ! c. \
         filesrc location=\"{}\" ! decodebin ! identity eos-after=1500 ! \
         videoscale add-borders=true ! video/x-raw,width=400,height=300,pixel-aspect-ratio=1/1 ! c.",
        clip.display(),
        data.join("clips/webcam-talking-head.webm").display(),
        common::talking_face(&data).display()
    );
    let pipeline = gst::parse::launch(&launch).unwrap();
    pipeline.set_state(gst::State::Playing).unwrap();
    let bus = pipeline.bus().unwrap();
    let done = bus.timed_pop_filtered(
        gst::ClockTime::from_seconds(120),
        &[gst::MessageType::Eos, gst::MessageType::Error],
    );
    pipeline.set_state(gst::State::Null).unwrap();
    assert!(
        matches!(
            done.as_ref().map(|m| m.view()),
            Some(gst::MessageView::Eos(_))
        ),
        "the cut clip is written: {done:?}"
    );

    let mut bundle = common::default_bundle();
    bundle.identities.retain(|i| i.name != "franck");
    let mut tracker = Tracker::new(&bundle, "auto", TrackerOptions::default()).unwrap();
    let mut enrolment = Enrolment::new(Arc::new(bundle.clone()), EnrolmentOptions::default())
        .expect("the enrolment thread starts");
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let mut enrolled: Vec<(u64, String)> = Vec::new();
    let mut new_person_at = Vec::new();
    decode_grey(&clip, FrameNumbering::Decode, |n, view, time| {
        let boxes = tracker.needs_detection().then(|| detector.detect(view));
        tracker.step(view, time, boxes.as_deref());
        let event = match enrolment.observe(&tracker, view, time) {
            Some(EnrolmentEvent::Training { .. }) => enrolment.wait(),
            e => e,
        };
        match event {
            Some(EnrolmentEvent::Enrolled(done)) => {
                tracker.adopt(&done.name, done.fitter.clone());
                enrolled.push((n, done.name));
            }
            Some(EnrolmentEvent::NewPerson) => {
                tracker.forget();
                new_person_at.push(n);
            }
            Some(EnrolmentEvent::Failed(e)) => panic!("training failed: {e}"),
            _ => {}
        }
        if let Some((_, name)) = enrolled.first().filter(|(at, _)| n < 750 && n > *at) {
            assert_eq!(tracker.identity(), name, "frame {n}, the first person");
        }
    })
    .unwrap();
    eprintln!("enrolled {enrolled:?}, new person at {new_person_at:?}");
    assert_eq!(enrolled.len(), 2, "both persons enrolled: {enrolled:?}");
    assert!(
        enrolled[0].0 < 750,
        "the first person enrolled at {}",
        enrolled[0].0
    );
    // Measured: frame 826, the new face tracked by the generic model from frame 776.
    assert_eq!(new_person_at.len(), 1, "{new_person_at:?}");
    assert!(
        (750..900).contains(&new_person_at[0]),
        "new person at frame {}",
        new_person_at[0]
    );
    assert!(enrolled[1].0 > new_person_at[0]);
    assert_ne!(enrolled[1].1, enrolled[0].1, "a new name");
    assert_eq!(
        tracker.identity(),
        enrolled[1].1,
        "the second person tracks to the end"
    );
}

/// The markup offset of an identity annotated in FGNet's points (converted) is where the
/// two markups define points differently, measured on the talking face's frames: the
/// brows' midline that the conversion takes lies below iBUG 68's upper edge of the brow,
/// the lower lip's outer points lie above its border, and the eye corners, which both
/// define alike, agree. The default bundle's `franck` carries this offset as its build
/// measured it.
#[test]
fn a_converted_markup_is_measured_where_the_definitions_differ() {
    use facecompose::engine::annotation::{fgnet_to_ibug68, read_pts};
    use facecompose::engine::train::Sample;
    use facecompose::trainer::enrol::{markup_offset, markup_step};
    let data = require_data!();
    let bundle = common::default_bundle();
    let tf = data.join("talking-face");
    // The frames the build measures on: franck's 1000, every tenth.
    let step = markup_step(1000);
    let samples: Vec<Sample> = (0..1000)
        .step_by(step)
        .map(|i| {
            let rgb = image::open(tf.join(format!("images/franck_{i:05}.jpg")))
                .unwrap()
                .to_rgb8();
            let points = read_pts(&tf.join(format!("points/franck_{i:05}.pts")), false).unwrap();
            Sample {
                shape: fgnet_to_ibug68(&points).unwrap(),
                image: OwnedImage::from_rgb(&rgb),
            }
        })
        .collect();
    let (offset, report) = markup_offset(&bundle, "franck", &samples).unwrap();
    assert_eq!(report.used, report.looked_at, "{report:?}");
    let iod = bundle.reference[36].distance(bundle.reference[45]);
    let y = |i: usize| offset[i].y / iod;
    for i in [19, 20, 23, 24] {
        assert!(
            y(i) > 0.03,
            "brow point {i}: {:.3} inter-ocular distances",
            y(i)
        );
    }
    for i in 56..=58 {
        assert!(y(i) < -0.02, "lower lip point {i}: {:.3}", y(i));
    }
    // The eye corners are defined alike: what is left is the generic landmarker's own
    // error on this person's corners, which moves from one rebuild's regressor to the
    // next (at point 45, the largest: 0.033, then 0.027 with the shipped one), below the
    // brows' difference (0.053).
    let brows = [19, 20, 23, 24].map(y).into_iter().fold(f32::MAX, f32::min);
    for i in [36, 39, 42, 45] {
        let d = offset[i].length() / iod;
        assert!(
            d < 0.04 && d < brows,
            "eye corner {i}: {d:.3} (brows {brows:.3})"
        );
    }
    let stored = bundle
        .identity("franck")
        .unwrap()
        .markup_offset
        .as_ref()
        .expect("the default bundle's franck has a markup offset");
    let differ = common::max_distance(stored, &offset);
    assert!(
        differ < 1e-4,
        "the bundle's offset is {differ} from what its build measures: rebuild it"
    );
}
