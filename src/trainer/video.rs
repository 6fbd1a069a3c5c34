//! `facecompose eval video`: a video decoded with GStreamer, every frame tracked as the
//! element tracks it, and the frames that have ground truth scored.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec2;
use gst::prelude::*;
use serde::Serialize;

use crate::engine::annotation::{AnnotationFormat, FGNET_TO_IBUG_EXACT, read_pts};
use std::sync::Arc;

use crate::engine::detect::{DETECTOR_MAX_SIDE, FaceDetector, Reduction};
use crate::engine::enrolment::{Enrolled, Enrolment, EnrolmentEvent, EnrolmentOptions};
use crate::engine::image::ImageView;
use crate::engine::model::{Bundle, TrackedIdentity};
use crate::engine::track::{
    REDETECTION_INTERVAL, TrackState, Tracker, TrackerOptions, face_region,
};
use crate::trainer::eval::summarize;
use crate::trainer::manifest::read_landmarks;

/// The frame number a points file belongs to: the digits its stem ends with.
pub fn frame_number(path: &Path) -> Option<u64> {
    let stem = path.file_stem()?.to_str()?;
    let digits: String = stem
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect();
    if digits.is_empty() {
        return None;
    }
    digits.chars().rev().collect::<String>().parse().ok()
}

/// Points files of `dir` by frame number.
pub fn points_by_frame(
    dir: &Path,
    format: AnnotationFormat,
) -> Result<BTreeMap<u64, PathBuf>, String> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .flatten()
    {
        let p = e.path();
        if p.extension().and_then(|x| x.to_str()) == Some(format.extension())
            && let Some(n) = frame_number(&p)
            && let Some(old) = out.insert(n, p.clone())
        {
            return Err(format!(
                "{} and {} both name frame {n}",
                old.display(),
                p.display()
            ));
        }
    }
    Ok(out)
}

/// The frame index of a buffer at `pts` nanoseconds in a stream of `fps` frames/s.
pub fn frame_index(pts_ns: u64, fps: gst::Fraction) -> u64 {
    let (n, d) = (fps.numer().max(1) as u128, fps.denom().max(1) as u128);
    ((pts_ns as u128 * n + d * 500_000_000) / (d * 1_000_000_000)) as u64
}

/// Ground truth mapped into the video: the scored points of the tracked shape, the truth,
/// and the outer-eye-corner distance.
struct Truth {
    /// (index in the tracked shape, point in video pixels).
    points: Vec<(usize, Vec2)>,
    iod: f32,
}

fn read_truth(
    bundle: &Bundle,
    path: &Path,
    format: AnnotationFormat,
    scale: f32,
    offset: Vec2,
) -> Result<Truth, String> {
    let map = |p: Vec2| p * scale + offset;
    match format {
        AnnotationFormat::Fgnet68 => {
            // Scored on the eleven points both markups share.
            let raw = read_pts(path, false).map_err(|e| e.to_string())?;
            if raw.len() != 68 {
                return Err(format!(
                    "{}: {} points, FGNet has 68",
                    path.display(),
                    raw.len()
                ));
            }
            let points = FGNET_TO_IBUG_EXACT
                .iter()
                .map(|&(f, i)| (i, map(raw[f])))
                .collect();
            Ok(Truth {
                points,
                iod: map(raw[27]).distance(map(raw[32])),
            })
        }
        _ => {
            let pts =
                read_landmarks(&bundle.scheme, path, format, (1, 1)).map_err(|e| e.to_string())?;
            let (r, l) = bundle.scheme.outer_eye_corners;
            Ok(Truth {
                iod: map(pts[r]).distance(map(pts[l])),
                points: pts.iter().enumerate().map(|(i, p)| (i, map(*p))).collect(),
            })
        }
    }
}

/// What `eval video` measured.
#[derive(Clone, Debug, Serialize)]
pub struct VideoReport {
    pub identity: String,
    pub frames: u64,
    pub scored: usize,
    /// Scored frames with no tracked face.
    pub lost: usize,
    /// Times the track was lost over the whole video.
    pub losses: usize,
    pub nme_mean: f64,
    pub nme_median: f64,
    /// Mean NME of each window of [`WINDOW`] frames (by frame number, from 0) that has
    /// a scored tracked frame: `(first frame, mean)`. A track that slides off the face
    /// for a while shows here, where the whole clip's mean would hide it.
    pub nme_windows: Vec<(u64, f64)>,
    /// The largest of `nme_windows`.
    pub nme_worst_window: f64,
    /// Each scored point over the scored tracked frames, in inter-ocular distances:
    /// its index in the tracked shape, its mean error, and its mean offset from the
    /// truth (x, y). An offset near its error is a bias: where the two markups place a
    /// point differently, or where the tracker is consistently off.
    pub points: Vec<PointError>,
    /// Mean NME with each point's mean offset (`points`) taken out first: what is left
    /// when a constant difference of markup between the tracker and the truth is not
    /// counted (the tracker's precision about its own markup).
    pub nme_unbiased_mean: f64,
    /// Self-enrolment (`--enrol on`): the persons enrolled.
    pub enrolments: Vec<EnrolmentRecord>,
    /// Drift checks (detections of the tracked face compared with the track) with the
    /// regressor, and the times one found the track off the face and acquired it again.
    pub drift_checks: usize,
    pub drift_recoveries: u64,
    /// The checks' disagreement: the mean distance between the track and the regressor's
    /// shape from the detection, in inter-ocular distances.
    pub disagreement_median: f64,
    pub disagreement_max: f64,
    /// Frames tracked per second of tracking and detection time (decoding excluded).
    pub frames_per_second: f64,
    /// Normalized fit residual over the tracked frames.
    pub residual_median: f64,
    pub residual_max: f64,
}

/// One scored point's figures in [`VideoReport::points`].
#[derive(Clone, Debug, Serialize)]
pub struct PointError {
    pub index: usize,
    pub error: f64,
    pub offset: [f64; 2],
}

/// A person enrolled during `eval video`.
#[derive(Clone, Debug, Serialize)]
pub struct EnrolmentRecord {
    pub identity: String,
    /// Frames collected and trained on.
    pub frames: usize,
    /// The frame at which training started, and the frame at which the tracker took the
    /// new identity: as in the element, the training's wall-clock seconds later in the
    /// video's time (the evaluation waits for it; the element tracks on meanwhile).
    pub training_started_at: u64,
    pub adopted_at: u64,
    pub training_seconds: f64,
}

/// Frames per window of [`VideoReport::nme_windows`].
pub const WINDOW: u64 = 100;

/// The mean error of each [`WINDOW`]-frame window of `(frame, error)`.
fn windows(errors: &[(u64, f64)]) -> Vec<(u64, f64)> {
    let mut sums: BTreeMap<u64, (f64, usize)> = BTreeMap::new();
    for &(i, e) in errors {
        let w = sums.entry(i / WINDOW * WINDOW).or_default();
        w.0 += e;
        w.1 += 1;
    }
    sums.into_iter()
        .map(|(k, (s, n))| (k, s / n as f64))
        .collect()
}

/// Options of `eval video`.
pub struct VideoEval<'a> {
    pub video: &'a Path,
    pub points: &'a Path,
    pub format: AnnotationFormat,
    pub scale: f32,
    pub offset: Vec2,
    pub identity: &'a str,
    /// Only frames in this range (inclusive) are scored; every frame is tracked.
    pub frames: Option<(u64, u64)>,
    pub numbering: FrameNumbering,
    /// Self-enrolment as the element does it (`enrol=true`, with `auto`).
    pub enrol: bool,
}

/// The pipeline `description` (GStreamer initialized) and its appsink named `sink`.
pub fn appsink_pipeline(description: &str) -> Result<(gst::Pipeline, gst_app::AppSink), String> {
    gst::init().map_err(|e| e.to_string())?;
    let pipeline = gst::parse::launch(description)
        .map_err(|e| format!("cannot build the pipeline: {e}"))?
        .downcast::<gst::Pipeline>()
        .map_err(|_| "not a pipeline".to_string())?;
    let sink = pipeline
        .by_name("sink")
        .and_then(|s| s.downcast::<gst_app::AppSink>().ok())
        .ok_or("the pipeline has no appsink named sink")?;
    Ok((pipeline, sink))
}

/// The next sample of `sink`, waiting a little at a time: `None` at the end of the
/// stream, the bus's error when the pipeline failed (input that does not decode posts an
/// error and never reaches the end of the stream).
pub fn next_sample(
    pipeline: &gst::Pipeline,
    sink: &gst_app::AppSink,
) -> Result<Option<gst::Sample>, String> {
    loop {
        if let Some(s) = sink.try_pull_sample(gst::ClockTime::from_mseconds(100)) {
            return Ok(Some(s));
        }
        if sink.is_eos() {
            return Ok(None);
        }
        if let Some(e) = bus_error(pipeline) {
            return Err(e);
        }
    }
}

/// What a command says of input that does not decode: the file and the pipeline's error.
pub fn cannot_decode(path: &std::path::Path, error: &dyn std::fmt::Display) -> String {
    format!("{}: cannot decode it as a video ({error})", path.display())
}

/// The first error message on the pipeline's bus, if any.
pub fn bus_error(pipeline: &gst::Pipeline) -> Option<String> {
    let bus = pipeline.bus()?;
    bus.pop_filtered(&[gst::MessageType::Error])
        .and_then(|m| match m.view() {
            gst::MessageView::Error(e) => Some(e.error().to_string()),
            _ => None,
        })
}

/// How a decoded frame is numbered, to pair it with its points file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FrameNumbering {
    /// The n-th decoded frame is frame n: how ground truth made frame by frame from a
    /// decoder's output is numbered (a clip whose timestamps skip keeps this pairing).
    #[default]
    Decode,
    /// From the timestamp: frame n is the one at n / fps seconds.
    Timestamp,
}

/// Decodes `video` to grey frames and hands each to `f(index, view, pts seconds)`, the
/// index numbered as `numbering` says.
pub fn decode_grey(
    video: &Path,
    numbering: FrameNumbering,
    f: impl FnMut(u64, &ImageView, f64),
) -> Result<u64, String> {
    decode(video, numbering, false, f)
}

/// As [`decode_grey`], the frames in RGB (three channels).
pub fn decode_rgb(
    video: &Path,
    numbering: FrameNumbering,
    f: impl FnMut(u64, &ImageView, f64),
) -> Result<u64, String> {
    decode(video, numbering, true, f)
}

fn decode(
    video: &Path,
    numbering: FrameNumbering,
    rgb: bool,
    mut f: impl FnMut(u64, &ImageView, f64),
) -> Result<u64, String> {
    let (pipeline, sink) = appsink_pipeline(&format!(
        "filesrc location=\"{}\" ! decodebin ! videoconvert ! video/x-raw,format={} ! appsink name=sink sync=false",
        video.display().to_string().replace('"', "\\\""),
        if rgb { "RGB" } else { "GRAY8" }
    ))?;
    pipeline
        .set_state(gst::State::Playing)
        .map_err(|e| format!("cannot play {}: {e}", video.display()))?;
    let mut count = 0;
    let result = loop {
        let sample = match next_sample(&pipeline, &sink) {
            Ok(Some(s)) => s,
            Ok(None) => break Ok(()),
            Err(e) => {
                break Err(cannot_decode(video, &e));
            }
        };
        let (Some(buffer), Some(caps)) = (sample.buffer(), sample.caps()) else {
            continue;
        };
        let Ok(info) = gst_video::VideoInfo::from_caps(caps) else {
            break Err("decoded caps are not raw video".to_string());
        };
        let Ok(map) = buffer.map_readable() else {
            break Err("cannot map a decoded buffer".to_string());
        };
        let stride = info.stride()[0] as usize;
        let Ok(view) = ImageView::new(
            map.as_slice(),
            info.width() as usize,
            info.height() as usize,
            stride,
            if rgb { 3 } else { 1 },
        ) else {
            break Err("decoded frame is smaller than its caps".to_string());
        };
        let pts = buffer.pts().map_or(0, |t| t.nseconds());
        let index = match numbering {
            FrameNumbering::Decode => count,
            FrameNumbering::Timestamp => frame_index(pts, info.fps()),
        };
        f(index, &view, pts as f64 / 1e9);
        count += 1;
    };
    let bus_error = bus_error(&pipeline);
    let _ = pipeline.set_state(gst::State::Null);
    if let Some(e) = bus_error {
        return Err(cannot_decode(video, &e));
    }
    result.map(|_| count)
}

pub fn eval_video(bundle: &Bundle, o: &VideoEval) -> Result<VideoReport, String> {
    let truth = points_by_frame(o.points, o.format)?;
    if truth.is_empty() {
        return Err(format!(
            "no .{} files in {}",
            o.format.extension(),
            o.points.display()
        ));
    }
    let mut tracker = Tracker::new(bundle, o.identity, TrackerOptions::default())?;
    let mut enrolment = if o.enrol {
        if !TrackedIdentity::parse(o.identity).is_auto() {
            return Err("self-enrolment needs the identity auto, as in the element".into());
        }
        Some(
            Enrolment::new(Arc::new(bundle.clone()), EnrolmentOptions::default())
                .map_err(|e| format!("cannot start the enrolment thread: {e}"))?,
        )
    } else {
        None
    };
    // A training's result, adopted once the video's clock has run its training time.
    let mut pending: Option<(f64, u64, Enrolled)> = None;
    let mut enrolments = Vec::new();
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let mut reduced = Vec::new();
    let mut last_check: Option<f64> = None;
    let mut disagreements = Vec::new();
    let mut errors = Vec::new();
    // Per scored point: summed error and offset (inter-ocular distances), frames; and
    // each scored frame's offsets, for the figure without the mean offsets.
    let mut per_point: BTreeMap<usize, (f64, [f64; 2], usize)> = BTreeMap::new();
    let mut offsets: Vec<Vec<(usize, [f64; 2])>> = Vec::new();
    let mut residuals = Vec::new();
    let (mut lost, mut losses, mut scored) = (0, 0, 0);
    let mut busy = 0.0f64;
    let mut failure: Option<String> = None;
    let frames = decode_grey(o.video, o.numbering, |index, view, time| {
        let start = Instant::now();
        // As the element does: a search detects on the whole frame; a tracked face is
        // checked for drift every `REDETECTION_INTERVAL` on a crop around it.
        let boxes = if tracker.needs_detection() {
            Some(detector.detect(view))
        } else if last_check.is_none_or(|t| time - t >= REDETECTION_INTERVAL || time < t) {
            last_check = Some(time);
            let crop = face_region(tracker.shape(), view.width(), view.height());
            Reduction::reduce(view, Some(crop), &mut reduced).map(|r| {
                let mut faces = ImageView::new(&reduced, r.width, r.height, r.width, 1)
                    .map(|v| detector.detect(&v))
                    .unwrap_or_default();
                r.to_frame(&mut faces);
                faces
            })
        } else {
            None
        };
        let checks = tracker.shape_checks();
        let state = tracker.step(view, time, boxes.as_deref());
        if let Some(e) = enrolment.as_mut() {
            match e.observe(&tracker, view, time) {
                Some(EnrolmentEvent::Training { .. }) => {
                    let waited = Instant::now();
                    if let Some(EnrolmentEvent::Enrolled(done)) = e.wait() {
                        pending = Some((time + done.seconds, index, done));
                    }
                    // The element does not wait: the wait is not tracking time.
                    busy -= waited.elapsed().as_secs_f64();
                }
                Some(EnrolmentEvent::NewPerson) => {
                    tracker.forget();
                    pending = None;
                }
                _ => {}
            }
            if let Some((_, started, done)) = pending.take_if(|p| time >= p.0) {
                tracker.adopt(&done.name, done.fitter.clone());
                enrolments.push(EnrolmentRecord {
                    identity: done.name,
                    frames: done.frames,
                    training_started_at: started,
                    adopted_at: index,
                    training_seconds: done.seconds,
                });
            }
        }
        if tracker.shape_checks() > checks
            && let Some(d) = tracker.disagreement()
        {
            disagreements.push(d as f64);
        }
        busy += start.elapsed().as_secs_f64();
        if state == TrackState::Lost {
            losses += 1;
        }
        if state == TrackState::Tracking {
            residuals.push(tracker.fit().residual as f64);
        }
        if o.frames.is_some_and(|(a, b)| index < a || index > b) {
            return;
        }
        let Some(path) = truth.get(&index) else {
            return;
        };
        match read_truth(bundle, path, o.format, o.scale, o.offset) {
            Ok(t) => {
                scored += 1;
                if state != TrackState::Tracking {
                    lost += 1;
                    return;
                }
                let shape = tracker.shape();
                let iod = t.iod.max(1e-6) as f64;
                let mut sum = 0.0;
                let mut frame = Vec::with_capacity(t.points.len());
                for &(i, p) in &t.points {
                    let d = shape[i] - p;
                    let (e, d) = (
                        d.length() as f64 / iod,
                        [d.x as f64 / iod, d.y as f64 / iod],
                    );
                    sum += e;
                    let a = per_point.entry(i).or_default();
                    a.0 += e;
                    a.1[0] += d[0];
                    a.1[1] += d[1];
                    a.2 += 1;
                    frame.push((i, d));
                }
                offsets.push(frame);
                errors.push((index, sum / t.points.len() as f64));
            }
            Err(e) => failure = failure.take().or(Some(e)),
        }
    })?;
    if let Some(e) = failure {
        return Err(e);
    }

    let s = summarize(&errors.iter().map(|e| e.1).collect::<Vec<_>>());
    let r = summarize(&residuals);
    let d = summarize(&disagreements);
    let nme_windows = windows(&errors);
    let points: Vec<PointError> = per_point
        .into_iter()
        .map(|(index, (e, d, n))| {
            let n = n as f64;
            PointError {
                index,
                error: e / n,
                offset: [d[0] / n, d[1] / n],
            }
        })
        .collect();
    let unbiased: Vec<f64> = offsets
        .iter()
        .map(|frame| {
            let sum: f64 = frame
                .iter()
                .map(|(i, d)| {
                    let b = points
                        .iter()
                        .find(|p| p.index == *i)
                        .map_or([0.0; 2], |p| p.offset);
                    (d[0] - b[0]).hypot(d[1] - b[1])
                })
                .sum();
            sum / frame.len().max(1) as f64
        })
        .collect();
    Ok(VideoReport {
        residual_median: r.nme_median,
        residual_max: r.nme_max,
        identity: tracker.identity().to_string(),
        frames,
        scored,
        lost,
        losses,
        nme_mean: s.nme_mean,
        nme_median: s.nme_median,
        drift_checks: disagreements.len(),
        drift_recoveries: tracker.drift_recoveries(),
        disagreement_median: d.nme_median,
        disagreement_max: d.nme_max,
        nme_worst_window: nme_windows.iter().map(|w| w.1).fold(f64::NAN, f64::max),
        points,
        nme_unbiased_mean: summarize(&unbiased).nme_mean,
        enrolments,
        nme_windows,
        frames_per_second: if busy > 0.0 {
            frames as f64 / busy
        } else {
            f64::NAN
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_numbers_and_indices_pair_exactly() {
        assert_eq!(
            frame_number(Path::new("points/franck_01000.pts")),
            Some(1000)
        );
        assert_eq!(frame_number(Path::new("a/b7.pts")), Some(7));
        assert_eq!(frame_number(Path::new("a/none.pts")), None);
        let fps = gst::Fraction::new(25, 1);
        for n in [0u64, 1, 999, 1000, 2999] {
            // 40 ms a frame; rounding absorbs timestamp jitter of up to half a frame.
            assert_eq!(frame_index(n * 40_000_000, fps), n);
            assert_eq!(frame_index(n * 40_000_000 + 19_000_000, fps), n);
        }
        let ntsc = gst::Fraction::new(30000, 1001);
        assert_eq!(frame_index(1001 * 1_000_000_000 / 30000 * 100, ntsc), 100);
    }
}
