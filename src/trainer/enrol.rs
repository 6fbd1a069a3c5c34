//! `facecompose enrol`: a new identity from plain photos or video frames, landmarked by
//! the engine itself (face detector, then the generic path's tracker: the box → shape
//! regressor, scored by the generic AAM), a varied subset of the usable frames kept, and
//! the identity's AAM and component models trained into the bundle's normalized frame.

use std::path::{Path, PathBuf};

use glam::Vec2;
use serde::Serialize;

use crate::engine::detect::{DETECTOR_MAX_SIDE, FaceDetector};
use crate::engine::enrolment::turn;
pub use crate::engine::enrolment::{MAX_RESIDUAL, MAX_TURN};
use crate::engine::image::{ImageView, OwnedImage};
use crate::engine::model::{Bundle, GENERIC, check_identity_name};
use crate::engine::track::{TrackState, Tracker, TrackerOptions};
use crate::engine::train::{IdentityReport, Progress, Sample, normalize, train_added_identity};
use crate::trainer::video::{FrameNumbering, decode_rgb};

/// At most this many frames are kept, the most varied (in shape) of those usable.
pub const MAX_FRAMES: usize = 120;

const IMAGE_EXTENSIONS: [&str; 7] = ["jpg", "jpeg", "png", "ppm", "pgm", "bmp", "webp"];

/// What happened to one image or frame.
#[derive(Clone, Debug, Serialize)]
pub struct Verdict {
    pub input: String,
    /// The frame of a video, `None` for an image.
    pub frame: Option<u64>,
    pub used: bool,
    /// Why it was not used (or, when used, nothing).
    pub reason: Option<String>,
    pub residual: Option<f32>,
}

/// What `enrol` did.
#[derive(Clone, Debug, Serialize)]
pub struct EnrolReport {
    pub name: String,
    /// Images and frames looked at, usable, and kept for training.
    pub looked_at: usize,
    pub usable: usize,
    pub used: usize,
    pub identity: IdentityReport,
    pub verdicts: Vec<Verdict>,
}

/// Options of `enrol`.
pub struct Enrol<'a> {
    pub name: &'a str,
    pub inputs: &'a [String],
    /// Only these frames of each video (inclusive).
    pub frames: Option<(u64, u64)>,
}

/// The inputs as files: each argument a file or a glob.
fn expand(inputs: &[String]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for i in inputs {
        if Path::new(i).exists() {
            out.push(PathBuf::from(i));
            continue;
        }
        let paths = glob::glob(i).map_err(|e| format!("bad pattern '{i}': {e}"))?;
        let before = out.len();
        out.extend(paths.flatten().filter(|p| p.is_file()));
        if out.len() == before {
            return Err(format!("{i}: no such file"));
        }
    }
    if out.is_empty() {
        return Err("no input images or videos".into());
    }
    Ok(out)
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Landmarks one grey frame with a fresh generic track (a detection, then the
/// regressor, scored by the generic AAM); the shape and residual, or why it is not used.
fn landmark(
    bundle: &Bundle,
    tracker: &mut Tracker,
    detector: &mut FaceDetector,
    grey: &OwnedImage,
) -> Result<(Vec<Vec2>, f32), String> {
    tracker.reset();
    let boxes = detector.detect(&grey.view());
    if boxes.is_empty() {
        return Err("no face found".into());
    }
    if tracker.step(&grey.view(), 0.0, Some(&boxes)) != TrackState::Tracking {
        return Err("no plausible fit of the face".into());
    }
    let fit = tracker.fit();
    if fit.residual > MAX_RESIDUAL {
        return Err(format!(
            "poor fit (residual {:.2} > {MAX_RESIDUAL})",
            fit.residual
        ));
    }
    let t = turn(&bundle.scheme, &fit.shape);
    if t.abs() > MAX_TURN {
        return Err(format!(
            "too far from frontal (nose {t:+.2} inter-ocular distances off the eyes' axis, at most ±{MAX_TURN})"
        ));
    }
    Ok((fit.shape.clone(), fit.residual))
}

/// An annotated identity's images that its markup offset is measured on, at most
/// (evenly spaced over them).
pub const MARKUP_IMAGES: usize = 100;

/// Every how many of `n` images the markup offset is measured on: at most
/// [`MARKUP_IMAGES`] of them, evenly spaced.
pub fn markup_step(n: usize) -> usize {
    n.div_ceil(MARKUP_IMAGES).max(1)
}

/// The fewest images landmarked by the generic model that a markup offset is measured
/// from.
pub const MIN_MARKUP_IMAGES: usize = 10;

/// What [`markup_offset`] measured.
#[derive(Clone, Debug, Serialize)]
pub struct MarkupReport {
    pub name: String,
    /// Images looked at, and landmarked by the generic model.
    pub looked_at: usize,
    pub used: usize,
    /// The mean and the largest of the points' offsets, in inter-ocular distances (of
    /// the reference shape), and the point with the largest.
    pub mean: f32,
    pub largest: f32,
    pub largest_point: usize,
}

/// The markup offset of an identity annotated in another markup
/// ([`Identity::markup_offset`](crate::engine::model::Identity::markup_offset)): for up
/// to [`MARKUP_IMAGES`] of its `samples`, evenly spaced, the annotated shape less the
/// generic model's landmarks of the same image (a fresh track, as `enrol` landmarks a
/// photo), both laid in the normalized frame by the similarity that lays the annotated
/// shape on the reference, averaged per point. Each image's landmarking error averages
/// out over the images; what the two markups define differently does not.
pub fn markup_offset(
    bundle: &Bundle,
    name: &str,
    samples: &[Sample],
) -> Result<(Vec<Vec2>, MarkupReport), String> {
    let n = bundle.scheme.n_points;
    let mut tracker = Tracker::new(bundle, GENERIC, TrackerOptions::default())?;
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let step = markup_step(samples.len());
    let mut sum = vec![glam::DVec2::ZERO; n];
    let (mut looked_at, mut used) = (0, 0);
    for s in samples.iter().step_by(step) {
        looked_at += 1;
        if s.shape.len() != n {
            continue;
        }
        let Ok((landmarks, _)) = landmark(bundle, &mut tracker, &mut detector, &s.image.to_gray())
        else {
            continue;
        };
        let (annotated, to_frame) = normalize(&s.shape, &bundle.reference);
        for ((acc, a), l) in sum.iter_mut().zip(&annotated).zip(&landmarks) {
            *acc += (*a - to_frame.apply(*l)).as_dvec2();
        }
        used += 1;
    }
    if used < MIN_MARKUP_IMAGES {
        return Err(format!(
            "identity '{name}' is annotated in another markup, but the generic model landmarked {used} of the {looked_at} images looked at, fewer than the {MIN_MARKUP_IMAGES} its offset is measured from"
        ));
    }
    let offset: Vec<Vec2> = sum.iter().map(|s| (*s / used as f64).as_vec2()).collect();
    let (e0, e1) = bundle.scheme.outer_eye_corners;
    let iod = bundle.reference[e0]
        .distance(bundle.reference[e1])
        .max(1e-6);
    let lengths: Vec<f32> = offset.iter().map(|d| d.length() / iod).collect();
    let (largest_point, largest) = lengths
        .iter()
        .copied()
        .enumerate()
        .fold((0, 0.0f32), |m, (i, v)| if v > m.1 { (i, v) } else { m });
    let report = MarkupReport {
        name: name.to_string(),
        looked_at,
        used,
        mean: lengths.iter().sum::<f32>() / n.max(1) as f32,
        largest,
        largest_point,
    };
    Ok((offset, report))
}

/// Picks up to `k` of `shapes` (aligned into one frame) that are the most varied:
/// farthest-point sampling from the first.
fn most_varied(shapes: &[Vec<Vec2>], k: usize) -> Vec<usize> {
    if shapes.len() <= k {
        return (0..shapes.len()).collect();
    }
    let dist = |a: &[Vec2], b: &[Vec2]| -> f32 {
        a.iter().zip(b).map(|(p, q)| p.distance_squared(*q)).sum()
    };
    let mut chosen = vec![0];
    let mut nearest: Vec<f32> = shapes.iter().map(|s| dist(s, &shapes[0])).collect();
    while chosen.len() < k {
        let (next, _) = nearest
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .expect("shapes is not empty");
        chosen.push(next);
        for (n, s) in nearest.iter_mut().zip(shapes) {
            *n = n.min(dist(s, &shapes[next]));
        }
    }
    chosen.sort();
    chosen
}

/// The copy of a decoded RGB frame.
fn owned(view: &ImageView) -> OwnedImage {
    let mut out = OwnedImage::new(view.width(), view.height(), 3);
    for y in 0..view.height() {
        for x in 0..view.width() {
            for c in 0..3 {
                out.data_mut()[(y * view.width() + x) * 3 + c] = view.get(x, y, c);
            }
        }
    }
    out
}

/// Enrols a new identity: returns the bundle with it added, and the report.
pub fn enrol(
    bundle: &Bundle,
    o: &Enrol,
    progress: &dyn Progress,
) -> Result<(Bundle, EnrolReport), String> {
    let name = o.name.trim();
    check_identity_name(name).map_err(|e| e.to_string())?;
    if bundle.identity(name).is_some() {
        return Err(format!("the bundle already has an identity '{name}'"));
    }
    let files = expand(o.inputs)?;
    let mut tracker = Tracker::new(bundle, GENERIC, TrackerOptions::default())?;
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let mut verdicts = Vec::new();
    // Usable images and frames: images keep their picture; videos are decoded again for
    // the chosen frames only.
    struct Usable {
        file: usize,
        frame: Option<u64>,
        shape: Vec<Vec2>,
        image: Option<OwnedImage>,
        verdict: usize,
    }
    let mut usable: Vec<Usable> = Vec::new();
    for (k, file) in files.iter().enumerate() {
        let input = file.display().to_string();
        let mut judge = |frame: Option<u64>, rgb: OwnedImage, keep: bool| {
            let grey = rgb.to_gray();
            let verdict = match landmark(bundle, &mut tracker, &mut detector, &grey) {
                Ok((shape, residual)) => {
                    usable.push(Usable {
                        file: k,
                        frame,
                        shape,
                        image: keep.then_some(rgb),
                        verdict: verdicts.len(),
                    });
                    Verdict {
                        input: input.clone(),
                        frame,
                        used: true,
                        reason: None,
                        residual: Some(residual),
                    }
                }
                Err(reason) => Verdict {
                    input: input.clone(),
                    frame,
                    used: false,
                    reason: Some(reason),
                    residual: None,
                },
            };
            verdicts.push(verdict);
        };
        if is_image(file) {
            let rgb = image::open(file)
                .map_err(|e| format!("{input}: cannot read the image: {e}"))?
                .to_rgb8();
            judge(None, OwnedImage::from_rgb(&rgb), true);
        } else {
            let mut in_range = 0u64;
            decode_rgb(file, FrameNumbering::Decode, |n, view, _| {
                if o.frames.is_some_and(|(a, b)| n < a || n > b) {
                    return;
                }
                in_range += 1;
                judge(Some(n), owned(view), false);
            })?;
            if in_range == 0 {
                return Err(match o.frames {
                    Some((a, b)) => format!("{input}: no frame in {a}-{b}"),
                    None => format!("{input}: no frames"),
                });
            }
        }
        progress.advance(1);
    }
    let looked_at = verdicts.len();
    let n_usable = usable.len();
    if usable.is_empty() {
        let reasons: Vec<String> = verdicts
            .iter()
            .filter_map(|v| v.reason.clone())
            .take(3)
            .collect();
        return Err(format!(
            "no usable face in {looked_at} images or frames ({})",
            reasons.join("; ")
        ));
    }
    // The most varied of them, by their shapes in the bundle's normalized frame.
    let aligned: Vec<Vec<Vec2>> = usable
        .iter()
        .map(|u| normalize(&u.shape, &bundle.reference).0)
        .collect();
    let chosen = most_varied(&aligned, MAX_FRAMES);
    let mut keep = vec![false; usable.len()];
    for &c in &chosen {
        keep[c] = true;
    }
    // Video frames chosen: decoded again, kept this time.
    for (k, file) in files.iter().enumerate() {
        if is_image(file) {
            continue;
        }
        let wanted: Vec<usize> = (0..usable.len())
            .filter(|&i| keep[i] && usable[i].file == k)
            .collect();
        if wanted.is_empty() {
            continue;
        }
        decode_rgb(file, FrameNumbering::Decode, |n, view, _| {
            if let Some(&i) = wanted.iter().find(|&&i| usable[i].frame == Some(n)) {
                usable[i].image = Some(owned(view));
            }
        })?;
    }
    let mut samples = Vec::with_capacity(chosen.len());
    for (u, kept) in usable.into_iter().zip(&keep) {
        let v = &mut verdicts[u.verdict];
        match (kept, u.image) {
            (true, Some(image)) => samples.push(Sample {
                shape: u.shape,
                image,
            }),
            (true, None) => {
                v.used = false;
                v.reason = Some("the frame was not decoded again".into());
            }
            (false, _) => {
                v.used = false;
                v.reason = Some(format!("usable; not among the {MAX_FRAMES} most varied"));
            }
        }
    }
    let used = samples.len();
    let (identity, report) = train_added_identity(bundle, name, &samples, progress)
        .map_err(|e| format!("training '{name}': {e}"))?;
    let mut out = bundle.clone();
    out.identities.push(identity);
    Ok((
        out,
        EnrolReport {
            name: name.to_string(),
            looked_at,
            usable: n_usable,
            used,
            identity: report,
            verdicts,
        },
    ))
}
