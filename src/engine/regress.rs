//! Cascaded shape regression from a detector box: the starting shape of a fit.
//!
//! The project-out AAM converges only from near the face; from a detector box on a face
//! in the wild it starts too far away. An ensemble of regression trees (Kazemi & Sullivan,
//! CVPR 2014) closes that distance: a cascade of stages, each reading grey levels at
//! points fixed relative to the current shape estimate and adding the outputs of its
//! trees (each tree compares pairs of those grey levels) to the estimate. Shapes live in
//! the box's frame — the normalized frame laid onto the image by the detector box →
//! pose relation — and the trees' outputs are coefficients on a PCA basis of the
//! training shapes in that frame, so that every estimate is a combination of real
//! shapes.

use glam::Vec2;
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::image::{ImageView, octave_for_ratio};
use super::morph::Morph;
use super::pca::pca;
use super::shape::Similarity;

/// How the cascade is trained.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegressionOptions {
    /// Stages of the cascade (the feature points move with the estimate between stages).
    pub stages: usize,
    /// Trees per stage.
    pub trees: usize,
    /// Splits from root to leaf.
    pub depth: u32,
    /// Feature points per stage.
    pub features: usize,
    /// Random split candidates (pairs of feature points) tried per node.
    pub candidates: usize,
    /// How each candidate's threshold is chosen.
    pub thresholds: Thresholds,
    /// Starting shapes per training image (the mean, then other images' shapes).
    pub oversampling: usize,
    /// Fraction of a leaf's mean residual that the leaf stores (learning rate).
    pub shrinkage: f32,
    /// Fraction of the training images whose instances each tree is grown on (its
    /// splits chosen and its leaves fitted), drawn anew for every tree; the tree then
    /// moves every instance's estimate. Below 1 each tree sees other faces (stochastic
    /// gradient boosting: the trees learn less of any one face), and its split search
    /// takes that fraction of the time (0.5 trained the default manifest in 57 CPU-minutes
    /// against 95: the features' reading and every instance's move stay whole).
    pub subsample: f32,
    /// Pairs of feature points farther apart than this fraction of the mean shape's width
    /// are rarely chosen: the chance of a pair is `exp(−distance / (locality · width))`.
    pub locality: f32,
    /// Shape variance the PCA basis of the outputs keeps.
    pub variance: f64,
    /// Train on every image and on its mirror image too (where the landmark scheme says
    /// how its points swap under a flip).
    pub mirror: bool,
    /// Each training instance's box frame moved at random (see [`Jitter`]): the trees
    /// read every face at many poses, not one.
    pub jitter: Jitter,
    /// Each training image (and mirror image) also warped toward other training faces'
    /// shapes (see [`super::morph`]): its copies are training images of their own.
    pub morph: Morph,
    pub seed: u64,
}

/// How far each training instance's box frame is moved at random, about the mean shape's
/// center: turned by up to ±`rotation` degrees, scaled by up to ±`scale`, shifted by up to
/// ±`shift` of the mean shape's width in x and y, and its grey levels multiplied by up to
/// 1 ± `contrast`. All uniform; zero (the default) leaves the frames as the detector's
/// boxes give them. A face's later stages otherwise read it at one pose only, however
/// many starts it has, and learn its pixels rather than faces.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Jitter {
    pub rotation: f32,
    pub scale: f32,
    pub shift: f32,
    pub contrast: f32,
}

impl Jitter {
    fn is_none(&self) -> bool {
        *self == Jitter::default()
    }

    /// A random move of the box frame about `center` (box-frame units, `width` the mean
    /// shape's width) and a grey-level gain.
    fn draw(&self, center: Vec2, width: f32, rng: &mut Rng) -> (Similarity, f32) {
        let mut uniform = |half: f32| (2.0 * rng.unit() - 1.0) * half;
        let angle = uniform(self.rotation).to_radians() as f64;
        let s = 1.0 + uniform(self.scale) as f64;
        let (dx, dy) = (uniform(self.shift) * width, uniform(self.shift) * width);
        let gain = 1.0 + uniform(self.contrast);
        let moved = Similarity::about(center, s, angle, (dx as f64, dy as f64));
        (moved, gain)
    }
}

impl Default for RegressionOptions {
    fn default() -> Self {
        RegressionOptions {
            stages: 10,
            trees: 250,
            depth: 4,
            features: 400,
            candidates: 20,
            thresholds: Thresholds::Best,
            oversampling: 10,
            shrinkage: 0.1,
            subsample: 1.0,
            locality: 0.1,
            variance: 0.995,
            mirror: true,
            jitter: Jitter::default(),
            morph: Morph::default(),
            seed: 0x5eed_face,
        }
    }
}

/// How a split candidate's threshold on its pair's grey-level difference is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Thresholds {
    /// Drawn uniform in ±64 grey levels with the pair (Kazemi & Sullivan).
    Random,
    /// The one that explains the most residual, for each pair drawn.
    Best,
}

/// A split: go left when `grey[a] − grey[b] > threshold`. (Laid out as C does, so that
/// the vector traversal gathers its fields.)
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C)]
pub struct Split {
    pub a: u16,
    pub b: u16,
    pub threshold: f32,
}

/// One stage: its feature points (an anchor landmark and an offset from it in the mean
/// shape's frame) and its trees, of fixed depth `d`, stored one after the other (so that
/// a prediction reads memory in order): each tree's `2^d − 1` splits in breadth-first
/// order (node `n`'s children are `2n + 1` and `2n + 2`), and its `2^d` leaves of `K`
/// coefficients each, as half-precision bits (as the bundle stores them: a frame's
/// cascade reads one leaf of every tree, scattered over megabytes, and half the bytes is
/// fewer cache misses).
#[derive(Clone, Debug, PartialEq)]
pub struct Stage {
    pub anchors: Vec<u16>,
    pub offsets: Vec<Vec2>,
    pub splits: Vec<Split>,
    pub leaves: Vec<u16>,
}

/// A trained cascade.
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeRegressor {
    /// The mean training shape in the box's frame: the estimate before the first stage.
    pub mean: Vec<Vec2>,
    /// 2L × K orthonormal: the trees' outputs are coefficients on these columns.
    pub basis: DMatrix<f32>,
    pub depth: u32,
    /// The median face scale (pose scale, image pixels per normalized unit) of the
    /// training images: faces larger than this are read from a coarser octave.
    pub scale: f32,
    /// Training images.
    pub images: u32,
    pub stages: Vec<Stage>,
}

/// Buffers reused between predictions, so that a prediction allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct RegressionWorkspace {
    coeffs: Vec<f32>,
    shape: Vec<Vec2>,
    grey: Vec<f32>,
    flipped: Vec<Vec2>,
    /// One start's estimate while [`ShapeRegressor::predict_from_box_into`] averages.
    start: Vec<Vec2>,
    /// Where each tree's leaf starts in its stage's leaves.
    leaves: Vec<u32>,
}

/// The boxes near a detector's box that an acquisition's
/// [`ShapeRegressor::predict_from_box_into`] also starts from: shifted by 3 % of the
/// mean shape's width left, right, up and down, and scaled by ±4 %.
pub const BOX_STARTS: [(f64, f64, f64); 6] = [
    (0.03, 0.0, 0.0),
    (-0.03, 0.0, 0.0),
    (0.0, 0.03, 0.0),
    (0.0, -0.03, 0.0),
    (0.0, 0.0, 0.04),
    (0.0, 0.0, -0.04),
];

/// Where [`ShapeRegressor::predict_from_box_into`] starts the cascade besides the box
/// itself.
#[derive(Clone, Copy, Debug)]
pub struct Starts {
    /// Boxes near the box: shift x, shift y (in the mean's widths), scale − 1.
    pub near: &'static [(f64, f64, f64)],
    /// Also from the box that lays the mean on the estimate so found, averaged with it:
    /// the detector box's own error is then not in that start.
    pub reboxed: bool,
}

/// A tracked frame's start: the box alone.
pub const TRACK_STARTS: Starts = Starts {
    near: &[],
    reboxed: false,
};

/// An acquisition's starts: [`BOX_STARTS`], then the box laid on their average. On
/// faces68/test with the default bundle, median NME 0.0318 and failures 0.7 %, against
/// 0.0323 and 1.6 % from [`BOX_STARTS`] alone (one cascade more than their seven; the
/// reboxed start alone, 0.0327 and 1.1 %: the two estimates' errors are in part
/// independent).
pub const ACQUIRE_STARTS: Starts = Starts {
    near: &BOX_STARTS,
    reboxed: true,
};

/// The boxes a drift check also starts from: the horizontal shifts of [`BOX_STARTS`].
/// Three cascades, not seven: on the webcam clip and the talking face the checks'
/// disagreement with a kept track stays as small (median 0.006 and 0.007, largest 0.025
/// and 0.020 inter-ocular distances, against 0.006 and 0.030, 0.006 and 0.021 from all
/// seven; from the box alone the webcam's largest was 0.048), far below a slid track's
/// (`track::DRIFT_DISTANCE`, 0.08), at 3/7 of the cost on the frame that checks.
pub const CHECK_STARTS: Starts = Starts {
    near: &[BOX_STARTS[0], BOX_STARTS[1]],
    reboxed: false,
};

/// A small deterministic generator (SplitMix64): training is reproducible.
pub(super) struct Rng(u64);

impl Rng {
    pub(super) fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    pub(super) fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    /// Uniform in [0, 1).
    pub(super) fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// `mean + basis · coeffs`, written into `out`.
fn shape_from(mean: &[Vec2], basis: &DMatrix<f32>, coeffs: &[f32], out: &mut Vec<Vec2>) {
    out.clear();
    out.extend_from_slice(mean);
    // The basis column by column (it is stored so), each point's x and y in turn.
    let rows = basis.nrows();
    for (col, &c) in basis.as_slice().chunks_exact(rows).zip(coeffs) {
        if c == 0.0 {
            continue;
        }
        for (p, xy) in out.iter_mut().zip(col.chunks_exact(2)) {
            p.x += xy[0] * c;
            p.y += xy[1] * c;
        }
    }
}

/// `basisᵀ (shape − mean)` into `out`, the shape's point `i` given by `point(i)`.
fn coefficients_into(
    basis: &DMatrix<f32>,
    mean: &[Vec2],
    point: impl Fn(usize) -> Vec2,
    out: &mut Vec<f32>,
) {
    out.clear();
    out.extend(basis.column_iter().map(|col| {
        mean.iter()
            .enumerate()
            .map(|(i, m)| {
                let d = point(i) - *m;
                col[2 * i] * d.x + col[2 * i + 1] * d.y
            })
            .sum::<f32>()
    }));
}

/// Grey levels at a stage's feature points for the estimate `shape` (box frame), the box
/// frame laid on the image by `pose`: eight at a time with AVX2 where `vector`, the
/// same values either way.
#[allow(clippy::too_many_arguments)]
fn read_features(
    stage: &Stage,
    mean: &[Vec2],
    shape: &[Vec2],
    pose: &BoxFrame,
    view: &ImageView,
    f: f32,
    vector: bool,
    out: &mut [f32],
) {
    // The offsets turn and scale with the estimate (its similarity to the mean).
    let t = Similarity::align(mean, shape);
    let (a, b) = (t.a as f32, t.b as f32);
    let n = stage.anchors.len().min(stage.offsets.len()).min(out.len());
    let mut done = 0;
    let _ = (vector, n);
    #[cfg(target_arch = "x86_64")]
    if vector
        && view.width() >= 2
        && view.height() >= 2
        && stage.anchors[..n]
            .iter()
            .all(|&k| (k as usize) < shape.len())
    {
        // SAFETY: `vector` says AVX2 is present; the view is 2 × 2 or more, every anchor
        // is a point of `shape`.
        done = unsafe { read_features_avx2(stage, shape, (a, b), pose, view, f, &mut out[..n]) };
    }
    let features = stage.anchors.iter().zip(&stage.offsets).zip(out.iter_mut());
    for ((&k, d), g) in features.skip(done) {
        let p = shape[k as usize] + Vec2::new(a * d.x - b * d.y, b * d.x + a * d.y);
        let q = (pose.apply(p) + Vec2::splat(0.5)) * f - Vec2::splat(0.5);
        *g = view.sample1(q.x, q.y);
    }
}

/// [`read_features`] for the features in whole groups of eight, with its arithmetic
/// (the same grey levels); returns the features read.
///
/// # Safety
/// AVX2 must be present; the view must be at least 2 × 2 and every anchor a point of
/// `shape`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn read_features_avx2(
    stage: &Stage,
    shape: &[Vec2],
    (a, b): (f32, f32),
    pose: &BoxFrame,
    view: &ImageView,
    f: f32,
    out: &mut [f32],
) -> usize {
    use std::arch::x86_64::*;
    let groups = out.len() / 8;
    let points = shape.as_ptr() as *const f32;
    let q = pose.pose;
    unsafe {
        let sampler = super::warp::sampling::avx2::Bilinear8::new(view);
        let (va, vb) = (_mm256_set1_ps(a), _mm256_set1_ps(b));
        let (pa, pb) = (_mm256_set1_pd(q.a), _mm256_set1_pd(q.b));
        let (tx, ty) = (_mm256_set1_pd(q.tx), _mm256_set1_pd(q.ty));
        let (half, vf) = (_mm256_set1_ps(0.5), _mm256_set1_ps(f));
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        for g in 0..groups {
            let r = 8 * g..8 * g + 8;
            let anchors = _mm256_cvtepu16_epi32(_mm_loadu_si128(
                stage.anchors[r.clone()].as_ptr() as *const __m128i
            ));
            let (sx, sy) = (
                _mm256_i32gather_ps::<8>(points, anchors),
                _mm256_i32gather_ps::<8>(points.add(1), anchors),
            );
            let offsets = stage.offsets[r.clone()].as_ptr() as *const f32;
            let (dx, dy) = (
                _mm256_i32gather_ps::<8>(offsets, lanes),
                _mm256_i32gather_ps::<8>(offsets.add(1), lanes),
            );
            // p = shape[k] + (a·d.x − b·d.y, b·d.x + a·d.y)
            let mut px = _mm256_add_ps(
                sx,
                _mm256_sub_ps(_mm256_mul_ps(va, dx), _mm256_mul_ps(vb, dy)),
            );
            let py = _mm256_add_ps(
                sy,
                _mm256_add_ps(_mm256_mul_ps(vb, dx), _mm256_mul_ps(va, dy)),
            );
            if let Some(axis) = pose.flip {
                px = _mm256_sub_ps(_mm256_set1_ps(axis), px);
            }
            // The box frame's similarity in double precision, as `Similarity::apply`,
            // four lanes at a time.
            let (x_lo, x_hi) = (_mm256_castps256_ps128(px), _mm256_extractf128_ps::<1>(px));
            let (y_lo, y_hi) = (_mm256_castps256_ps128(py), _mm256_extractf128_ps::<1>(py));
            // (A loop, not a closure: closures do not inherit this function's AVX2.)
            let mut image = [(_mm_setzero_ps(), _mm_setzero_ps()); 2];
            for (o, (x, y)) in image.iter_mut().zip([(x_lo, y_lo), (x_hi, y_hi)]) {
                let (x, y) = (_mm256_cvtps_pd(x), _mm256_cvtps_pd(y));
                let ix = _mm256_add_pd(
                    _mm256_sub_pd(_mm256_mul_pd(pa, x), _mm256_mul_pd(pb, y)),
                    tx,
                );
                let iy = _mm256_add_pd(
                    _mm256_add_pd(_mm256_mul_pd(pb, x), _mm256_mul_pd(pa, y)),
                    ty,
                );
                *o = (_mm256_cvtpd_ps(ix), _mm256_cvtpd_ps(iy));
            }
            let ix = _mm256_set_m128(image[1].0, image[0].0);
            let iy = _mm256_set_m128(image[1].1, image[0].1);
            // Into the octave: (p + 0.5)·f − 0.5.
            let qx = _mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(ix, half), vf), half);
            let qy = _mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(iy, half), vf), half);
            _mm256_storeu_ps(out[r].as_mut_ptr(), sampler.sample(qx, qy));
        }
    }
    groups * 8
}

/// The octave (of `octaves`) to read for a face at `pose` when the training faces had
/// scale `scale`, and the factor from image coordinates into it.
fn octave(face_scale: f64, scale: f32, octaves: usize) -> (usize, f32) {
    let o = octave_for_ratio(face_scale as f32 / scale.max(1e-6), octaves);
    (o, 1.0 / (1u32 << o) as f32)
}

impl ShapeRegressor {
    pub fn n_coeffs(&self) -> usize {
        self.basis.ncols()
    }

    /// Trees per stage.
    pub fn n_trees(&self) -> usize {
        self.stages
            .first()
            .map_or(0, |s| s.splits.len() / ((1usize << self.depth) - 1))
    }

    /// The face's landmarks in image pixels, regressed from the box frame laid by `pose`
    /// (the detector box → pose relation). `pyramid[o]` is the grey image at 1/2^o.
    pub fn predict_into(
        &self,
        pyramid: &[ImageView],
        pose: &Similarity,
        ws: &mut RegressionWorkspace,
        out: &mut Vec<Vec2>,
    ) {
        ws.coeffs.clear();
        ws.coeffs.resize(self.n_coeffs(), 0.0);
        self.run(pyramid, &BoxFrame::new(*pose, None), ws, out);
    }

    /// As [`ShapeRegressor::predict_into`], averaged with the cascade run on the image
    /// flipped left to right (the flip read through the box frame, no copy of the image):
    /// two estimates whose errors are in part independent. `mirror` is the scheme's
    /// point permutation under a flip (`None`, or one of another length: the cascade on
    /// the image alone, as `predict_into`).
    pub fn predict_symmetric_into(
        &self,
        pyramid: &[ImageView],
        pose: &Similarity,
        mirror: Option<&[usize]>,
        ws: &mut RegressionWorkspace,
        out: &mut Vec<Vec2>,
    ) {
        self.predict_into(pyramid, pose, ws, out);
        let Some(mirror) = mirror.filter(|m| m.len() == out.len()) else {
            return;
        };
        // The mean's center line: the flip maps the mean face onto itself.
        let center = self.mean.iter().map(|p| p.x).sum::<f32>() / self.mean.len().max(1) as f32;
        let mut flipped = std::mem::take(&mut ws.flipped);
        ws.coeffs.clear();
        ws.coeffs.resize(self.n_coeffs(), 0.0);
        self.run(
            pyramid,
            &BoxFrame::new(*pose, Some(2.0 * center)),
            ws,
            &mut flipped,
        );
        for (i, p) in out.iter_mut().enumerate() {
            // Point i of the flipped face is point mirror[i] of the face.
            *p = 0.5 * (*p + flipped[mirror[i]]);
        }
        ws.flipped = flipped;
    }

    /// From a detector's box (its pose `pose`): [`ShapeRegressor::predict_symmetric_into`]
    /// averaged over the box and the boxes near it that `starts` gives, whose errors
    /// differ where the box is off (with [`BOX_STARTS`], on faces68/test, median NME
    /// 0.0337 against 0.0347 from the box alone, failures 1.6 % both, with an earlier
    /// bundle), then, where `starts.reboxed`, averaged with the cascade from the box laid
    /// on that average ([`ACQUIRE_STARTS`]): eight cascades, for a face found, not every
    /// frame.
    pub fn predict_from_box_into(
        &self,
        pyramid: &[ImageView],
        pose: &Similarity,
        starts: &Starts,
        mirror: Option<&[usize]>,
        ws: &mut RegressionWorkspace,
        out: &mut Vec<Vec2>,
    ) {
        self.predict_near_box_into(pyramid, pose, starts.near, mirror, ws, out);
        if starts.reboxed {
            let reboxed = self.box_on(out);
            let mut start = std::mem::take(&mut ws.start);
            self.predict_symmetric_into(pyramid, &reboxed, mirror, ws, &mut start);
            for (o, p) in out.iter_mut().zip(&start) {
                *o = 0.5 * (*o + *p);
            }
            ws.start = start;
        }
    }

    /// The nearest shape to `truth` (image pixels) that the cascade can give from the box
    /// `pose`: the mean plus `truth`'s projection onto the basis, in the box's frame. Its
    /// distance from `truth` is the error no number of trees removes, only a basis that
    /// keeps more of the training shapes' variance (`RegressionOptions::variance`).
    pub fn nearest_output(&self, pose: &Similarity, truth: &[Vec2]) -> Vec<Vec2> {
        if truth.len() != self.mean.len() {
            return truth.to_vec();
        }
        let inv = pose.inverse();
        let mut coeffs = Vec::new();
        coefficients_into(
            &self.basis,
            &self.mean,
            |i| inv.apply(truth[i]),
            &mut coeffs,
        );
        let mut shape = Vec::new();
        shape_from(&self.mean, &self.basis, &coeffs, &mut shape);
        shape.iter_mut().for_each(|p| *p = pose.apply(*p));
        shape
    }

    /// The box frame that lays the mean on `shape` (image pixels): a start whose error
    /// is the shape's, not a detector box's.
    pub fn box_on(&self, shape: &[Vec2]) -> Similarity {
        Similarity::align(&self.mean, shape)
    }

    /// [`ShapeRegressor::predict_symmetric_into`] averaged over the box `pose` and the
    /// boxes near it that `near` gives (shift x, shift y in the mean's widths, scale − 1).
    fn predict_near_box_into(
        &self,
        pyramid: &[ImageView],
        pose: &Similarity,
        near: &[(f64, f64, f64)],
        mirror: Option<&[usize]>,
        ws: &mut RegressionWorkspace,
        out: &mut Vec<Vec2>,
    ) {
        self.predict_symmetric_into(pyramid, pose, mirror, ws, out);
        if near.is_empty() {
            // The box alone (a tracked frame's start): nothing to average.
            return;
        }
        let lo = self.mean.iter().fold(f32::MAX, |m, p| m.min(p.x));
        let hi = self.mean.iter().fold(f32::MIN, |m, p| m.max(p.x));
        let (width, c) = ((hi - lo) as f64, super::shape::centroid(&self.mean));
        let mut start = std::mem::take(&mut ws.start);
        for &(dx, dy, ds) in near {
            // The box moved by (dx, dy) widths and scaled by 1 + ds about the mean's
            // center, in the box frame.
            let moved = Similarity::about(c, 1.0 + ds, 0.0, (dx * width, dy * width));
            self.predict_symmetric_into(pyramid, &pose.compose(&moved), mirror, ws, &mut start);
            for (o, p) in out.iter_mut().zip(&start) {
                *o += *p;
            }
        }
        let n = (1 + near.len()) as f32;
        for o in out.iter_mut() {
            *o /= n;
        }
        ws.start = start;
    }

    /// Every stage, from the estimate `ws.coeffs` in the box frame `pose`.
    fn run(
        &self,
        pyramid: &[ImageView],
        pose: &BoxFrame,
        ws: &mut RegressionWorkspace,
        out: &mut Vec<Vec2>,
    ) {
        let k = self.n_coeffs();
        let vector = super::cpu::f16c();
        let avx2 = super::cpu::avx2();
        let gather = super::warp::bilinear::gathers_fast();
        let (o, f) = octave(pose.scale(), self.scale, pyramid.len());
        let view = &pyramid[o];
        for stage in &self.stages {
            shape_from(&self.mean, &self.basis, &ws.coeffs, &mut ws.shape);
            ws.grey.resize(stage.anchors.len(), 0.0);
            read_features(
                stage,
                &self.mean,
                &ws.shape,
                pose,
                view,
                f,
                avx2,
                &mut ws.grey,
            );
            // Every tree's leaf first (the splits read only this stage's grey levels),
            // each asked for as it is found, then their sum: the leaves' reads, scattered
            // over megabytes, no longer wait on each other.
            leaf_starts(stage, self.depth, k, &ws.grey, gather, &mut ws.leaves);
            add_leaves(&mut ws.coeffs, &stage.leaves, &ws.leaves, vector);
        }
        shape_from(&self.mean, &self.basis, &ws.coeffs, &mut ws.shape);
        out.clear();
        out.extend(ws.shape.iter().map(|&p| pose.apply(p)));
    }

    pub fn predict(&self, pyramid: &[ImageView], pose: &Similarity) -> Vec<Vec2> {
        let mut out = Vec::new();
        self.predict_into(pyramid, pose, &mut RegressionWorkspace::default(), &mut out);
        out
    }
}

/// Where each tree's leaf starts in `stage.leaves` (of `k` coefficients, `depth`
/// levels), for the stage's grey levels `grey`, into `starts`, each leaf asked of the
/// cache as it is found. With `gather` (AVX2, gathers measured fast), eight trees at a
/// time, the same leaves. A split's feature past `grey` reads its last one (a bundle's
/// loader refuses such splits).
fn leaf_starts(
    stage: &Stage,
    depth: u32,
    k: usize,
    grey: &[f32],
    gather: bool,
    starts: &mut Vec<u32>,
) {
    let n_splits = (1usize << depth) - 1;
    let leaf_len = (n_splits + 1) * k;
    starts.clear();
    let Some(last) = grey.len().checked_sub(1) else {
        return;
    };
    let trees = stage.splits.len() / n_splits;
    let mut vector_trees = 0;
    #[cfg(target_arch = "x86_64")]
    if gather && leaf_len * trees < 1 << 31 && stage.splits.len() < 1 << 28 {
        // SAFETY: `gather` says AVX2 is present; the sizes fit 32-bit lanes.
        vector_trees = unsafe { leaf_starts_avx2(stage, depth, k, grey, starts) };
    }
    let _ = gather;
    for t in vector_trees..trees {
        let splits = &stage.splits[t * n_splits..(t + 1) * n_splits];
        let mut n = 0usize;
        for _ in 0..depth {
            let s = splits[n];
            let (a, b) = ((s.a as usize).min(last), (s.b as usize).min(last));
            let right = grey[a] - grey[b] <= s.threshold;
            n = 2 * n + 1 + right as usize;
        }
        let at = t * leaf_len + (n - n_splits) * k;
        prefetch(&stage.leaves, at, k);
        starts.push(at as u32);
    }
}

/// [`leaf_starts`] for the stage's trees in whole groups of eight, each level's splits,
/// features and thresholds gathered for the group's eight nodes at once; returns the
/// trees done.
///
/// # Safety
/// AVX2 must be present; `grey` must not be empty; a stage's leaf offsets and split
/// indices must fit 31 bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn leaf_starts_avx2(
    stage: &Stage,
    depth: u32,
    k: usize,
    grey: &[f32],
    starts: &mut Vec<u32>,
) -> usize {
    use std::arch::x86_64::*;
    let n_splits = (1usize << depth) - 1;
    let leaf_len = (n_splits + 1) * k;
    let groups = stage.splits.len() / n_splits / 8;
    let splits = stage.splits.as_ptr() as *const i32;
    unsafe {
        let last = _mm256_set1_epi32(grey.len() as i32 - 1);
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let one = _mm256_set1_epi32(1);
        let low = _mm256_set1_epi32(0xffff);
        // Groups walked in pairs, whose levels' gathers do not wait on each other.
        const WALKS: usize = 2;
        let pairs = groups / WALKS;
        // Each pair's splits (some 4 KB, on several cache lines a tree, and a level's
        // gathers wait for all of theirs) are asked of the cache while the pair before
        // walks: a cascade's splits (1.2 MB for the default bundle) are more than the
        // core's cache holds, and a frame's pixels go through it between cascades.
        let pair_splits = WALKS * 8 * n_splits;
        let ask = |pair: usize| {
            let first = (pair * pair_splits).min(stage.splits.len());
            let last = ((pair + 1) * pair_splits).min(stage.splits.len());
            let bytes = &stage.splits[first..last];
            let base = bytes.as_ptr() as *const i8;
            for at in (0..std::mem::size_of_val(bytes)).step_by(64) {
                // SAFETY: a prefetch only hints the cache; the address lies in `splits`.
                _mm_prefetch::<_MM_HINT_T0>(base.add(at));
            }
        };
        ask(0);
        for g in 0..pairs {
            ask(g + 1);
            // Each lane's tree's first split, and the node it is at.
            let mut first = [_mm256_setzero_si256(); WALKS];
            for (w, f) in first.iter_mut().enumerate() {
                let tree = _mm256_add_epi32(_mm256_set1_epi32((8 * (WALKS * g + w)) as i32), lanes);
                *f = _mm256_mullo_epi32(tree, _mm256_set1_epi32(n_splits as i32));
            }
            let mut n = [_mm256_setzero_si256(); WALKS];
            for _ in 0..depth {
                for (n, &first) in n.iter_mut().zip(&first) {
                    // The split's pair (a, b) and threshold, eight bytes a split.
                    let at = _mm256_add_epi32(first, *n);
                    let pair = _mm256_i32gather_epi32::<8>(splits, at);
                    let threshold = _mm256_i32gather_ps::<8>(splits.add(1) as *const f32, at);
                    let a = _mm256_min_epu32(_mm256_and_si256(pair, low), last);
                    let b = _mm256_min_epu32(_mm256_srli_epi32::<16>(pair), last);
                    let ga = _mm256_i32gather_ps::<4>(grey.as_ptr(), a);
                    let gb = _mm256_i32gather_ps::<4>(grey.as_ptr(), b);
                    // Right (all ones) where grey[a] − grey[b] ≤ threshold: n → 2n + 1 +
                    // right.
                    let right = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LE_OQ>(
                        _mm256_sub_ps(ga, gb),
                        threshold,
                    ));
                    *n = _mm256_sub_epi32(_mm256_add_epi32(_mm256_slli_epi32::<1>(*n), one), right);
                }
            }
            let mut leaf = [0i32; 8 * WALKS];
            for (w, &n) in n.iter().enumerate() {
                _mm256_storeu_si256(leaf[8 * w..].as_mut_ptr() as *mut __m256i, n);
            }
            for (lane, &n) in leaf.iter().enumerate() {
                let t = 8 * WALKS * g + lane;
                let at = t * leaf_len + (n as usize - n_splits) * k;
                prefetch(&stage.leaves, at, k);
                starts.push(at as u32);
            }
        }
        pairs * WALKS * 8
    }
}

/// Asks the cache for `leaves[at..at + k]` (its first and last line), to be read soon.
#[inline(always)]
fn prefetch(leaves: &[u16], at: usize, k: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        if at + k <= leaves.len() && k > 0 {
            let first = leaves[at..].as_ptr() as *const i8;
            let last = leaves[at + k - 1..].as_ptr() as *const i8;
            // SAFETY: a prefetch only hints the cache; both addresses lie in `leaves`.
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(first);
                _mm_prefetch::<_MM_HINT_T0>(last);
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (leaves, at, k);
}

/// Adds to `coeffs` the leaves (half-precision bits, `coeffs.len()` each) that start at
/// each of `starts` in `leaves`, in order: with F16C eight coefficients at a time where
/// `vector`, the same sums either way (each coefficient adds the same values in the same
/// order).
fn add_leaves(coeffs: &mut [f32], leaves: &[u16], starts: &[u32], vector: bool) {
    let k = coeffs.len();
    #[cfg(target_arch = "x86_64")]
    if vector {
        // SAFETY: `vector` is `cpu::f16c()`: the CPU has AVX2 and F16C.
        unsafe { add_leaves_f16c(coeffs, leaves, starts) };
        return;
    }
    let _ = vector;
    for &at in starts {
        let at = at as usize;
        let leaf = leaves.get(at..at + k).unwrap_or_default();
        for (c, &v) in coeffs.iter_mut().zip(leaf) {
            *c += super::half::value(v);
        }
    }
}

/// # Safety
/// The CPU must have AVX2 and F16C.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
unsafe fn add_leaves_f16c(coeffs: &mut [f32], leaves: &[u16], starts: &[u32]) {
    use std::arch::x86_64::*;
    let k = coeffs.len();
    let whole = k / 8 * 8;
    for &at in starts {
        let at = at as usize;
        let Some(leaf) = leaves.get(at..at + k) else {
            continue;
        };
        for (c, v) in coeffs[..whole]
            .chunks_exact_mut(8)
            .zip(leaf[..whole].chunks_exact(8))
        {
            // SAFETY: eight u16 (16 bytes) read and eight f32 read and written, in
            // bounds by the chunks' lengths.
            unsafe {
                let h = _mm_loadu_si128(v.as_ptr() as *const __m128i);
                let sum = _mm256_add_ps(_mm256_loadu_ps(c.as_ptr()), _mm256_cvtph_ps(h));
                _mm256_storeu_ps(c.as_mut_ptr(), sum);
            }
        }
    }
    if whole == k {
        return;
    }
    // The last coefficients, fewer than eight, summed over the leaves in one register:
    // eight halves read where the leaves hold them (the lanes past a leaf's end added
    // and dropped), else converted one by one.
    let mut sum = [0f32; 8];
    sum[..k - whole].copy_from_slice(&coeffs[whole..]);
    // SAFETY: eight u16 read where `get` found them, eight f32 read and written in
    // `sum`.
    unsafe {
        let mut acc = _mm256_loadu_ps(sum.as_ptr());
        for &at in starts {
            let at = at as usize;
            let Some(leaf) = leaves.get(at..at + k) else {
                continue;
            };
            let v = match leaves.get(at + whole..at + whole + 8) {
                Some(h) => _mm256_cvtph_ps(_mm_loadu_si128(h.as_ptr() as *const __m128i)),
                None => {
                    let mut v = [0f32; 8];
                    for (v, &h) in v.iter_mut().zip(&leaf[whole..]) {
                        *v = super::half::value(h);
                    }
                    _mm256_loadu_ps(v.as_ptr())
                }
            };
            acc = _mm256_add_ps(acc, v);
        }
        _mm256_storeu_ps(sum.as_mut_ptr(), acc);
    }
    coeffs[whole..].copy_from_slice(&sum[..k - whole]);
}

/// The box frame laid on the image: a similarity, after an optional flip of the frame
/// about the vertical line `x = axis / 2` (the cascade then sees the image mirrored).
#[derive(Clone, Copy, Debug)]
struct BoxFrame {
    pose: Similarity,
    flip: Option<f32>,
}

impl BoxFrame {
    fn new(pose: Similarity, flip: Option<f32>) -> BoxFrame {
        BoxFrame { pose, flip }
    }

    fn apply(&self, p: Vec2) -> Vec2 {
        match self.flip {
            Some(axis) => self.pose.apply(Vec2::new(axis - p.x, p.y)),
            None => self.pose.apply(p),
        }
    }

    fn scale(&self) -> f64 {
        self.pose.scale()
    }
}

/// One training image: its grey pyramid, the pose its detector box gives, and its
/// landmarks in image pixels.
pub struct RegressionSample<'a> {
    pub pyramid: Vec<ImageView<'a>>,
    pub pose: Similarity,
    pub truth: &'a [Vec2],
}

/// What training reports: the mean shape error (normalized units of the box frame)
/// of the training estimates after each stage.
#[derive(Clone, Debug, Serialize)]
pub struct RegressionReport {
    pub images: usize,
    pub instances: usize,
    pub coefficients: usize,
    pub variance_retained: f64,
    pub residual_per_stage: Vec<f64>,
}

/// Trains the cascade on `samples` (Kazemi & Sullivan's algorithm: greedy splits chosen
/// among random candidates by the residual sum of squares they explain, leaves the mean
/// residual scaled by the shrinkage; each candidate's threshold drawn with it or, with
/// [`Thresholds::Best`], the best for its pair). `progress` is called once per tree.
pub fn train(
    samples: &[RegressionSample],
    o: &RegressionOptions,
    progress: &(dyn Fn() + Sync),
) -> Option<(ShapeRegressor, RegressionReport)> {
    let n_img = samples.len();
    if n_img < 2 || o.depth == 0 || o.depth > 8 || o.features < 2 || o.features > 65535 {
        return None;
    }
    let l = samples[0].truth.len();
    // The truths in the box frame, their mean and PCA basis, and their coefficients.
    let boxed: Vec<Vec<Vec2>> = samples
        .iter()
        .map(|s| {
            let inv = s.pose.inverse();
            s.truth.iter().map(|&p| inv.apply(p)).collect()
        })
        .collect();
    let r = o.oversampling.max(1);
    // Each instance's move of its box frame and grey-level gain (drawn apart from the
    // other choices, so that without jitter the cascade is the one trained before).
    let jitters: Option<Vec<(Similarity, f32)>> = (!o.jitter.is_none()).then(|| {
        let average: Vec<Vec2> = (0..l)
            .map(|p| boxed.iter().map(|s| s[p]).sum::<Vec2>() / n_img as f32)
            .collect();
        let lo = average.iter().fold(f32::MAX, |m, p| m.min(p.x));
        let hi = average.iter().fold(f32::MIN, |m, p| m.max(p.x));
        let center = super::shape::centroid(&average);
        let mut rng = Rng(o.seed ^ 0x6a17_7e25_0f0c_a1e5);
        (0..n_img * r)
            .map(|_| o.jitter.draw(center, hi - lo, &mut rng))
            .collect()
    });
    // The truth of instance `q` (image `q / r`) in its box frame.
    let instance_truth = |q: usize, p: usize| match &jitters {
        Some(j) => j[q].0.inverse().apply(boxed[q / r][p]),
        None => boxed[q / r][p],
    };
    let n_rows = if jitters.is_some() { n_img * r } else { n_img };
    let rows = DMatrix::<f64>::from_fn(n_rows, 2 * l, |i, j| {
        let q = if jitters.is_some() { i } else { i * r };
        let p = instance_truth(q, j / 2);
        (if j % 2 == 0 { p.x } else { p.y }) as f64
    });
    let fit = pca(&rows, o.variance, 2 * l);
    let mean: Vec<Vec2> = fit
        .model
        .mean
        .as_slice()
        .chunks_exact(2)
        .map(|c| Vec2::new(c[0], c[1]))
        .collect();
    let basis = fit.model.basis.clone();
    let k = basis.ncols();
    let truth_coeffs: Vec<Vec<f32>> = boxed
        .iter()
        .map(|s| {
            let mut c = Vec::with_capacity(k);
            coefficients_into(&basis, &mean, |i| s[i], &mut c);
            c
        })
        .collect();
    // Each instance's truth on the basis: its image's, or its own in a moved frame.
    let jittered_coeffs: Vec<Vec<f32>> = match &jitters {
        Some(_) => (0..n_img * r)
            .into_par_iter()
            .map(|q| {
                let mut c = Vec::with_capacity(k);
                coefficients_into(&basis, &mean, |p| instance_truth(q, p), &mut c);
                c
            })
            .collect(),
        None => Vec::new(),
    };
    let instance_coeffs = |q: usize| -> &[f32] {
        if jitters.is_some() {
            &jittered_coeffs[q]
        } else {
            &truth_coeffs[q / r]
        }
    };
    let mut scales: Vec<f32> = samples.iter().map(|s| s.pose.scale() as f32).collect();
    scales.sort_by(f32::total_cmp);
    let scale = scales[scales.len() / 2];

    // Training instances, `r` an image (instance `q` of image `q / r`): residual = truth −
    // estimate in coefficients, a start the mean or another image's truth.
    let mut rng = Rng(o.seed);
    let n = n_img * r;
    let mut residual = Vec::with_capacity(n * k);
    for i in 0..n_img {
        for j in 0..r {
            let start = if j == 0 {
                None
            } else {
                let mut other = rng.below(n_img - 1);
                if other >= i {
                    other += 1;
                }
                Some(other)
            };
            residual.extend(
                instance_coeffs(i * r + j)
                    .iter()
                    .enumerate()
                    .map(|(c, t)| t - start.map_or(0.0, |o| truth_coeffs[o][c])),
            );
        }
    }
    let lo = mean.iter().fold(Vec2::splat(f32::MAX), |m, p| m.min(*p));
    let hi = mean.iter().fold(Vec2::splat(f32::MIN), |m, p| m.max(*p));
    let width = (hi.x - lo.x).max(1e-6);
    let n_splits = (1usize << o.depth) - 1;
    let n_leaves = 1usize << o.depth;
    let p = o.features;
    let mut stages = Vec::with_capacity(o.stages);
    let mut report = Vec::new();
    let mut grey = vec![0.0f32; n * p];
    // The instances each tree is grown on, drawn by image from their own random stream
    // (without subsampling the cascade is the one trained before).
    let mut subsample =
        (o.subsample < 1.0).then(|| (Rng(o.seed ^ 0x50b5_a3f1_e0d6_7c29), Vec::with_capacity(n)));
    for _ in 0..o.stages {
        // Feature points uniform over the mean shape's box, anchored at the nearest
        // landmark.
        let mut anchors = Vec::with_capacity(p);
        let mut offsets = Vec::with_capacity(p);
        let mut points = Vec::with_capacity(p);
        for _ in 0..p {
            let u = Vec2::new(
                lo.x + rng.unit() * (hi.x - lo.x),
                lo.y + rng.unit() * (hi.y - lo.y),
            );
            let (a, m) = mean
                .iter()
                .enumerate()
                .min_by(|x, y| x.1.distance_squared(u).total_cmp(&y.1.distance_squared(u)))
                .expect("the mean has points");
            anchors.push(a as u16);
            offsets.push(u - *m);
            points.push(u);
        }
        let mut stage = Stage {
            anchors,
            offsets,
            splits: Vec::with_capacity(o.trees * n_splits),
            leaves: Vec::with_capacity(o.trees * n_leaves * k),
        };
        // Everyone's grey levels at the current estimates.
        let avx2 = super::cpu::avx2();
        grey.par_chunks_mut(p)
            .zip(residual.par_chunks(k))
            .enumerate()
            .for_each_init(
                || (Vec::new(), Vec::new()),
                |(coeffs, shape), (q, (g, res))| {
                    let s = &samples[q / r];
                    coeffs.clear();
                    coeffs.extend(instance_coeffs(q).iter().zip(res).map(|(t, r)| t - r));
                    shape_from(&mean, &basis, coeffs, shape);
                    let (pose, gain) = match &jitters {
                        Some(j) => (s.pose.compose(&j[q].0), j[q].1),
                        None => (s.pose, 1.0),
                    };
                    let (oct, f) = octave(pose.scale(), scale, s.pyramid.len());
                    let frame = BoxFrame::new(pose, None);
                    read_features(&stage, &mean, shape, &frame, &s.pyramid[oct], f, avx2, g);
                    if gain != 1.0 {
                        g.iter_mut().for_each(|v| *v *= gain);
                    }
                },
            );
        for _ in 0..o.trees {
            if let Some((rng, members)) = &mut subsample {
                members.clear();
                for i in 0..n_img {
                    if rng.unit() < o.subsample {
                        members.extend((i * r..(i + 1) * r).map(|q| q as u32));
                    }
                }
            }
            let members = subsample.as_ref().map(|(_, m)| m.as_slice());
            let (splits, leaves) = fit_tree(
                &grey,
                &mut residual,
                members,
                (n, p, k),
                &points,
                width,
                o,
                &mut rng,
            );
            debug_assert_eq!(splits.len(), n_splits);
            debug_assert_eq!(leaves.len(), n_leaves * k);
            stage.splits.extend(splits);
            stage
                .leaves
                .extend(leaves.iter().map(|&v| super::half::bits(v)));
            progress();
        }
        let rms = (residual.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / n as f64).sqrt();
        report.push(rms / l as f64);
        stages.push(stage);
    }
    Some((
        ShapeRegressor {
            mean,
            basis,
            depth: o.depth,
            scale,
            images: n_img as u32,
            stages,
        },
        RegressionReport {
            images: n_img,
            instances: n,
            coefficients: k,
            variance_retained: fit.variance_retained,
            residual_per_stage: report,
        },
    ))
}

/// A random split candidate: a pair of feature points, near ones more likely, and a
/// threshold uniform in ±64 grey levels.
fn candidate(points: &[Vec2], width: f32, o: &RegressionOptions, rng: &mut Rng) -> Split {
    let lambda = (o.locality * width).max(1e-6);
    loop {
        let a = rng.below(points.len());
        let b = rng.below(points.len());
        if a == b {
            continue;
        }
        if (-points[a].distance(points[b]) / lambda).exp() > rng.unit() {
            return Split {
                a: a as u16,
                b: b as u16,
                threshold: (rng.unit() * 128.0) - 64.0,
            };
        }
    }
}

/// The pieces a level's sums are split into (at most; each at least
/// `ACCUMULATE_MIN_PIECE` instances): a fixed number, so that a bundle is the same bytes
/// on any machine, enough for a few cores; each holds its own accumulators (up to 6 MB
/// at the deepest level with best thresholds).
const ACCUMULATE_PIECES: usize = 8;
const ACCUMULATE_MIN_PIECE: usize = 2048;

/// One level of a tree being grown: what choosing its nodes' splits reads.
struct Level<'a> {
    /// N × P grey levels at the feature points.
    grey: &'a [f32],
    /// N × K residuals.
    residual: &'a [f32],
    /// Each instance's node (breadth-first index).
    node: &'a [u32],
    /// The instances the tree is grown on (in order), or `None` for all.
    members: Option<&'a [u32]>,
    /// The level's first node and its node count.
    first: usize,
    count: usize,
    /// `c` candidate splits per node, node by node.
    cands: &'a [Split],
    c: usize,
    p: usize,
    k: usize,
}

impl Level<'_> {
    /// Sums per instance, over every instance, into `width` accumulators: `add` adds
    /// instance `i`'s share (its node `nd`, residual `r`, grey levels `g`) to `acc`.
    fn accumulate(
        &self,
        width: usize,
        add: impl Fn(&mut [f32], usize, &[f32], &[f32]) + Sync,
    ) -> Vec<f32> {
        let (k, p) = (self.k, self.p);
        let n = self.members.map_or(self.node.len(), |m| m.len());
        // Fixed pieces, whatever the threads, added in order: the sums' last bits do not
        // depend on how the work was shared out.
        let pieces = ACCUMULATE_PIECES
            .min(n.div_ceil(ACCUMULATE_MIN_PIECE))
            .max(1);
        let partial: Vec<Vec<f32>> = (0..pieces)
            .into_par_iter()
            .map(|j| {
                let mut acc = vec![0.0f32; width];
                for m in j * n / pieces..(j + 1) * n / pieces {
                    let i = self.members.map_or(m, |ms| ms[m] as usize);
                    let nd = self.node[i] as usize - self.first;
                    let r = &self.residual[i * k..(i + 1) * k];
                    let g = &self.grey[i * p..(i + 1) * p];
                    add(&mut acc, nd, r, g);
                }
                acc
            })
            .collect();
        let mut partial = partial.into_iter();
        let mut total = partial.next().unwrap_or_else(|| vec![0.0f32; width]);
        for piece in partial {
            total.iter_mut().zip(&piece).for_each(|(x, y)| *x += y);
        }
        total
    }

    /// Each node's candidate, with its own threshold, that explains the most residual.
    fn splits(&self, thresholds: Thresholds) -> Vec<Split> {
        match thresholds {
            Thresholds::Random => self.random_threshold_splits(),
            Thresholds::Best => self.best_threshold_splits(),
        }
    }

    /// The candidates as drawn: per node, residual sum and count; per candidate, its
    /// left side's.
    fn random_threshold_splits(&self) -> Vec<Split> {
        let (count, c, k) = (self.count, self.c, self.k);
        let acc = self.accumulate(count * (k + 1) * (1 + c), |acc, nd, r, g| {
            let (tot, lsum) = acc.split_at_mut(count * (k + 1));
            add_to(&mut tot[nd * (k + 1)..(nd + 1) * (k + 1)], r);
            for j in 0..c {
                let s = self.cands[nd * c + j];
                if g[s.a as usize] - g[s.b as usize] > s.threshold {
                    let at = (nd * c + j) * (k + 1);
                    add_to(&mut lsum[at..at + k + 1], r);
                }
            }
        });
        let (tot, lsum) = acc.split_at(count * (k + 1));
        (0..count)
            .map(|nd| {
                let t = &tot[nd * (k + 1)..(nd + 1) * (k + 1)];
                let mut best = (f32::MIN, self.cands[nd * c]);
                for j in 0..c {
                    let at = (nd * c + j) * (k + 1);
                    let score = split_score(&lsum[at..at + k + 1], t);
                    if score > best.0 {
                        best = (score, self.cands[nd * c + j]);
                    }
                }
                best.1
            })
            .collect()
    }

    /// Each candidate pair's differences binned (`THRESHOLD_BINS` bins over ±128 grey
    /// levels, the outer ones open), and its threshold the bin boundary that explains the
    /// most residual.
    fn best_threshold_splits(&self) -> Vec<Split> {
        let (count, c, k) = (self.count, self.c, self.k);
        let bins = THRESHOLD_BINS;
        let step = 2.0 * THRESHOLD_RANGE / bins as f32;
        let acc = self.accumulate(count * c * bins * (k + 1), |acc, nd, r, g| {
            for j in 0..c {
                let s = self.cands[nd * c + j];
                let d = g[s.a as usize] - g[s.b as usize];
                let b = ((d + THRESHOLD_RANGE) / step).clamp(0.0, (bins - 1) as f32) as usize;
                let at = ((nd * c + j) * bins + b) * (k + 1);
                add_to(&mut acc[at..at + k + 1], r);
            }
        });
        let mut total = vec![0.0f32; k + 1];
        let mut left = vec![0.0f32; k + 1];
        (0..count)
            .map(|nd| {
                let mut best = (f32::MIN, self.cands[nd * c]);
                for j in 0..c {
                    let cand = &acc[(nd * c + j) * bins * (k + 1)..][..bins * (k + 1)];
                    total.fill(0.0);
                    for bin in cand.chunks_exact(k + 1) {
                        total.iter_mut().zip(bin).for_each(|(t, v)| *t += v);
                    }
                    // Left is `difference > threshold`: the bins above the boundary.
                    left.fill(0.0);
                    for b in (1..bins).rev() {
                        let bin = &cand[b * (k + 1)..(b + 1) * (k + 1)];
                        left.iter_mut().zip(bin).for_each(|(t, v)| *t += v);
                        let score = split_score(&left, &total);
                        if score > best.0 {
                            let threshold = b as f32 * step - THRESHOLD_RANGE;
                            best = (
                                score,
                                Split {
                                    threshold,
                                    ..self.cands[nd * c + j]
                                },
                            );
                        }
                    }
                }
                best.1
            })
            .collect()
    }
}

/// Best thresholds are looked for among bin boundaries `2 · THRESHOLD_RANGE /
/// THRESHOLD_BINS` (4) grey levels apart.
const THRESHOLD_BINS: usize = 64;
const THRESHOLD_RANGE: f32 = 128.0;

/// Adds a residual to a sum whose last entry counts.
fn add_to(sum: &mut [f32], r: &[f32]) {
    let (s, count) = sum.split_at_mut(r.len());
    s.iter_mut().zip(r).for_each(|(t, v)| *t += v);
    count[0] += 1.0;
}

/// What a split explains of a node's residual (its sum of squares less the two sides'):
/// `|L|²/n_L + |T − L|²/n_R`, the sums `left` and `total` with their counts last.
fn split_score(left: &[f32], total: &[f32]) -> f32 {
    let k = left.len() - 1;
    let (nl, nr) = (left[k], total[k] - left[k]);
    let mut score = 0.0;
    if nl > 0.0 {
        score += left[..k].iter().map(|v| v * v).sum::<f32>() / nl;
    }
    if nr > 0.0 {
        score += left[..k]
            .iter()
            .zip(&total[..k])
            .map(|(a, b)| (b - a) * (b - a))
            .sum::<f32>()
            / nr;
    }
    score
}

/// Grows one tree on the residuals (N × K) from the grey levels (N × P), level by level,
/// on the instances `members` (all of them for `None`), subtracts its leaves from every
/// instance's residual, and returns its splits and leaves.
#[allow(clippy::too_many_arguments)]
fn fit_tree(
    grey: &[f32],
    residual: &mut [f32],
    members: Option<&[u32]>,
    (n, p, k): (usize, usize, usize),
    points: &[Vec2],
    width: f32,
    o: &RegressionOptions,
    rng: &mut Rng,
) -> (Vec<Split>, Vec<f32>) {
    let c = o.candidates.max(1);
    let mut node = vec![0u32; n];
    let mut splits = Vec::with_capacity((1 << o.depth) - 1);
    for level in 0..o.depth {
        let first = (1usize << level) - 1;
        let count = 1usize << level;
        let cands: Vec<Split> = (0..count * c)
            .map(|_| candidate(points, width, o, rng))
            .collect();
        let chosen = Level {
            grey,
            residual,
            node: &node,
            members,
            first,
            count,
            cands: &cands,
            c,
            p,
            k,
        }
        .splits(o.thresholds);
        node.par_iter_mut().enumerate().for_each(|(i, nd)| {
            let s = chosen[*nd as usize - first];
            let g = &grey[i * p..(i + 1) * p];
            *nd = if g[s.a as usize] - g[s.b as usize] > s.threshold {
                2 * *nd + 1
            } else {
                2 * *nd + 2
            };
        });
        splits.extend(chosen);
    }
    let n_leaves = 1usize << o.depth;
    let first_leaf = splits.len();
    let mut leaves = vec![0.0f32; n_leaves * k];
    let mut counts = vec![0.0f32; n_leaves];
    let grown = members.map_or(n, |m| m.len());
    for m in 0..grown {
        let i = members.map_or(m, |ms| ms[m] as usize);
        let leaf = node[i] as usize - first_leaf;
        counts[leaf] += 1.0;
        for (t, v) in leaves[leaf * k..(leaf + 1) * k]
            .iter_mut()
            .zip(&residual[i * k..(i + 1) * k])
        {
            *t += v;
        }
    }
    // Leaves are stored at half precision: the residuals move by what will be stored.
    for (leaf, &cnt) in counts.iter().enumerate() {
        let scale = if cnt > 0.0 { o.shrinkage / cnt } else { 0.0 };
        leaves[leaf * k..(leaf + 1) * k]
            .iter_mut()
            .for_each(|v| *v = super::half::round(*v * scale));
    }
    residual
        .par_chunks_mut(k)
        .zip(node.par_iter())
        .for_each(|(r, &nd)| {
            let leaf = nd as usize - first_leaf;
            for (x, v) in r.iter_mut().zip(&leaves[leaf * k..(leaf + 1) * k]) {
                *x -= v;
            }
        });
    (splits, leaves)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A best threshold finds a step in the residual that no drawn threshold hits: the
    /// residual is +1 where the pair's difference is above 32 grey levels, −1 below; the
    /// drawn thresholds (−50, 10, 60) split it impurely, the best one cleanly.
    #[test]
    fn a_best_threshold_splits_where_the_residual_steps() {
        let mut rng = Rng(3);
        let n = 500;
        let mut grey = Vec::with_capacity(2 * n);
        let mut residual = Vec::with_capacity(n);
        for _ in 0..n {
            // Differences in ±100, none within half a grey level of the step.
            let mut d = rng.unit() * 200.0 - 100.0;
            if (d - 32.0).abs() < 0.5 {
                d += 1.0;
            }
            let base = 60.0 + rng.unit() * 100.0;
            grey.extend([base + d, base]);
            residual.push(if d > 32.0 { 1.0 } else { -1.0 });
        }
        let cands: Vec<Split> = [-50.0, 10.0, 60.0]
            .into_iter()
            .map(|threshold| Split {
                a: 0,
                b: 1,
                threshold,
            })
            .collect();
        let node = vec![0u32; n];
        let level = Level {
            grey: &grey,
            residual: &residual,
            node: &node,
            members: None,
            first: 0,
            count: 1,
            cands: &cands,
            c: cands.len(),
            p: 2,
            k: 1,
        };
        let purity = |s: Split| {
            // The share of instances on the side of their sign's majority.
            let (mut left, mut right) = ([0usize; 2], [0usize; 2]);
            for (i, r) in residual.iter().enumerate() {
                let d = grey[2 * i + s.a as usize] - grey[2 * i + s.b as usize];
                let side = if d > s.threshold {
                    &mut left
                } else {
                    &mut right
                };
                side[usize::from(*r > 0.0)] += 1;
            }
            (left[0].max(left[1]) + right[0].max(right[1])) as f64 / n as f64
        };
        let drawn = level.splits(Thresholds::Random)[0];
        let best = level.splits(Thresholds::Best)[0];
        assert_eq!(best.threshold, 32.0, "{best:?}");
        assert_eq!(purity(best), 1.0);
        assert!(purity(drawn) < 0.95, "{drawn:?}: {}", purity(drawn));
        // The pair the other way round: the same step, mirrored.
        let swapped: Vec<Split> = cands.iter().map(|s| Split { a: 1, b: 0, ..*s }).collect();
        let best = Level {
            cands: &swapped,
            ..level
        }
        .splits(Thresholds::Best)[0];
        assert_eq!(best.threshold, -32.0, "{best:?}");
        assert_eq!(purity(best), 1.0);
    }

    /// A tree grown on some of the instances fits its leaves to theirs alone and moves
    /// every instance by them: the members' residuals +1, the others' −1 (over all of
    /// them a leaf's mean would be near 0), one level, shrinkage 1.
    #[test]
    fn a_subsampled_tree_fits_its_members_and_moves_everyone() {
        let (n, p, k) = (400, 2, 1);
        let mut rng = Rng(5);
        let grey: Vec<f32> = (0..n * p).map(|_| rng.unit() * 255.0).collect();
        let mut residual: Vec<f32> = (0..n)
            .map(|i| if i % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        let members: Vec<u32> = (0..n as u32).step_by(2).collect();
        let o = RegressionOptions {
            depth: 1,
            candidates: 4,
            shrinkage: 1.0,
            ..RegressionOptions::default()
        };
        let points = [Vec2::ZERO, Vec2::new(1.0, 0.0)];
        let (_, leaves) = fit_tree(
            &grey,
            &mut residual,
            Some(&members),
            (n, p, k),
            &points,
            1.0,
            &o,
            &mut rng,
        );
        assert_eq!(leaves, [1.0, 1.0]);
        for (i, r) in residual.iter().enumerate() {
            assert_eq!(*r, if i % 2 == 0 { 0.0 } else { -2.0 }, "instance {i}");
        }
    }

    /// A level's sums are the same bits on one thread and on three: the split scores
    /// compare them, and a near tie must not fall with the threads' timing (a bundle
    /// built twice is the same bundle).
    #[test]
    fn a_level_sums_the_same_on_any_number_of_threads() {
        let mut rng = Rng(13);
        let (n, p, k, count) = (20_000usize, 6usize, 9usize, 4usize);
        let grey: Vec<f32> = (0..n * p).map(|_| rng.unit() * 255.0).collect();
        // Residuals of mixed magnitudes, whose sums depend on the order of the additions.
        let residual: Vec<f32> = (0..n * k)
            .map(|_| (rng.unit() - 0.5) * 10f32.powi(rng.below(5) as i32 - 2))
            .collect();
        let node: Vec<u32> = (0..n).map(|_| 3 + rng.below(count) as u32).collect();
        let cands: Vec<Split> = (0..count * 3)
            .map(|_| {
                candidate(
                    &[Vec2::ZERO, Vec2::X, Vec2::Y, Vec2::ONE],
                    1.0,
                    &RegressionOptions::default(),
                    &mut rng,
                )
            })
            .collect();
        let level = Level {
            grey: &grey,
            residual: &residual,
            node: &node,
            members: None,
            first: 3,
            count,
            cands: &cands,
            c: 3,
            p,
            k,
        };
        let sums = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            pool.install(|| {
                let sums = level.accumulate(count * k, |acc, nd, r, _| {
                    add_to(&mut acc[nd * k..(nd + 1) * k], &r[..k - 1]);
                });
                let splits = level.splits(Thresholds::Best);
                (sums.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), splits)
            })
        };
        let (one, splits_one) = sums(1);
        for threads in [2, 3] {
            let (many, splits_many) = sums(threads);
            assert_eq!(one, many, "{threads} threads");
            assert_eq!(splits_one, splits_many, "{threads} threads");
        }
    }

    /// The vector sum of the leaves is the portable one, bit for bit (`cpu::loops` says
    /// whether this machine compared them).
    #[test]
    fn leaves_add_up_the_same_with_and_without_f16c() {
        let mut rng = Rng(7);
        for k in [1usize, 7, 8, 9, 37, 40] {
            let leaves: Vec<u16> = (0..64 * k)
                .map(|_| crate::engine::half::bits((rng.unit() - 0.5) * 0.01))
                .collect();
            let starts: Vec<u32> = (0..500).map(|_| (rng.below(64) * k) as u32).collect();
            let mut portable = vec![0.25f32; k];
            add_leaves(&mut portable, &leaves, &starts, false);
            let mut vector = vec![0.25f32; k];
            add_leaves(&mut vector, &leaves, &starts, crate::engine::cpu::f16c());
            eprintln!("{}", crate::engine::cpu::loops());
            assert_eq!(
                portable.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                vector.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "k = {k}"
            );
            // And the sum is the leaves' values added in order.
            let mut want = 0.25f32;
            for &at in &starts {
                want += crate::engine::half::value(leaves[at as usize]);
            }
            assert_eq!(portable[0], want);
        }
    }

    /// The trees traversed eight at a time reach the leaves the one-by-one traversal
    /// reaches (where the machine gathers; `cpu::loops` says whether it compared them),
    /// ties at the thresholds included, for groups of eight and a rest.
    #[test]
    fn the_vector_traversal_reaches_the_same_leaves() {
        let mut rng = Rng(11);
        for (depth, trees, features) in [(5u32, 500usize, 400usize), (3, 13, 9), (1, 8, 2)] {
            let n_splits = (1usize << depth) - 1;
            let k = 5;
            let grey: Vec<f32> = (0..features).map(|_| rng.unit().round() * 0.5).collect();
            let splits = (0..trees * n_splits)
                .map(|_| Split {
                    a: rng.below(features) as u16,
                    b: rng.below(features) as u16,
                    // Some thresholds tie with a difference of the grey levels.
                    threshold: [-0.5, 0.0, 0.5, rng.unit() - 0.5][rng.below(4)],
                })
                .collect();
            let stage = Stage {
                anchors: vec![0; features],
                offsets: vec![Vec2::ZERO; features],
                splits,
                leaves: vec![0; trees * (n_splits + 1) * k],
            };
            let (mut one, mut eight) = (Vec::new(), Vec::new());
            leaf_starts(&stage, depth, k, &grey, false, &mut one);
            leaf_starts(
                &stage,
                depth,
                k,
                &grey,
                crate::engine::cpu::avx2(),
                &mut eight,
            );
            eprintln!("{}", crate::engine::cpu::loops());
            assert_eq!(one.len(), trees);
            assert_eq!(one, eight, "depth {depth}, {trees} trees");
            // Every start is a leaf of its own tree.
            let leaf_len = (n_splits + 1) * k;
            for (t, &at) in one.iter().enumerate() {
                let at = at as usize;
                assert!(at >= t * leaf_len && at < (t + 1) * leaf_len && at % k == 0);
            }
        }
    }

    /// The nearest output keeps what the basis spans of a truth's offset from the mean and
    /// drops the rest, in the box's frame: a truth the cascade can give comes back as it
    /// is; one moved off the basis comes back without that move.
    #[test]
    fn the_nearest_output_is_the_truth_projected_onto_the_basis() {
        let mean = vec![
            Vec2::new(-1.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.0, 1.0),
        ];
        // One mode: the first two points apart (x), the third still.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let basis = DMatrix::from_column_slice(6, 1, &[-h, 0.0, h, 0.0, 0.0, 0.0]);
        let r = ShapeRegressor {
            mean: mean.clone(),
            basis,
            depth: 1,
            scale: 1.0,
            images: 1,
            stages: Vec::new(),
        };
        let pose = Similarity::new(40.0, 0.3, 100.0, 50.0);
        let on_basis: Vec<Vec2> = [(-1.5, 0.0), (1.5, 0.0), (0.0, 1.0)]
            .map(|(x, y)| pose.apply(Vec2::new(x, y)))
            .to_vec();
        for (got, want) in r.nearest_output(&pose, &on_basis).iter().zip(&on_basis) {
            assert!(got.distance(*want) < 1e-3, "{got} against {want}");
        }
        // The third point moved down: off the basis, so back at the mean's place.
        let mut off = on_basis.clone();
        off[2] = pose.apply(Vec2::new(0.0, 1.25));
        let nearest = r.nearest_output(&pose, &off);
        assert!(nearest[2].distance(pose.apply(mean[2])) < 1e-3);
        assert!(nearest[0].distance(on_basis[0]) < 1e-3);
    }

    /// The features read eight at a time are the ones read one by one, bit for bit, with
    /// the box frame flipped or not, points inside and outside the octave, and a rest
    /// of fewer than eight.
    #[test]
    fn features_read_eight_at_a_time_are_the_ones_read_one_by_one() {
        let mut rng = Rng(5);
        let (w, h) = (97usize, 61usize);
        let data: Vec<u8> = (0..w * h).map(|_| rng.below(256) as u8).collect();
        let view = ImageView::new(&data, w, h, w, 1).expect("view");
        let mean: Vec<Vec2> = (0..68)
            .map(|_| Vec2::new(rng.unit() - 0.5, rng.unit() - 0.5))
            .collect();
        let shape: Vec<Vec2> = mean
            .iter()
            .map(|p| *p * 1.1 + Vec2::new(rng.unit() * 0.05, rng.unit() * 0.05))
            .collect();
        let features = 203;
        let stage = Stage {
            anchors: (0..features).map(|_| rng.below(68) as u16).collect(),
            offsets: (0..features)
                .map(|_| Vec2::new(rng.unit() - 0.5, rng.unit() - 0.5) * 0.6)
                .collect(),
            splits: Vec::new(),
            leaves: Vec::new(),
        };
        for flip in [None, Some(0.1)] {
            // Some points fall outside the octave: the border's values.
            let frame = BoxFrame::new(Similarity::new(90.0, 0.2, 50.0, 30.0), flip);
            let (mut one, mut eight) = (vec![0.0; features], vec![0.0; features]);
            read_features(&stage, &mean, &shape, &frame, &view, 0.5, false, &mut one);
            let vector = crate::engine::cpu::avx2();
            read_features(
                &stage, &mean, &shape, &frame, &view, 0.5, vector, &mut eight,
            );
            eprintln!("{}", crate::engine::cpu::loops());
            let bits = |v: &[f32]| v.iter().map(|g| g.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&one), bits(&eight), "flip {flip:?}");
            assert!(one.iter().any(|&g| g > 0.0) && one.iter().any(|&g| g != one[0]));
        }
    }
}
