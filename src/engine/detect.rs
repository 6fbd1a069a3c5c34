//! Face detection (rustface, its frontal model embedded at build time) on a downscaled
//! luma image, and the mapping of a detector box to an initial AAM pose.

use glam::Vec2;
use serde::{Deserialize, Serialize};

use super::image::ImageView;
use super::shape::Similarity;

static MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/seeta_fd_frontal_v1.0.bin"));

/// A detected face: its box in image pixels and the detector's score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaceBox {
    pub x: f32,
    pub y: f32,
    pub width: f32,
    pub height: f32,
    pub score: f32,
}

impl FaceBox {
    pub fn center(&self) -> Vec2 {
        Vec2::new(self.x + 0.5 * self.width, self.y + 0.5 * self.height)
    }

    /// The bounding box of a set of points.
    pub fn of_points(points: &[Vec2]) -> FaceBox {
        let lo = points.iter().fold(Vec2::splat(f32::MAX), |m, p| m.min(*p));
        let hi = points.iter().fold(Vec2::splat(f32::MIN), |m, p| m.max(*p));
        FaceBox {
            x: lo.x,
            y: lo.y,
            width: hi.x - lo.x,
            height: hi.y - lo.y,
            score: 0.0,
        }
    }

    /// Of `faces`, the one that overlaps this (ground-truth) box most, if its IoU is at
    /// least 0.3: the detection that found this face.
    pub fn best_match(&self, faces: &[FaceBox]) -> Option<FaceBox> {
        self.best_overlap(faces, 0.3)
    }

    /// Of `faces`, the one that overlaps this box most, if its IoU is at least `min_iou`.
    pub fn best_overlap(&self, faces: &[FaceBox], min_iou: f32) -> Option<FaceBox> {
        faces
            .iter()
            .copied()
            .max_by(|a, b| a.iou(self).total_cmp(&b.iou(self)))
            .filter(|b| b.iou(self) >= min_iou)
    }

    /// Intersection over union.
    pub fn iou(&self, other: &FaceBox) -> f32 {
        let x0 = self.x.max(other.x);
        let y0 = self.y.max(other.y);
        let x1 = (self.x + self.width).min(other.x + other.width);
        let y1 = (self.y + self.height).min(other.y + other.height);
        let inter = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
        let union = self.width * self.height + other.width * other.height - inter;
        if union > 0.0 { inter / union } else { 0.0 }
    }
}

/// The longer side a crop around a tracked face is reduced to for the drift check: the
/// face, about 2/5 of the crop, is some 45 pixels across, just above the detector's
/// 40-pixel window (the smallest face it finds), so that the check costs as little as
/// it can (the detector's cost follows the image's area).
pub const CROP_SIDE: usize = 112;

/// How an image reduced for detection maps back to the frame it came from.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Reduction {
    pub width: usize,
    pub height: usize,
    /// Frame pixels per pixel of the reduced image.
    pub scale: f32,
    /// The frame point of the reduced image's origin.
    pub origin: (f32, f32),
}

impl Reduction {
    /// Writes into `out` a copy of `luma` (channel 0), or of its `crop` (`x0, y0, x1,
    /// y1`), reduced so that its longer side is at most [`DETECTOR_MAX_SIDE`] pixels for
    /// a whole frame (the detector works at that size anyway, and the copy stays cheap)
    /// and [`CROP_SIDE`] for a crop; never enlarged. `None` when nothing is left.
    pub fn reduce(
        luma: &ImageView,
        crop: Option<(usize, usize, usize, usize)>,
        out: &mut Vec<u8>,
    ) -> Option<Reduction> {
        let (cx0, cy0, cx1, cy1) = match crop {
            Some((x0, y0, x1, y1)) => (
                x0.min(luma.width()),
                y0.min(luma.height()),
                x1.min(luma.width()),
                y1.min(luma.height()),
            ),
            None => (0, 0, luma.width(), luma.height()),
        };
        let (cw, ch) = (cx1.saturating_sub(cx0), cy1.saturating_sub(cy0));
        let long = cw.max(ch);
        let side = match crop {
            Some(_) => CROP_SIDE,
            None => DETECTOR_MAX_SIDE,
        };
        // Frame pixels per reduced pixel: at least one (nothing is enlarged).
        let step = (long as f32 / side as f32).max(1.0);
        // (The long side comes out at `side` exactly, not one less by rounding.)
        let fit = |n: usize| (n as f32 / step + 1e-3) as usize;
        let (w, h) = (fit(cw), fit(ch));
        if w == 0 || h == 0 {
            return None;
        }
        out.clear();
        out.reserve(w * h);
        // Each reduced pixel is the mean of four frame pixels spread over the
        // `step × step` block it covers, at a quarter and three quarters of its side.
        let at = |i: usize, quarter: f32, origin: usize, end: usize| {
            (origin + ((i as f32 + quarter) * step) as usize).min(end - 1)
        };
        for y in 0..h {
            let (y0, y1) = (at(y, 0.25, cy0, cy1), at(y, 0.75, cy0, cy1));
            out.extend((0..w).map(|x| {
                let (x0, x1) = (at(x, 0.25, cx0, cx1), at(x, 0.75, cx0, cx1));
                let sum = luma.get(x0, y0, 0) as u32
                    + luma.get(x1, y0, 0) as u32
                    + luma.get(x0, y1, 0) as u32
                    + luma.get(x1, y1, 0) as u32;
                ((sum + 2) / 4) as u8
            }));
        }
        Some(Reduction {
            width: w,
            height: h,
            scale: step,
            origin: (cx0 as f32, cy0 as f32),
        })
    }

    /// Boxes found in the reduced image, moved into the frame's pixels.
    pub fn to_frame(&self, faces: &mut [FaceBox]) {
        for f in faces {
            f.x = f.x * self.scale + self.origin.0;
            f.y = f.y * self.scale + self.origin.1;
            f.width *= self.scale;
            f.height *= self.scale;
        }
    }
}

/// The frontal face detector. Detection is slow (tenths of a second on a VGA frame), so
/// it runs on a copy of the luma scaled so that its longer side is at most `max_side`,
/// and it owns its buffers: a caller may run it on a thread of its own.
pub struct FaceDetector {
    inner: Box<dyn rustface::Detector + Send>,
    max_side: usize,
    buffer: Vec<u8>,
}

impl std::fmt::Debug for FaceDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FaceDetector")
            .field("max_side", &self.max_side)
            .finish()
    }
}

/// The longer side of the image the detector searches, by default.
pub const DETECTOR_MAX_SIDE: usize = 320;

/// The detector's smallest face setting, and the smallest image side searched (in the
/// downscaled image). The detector searches from its 40-pixel window down (rustface
/// 0.1.7 does not enlarge the image for smaller faces whatever this says), so the
/// smallest face it finds is about 40 pixels across.
const MIN_FACE: u32 = 20;

impl FaceDetector {
    /// A detector that searches an image downscaled to at most `max_side` pixels.
    pub fn new(max_side: usize) -> FaceDetector {
        let model = rustface::read_model(MODEL).expect("the embedded detector model reads");
        let mut inner = rustface::create_detector_with_model(model);
        inner.set_min_face_size(MIN_FACE);
        inner.set_score_thresh(2.0);
        inner.set_pyramid_scale_factor(0.8);
        inner.set_slide_window_step(4, 4);
        FaceDetector {
            inner: into_send(inner),
            max_side: max_side.max(MIN_FACE as usize * 2),
            buffer: Vec::new(),
        }
    }

    /// Faces in a grey image, best score first, in the image's pixels.
    pub fn detect(&mut self, image: &ImageView) -> Vec<FaceBox> {
        let long = image.width().max(image.height());
        let f = if long > self.max_side {
            self.max_side as f32 / long as f32
        } else {
            1.0
        };
        let w = ((image.width() as f32 * f).round() as usize).max(1);
        let h = ((image.height() as f32 * f).round() as usize).max(1);
        if w < MIN_FACE as usize || h < MIN_FACE as usize {
            return Vec::new();
        }
        self.buffer.resize(w * h, 0);
        let mut v = [0.0f32; 4];
        let ch = image.channels().min(4);
        for y in 0..h {
            for x in 0..w {
                // Box-ish downscale: the bilinear sample at the center of the target pixel.
                let sx = (x as f32 + 0.5) / f - 0.5;
                let sy = (y as f32 + 0.5) / f - 0.5;
                image.sample(sx, sy, &mut v[..ch]);
                self.buffer[y * w + x] = v[0].round().clamp(0.0, 255.0) as u8;
            }
        }
        let data = rustface::ImageData::new(&self.buffer, w as u32, h as u32);
        let mut faces: Vec<FaceBox> = self
            .inner
            .detect(&data)
            .iter()
            .map(|fi| {
                let b = fi.bbox();
                FaceBox {
                    x: b.x() as f32 / f,
                    y: b.y() as f32 / f,
                    width: b.width() as f32 / f,
                    height: b.height() as f32 / f,
                    score: fi.score() as f32,
                }
            })
            .collect();
        faces.sort_by(|a, b| b.score.total_cmp(&a.score));
        faces
    }
}

fn into_send(d: Box<dyn rustface::Detector>) -> Box<dyn rustface::Detector + Send> {
    // SAFETY: rustface's detector owns its model and buffers outright (no Rc, RefCell,
    // thread-local or global state in rustface 0.1.7); the trait object merely lacks the
    // Send bound. It is used by one thread at a time through `&mut self`.
    struct AssertSend(Box<dyn rustface::Detector>);
    unsafe impl Send for AssertSend {}
    impl rustface::Detector for AssertSend {
        fn detect(&mut self, image: &rustface::ImageData) -> Vec<rustface::FaceInfo> {
            self.0.detect(image)
        }
        fn set_window_size(&mut self, s: u32) {
            self.0.set_window_size(s)
        }
        fn set_slide_window_step(&mut self, x: u32, y: u32) {
            self.0.set_slide_window_step(x, y)
        }
        fn set_min_face_size(&mut self, s: u32) {
            self.0.set_min_face_size(s)
        }
        fn set_max_face_size(&mut self, s: u32) {
            self.0.set_max_face_size(s)
        }
        fn set_pyramid_scale_factor(&mut self, s: f32) {
            self.0.set_pyramid_scale_factor(s)
        }
        fn set_score_thresh(&mut self, t: f64) {
            self.0.set_score_thresh(t)
        }
    }
    Box::new(AssertSend(d))
}

/// How a detector box maps to the initial pose of the AAM: the pose's scale is
/// `scale · box width`, its translation `box center + (dx, dy) · box width` (no
/// rotation). Learned by the trainer from its images; [`BoxToPose::FALLBACK`] otherwise.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxToPose {
    pub scale: f32,
    pub dx: f32,
    pub dy: f32,
    /// Training images the relation was measured on (0: the fallback).
    pub images: u32,
}

impl BoxToPose {
    /// Without training data: the normalized mean shape (unit centroid size, about 0.5
    /// wide) filling 0.9 of the box, a little below its center.
    pub const FALLBACK: BoxToPose = BoxToPose {
        scale: 1.8,
        dx: 0.0,
        dy: 0.08,
        images: 0,
    };

    pub fn pose(&self, b: &FaceBox) -> Similarity {
        let c = b.center();
        Similarity::new(
            (self.scale * b.width) as f64,
            0.0,
            (c.x + self.dx * b.width) as f64,
            (c.y + self.dy * b.width) as f64,
        )
    }

    /// The relation measured on (box, pose) pairs: medians of each ratio.
    pub fn learn(pairs: &[(FaceBox, Similarity)]) -> Option<BoxToPose> {
        if pairs.is_empty() {
            return None;
        }
        let median = |mut v: Vec<f32>| {
            v.sort_by(f32::total_cmp);
            v[v.len() / 2]
        };
        let scale = median(
            pairs
                .iter()
                .map(|(b, t)| t.scale() as f32 / b.width)
                .collect(),
        );
        let dx = median(
            pairs
                .iter()
                .map(|(b, t)| (t.tx as f32 - b.center().x) / b.width)
                .collect(),
        );
        let dy = median(
            pairs
                .iter()
                .map(|(b, t)| (t.ty as f32 - b.center().y) / b.width)
                .collect(),
        );
        Some(BoxToPose {
            scale,
            dx,
            dy,
            images: pairs.len() as u32,
        })
    }
}

/// The pose that lays the bounding box of `mean` (normalized frame) onto `b`: the
/// start from a ground-truth or tracked box.
pub fn pose_from_landmark_box(mean: &[Vec2], b: &FaceBox) -> Similarity {
    let m = FaceBox::of_points(mean);
    let s = (b.width / m.width.max(1e-6) + b.height / m.height.max(1e-6)) * 0.5;
    let c = b.center() - m.center() * s;
    Similarity::new(s as f64, 0.0, c.x as f64, c.y as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey frame with a bright square at (x, y) of side `side`.
    fn frame_with_square(w: usize, h: usize, x: usize, y: usize, side: usize) -> Vec<u8> {
        let mut data = vec![40u8; w * h];
        for row in y..y + side {
            data[row * w + x..row * w + x + side].fill(220);
        }
        data
    }

    /// Where the bright pixels of a reduced image lie: (x0, y0, x1, y1), exclusive ends.
    fn bright_box(data: &[u8], w: usize) -> (usize, usize, usize, usize) {
        let bright = data.iter().enumerate().filter(|(_, v)| **v > 130);
        bright.fold(
            (usize::MAX, usize::MAX, 0, 0),
            |(x0, y0, x1, y1), (i, _)| {
                let (x, y) = (i % w, i / w);
                (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1))
            },
        )
    }

    /// A crop of a large frame is reduced by a fractional step to the drift check's side,
    /// and what it shows maps back to where it is in the frame.
    #[test]
    fn a_crop_is_reduced_to_its_side_and_maps_back_to_the_frame() {
        let (w, h) = (1920, 1080);
        let data = frame_with_square(w, h, 700, 400, 300);
        let luma = ImageView::new(&data, w, h, w, 1).unwrap();
        let crop = (520, 250, 1460, 1010);
        let mut out = Vec::new();
        let r = Reduction::reduce(&luma, Some(crop), &mut out).unwrap();
        // 940 pixels to 112: a step of 8.39, not the 8 or 9 an integer step would take.
        assert_eq!(r.width, CROP_SIDE);
        assert!(
            (r.scale - 940.0 / CROP_SIDE as f32).abs() < 1e-4,
            "{}",
            r.scale
        );
        assert_eq!(r.height, (760.0 / r.scale) as usize);
        assert_eq!(out.len(), r.width * r.height);
        let (x0, y0, x1, y1) = bright_box(&out, r.width);
        let mut found = [FaceBox {
            x: x0 as f32,
            y: y0 as f32,
            width: (x1 - x0) as f32,
            height: (y1 - y0) as f32,
            score: 1.0,
        }];
        r.to_frame(&mut found);
        let f = found[0];
        for (got, want) in [
            (f.x, 700.0),
            (f.y, 400.0),
            (f.width, 300.0),
            (f.height, 300.0),
        ] {
            assert!((got - want).abs() <= r.scale, "{f:?}");
        }
    }

    /// A whole frame is reduced to at most the detector's side, and a small crop is
    /// copied as it is (never enlarged).
    #[test]
    fn a_frame_is_reduced_to_the_detectors_side_and_a_small_crop_is_kept() {
        let (w, h) = (1000, 700);
        let data = frame_with_square(w, h, 100, 100, 50);
        let luma = ImageView::new(&data, w, h, w, 1).unwrap();
        let mut out = Vec::new();
        let r = Reduction::reduce(&luma, None, &mut out).unwrap();
        assert_eq!((r.width, r.height), (DETECTOR_MAX_SIDE, 224));
        assert_eq!(r.origin, (0.0, 0.0));
        let r = Reduction::reduce(&luma, Some((90, 80, 170, 160)), &mut out).unwrap();
        assert_eq!((r.width, r.height, r.scale), (80, 80, 1.0));
        let expected: Vec<u8> = (80..160)
            .flat_map(|y| data[y * w + 90..y * w + 170].iter().copied())
            .collect();
        assert_eq!(out, expected);
        assert!(Reduction::reduce(&luma, Some((990, 0, 1200, 700)), &mut out).is_some());
        assert!(Reduction::reduce(&luma, Some((1000, 0, 1200, 700)), &mut out).is_none());
    }
}
