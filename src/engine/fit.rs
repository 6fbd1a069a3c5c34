//! Project-out inverse compositional AAM fitting (Matthews & Baker 2004; the paper's
//! eq. 5) with the similarity global warp `N(W(x; p); q)`.
//!
//! Per model and pyramid level, at load time: the steepest-descent images of the template
//! `A0` for the four similarity and m shape parameters, with the appearance subspace and a
//! gain/bias lighting term projected out, and the inverse Gauss–Newton Hessian. Per
//! iteration: warp the image into the reference frame, take the error against `A0`, solve
//! for `Δ = (Δq, Δp)`, and compose the inverse update into the current warp through the
//! mesh (each vertex of `W(s0; −Δ)` mapped by the current piecewise affine warp, averaged
//! over its triangles); the composed shape is then split back into a similarity and
//! shape parameters, which are kept within ±3 standard deviations.

use glam::Vec2;
use nalgebra::{DMatrix, DVector};

use super::image::{ImageView, octave_for_ratio};
use super::mesh::Mesh;
use super::model::{Aam, AppearanceLevel, level_scale};
use super::pca::extend_orthonormal;
use super::shape::Similarity;
use super::warp::frame::ReferenceFrame;
use super::warp::sampling::TriangleRuns;

/// Precomputed fitting data of one pyramid level.
#[derive(Clone, Debug)]
pub struct FitLevel {
    /// The level's frame, pixels in the bundle's order.
    pub frame: ReferenceFrame,
    /// The frame's pixels grouped by triangle: the order of every per-pixel vector below.
    runs: TriangleRuns,
    /// `A0`, grey levels in [0, 1].
    template: Vec<f32>,
    /// P × n steepest-descent images, projected out.
    sd: Columns16,
    /// n × n inverse Hessian.
    hessian_inv: DMatrix<f32>,
    /// P × k orthonormal: appearance eigen-textures, `A0` (gain) and a constant (bias).
    projector: Columns16,
    /// Frame pixels per normalized unit.
    scale: f32,
    /// Centroid size of the frame's shape, against which a face's size picks the octave.
    shape_size: f32,
    /// MAP prior weight per shape parameter.
    prior: Vec<f32>,
    /// P × 4 steepest-descent images of the similarity, lighting projected out, and
    /// their inverse Hessian, for the pose phase.
    sd_pose: Columns16,
    hessian_pose_inv: DMatrix<f32>,
}

/// An AAM ready to fit.
#[derive(Clone, Debug)]
pub struct Fitter {
    pub mesh: Mesh,
    /// `S0` in the normalized frame.
    pub mean: Vec<Vec2>,
    /// 2L × m eigen-shapes.
    basis: DMatrix<f32>,
    /// ±3 standard deviations per eigen-shape.
    limits: Vec<f32>,
    /// 2L × (4 + m): similarity then shape eigen-shapes.
    joint: DMatrix<f32>,
    /// Triangles around each vertex.
    vertex_triangles: Vec<Vec<u32>>,
    pub levels: Vec<FitLevel>,
}

/// Options of one fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitOptions {
    /// Iterations at most, per level.
    pub max_iterations: u32,
    /// Iterations at most at the finest level, where they cost most (`None`:
    /// `max_iterations`).
    pub finest_iterations: Option<u32>,
    /// Stop a level when the largest vertex update is below this many frame pixels.
    pub tolerance: f32,
    /// Iterations at the first level that update the similarity only.
    pub pose_iterations: u32,
    /// The level to start at (`None`: the coarsest).
    pub first_level: Option<usize>,
    /// Score every iterate of the finest level and keep the best; otherwise only the
    /// start and the last iterate are scored (cheaper: tracking).
    pub score_iterations: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            max_iterations: 20,
            finest_iterations: None,
            tolerance: 0.02,
            pose_iterations: 5,
            first_level: None,
            score_iterations: true,
        }
    }
}

/// The result of a fit.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Fit {
    /// The fitted shape in image pixels.
    pub shape: Vec<Vec2>,
    /// Shape parameters `p`.
    pub params: Vec<f32>,
    /// The global similarity `N(·; q)` from the normalized frame to the image.
    pub pose: Similarity,
    /// RMS of the error left after projecting out appearance and lighting, over the
    /// standard deviation of the warped texture: 0 is a perfect fit, 1 explains nothing
    /// (and a texture without contrast, which no face has, is 1).
    pub residual: f32,
    pub iterations: u32,
    pub converged: bool,
}

/// Buffers reused from fit to fit, so that a fit allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct FitWorkspace {
    warped: Vec<f32>,
    error: Vec<f32>,
    shape: Vec<Vec2>,
    composed: Vec<Vec2>,
    best: Vec<f32>,
    delta: Vec<f32>,
    b: Vec<f32>,
    coeffs: Vec<f32>,
    params: Vec<f32>,
    /// Each mesh triangle's corners on the current shape, in the octave's pixels.
    corners: Vec<[Vec2; 3]>,
}

/// Whether `pose` is still near `start`: within half to twice its scale, its center
/// moved by at most half the start's centroid size (the mean shape has unit centroid
/// size, so that is `0.5 · scale`, about one and a half face widths). A fit that leaves
/// this has run off the face, onto background the appearance model can also explain,
/// and is not a candidate.
fn within(start: &Similarity, pose: &Similarity) -> bool {
    let r = pose.scale() / start.scale().max(1e-12);
    let moved = (pose.tx - start.tx).hypot(pose.ty - start.ty);
    (0.5..=2.0).contains(&r) && moved <= 0.5 * start.scale()
}

/// `a · b` with 32 running sums, so that the compiler can vectorize it; where the
/// machine has AVX2, the same loop compiled for it (the same sums in the same order, so
/// the same value).
#[inline]
fn dot<T: Copy + Into<f32>>(a: &[T], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if crate::engine::cpu::avx2() {
        // SAFETY: AVX2 is present (`cpu::avx2` asks the CPU).
        return unsafe { dot_avx2(a, b) };
    }
    dot_lanes(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_avx2<T: Copy + Into<f32>>(a: &[T], b: &[f32]) -> f32 {
    dot_lanes(a, b)
}

#[inline(always)]
fn dot_lanes<T: Copy + Into<f32>>(a: &[T], b: &[f32]) -> f32 {
    const LANES: usize = 32;
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, y)| x.into() * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..LANES {
            acc[k] += x[k].into() * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Columns stored at 16 bits, one scale per column: the fit reads every column of the
/// projector and of the steepest-descent images once or twice a tracked frame, and at
/// half the bytes of `f32` a large model's stay in cache (an entry's rounding is below
/// 2⁻¹⁶ of the column's largest).
#[derive(Clone, Debug)]
struct Columns16 {
    rows: usize,
    data: Vec<i16>,
    scale: Vec<f32>,
}

impl Columns16 {
    fn new(m: &DMatrix<f32>) -> Columns16 {
        let rows = m.nrows();
        let mut data = vec![0i16; m.len()];
        let mut scale = Vec::with_capacity(m.ncols());
        // (Slices and lane-wise maxima, so that both loops vectorize: the matrices
        // are a few million entries, made for each fitter at start-up.)
        for (c, out) in m
            .as_slice()
            .chunks_exact(rows.max(1))
            .zip(data.chunks_exact_mut(rows.max(1)))
        {
            let mut lanes = [0.0f32; 8];
            let chunks = c.chunks_exact(8);
            let tail = chunks
                .remainder()
                .iter()
                .fold(0.0f32, |a, v| a.max(v.abs()));
            for x in chunks {
                for k in 0..8 {
                    let v = x[k].abs();
                    lanes[k] = if v > lanes[k] { v } else { lanes[k] };
                }
            }
            let max = lanes.iter().fold(tail, |a, &v| a.max(v));
            let s = if max > 0.0 {
                max / i16::MAX as f32
            } else {
                1.0
            };
            // Rounded to nearest (ties to even) by adding and taking away 1.5 · 2²³,
            // exact below 2²²: `round` is a libm call a value where the target has no
            // rounding instruction.
            const ROUND: f32 = 12_582_912.0;
            let inv = 1.0 / s;
            for (o, v) in out.iter_mut().zip(c) {
                *o = ((v * inv + ROUND) - ROUND) as i16;
            }
            scale.push(s);
        }
        // (A matrix without rows has no chunks: its columns are scaled by one.)
        scale.resize(m.ncols(), 1.0);
        Columns16 { rows, data, scale }
    }

    fn ncols(&self) -> usize {
        self.scale.len()
    }

    /// Column `j` · `v`.
    fn dot(&self, j: usize, v: &[f32]) -> f32 {
        dot(&self.data[j * self.rows..(j + 1) * self.rows], v) * self.scale[j]
    }
}

/// `Σ a` with eight running sums, so that the compiler can vectorize it.
#[inline]
fn sum(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let tail: f32 = ca.remainder().iter().sum();
    for x in ca {
        for k in 0..8 {
            acc[k] += x[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Pixel-noise variance `σ²` (grey levels in [0, 1]) of the MAP prior on the shape
/// parameters; tuned on the recovery test of rendered faces (`tests/fitting.rs`).
const PRIOR_NOISE: f32 = 0.1;

/// A warped texture with a smaller variance (on the 0..1 scale: a standard deviation of
/// 1.5 grey levels) has no face in it.
const MIN_TEXTURE_VARIANCE: f32 = (1.5 / 255.0) * (1.5 / 255.0);

/// MAP prior on the shape parameters, Gaussian with the eigenvalues as variances: the
/// weight `σ² / λ_j` that joins the Gauss–Newton Hessian per parameter.
fn prior_weights(eigenvalues: &[f32]) -> Vec<f32> {
    eigenvalues
        .iter()
        .map(|e| PRIOR_NOISE / e.max(1e-12))
        .collect()
}

/// The template's gradient at each frame pixel: central differences where both
/// neighbours lie inside the mesh, one-sided at its border.
fn template_gradient(frame: &ReferenceFrame, template: &[f32]) -> Vec<[f32; 2]> {
    let (w, h) = (frame.width, frame.height);
    let mut grid = vec![f32::NAN; w * h];
    for (px, v) in frame.pixels.iter().zip(template) {
        grid[px.y as usize * w + px.x as usize] = *v;
    }
    let at = |x: i64, y: i64| -> Option<f32> {
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            return None;
        }
        let v = grid[y as usize * w + x as usize];
        (!v.is_nan()).then_some(v)
    };
    let diff = |prev: Option<f32>, here: f32, next: Option<f32>| match (prev, next) {
        (Some(a), Some(b)) => 0.5 * (b - a),
        (None, Some(b)) => b - here,
        (Some(a), None) => here - a,
        (None, None) => 0.0,
    };
    frame
        .pixels
        .iter()
        .zip(template)
        .map(|(px, &v)| {
            let (x, y) = (px.x as i64, px.y as i64);
            [
                diff(at(x - 1, y), v, at(x + 1, y)),
                diff(at(x, y - 1), v, at(x, y + 1)),
            ]
        })
        .collect()
}

impl FitLevel {
    fn new(
        level: &AppearanceLevel,
        mesh: &Mesh,
        joint: &DMatrix<f32>,
        eigenvalues: &[f32],
        scale: f32,
    ) -> FitLevel {
        // Every per-pixel vector in the triangle order that the warp samples in.
        let (runs, order) = TriangleRuns::new(&level.frame);
        let frame = ReferenceFrame {
            pixels: order.iter().map(|&i| level.frame.pixels[i]).collect(),
            ..level.frame.clone()
        };
        let template: Vec<f32> = order.iter().map(|&i| level.model.mean[i]).collect();
        let grad = template_gradient(&frame, &template);
        let n = joint.ncols();
        let p = frame.len();
        // Steepest descent: ∇A0 · ∂W/∂Δ, with ∂W/∂Δ the barycentric blend of the
        // vertices' joint eigen-shape displacements (frame pixels per unit).
        let mut sd = DMatrix::<f32>::zeros(p, n);
        for (i, px) in frame.pixels.iter().enumerate() {
            let tri = mesh.triangles[px.triangle as usize];
            for j in 0..n {
                let mut dx = 0.0;
                let mut dy = 0.0;
                for (k, &v) in tri.iter().enumerate() {
                    dx += px.weights[k] * joint[(2 * v as usize, j)];
                    dy += px.weights[k] * joint[(2 * v as usize + 1, j)];
                }
                sd[(i, j)] = (grad[i][0] * dx + grad[i][1] * dy) * scale;
            }
        }
        // The texture's eigen-vectors (in the frame's pixel order), then lighting: gain
        // (the template) and bias (a constant), orthonormalized against them.
        let basis = DMatrix::from_fn(p, level.model.basis.ncols(), |i, j| {
            level.model.basis[(order[i], j)] as f64
        });
        let lighting = [
            DVector::from_iterator(p, template.iter().map(|v| *v as f64)),
            DVector::from_element(p, 1.0),
        ];
        let projector = extend_orthonormal(&basis, &lighting).map(|v| v as f32);
        // The pose phase projects out lighting only (gain and bias: the last two columns).
        let lighting = projector.columns(projector.ncols() - 2, 2).into_owned();
        let sd_pose = sd.columns(0, 4).into_owned();
        let sd_pose = &sd_pose - &lighting * lighting.tr_mul(&sd_pose);
        let hessian_pose_inv = sd_pose
            .map(|v| v as f64)
            .tr_mul(&sd_pose.map(|v| v as f64))
            .try_inverse()
            .unwrap_or_else(|| DMatrix::zeros(4, 4))
            .map(|v| v as f32);
        // (Transposed products: the product kernel, four times faster than `tr_mul`'s
        // dot per entry on these tall matrices.)
        let sd = &sd - &projector * (projector.transpose() * &sd);
        let sd64 = sd.map(|v| v as f64);
        let mut h = sd64.transpose() * &sd64;
        let prior = prior_weights(eigenvalues);
        for (j, w) in prior.iter().enumerate() {
            h[(4 + j, 4 + j)] += *w as f64;
        }
        let hessian_inv = h
            .clone()
            .try_inverse()
            .or_else(|| (h + DMatrix::identity(n, n) * 1e-6).try_inverse())
            .unwrap_or_else(|| DMatrix::zeros(n, n))
            .map(|v| v as f32);
        FitLevel {
            shape_size: super::shape::centroid_size(&frame.shape) as f32,
            sd_pose: Columns16::new(&sd_pose),
            hessian_pose_inv,
            prior,
            frame: level.frame.clone(),
            runs,
            template,
            sd: Columns16::new(&sd),
            hessian_inv,
            projector: Columns16::new(&projector),
            scale,
        }
    }
}

impl Fitter {
    /// Precomputes everything a fit needs for `aam`.
    pub fn new(aam: &Aam, mesh: &Mesh, frame_scale: f32) -> Fitter {
        let pdm = &aam.shape.pdm;
        let l2 = pdm.dim();
        let m = pdm.n_components();
        let joint = DMatrix::from_fn(l2, 4 + m, |i, j| {
            if j < 4 {
                aam.shape.similarity[(i, j)]
            } else {
                pdm.basis[(i, j - 4)]
            }
        });
        let levels = aam
            .levels
            .iter()
            .enumerate()
            .map(|(l, level)| {
                FitLevel::new(
                    level,
                    mesh,
                    &joint,
                    &pdm.eigenvalues,
                    level_scale(frame_scale, l),
                )
            })
            .collect();
        let mut vertex_triangles = vec![Vec::new(); l2 / 2];
        for (t, tri) in mesh.triangles.iter().enumerate() {
            for &v in tri {
                vertex_triangles[v as usize].push(t as u32);
            }
        }
        Fitter {
            mesh: mesh.clone(),
            mean: pdm
                .mean
                .as_slice()
                .chunks_exact(2)
                .map(|c| Vec2::new(c[0], c[1]))
                .collect(),
            basis: pdm.basis.clone(),
            limits: pdm
                .eigenvalues
                .iter()
                .map(|e| 3.0 * e.max(0.0).sqrt())
                .collect(),
            joint,
            vertex_triangles,
            levels,
        }
    }

    pub fn n_params(&self) -> usize {
        self.basis.ncols()
    }

    /// The model shape `N(S0 + S p; q)` in image pixels, written into `out`.
    pub fn shape_instance(&self, pose: &Similarity, params: &[f32], out: &mut Vec<Vec2>) {
        out.clear();
        for (i, m) in self.mean.iter().enumerate() {
            let mut p = *m;
            for (j, &c) in params.iter().enumerate() {
                p.x += self.basis[(2 * i, j)] * c;
                p.y += self.basis[(2 * i + 1, j)] * c;
            }
            out.push(pose.apply(p));
        }
    }

    /// Splits an image shape into the closest similarity and plausible parameters.
    pub fn project(&self, shape: &[Vec2], params: &mut Vec<f32>) -> Similarity {
        let pose = Similarity::align(&self.mean, shape);
        let inv = pose.inverse();
        params.clear();
        params.resize(self.basis.ncols(), 0.0);
        for (i, (s, m)) in shape.iter().zip(&self.mean).enumerate() {
            let d = inv.apply(*s) - *m;
            for (j, p) in params.iter_mut().enumerate() {
                *p += self.basis[(2 * i, j)] * d.x + self.basis[(2 * i + 1, j)] * d.y;
            }
        }
        for (p, lim) in params.iter_mut().zip(&self.limits) {
            *p = p.clamp(-lim, *lim);
        }
        pose
    }

    /// Fits from an initial pose and parameters (e.g. the last frame's), coarse to fine.
    /// `pyramid[o]` is the image at 1/2^o of its size (octave 0 the image itself); the
    /// octave sampled at each level is the one that matches the face to the frame, as in
    /// training.
    pub fn fit(
        &self,
        pyramid: &[ImageView],
        pose: Similarity,
        params: &[f32],
        options: &FitOptions,
        ws: &mut FitWorkspace,
    ) -> Fit {
        let mut out = Fit::default();
        self.fit_into(pyramid, pose, params, options, ws, &mut out);
        out
    }

    /// As [`Fitter::fit`], writing into `out` and reusing its buffers: after the first
    /// call with the same workspace and output, a fit allocates nothing.
    pub fn fit_into(
        &self,
        pyramid: &[ImageView],
        pose: Similarity,
        params: &[f32],
        options: &FitOptions,
        ws: &mut FitWorkspace,
        out: &mut Fit,
    ) {
        let mut pose = pose;
        ws.params.clear();
        ws.params.extend_from_slice(params);
        ws.params.resize(self.n_params(), 0.0);
        let mut best_residual = f32::INFINITY;
        let start_pose = pose;
        let mut best_pose = pose;
        let mut iterations = 0;
        let mut converged = false;
        ws.best.clear();
        let coarsest = self.levels.len().saturating_sub(1);
        let first = options.first_level.unwrap_or(coarsest).min(coarsest);
        // The start is a candidate too, scored at the finest level: a fit never ends
        // with a worse residual than where it began.
        if first > 0
            && let Some(level) = self.levels.first()
        {
            let params = std::mem::take(&mut ws.params);
            self.shape_instance(&pose, &params, &mut ws.shape);
            best_residual = self.warp_and_error(level, pyramid, ws, true);
            best_pose = pose;
            ws.best.clear();
            ws.best.extend_from_slice(&params);
            ws.params = params;
        }
        for (l, level) in self.levels.iter().enumerate().take(first + 1).rev() {
            converged = false;
            let cap = match (l, options.finest_iterations) {
                (0, Some(n)) => n,
                _ => options.max_iterations,
            };
            for it in 0..cap {
                // The pose first: at the first level the first iterations move only the
                // similarity, which converges from much further away than the full warp.
                let similarity_only = l == first && it < options.pose_iterations;
                iterations += 1;
                let mut params = std::mem::take(&mut ws.params);
                self.shape_instance(&pose, &params, &mut ws.shape);
                // Residuals of different levels do not compare: the best iterate is
                // chosen at the finest level.
                let residual =
                    self.warp_and_error(level, pyramid, ws, l == 0 && options.score_iterations);
                if l == 0 && residual < best_residual && within(&start_pose, &pose) {
                    best_residual = residual;
                    best_pose = pose;
                    ws.best.clear();
                    ws.best.extend_from_slice(&params);
                }
                let step = self.update(level, &params, similarity_only, ws);
                pose = self.project(&ws.composed, &mut params);
                ws.params = params;
                if step < options.tolerance && !similarity_only {
                    converged = true;
                    break;
                }
            }
        }
        // The last update, scored.
        let mut params = std::mem::take(&mut ws.params);
        self.shape_instance(&pose, &params, &mut ws.shape);
        if let Some(level) = self.levels.first() {
            let residual = self.warp_and_error(level, pyramid, ws, true);
            if residual <= best_residual && within(&start_pose, &pose) {
                best_residual = residual;
                best_pose = pose;
                ws.best.clear();
                ws.best.extend_from_slice(&params);
            }
        }
        params.clear();
        params.extend_from_slice(&ws.best);
        self.shape_instance(&best_pose, &params, &mut out.shape);
        out.params.clear();
        out.params.extend_from_slice(&params);
        out.pose = best_pose;
        out.residual = best_residual;
        out.iterations = iterations;
        out.converged = converged;
        ws.params = params;
    }

    /// Warps the image at `ws.shape` into the level's frame, leaves `I(W) − A0` in
    /// `ws.error` and returns the normalized residual (when `with_residual`; else ∞).
    fn warp_and_error(
        &self,
        level: &FitLevel,
        pyramid: &[ImageView],
        ws: &mut FitWorkspace,
        with_residual: bool,
    ) -> f32 {
        let frame = &level.frame;
        let size = super::shape::centroid_size(&ws.shape) as f32;
        let ratio = size / level.shape_size.max(1e-6);
        let o = octave_for_ratio(ratio, pyramid.len());
        let view = &pyramid[o];
        let f = 1.0 / (1u32 << o) as f32;
        ws.warped.resize(frame.len(), 0.0);
        ws.error.resize(frame.len(), 0.0);
        // The corners once per triangle, already in the octave's pixels (the map to the
        // octave is affine, so it commutes with the barycentric combination).
        ws.corners.clear();
        ws.corners.extend(
            self.mesh.triangles.iter().map(|t| {
                t.map(|i| (ws.shape[i as usize] + Vec2::splat(0.5)) * f - Vec2::splat(0.5))
            }),
        );
        let (warped, error) = (&mut ws.warped[..], &mut ws.error[..]);
        level
            .runs
            .sample_into(view, &ws.corners, 1.0 / 255.0, warped);
        for ((e, g), t) in error.iter_mut().zip(&*warped).zip(&level.template) {
            *e = g - t;
        }
        if !with_residual {
            return f32::INFINITY;
        }
        let n = frame.len() as f32;
        let (sum, sum2) = (sum(&ws.warped), dot(&ws.warped, &ws.warped));
        let var = sum2 / n - (sum / n).powi(2);
        if var < MIN_TEXTURE_VARIANCE {
            // No contrast (a blank frame, a covered lens): the lighting terms alone would
            // explain it perfectly, but there is no face to explain.
            return 1.0;
        }
        // ‖e − Q Qᵀ e‖² = ‖e‖² − ‖Qᵀ e‖² for orthonormal Q.
        let k = level.projector.ncols();
        ws.coeffs.resize(k, 0.0);
        let e2 = dot(&ws.error, &ws.error);
        let mut c2 = 0.0;
        for j in 0..k {
            let c = level.projector.dot(j, &ws.error);
            ws.coeffs[j] = c;
            c2 += c * c;
        }
        ((e2 - c2).max(0.0) / n / var).sqrt()
    }

    /// Solves for Δ from `ws.error`, composes `W(s0; −Δ)` through the current warp into
    /// `ws.composed`, and returns the largest frame-vertex displacement of the update.
    fn update(
        &self,
        level: &FitLevel,
        params: &[f32],
        similarity_only: bool,
        ws: &mut FitWorkspace,
    ) -> f32 {
        let n = self.joint.ncols();
        ws.b.resize(n, 0.0);
        ws.delta.resize(n, 0.0);
        if similarity_only {
            for j in 0..4 {
                ws.b[j] = level.sd_pose.dot(j, &ws.error);
            }
            for i in 0..4 {
                ws.delta[i] = (0..4)
                    .map(|j| level.hessian_pose_inv[(i, j)] * ws.b[j])
                    .sum();
            }
            ws.delta[4..].iter_mut().for_each(|d| *d = 0.0);
        } else {
            for j in 0..n {
                ws.b[j] = level.sd.dot(j, &ws.error);
            }
            // The prior pulls p towards the mean: Δ = H⁻¹(SDᵀe + σ²Λ⁻¹ p), the update
            // being subtracted in the inverse compositional step.
            for (j, w) in level.prior.iter().enumerate() {
                ws.b[4 + j] += w * params[j];
            }
            for i in 0..n {
                ws.delta[i] = (0..n).map(|j| level.hessian_inv[(i, j)] * ws.b[j]).sum();
            }
        }
        let frame = &level.frame;
        let mut step = 0.0f32;
        ws.composed.clear();
        for (i, tris) in self.vertex_triangles.iter().enumerate() {
            // W(s0; −Δ) at vertex i, in frame pixels.
            let mut d = Vec2::ZERO;
            for j in 0..n {
                d.x += self.joint[(2 * i, j)] * ws.delta[j];
                d.y += self.joint[(2 * i + 1, j)] * ws.delta[j];
            }
            d *= level.scale;
            step = step.max(d.length());
            let target = frame.shape[i] - d;
            let mut acc = Vec2::ZERO;
            for &t in tris {
                let [a, b, c] = self.mesh.corners(t as usize, &frame.shape);
                let [a2, b2, c2] = self.mesh.corners(t as usize, &ws.shape);
                let area = super::mesh::signed_area2(a, b, c);
                let w0 = super::mesh::signed_area2(target, b, c) / area;
                let w1 = super::mesh::signed_area2(a, target, c) / area;
                let w2 = 1.0 - w0 - w1;
                acc += a2 * w0 + b2 * w1 + c2 * w2;
            }
            let p = if tris.is_empty() {
                ws.shape[i]
            } else {
                acc / tris.len() as f32
            };
            ws.composed.push(p);
        }
        step
    }
}
