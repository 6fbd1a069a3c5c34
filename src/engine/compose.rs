//! Rendering the synthesized face into the frame (paper Sec. III-C): the frame's own
//! texture, warped piecewise-affinely from the tracked shape to the synthesized one.
//!
//! The render mesh is the Delaunay triangulation of the bundle's reference shape, a ring
//! of anchor points around the face and a lattice of points in the band between the
//! face's outline and the ring. The anchors are placed by the tracked pose and do not
//! move; the band's points move with the outline and fade smoothly to rest at the ring
//! ([`super::displacement`]), so the warp meets the untouched background with no seam
//! and no bend at the outline; only the ring's bounding box is read or written.
//! Triangles that the synthesized shape would fold over are pulled back toward the
//! tracked shape first (in [`Compositor::prepare`]).
//! Every plane of a frame is warped at its own subsampling.

use glam::Vec2;

use super::bilinear::{PADDING, Region, Span, blend, blend_span_with, vector_usable};
use super::displacement::{Lattice, anchor_ring};
use super::mesh::{Mesh, MeshError, signed_area2};
use super::parallel;
use super::shape::Similarity;

/// One plane of a frame, borrowed mutably: `channels` samples at byte offsets
/// `offsets[..channels]` inside each pixel, pixels `pixel_stride` bytes apart, rows
/// `stride` bytes apart. A plane subsampled by `2^log2_sub.0 × 2^log2_sub.1` holds one
/// pixel per that many frame pixels.
#[derive(Debug)]
pub struct Plane<'a> {
    pub data: &'a mut [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub pixel_stride: usize,
    pub offsets: [usize; 4],
    pub channels: usize,
    pub log2_sub: (u32, u32),
}

impl<'a> Plane<'a> {
    /// A packed one-channel `width × height` plane (a grey image, or a luma plane).
    pub fn grey(data: &'a mut [u8], width: usize, height: usize) -> Plane<'a> {
        Plane {
            data,
            width,
            height,
            stride: width,
            pixel_stride: 1,
            offsets: [0; 4],
            channels: 1,
            log2_sub: (0, 0),
        }
    }

    /// Whether `other` has this plane's size, layout and subsampling.
    pub fn same_geometry(&self, other: &Plane) -> bool {
        (self.width, self.height, self.stride, self.pixel_stride)
            == (other.width, other.height, other.stride, other.pixel_stride)
            && (self.offsets, self.channels, self.log2_sub)
                == (other.offsets, other.channels, other.log2_sub)
    }

    /// Whether the plane's layout fits its data.
    pub fn is_valid(&self) -> bool {
        self.width > 0
            && self.height > 0
            && self.channels > 0
            && self.channels <= 4
            && self.offsets[..self.channels]
                .iter()
                .all(|&o| o < self.pixel_stride)
            && self.stride >= self.width * self.pixel_stride
            && self.data.len() >= self.stride * (self.height - 1) + self.width * self.pixel_stride
    }

    /// Frame pixel coordinates to this plane's (pixel centers at integers; chroma sited
    /// at the center of the pixels it covers).
    #[inline]
    pub fn to_plane(&self, p: Vec2) -> Vec2 {
        let sx = 1.0 / (1u32 << self.log2_sub.0) as f32;
        let sy = 1.0 / (1u32 << self.log2_sub.1) as f32;
        Vec2::new((p.x + 0.5) * sx - 0.5, (p.y + 0.5) * sy - 0.5)
    }
}

/// Anchor points in the ring around the face.
pub const RING_POINTS: usize = 20;
/// How far out the ring sits, as a multiple of the face's extent from its center in each
/// direction.
const RING_SCALE: f32 = 1.35;
/// A synthesized triangle must keep at least this fraction of its tracked area with the
/// same orientation.
const FOLD_MARGIN: f32 = 0.1;
/// Triangles smaller than this (twice the area, px²) in the tracked shape are degenerate
/// there (a closed mouth's inner lips) and not checked.
const MIN_AREA2: f32 = 1.0;
/// A triangle whose corners all move less than this (px) is left untouched.
const STILL: f32 = 1.0 / 32.0;

/// The face renderer of one stream: the render mesh and its buffers.
#[derive(Clone, Debug)]
pub struct Compositor {
    mesh: Mesh,
    n_face: usize,
    reference: Vec<Vec2>,
    ring: Vec<Vec2>,
    lattice: Lattice,
    source: Vec<Vec2>,
    target: Vec<Vec2>,
    /// The two shapes in the coordinates of the region of the plane being warped.
    plane_source: Vec<Vec2>,
    plane_target: Vec<Vec2>,
    pull: Vec<f32>,
    /// The region copies a warp reads, one per plane warped together.
    scratch: [Vec<u8>; 2],
    /// Whether a warp's rows are shared with the helper thread ([`parallel::join`]).
    parallel: bool,
}

impl Compositor {
    /// A compositor for shapes of the bundle whose common reference is `reference`.
    pub fn new(reference: &[Vec2]) -> Result<Compositor, MeshError> {
        let ring = anchor_ring(reference, RING_POINTS, RING_SCALE);
        let anchored: Vec<Vec2> = reference.iter().chain(&ring).copied().collect();
        let lattice = Lattice::new(reference, &ring, &Mesh::delaunay(&anchored)?, RING_SCALE);
        let all: Vec<Vec2> = anchored.iter().chain(lattice.points()).copied().collect();
        let mesh = Mesh::delaunay(&all)?;
        Ok(Compositor {
            mesh,
            n_face: reference.len(),
            reference: reference.to_vec(),
            ring,
            lattice,
            source: Vec::with_capacity(all.len()),
            target: Vec::with_capacity(all.len()),
            plane_source: Vec::with_capacity(all.len()),
            plane_target: Vec::with_capacity(all.len()),
            pull: Vec::with_capacity(all.len()),
            scratch: [Vec::new(), Vec::new()],
            parallel: false,
        })
    }

    /// Whether a warp's lower rows go to the helper thread while the caller does the
    /// upper ones (the same bytes either way).
    pub fn set_parallel(&mut self, parallel: bool) {
        self.parallel = parallel;
    }

    /// The render mesh (face points, then the ring's, then the lattice's).
    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }

    /// The tracked and synthesized shapes with the anchor ring and the lattice, as the
    /// last [`Compositor::prepare`] left them (the synthesized one after fold prevention).
    pub fn shapes(&self) -> (&[Vec2], &[Vec2]) {
        (&self.source, &self.target)
    }

    /// The anchor ring as the last [`Compositor::prepare`] laid it.
    pub fn ring(&self) -> &[Vec2] {
        self.source
            .get(self.n_face..self.n_face + RING_POINTS)
            .unwrap_or_default()
    }

    /// Lays the anchor ring around `tracked` (by the similarity of the reference onto
    /// it) and the lattice between, sets up the warp from `tracked` to `synthesized`, and
    /// prevents folds. Returns how many points were pulled back. `synthesized` is updated
    /// to the fold-free shape.
    pub fn prepare(&mut self, tracked: &[Vec2], synthesized: &mut [Vec2]) -> usize {
        let q = Similarity::align(&self.reference, tracked);
        self.source.clear();
        self.source.extend_from_slice(tracked);
        self.source.extend(self.ring.iter().map(|&p| q.apply(p)));
        self.target.clear();
        self.target.extend_from_slice(synthesized);
        self.target.extend_from_slice(&self.source[tracked.len()..]);
        self.lattice.extend(&mut self.source, &mut self.target);
        let pulled = self.prevent_folds();
        synthesized.copy_from_slice(&self.target[..self.n_face.min(synthesized.len())]);
        pulled
    }

    /// Pulls synthesized points back toward the tracked ones, vertex by vertex and just
    /// enough, until no triangle of the render mesh flips (or shrinks below
    /// [`FOLD_MARGIN`] of its tracked area) relative to the tracked shape.
    fn prevent_folds(&mut self) -> usize {
        let n = self.source.len();
        self.pull.clear();
        self.pull.resize(n, 1.0);
        let (src, dst) = (&self.source, &self.target);
        let at = |pull: &[f32], i: u32| {
            let i = i as usize;
            src[i].lerp(dst[i], pull[i])
        };
        for pass in 0..64 {
            let mut folded = false;
            for tri in &self.mesh.triangles {
                let a_tr = signed_area2(
                    src[tri[0] as usize],
                    src[tri[1] as usize],
                    src[tri[2] as usize],
                );
                if a_tr.abs() < MIN_AREA2 {
                    continue;
                }
                let a = signed_area2(
                    at(&self.pull, tri[0]),
                    at(&self.pull, tri[1]),
                    at(&self.pull, tri[2]),
                );
                if a * a_tr.signum() < FOLD_MARGIN * a_tr.abs() {
                    folded = true;
                    for &v in tri {
                        let p = &mut self.pull[v as usize];
                        *p = if pass >= 48 { 0.0 } else { *p * 0.8 };
                    }
                }
            }
            if !folded {
                break;
            }
        }
        let mut pulled = 0;
        for i in 0..n {
            if self.pull[i] < 1.0 && self.source[i] != self.target[i] {
                pulled += 1;
                self.target[i] = self.source[i].lerp(self.target[i], self.pull[i]);
            }
        }
        pulled
    }

    /// The region the warp may touch, in frame pixels: `(x0, y0, x1, y1)`, exclusive
    /// ends, clamped to a `width × height` frame (the mesh and its ring of anchors). Empty
    /// when the face is outside.
    pub fn region(&self, width: usize, height: usize) -> (usize, usize, usize, usize) {
        let all = self.source.iter().chain(&self.target).copied();
        bounded_region(all, width, height)
    }

    /// The part of [`Compositor::region`] that the triangles that move read and write:
    /// where the composition keeps the tracked geometry (the person's own bare face) the
    /// warp copies and rasterizes nothing, so that its cost follows what changes.
    fn moving_region(&self, width: usize, height: usize) -> (usize, usize, usize, usize) {
        let moving = self
            .mesh
            .triangles
            .iter()
            .filter(|tri| {
                !tri.iter().all(|&i| {
                    let i = i as usize;
                    (self.source[i] - self.target[i]).abs().max_element() < STILL
                })
            })
            .flat_map(|tri| {
                tri.iter()
                    .flat_map(|&i| [self.source[i as usize], self.target[i as usize]])
            });
        bounded_region(moving, width, height)
    }
}

/// The pixel box around `points` with the bilinear neighbours' margin, clamped to a
/// `width × height` frame: `(x0, y0, x1, y1)`, exclusive ends; empty without points or
/// with a non-finite one.
fn bounded_region(
    points: impl Iterator<Item = Vec2> + Clone,
    width: usize,
    height: usize,
) -> (usize, usize, usize, usize) {
    let lo = points.clone().fold(Vec2::splat(f32::MAX), |m, p| m.min(p));
    let hi = points.fold(Vec2::splat(f32::MIN), |m, p| m.max(p));
    if !(lo.is_finite() && hi.is_finite()) {
        return (0, 0, 0, 0);
    }
    let clamp = |v: f32, max: usize| (v.max(0.0) as usize).min(max);
    let x0 = clamp(lo.x.floor() - 1.0, width);
    let y0 = clamp(lo.y.floor() - 1.0, height);
    let x1 = clamp(hi.x.ceil() + 2.0, width);
    let y1 = clamp(hi.y.ceil() + 2.0, height);
    (x0, y0, x1.max(x0), y1.max(y0))
}

impl Compositor {
    /// Warps one plane from the prepared tracked shape to the synthesized one, in place.
    /// Reads and writes only inside [`Compositor::region`] (at the plane's subsampling).
    pub fn warp(&mut self, plane: &mut Plane) {
        self.warp_shared(&mut [plane]);
    }

    /// Warps two planes as [`Compositor::warp`]; planes of one geometry (I420's U and
    /// V: the same size, layout and subsampling) share the rasterization.
    pub fn warp_pair<'a>(&mut self, a: &mut Plane<'a>, b: &mut Plane<'a>) {
        if a.same_geometry(b) {
            self.warp_shared(&mut [a, b]);
        } else {
            self.warp(a);
            self.warp(b);
        }
    }

    /// Warps planes of one geometry (one or two).
    fn warp_shared(&mut self, planes: &mut [&mut Plane]) {
        let Some(plane) = planes.first() else {
            return;
        };
        if planes.iter().any(|p| !p.is_valid()) || self.source.is_empty() {
            return;
        }
        let (sx, sy) = (plane.log2_sub.0, plane.log2_sub.1);
        let fw = plane.width << sx;
        let fh = plane.height << sy;
        let (x0, y0, x1, y1) = self.moving_region(fw, fh);
        let (px0, py0) = (x0 >> sx, y0 >> sy);
        let px1 = (x1.div_ceil(1 << sx)).min(plane.width);
        let py1 = (y1.div_ceil(1 << sy)).min(plane.height);
        if px1 <= px0 || py1 <= py0 {
            return;
        }
        let (bw, bh) = (px1 - px0, py1 - py0);
        let ps = plane.pixel_stride;
        let origin = Vec2::new(px0 as f32, py0 as f32);
        self.plane_source.clear();
        self.plane_source
            .extend(self.source.iter().map(|&p| plane.to_plane(p) - origin));
        self.plane_target.clear();
        self.plane_target
            .extend(self.target.iter().map(|&p| plane.to_plane(p) - origin));
        let (channels, o) = (plane.channels, plane.offsets);
        // The sources: a copy of each plane's region, with its last column and row
        // repeated once (the bilinear neighbours of the edge pixels), and the sampler's
        // padding.
        let row = (bw + 1) * ps;
        // The region's rows in two bands, the lower one from region row `split` on,
        // copied and then warped by the helper thread.
        let split = if self.parallel && bh >= 2 * MIN_BAND_ROWS {
            bh / 2
        } else {
            bh + 1
        };
        let mut upper: [&mut [u8]; 2] = [&mut [], &mut []];
        let mut lower: [&mut [u8]; 2] = [&mut [], &mut []];
        let n = planes.len();
        for ((u, l), scratch) in upper.iter_mut().zip(&mut lower).zip(&mut self.scratch[..n]) {
            // (Of the same length as on the last frame, no byte is written here; grown,
            // with room for the face to come nearer.)
            let len = (bh + 1) * row + PADDING;
            if scratch.capacity() < len {
                scratch.reserve_exact(len + len / 2 - scratch.len());
            }
            scratch.resize(len, 0);
            let (rows, padding) = scratch.split_at_mut((bh + 1) * row);
            padding.fill(0);
            (*u, *l) = rows.split_at_mut(split * row);
        }
        let copy = |dst: &mut [&mut [u8]], first: usize| {
            for (plane, dst) in planes.iter().zip(dst.iter_mut()) {
                for (k, d) in dst.chunks_exact_mut(row).enumerate() {
                    let y = (py0 + first + k).min(py1 - 1);
                    let s = y * plane.stride + px0 * ps;
                    let (pixels, last) = d.split_at_mut(bw * ps);
                    pixels.copy_from_slice(&plane.data[s..s + bw * ps]);
                    last.copy_from_slice(&plane.data[s + (bw - 1) * ps..s + bw * ps]);
                }
            }
        };
        parallel::join(
            split <= bh,
            || copy(&mut upper[..n], 0),
            || copy(&mut lower[..n], split),
        );
        let region = |data| Region {
            data,
            width: bw,
            height: bh,
            stride: row,
            pixel_stride: ps,
        };
        let [first, second] = &self.scratch;
        let regions = [region(first), region(second)];
        let job = Job {
            triangles: &self.mesh.triangles,
            source: &self.plane_source,
            target: &self.plane_target,
            regions: &regions[..planes.len()],
        };
        let split = split.min(bh);
        let stride = plane.stride;
        let mut upper: [&mut [u8]; 2] = [&mut [], &mut []];
        let mut lower: [&mut [u8]; 2] = [&mut [], &mut []];
        for ((u, l), plane) in upper.iter_mut().zip(&mut lower).zip(planes.iter_mut()) {
            let at = ((py0 + split) * stride).min(plane.data.len());
            let (top, bottom) = plane.data[py0 * stride..].split_at_mut(at - py0 * stride);
            (*u, *l) = (top, bottom);
        }
        let band = |rows: (usize, usize), outs: &mut [&mut [u8]]| {
            let out = PlaneRows {
                stride,
                pixel_stride: ps,
                x0: px0,
                rows,
            };
            match channels {
                1 => warp_plane::<1>(&job, &out, outs, [o[0]]),
                2 => warp_plane::<2>(&job, &out, outs, [o[0], o[1]]),
                3 => warp_plane::<3>(&job, &out, outs, [o[0], o[1], o[2]]),
                _ => warp_plane::<4>(&job, &out, outs, o),
            }
        };
        parallel::join(
            split < bh,
            || band((0, split), &mut upper[..n]),
            || band((split, bh), &mut lower[..n]),
        );
    }
}

/// A warp shares its rows with the helper thread only from twice this many rows up: a
/// smaller one costs less than the hand-over.
const MIN_BAND_ROWS: usize = 48;

/// One geometry's warp: the render mesh's triangles with their corners in region
/// coordinates and the region copies it reads (one per plane, laid out alike).
struct Job<'a> {
    triangles: &'a [[u32; 3]],
    source: &'a [Vec2],
    target: &'a [Vec2],
    regions: &'a [Region<'a>],
}

/// Every triangle that moves: compiled for AVX2 with the vector spans where the machine
/// and the region allow, else portable.
fn warp_plane<const N: usize>(
    job: &Job,
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
) {
    #[cfg(target_arch = "x86_64")]
    if job.regions.iter().all(vector_usable) {
        // SAFETY: AVX2 is present and the regions suit the vector loop.
        unsafe { warp_plane_avx2::<N>(job, out, outs, offsets) };
        return;
    }
    // SAFETY: the portable loop has no precondition.
    unsafe { warp_triangles::<N, false>(job, out, outs, offsets) };
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn warp_plane_avx2<const N: usize>(
    job: &Job,
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
) {
    // SAFETY: compiled for AVX2; the caller checked the regions.
    unsafe { warp_triangles::<N, true>(job, out, outs, offsets) };
}

/// # Safety
/// As [`blend_span_with`] for `VECTOR`.
#[inline(always)]
unsafe fn warp_triangles<const N: usize, const VECTOR: bool>(
    job: &Job,
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
) {
    for tri in job.triangles {
        let s = tri.map(|i| job.source[i as usize]);
        let d = tri.map(|i| job.target[i as usize]);
        if (0..3).all(|k| (s[k] - d[k]).abs().max_element() < STILL) {
            continue;
        }
        // SAFETY: passed on.
        unsafe { warp_triangle::<N, VECTOR>(job.regions, out, outs, offsets, s, d) };
    }
}

/// The rows of the region a warp writes, `rows.0..rows.1`, and where region pixel
/// (x, y) of them is in the planes' bytes it is given (which start at row `rows.0`).
struct PlaneRows {
    stride: usize,
    pixel_stride: usize,
    x0: usize,
    rows: (usize, usize),
}

/// Writes every pixel whose center lies in the destination triangle `d` (region
/// coordinates) with the bilinear sample of `region` at the corresponding point of the
/// source triangle `s`: row spans, the source point stepped incrementally along a row
/// (the map is affine on a triangle), fixed-point weights.
///
/// # Safety
/// As [`blend_span_with`] for `VECTOR`.
#[inline(always)]
unsafe fn warp_triangle<const N: usize, const VECTOR: bool>(
    regions: &[Region],
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
    s: [Vec2; 3],
    d: [Vec2; 3],
) {
    let Some(region) = regions.first() else {
        return;
    };
    let area = signed_area2(d[0], d[1], d[2]);
    if area.abs() < 1e-6 || !area.is_finite() {
        return;
    }
    // The affine map destination → source: src = s0 + M · (p − d0), with M = S · D⁻¹
    // for the edge matrices D = [d1 − d0, d2 − d0], S = [s1 − s0, s2 − s0].
    let (e1, e2) = (d[1] - d[0], d[2] - d[0]);
    let (f1, f2) = (s[1] - s[0], s[2] - s[0]);
    let inv = 1.0 / area;
    // D⁻¹ = [e2.y −e2.x; −e1.y e1.x] / det
    let col_x = (f1 * e2.y - f2 * e1.y) * inv; // ∂src/∂x
    let col_y = (f2 * e1.x - f1 * e2.x) * inv; // ∂src/∂y
    let maxx = (region.width - 1) as f32;
    let maxy = (region.height - 1) as f32;
    // Rounding: one instruction where compiled for AVX2 (SSE4.1), else without libm.
    let ceil = |v: f32| if VECTOR { v.ceil() } else { ceil(v) };
    let floor = |v: f32| if VECTOR { v.floor() } else { floor(v) };
    // The corners from top to bottom; the long edge v0 → v2 bounds every row on one
    // side, v0 → v1 and then v1 → v2 on the other. Each edge's x(y) is taken from its
    // upper end, so that neighbouring triangles agree on their shared edge.
    let mut v = d;
    v.sort_unstable_by(|a, b| a.y.total_cmp(&b.y));
    let [v0, v1, v2] = v;
    // (The corners are finite: the area check above returned otherwise.)
    let lo_y = ceil(v0.y).max(out.rows.0 as f32);
    let hi_y = floor(v2.y).min(maxy).min(out.rows.1 as f32 - 1.0);
    if lo_y > hi_y {
        return;
    }
    let slope = |a: Vec2, b: Vec2| (b.x - a.x) / (b.y - a.y);
    let (s02, s01, s12) = (slope(v0, v2), slope(v0, v1), slope(v1, v2));
    const EPS: f32 = 1e-4;
    let fix = |v: f32| (v * 65536.0) as i64;
    let (dsx, dsy) = (fix(col_x.x), fix(col_x.y));
    let (mx, my) = (fix(maxx), fix(maxy));
    let (ps, stride) = (region.pixel_stride, region.stride);
    // A horizontal lower edge ends at its upper corner: its x is v1.x on its row.
    let s12 = if v2.y > v1.y { s12 } else { 0.0 };
    let (first, last) = (lo_y as usize, hi_y as usize);
    // Rows are set up eight at a time with no branch (the compiler vectorizes the
    // batch), then drawn one by one.
    const BATCH: usize = 8;
    let mut bounds = [[0i32; BATCH]; 2];
    let mut start_point = [[0i32; BATCH]; 2];
    for batch in (first..=last).step_by(BATCH) {
        for k in 0..BATCH {
            let yf = (batch + k) as f32;
            // The span of this row inside the triangle: the long edge and the short
            // one at this height.
            let long = v0.x + (yf - v0.y) * s02;
            let upper = v0.x + (yf - v0.y) * s01;
            let lower = v1.x + (yf - v1.y) * s12;
            let short = if yf < v1.y { upper } else { lower };
            // (Neither bound is NaN: `max` and `min` drop a NaN operand; both lie in
            // 0..=maxx where the row is not empty.)
            let xl = ceil(long.min(short) - EPS).max(0.0);
            let xr = floor(long.max(short) + EPS).min(maxx);
            let p = s[0] + col_x * (xl - d[0].x) + col_y * (yf - d[0].y);
            bounds[0][k] = xl as i32;
            bounds[1][k] = if xl > xr { -1 } else { xr as i32 };
            // The source point in 16.16 fixed point, stepped along the row (one 2^15
            // pixels away saturates; its row then takes the clamped path).
            start_point[0][k] = (p.x * 65536.0) as i32;
            start_point[1][k] = (p.y * 65536.0) as i32;
        }
        for k in 0..BATCH.min(last + 1 - batch) {
            let y = batch + k;
            let (xa, xb) = (bounds[0][k], bounds[1][k]);
            if xb < xa {
                continue;
            }
            let (xa, xb) = (xa as usize, xb as usize);
            let (sx, sy) = (start_point[0][k] as i64, start_point[1][k] as i64);
            let base = (y - out.rows.0) * out.stride + out.x0 * out.pixel_stride;
            // This row's destination pixels, whole (the plane holds every byte of each).
            let (start, end) = (
                base + xa * out.pixel_stride,
                base + (xb + 1) * out.pixel_stride,
            );
            let n = (xb - xa) as i64;
            // Where the whole span reads inside the region (the usual case), no clamping.
            let inside = |v: i64, m: i64| (0..=m).contains(&v);
            let (ex, ey) = (sx + n * dsx, sy + n * dsy);
            let ops = out.pixel_stride;
            if inside(sx, mx) && inside(ex, mx) && inside(sy, my) && inside(ey, my) {
                let span = Span {
                    x: sx,
                    y: sy,
                    dx: dsx,
                    dy: dsy,
                    count: xb - xa + 1,
                    out_stride: ops,
                };
                for (region, data) in regions.iter().zip(outs.iter_mut()) {
                    // SAFETY: passed on; both ends, so every point, lie inside the region.
                    unsafe {
                        blend_span_with::<N, VECTOR>(region, &mut data[start..end], offsets, &span)
                    };
                }
            } else {
                for (region, data) in regions.iter().zip(outs.iter_mut()) {
                    let row = &mut data[start..end];
                    let (mut sx, mut sy) = (sx, sy);
                    for k in 0..=xb - xa {
                        let (cx, cy) = (sx.clamp(0, mx), sy.clamp(0, my));
                        sx += dsx;
                        sy += dsy;
                        blend::<N>(region, row, k * ops, offsets, cx, cy, ps, stride);
                    }
                }
            }
        }
    }
}

/// `v.ceil()` for the finite values the warp's bounds take (NaN stays NaN), without a
/// call into libm where the target has no rounding instruction.
#[inline]
fn ceil(v: f32) -> f32 {
    if v.is_nan() || v.abs() >= 8_388_608.0 {
        return v;
    }
    let t = v as i32 as f32;
    if t < v { t + 1.0 } else { t }
}

/// `v.floor()` as [`ceil`].
#[inline]
fn floor(v: f32) -> f32 {
    if v.is_nan() || v.abs() >= 8_388_608.0 {
        return v;
    }
    let t = v as i32 as f32;
    if t > v { t - 1.0 } else { t }
}

/// Sets the samples of the plane pixel under frame point `p` (and its neighbours within
/// `radius` frame pixels) to `value`: the overlay's dots.
pub fn draw_dot(plane: &mut Plane, p: Vec2, radius: f32, value: [u8; 4]) {
    if !plane.is_valid() || !p.is_finite() {
        return;
    }
    let c = plane.to_plane(p);
    let r = (radius / (1u32 << plane.log2_sub.0) as f32).max(0.5);
    let x0 = (c.x - r).round().max(0.0) as usize;
    let y0 = (c.y - r).round().max(0.0) as usize;
    let x1 = ((c.x + r).round().max(-1.0) as i64).min(plane.width as i64 - 1);
    let y1 = ((c.y + r).round().max(-1.0) as i64).min(plane.height as i64 - 1);
    if x1 < x0 as i64 || y1 < y0 as i64 {
        return;
    }
    for y in y0..=y1 as usize {
        for x in x0..=x1 as usize {
            let o = y * plane.stride + x * plane.pixel_stride;
            for (&off, &v) in plane.offsets[..plane.channels].iter().zip(&value) {
                plane.data[o + off] = v;
            }
        }
    }
}

/// A line of dots from `a` to `b` (frame pixels), one per pixel step.
pub fn draw_line(plane: &mut Plane, a: Vec2, b: Vec2, value: [u8; 4]) {
    if !(a.is_finite() && b.is_finite()) {
        return;
    }
    let steps = (b - a).abs().max_element().ceil().min(4096.0) as usize;
    for i in 0..=steps {
        let t = if steps == 0 {
            0.0
        } else {
            i as f32 / steps as f32
        };
        draw_dot(plane, a.lerp(b, t), 0.0, value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square_face() -> Vec<Vec2> {
        let mut v = Vec::new();
        for y in 0..5 {
            for x in 0..5 {
                v.push(Vec2::new(x as f32 * 0.25 - 0.5, y as f32 * 0.25 - 0.5));
            }
        }
        v
    }

    #[test]
    fn identity_warp_changes_nothing_and_folds_are_pulled_back() {
        let reference = square_face();
        let mut c = Compositor::new(&reference).unwrap();
        let q = Similarity::new(80.0, 0.1, 60.0, 55.0);
        let tracked = q.apply_all(&reference);
        let mut same = tracked.clone();
        assert_eq!(c.prepare(&tracked, &mut same), 0);
        let (w, h) = (120, 110);
        let mut data: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let before = data.clone();
        let mut plane = Plane {
            data: &mut data,
            width: w,
            height: h,
            stride: w * 3,
            pixel_stride: 3,
            offsets: [0, 1, 2, 0],
            channels: 3,
            log2_sub: (0, 0),
        };
        c.warp(&mut plane);
        assert_eq!(data, before);

        // Push the center point far across its neighbours: it must come back enough.
        let mut folded = tracked.clone();
        folded[12] += Vec2::new(60.0, 0.0);
        let pulled = c.prepare(&tracked, &mut folded);
        assert!(pulled > 0);
        let (src, dst) = c.shapes();
        for t in 0..c.mesh().triangles.len() {
            let [a, b, cc] = c.mesh().corners(t, src);
            let [x, y, z] = c.mesh().corners(t, dst);
            let a_tr = signed_area2(a, b, cc);
            assert!(signed_area2(x, y, z) * a_tr.signum() >= FOLD_MARGIN * a_tr.abs() * 0.999);
        }
        assert!(
            (folded[12] - tracked[12]).x > 1.0,
            "pulled back just enough, not all the way"
        );
    }

    /// Two planes of one geometry warped together get the bytes each gets alone.
    #[test]
    fn a_pair_of_planes_warps_as_each_alone() {
        let reference = square_face();
        let mut c = Compositor::new(&reference).unwrap();
        let tracked = Similarity::new(70.0, 0.05, 64.0, 50.0).apply_all(&reference);
        let mut synth = tracked.clone();
        synth[12] += Vec2::new(4.0, -3.0);
        synth[6] += Vec2::new(-2.0, 2.5);
        c.prepare(&tracked, &mut synth);
        let (w, h) = (64, 52);
        let chroma =
            |seed: usize| -> Vec<u8> { (0..w * h).map(|i| (i * seed % 253) as u8).collect() };
        let (mut u, mut v) = (chroma(7), chroma(11));
        let plane = |data| Plane {
            log2_sub: (1, 1),
            ..Plane::grey(data, w, h)
        };
        let (mut u_alone, mut v_alone) = (u.clone(), v.clone());
        c.warp(&mut plane(&mut u_alone));
        c.warp(&mut plane(&mut v_alone));
        c.warp_pair(&mut plane(&mut u), &mut plane(&mut v));
        assert_ne!(u, chroma(7));
        assert_eq!((u, v), (u_alone, v_alone));
    }

    #[test]
    fn warp_stays_inside_the_region_and_the_frame() {
        let reference = square_face();
        let mut c = Compositor::new(&reference).unwrap();
        // A face hanging off the top-left corner.
        let q = Similarity::new(60.0, 0.0, 5.0, 5.0);
        let tracked = q.apply_all(&reference);
        let mut synth = tracked.clone();
        for p in &mut synth[..] {
            *p += Vec2::new(2.0, 1.0);
        }
        c.prepare(&tracked, &mut synth);
        let (w, h) = (200, 150);
        let mut data: Vec<u8> = (0..w * h).map(|i| (i * 13 % 241) as u8).collect();
        let before = data.clone();
        c.warp(&mut Plane::grey(&mut data, w, h));
        let (_, _, x1, y1) = c.region(w, h);
        assert!(x1 < w && y1 < h);
        assert_ne!(data, before);
        for y in 0..h {
            for x in 0..w {
                if x >= x1 || y >= y1 {
                    assert_eq!(data[y * w + x], before[y * w + x]);
                }
            }
        }
    }
}
