//! `facecompose eval composition`: runs a video through the element and measures what it
//! drew, frame by frame:
//!
//! - whether the geometry is really in the pixels: an independent landmarker (every
//!   eighth frame found and fitted afresh) on the output against the synthesized
//!   landmarks, beside the same on the input against the tracked ones;
//! - how plausible the synthesized shapes are against the tracked ones: the share of
//!   each beyond a bound on the squared Mahalanobis distance in the generic shape model
//!   (the 99th percentile of real faces' when a folder of annotated faces is given, the
//!   model's 99.9 % χ² point otherwise);
//! - how far each component moved toward its donor (inter-ocular distances);
//! - frame-to-frame flicker over the face, output against input (grey levels);
//! - seams: the excess of the output's gradient over the input's in a band along the
//!   anchor ring (the warp's border) and along the face's outline (jaw and brows);
//! - sharpness: the output's fine detail over the inner face against the input's (the
//!   warp resamples every pixel it moves).

use std::path::Path;

use glam::Vec2;
use serde::Serialize;

use crate::engine::annotation::read_pts;
use crate::engine::compose::Compositor;
use crate::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
use crate::engine::image::{ImageView, OwnedImage};
use crate::engine::model::{Bundle, GENERIC, in_generic_markup};
use crate::engine::plausibility::Plausibility;
use crate::engine::scheme::Component;
use crate::engine::shape::normalized_distance;
use crate::engine::track::{TrackState, Tracker, TrackerOptions};
use crate::trainer::eval::summarize;
use crate::trainer::transcode::{face_meta, for_each_pair, meta_points};

/// Every how many tracked frames the output and the input are landmarked afresh (a
/// detection and two acquisitions: tens of milliseconds).
const RETRACK_EVERY: u64 = 8;

/// Half the width of the bands along the ring and the outline, pixels.
const BAND: f32 = 3.0;

/// What `eval composition` measured.
#[derive(Clone, Debug, Serialize)]
pub struct CompositionReport {
    pub frames: u64,
    pub tracked: u64,
    /// The bound on `D²` and where it comes from.
    pub plausibility_bound: f64,
    pub bound_source: String,
    /// Shares of the tracked frames whose tracked / synthesized shape is beyond it.
    pub tracked_beyond: f64,
    pub synthesized_beyond: f64,
    /// Mean share of the composition the element's own bound kept, and the share of
    /// frames where it moved the composition.
    pub kept_mean: f64,
    pub bounded_frames: f64,
    /// Mean NME of the independent landmarker on the input against the element's tracked
    /// landmarks, and on the output against the synthesized ones, over the frames both
    /// were landmarked; their difference (output − input).
    pub retrack_input_nme: f64,
    pub retrack_output_nme: f64,
    pub retrack_excess: f64,
    pub retracked_frames: usize,
    /// Per component, in [`Component::ALL`] order: the mean distance of the input's fresh
    /// landmarks from the tracked ones and of the output's from the synthesized ones
    /// (inter-ocular distances).
    pub retrack_components: Vec<(String, f64, f64)>,
    /// Per component, in [`Component::ALL`] order: the share of its move (tracked to
    /// synthesized) that re-tracking found in the pixels, the output's fresh landmarks
    /// less the input's projected on it (`Σ (o − i)·(s − t) / Σ |s − t|²` over its
    /// points and the re-tracked frames); `None` where it did not move. Below 1 where
    /// the landmarker's shape prior holds a changed component near the faces it was
    /// trained on, as the excess above then counts.
    pub retrack_follow: Vec<(String, Option<f64>)>,
    /// Mean distance each component's points moved from tracked to synthesized, in
    /// inter-ocular distances, in [`Component::ALL`] order.
    pub component_move: Vec<(String, f64)>,
    /// Mean absolute frame-to-frame difference over the face box (grey levels), of the
    /// input and of the output, over consecutive tracked frames.
    pub flicker_input: f64,
    pub flicker_output: f64,
    /// Mean gradient magnitude of the output less the input's (grey levels per pixel)
    /// within the bands along the anchor ring and along the face's outline.
    pub seam_ring: f64,
    pub seam_outline: f64,
    /// The output's Laplacian energy over the inner face (the box of the brows, eyes,
    /// nose and mouth) against the input's, summed over the tracked frames: 1 where the
    /// warp keeps the input's fine detail, less where its resampling smooths it.
    pub sharpness: f64,
}

/// The 99th percentile of `D²` over the annotated faces (`.pts`) in `dir`.
fn real_faces_bound(p: &mut Plausibility, dir: &Path) -> Result<f64, String> {
    let mut d2: Vec<f64> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "pts"))
        .filter_map(|f| read_pts(&f, true).ok())
        .map(|s| p.distance2(&s) as f64)
        .collect();
    if d2.len() < 100 {
        return Err(format!(
            "{}: {} annotated faces, at least 100 needed for a 99th percentile",
            dir.display(),
            d2.len()
        ));
    }
    d2.sort_by(f64::total_cmp);
    Ok(d2[(d2.len() - 1) * 99 / 100])
}

/// A grey copy of a GRAY8 sample.
fn grey(sample: &gst::Sample) -> Option<OwnedImage> {
    let info = gst_video::VideoInfo::from_caps(sample.caps()?).ok()?;
    let map = sample.buffer()?.map_readable().ok()?;
    let (w, h, stride) = (
        info.width() as usize,
        info.height() as usize,
        info.stride()[0] as usize,
    );
    let mut img = OwnedImage::new(w, h, 1);
    for y in 0..h {
        img.data_mut()[y * w..(y + 1) * w].copy_from_slice(map.get(y * stride..y * stride + w)?);
    }
    Some(img)
}

/// Gradient magnitude (central differences) at pixel `(x, y)`.
fn gradient(img: &ImageView, x: usize, y: usize) -> f32 {
    let (w, h) = (img.width(), img.height());
    if x == 0 || y == 0 || x + 1 >= w || y + 1 >= h {
        return 0.0;
    }
    let gx = img.get(x + 1, y, 0) as f32 - img.get(x - 1, y, 0) as f32;
    let gy = img.get(x, y + 1, 0) as f32 - img.get(x, y - 1, 0) as f32;
    0.5 * (gx * gx + gy * gy).sqrt()
}

/// Sums of gradient magnitude of `a` and `b` over the pixels within [`BAND`] of the
/// closed polyline `points` (and their count).
fn band_gradients(
    a: &ImageView,
    b: &ImageView,
    points: &[Vec2],
    closed: bool,
) -> (f64, f64, usize) {
    let (mut sa, mut sb, mut n) = (0.0, 0.0, 0);
    let segments = if closed {
        points.len()
    } else {
        points.len().saturating_sub(1)
    };
    let (w, h) = (a.width() as f32, a.height() as f32);
    let mut seen = std::collections::HashSet::new();
    for k in 0..segments {
        let (p, q) = (points[k], points[(k + 1) % points.len()]);
        let steps = p.distance(q).ceil().max(1.0) as usize;
        for s in 0..=steps {
            let c = p.lerp(q, s as f32 / steps as f32);
            for dy in -(BAND as i32)..=BAND as i32 {
                for dx in -(BAND as i32)..=BAND as i32 {
                    let (x, y) = (c.x.round() + dx as f32, c.y.round() + dy as f32);
                    if x < 0.0 || y < 0.0 || x >= w || y >= h || !seen.insert((x as i32, y as i32))
                    {
                        continue;
                    }
                    sa += gradient(a, x as usize, y as usize) as f64;
                    sb += gradient(b, x as usize, y as usize) as f64;
                    n += 1;
                }
            }
        }
    }
    (sa, sb, n)
}

/// The energy of the 5-point Laplacian of `a` and of `b` over the box of `points`
/// (within the frame, one pixel in).
fn laplacian_energy(a: &OwnedImage, b: &OwnedImage, points: &[Vec2]) -> (f64, f64) {
    let (w, h) = (a.width(), a.height());
    if w < 3 || h < 3 || points.is_empty() {
        return (0.0, 0.0);
    }
    let face = FaceBox::of_points(points);
    let x = |v: f32| (v.max(1.0) as usize).min(w - 2);
    let y = |v: f32| (v.max(1.0) as usize).min(h - 2);
    let (x0, x1) = (x(face.x), x(face.x + face.width));
    let (y0, y1) = (y(face.y), y(face.y + face.height));
    let energy = |img: &OwnedImage| {
        let d = img.data();
        let mut e = 0.0f64;
        for yy in y0..=y1 {
            for xx in x0..=x1 {
                let i = yy * w + xx;
                let l = 4.0 * d[i] as f64
                    - d[i - 1] as f64
                    - d[i + 1] as f64
                    - d[i - w] as f64
                    - d[i + w] as f64;
                e += l * l;
            }
        }
        e
    };
    (energy(a), energy(b))
}

/// Mean absolute difference of `a` and `b` over the box of `shape` (clamped).
fn box_difference(a: &OwnedImage, b: &OwnedImage, shape: &[Vec2]) -> Option<f64> {
    let (x0, y0, x1, y1) = crate::engine::track::face_region(shape, a.width(), a.height());
    let mut sum = 0.0;
    let mut n = 0usize;
    for y in y0..y1 {
        for x in x0..x1 {
            let i = y * a.width() + x;
            sum += (a.data()[i] as f64 - b.data()[i] as f64).abs();
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// An independent landmarker: a frame found and fitted afresh (the detector, then the
/// generic tracker's acquisition from its box), with nothing carried from the frame
/// before. The element's own tracker, run again on unchanged pixels, would reproduce its
/// track exactly and so measure nothing on the input; this one has its own error on
/// both sides, and the difference between the sides is what the composition adds.
struct Retracker {
    tracker: Tracker,
    detector: FaceDetector,
}

impl Retracker {
    fn new(bundle: &Bundle) -> Result<Retracker, String> {
        Ok(Retracker {
            tracker: Tracker::new(bundle, GENERIC, TrackerOptions::default())?,
            detector: FaceDetector::new(DETECTOR_MAX_SIDE),
        })
    }

    /// The landmarks of the face nearest `near` (the element's shape on this frame) in
    /// `input` and in `output`, both fitted from the box the detector finds in the input:
    /// the two differ only by what the composition changed in the pixels.
    fn landmark(
        &mut self,
        input: &OwnedImage,
        output: &OwnedImage,
        near: &[Vec2],
    ) -> Option<(Vec<Vec2>, Vec<Vec2>)> {
        let found = FaceBox::of_points(near).best_match(&self.detector.detect(&input.view()))?;
        let mut fit = |img: &OwnedImage| {
            self.tracker.reset();
            (self.tracker.step(&img.view(), 0.0, Some(&[found])) == TrackState::Tracking)
                .then(|| self.tracker.shape().to_vec())
        };
        Some((fit(input)?, fit(output)?))
    }
}

/// Runs `video` through the element (the bundle `bundle_path`, loaded as `bundle`, and
/// `properties`) and measures the composition; `real_faces`: a folder of `.pts` faces
/// for the plausibility bound.
pub fn eval_composition(
    bundle: &Bundle,
    bundle_path: &Path,
    video: &Path,
    properties: &[String],
    real_faces: Option<&Path>,
) -> Result<CompositionReport, String> {
    let mut plausibility = Plausibility::new(bundle)
        .ok_or("the bundle's generic identity has no shape model to measure plausibility")?;
    let (bound, bound_source) = match real_faces {
        Some(dir) => (
            real_faces_bound(&mut plausibility, dir)?,
            format!("99th percentile of the faces in {}", dir.display()),
        ),
        None => (
            plausibility.limit() as f64,
            "the generic shape model's 99.9 % chi-square point".to_string(),
        ),
    };
    let mut props = vec![format!("model={}", bundle_path.display())];
    props.extend_from_slice(properties);
    let mut retracker = Retracker::new(bundle)?;
    let mut compositor = Compositor::new(&bundle.reference)
        .map_err(|e| format!("the bundle's reference shape cannot be meshed: {e}"))?;
    let eyes = bundle.scheme.outer_eye_corners;
    let n_points = bundle.scheme.n_points;
    let (mut tracked_frames, mut t_beyond, mut s_beyond, mut bounded) = (0u64, 0, 0, 0);
    let mut kept = Vec::new();
    let (mut retrack_in, mut retrack_out) = (Vec::new(), Vec::new());
    let mut moved = [0.0f64; 5];
    let mut retrack_parts = [(0.0f64, 0.0f64); 5];
    // Per component: Σ (o − i)·(s − t) and Σ |s − t|² (inter-ocular units squared).
    let mut follow = [(0.0f64, 0.0f64); 5];
    let (mut flicker_in, mut flicker_out) = (Vec::new(), Vec::new());
    let mut ring = (0.0, 0.0, 0usize);
    let mut outline = (0.0, 0.0, 0usize);
    let mut last: Option<(OwnedImage, OwnedImage)> = None;
    let mut detail = (0.0f64, 0.0f64);
    let inner: Vec<usize> = Component::FEATURES
        .iter()
        .flat_map(|&c| bundle.scheme.points(c).iter().copied())
        .collect();
    let mut failure = None;
    let outline_points: Vec<usize> = (0..17).chain((17..27).rev()).collect();
    let frames = for_each_pair(video, "GRAY8", &props, |_, a, b| {
        let (Some(input), Some(output)) = (grey(a), grey(b)) else {
            failure = Some("a decoded frame could not be read".to_string());
            return false;
        };
        let meta = face_meta(b);
        let shapes = meta.as_ref().and_then(|m| {
            let t = meta_points(m, "landmarks");
            let s = meta_points(m, "synthesized");
            let offset = m
                .get::<&str>("identity")
                .ok()
                .and_then(|name| bundle.identity(name))
                .and_then(|id| id.markup_offset.as_deref());
            (t.len() == n_points && s.len() == n_points).then(|| {
                let generic = (
                    in_generic_markup(&t, &t, offset, &bundle.reference),
                    in_generic_markup(&s, &t, offset, &bundle.reference),
                );
                (t, s, generic, m.get::<f64>("kept").unwrap_or(1.0))
            })
        });
        let Some((tracked, synthesized, (tracked_g, synthesized_g), k)) = shapes else {
            last = None;
            return true;
        };
        tracked_frames += 1;
        kept.push(k);
        if k < 1.0 {
            bounded += 1;
        }
        if f64::from(plausibility.distance2(&tracked_g)) > bound {
            t_beyond += 1;
        }
        if f64::from(plausibility.distance2(&synthesized_g)) > bound {
            s_beyond += 1;
        }
        let iod = tracked[eyes.0].distance(tracked[eyes.1]).max(1e-6) as f64;
        let sampled = (tracked_frames - 1) % RETRACK_EVERY == 0;
        if let Some((i, o)) = sampled
            .then(|| retracker.landmark(&input, &output, &tracked))
            .flatten()
        {
            for c in Component::ALL {
                let idx = bundle.scheme.points(c);
                let d = |a: &[Vec2], b: &[Vec2]| {
                    idx.iter().map(|&k| a[k].distance(b[k]) as f64).sum::<f64>()
                        / idx.len().max(1) as f64
                        / iod
                };
                retrack_parts[c.index()].0 += d(&i, &tracked_g);
                retrack_parts[c.index()].1 += d(&o, &synthesized_g);
                for &k in idx {
                    let moved = ((synthesized_g[k] - tracked_g[k]) / iod as f32).as_dvec2();
                    let found = ((o[k] - i[k]) / iod as f32).as_dvec2();
                    follow[c.index()].0 += found.dot(moved);
                    follow[c.index()].1 += moved.length_squared();
                }
            }
            retrack_in.push(normalized_distance(&i, &tracked_g, eyes));
            retrack_out.push(normalized_distance(&o, &synthesized_g, eyes));
        }
        for c in Component::ALL {
            let idx = bundle.scheme.points(c);
            let d: f64 = idx
                .iter()
                .map(|&i| tracked[i].distance(synthesized[i]) as f64)
                .sum();
            moved[c.index()] += d / idx.len().max(1) as f64 / iod;
        }
        if let Some((li, lo)) = &last {
            if let (Some(fi), Some(fo)) = (
                box_difference(&input, li, &tracked),
                box_difference(&output, lo, &tracked),
            ) {
                flicker_in.push(fi);
                flicker_out.push(fo);
            }
        }
        // The warp's border: the anchor ring laid on the tracked shape.
        let mut synth = synthesized.clone();
        compositor.prepare(&tracked, &mut synth);
        let ring_points = compositor.ring();
        let add = |acc: &mut (f64, f64, usize), g: (f64, f64, usize)| {
            acc.0 += g.0;
            acc.1 += g.1;
            acc.2 += g.2;
        };
        add(
            &mut ring,
            band_gradients(&input.view(), &output.view(), ring_points, true),
        );
        let outline_shape: Vec<Vec2> = outline_points.iter().map(|&i| tracked[i]).collect();
        add(
            &mut outline,
            band_gradients(&input.view(), &output.view(), &outline_shape, true),
        );
        let inner_points: Vec<Vec2> = inner.iter().map(|&i| tracked[i]).collect();
        let (di, dout) = laplacian_energy(&input, &output, &inner_points);
        detail.0 += di;
        detail.1 += dout;
        last = Some((input, output));
        true
    })?;
    if let Some(f) = failure {
        return Err(f);
    }
    if tracked_frames == 0 {
        return Err(format!("{}: no frame had a tracked face", video.display()));
    }
    let share = |n: u64| n as f64 / tracked_frames as f64;
    let mean = |v: &[f64]| summarize(v).nme_mean;
    let excess = |(a, b, n): (f64, f64, usize)| if n > 0 { (b - a) / n as f64 } else { 0.0 };
    let (ri, ro) = (mean(&retrack_in), mean(&retrack_out));
    Ok(CompositionReport {
        frames,
        tracked: tracked_frames,
        plausibility_bound: bound,
        bound_source,
        tracked_beyond: share(t_beyond),
        synthesized_beyond: share(s_beyond),
        kept_mean: mean(&kept),
        bounded_frames: share(bounded),
        retrack_input_nme: ri,
        retrack_output_nme: ro,
        retrack_excess: ro - ri,
        retracked_frames: retrack_in.len(),
        retrack_components: Component::ALL
            .iter()
            .map(|c| {
                let (i, o) = retrack_parts[c.index()];
                let n = retrack_in.len().max(1) as f64;
                (c.name().to_string(), i / n, o / n)
            })
            .collect(),
        retrack_follow: Component::ALL
            .iter()
            .map(|c| {
                let (found, moved) = follow[c.index()];
                // Unmoved: under a thousandth of an inter-ocular distance a point.
                let points = (bundle.scheme.points(*c).len() * retrack_in.len()) as f64;
                let share = (moved > points * 1e-6).then(|| found / moved);
                (c.name().to_string(), share)
            })
            .collect(),
        component_move: Component::ALL
            .iter()
            .map(|c| {
                (
                    c.name().to_string(),
                    moved[c.index()] / tracked_frames as f64,
                )
            })
            .collect(),
        flicker_input: mean(&flicker_in),
        flicker_output: mean(&flicker_out),
        seam_ring: excess(ring),
        seam_outline: excess(outline),
        sharpness: if detail.0 > 0.0 {
            detail.1 / detail.0
        } else {
            1.0
        },
    })
}
