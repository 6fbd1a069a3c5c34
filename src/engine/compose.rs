//! Rendering the synthesized face into the frame (paper Sec. III-C): the frame's own
//! texture, warped piecewise-affinely from the tracked shape to the synthesized one.
//!
//! The render mesh is the Delaunay triangulation of the bundle's reference shape, a ring
//! of anchor points around the face and a lattice of points in the band between the
//! face's outline and the ring. The anchors are placed by the tracked pose and do not
//! move; the band's points move with the outline and fade smoothly to rest at the ring
//! (`super::displacement`), so the warp meets the untouched background with no seam
//! and no bend at the outline; only the ring's bounding box is read or written.
//! Triangles that the synthesized shape would fold over are pulled back toward the
//! tracked shape first (in [`Compositor::prepare`]).
//! Every plane of a frame is warped at its own subsampling.

use glam::Vec2;

use super::displacement::{Lattice, anchor_ring};
use super::mesh::{Mesh, MeshError, signed_area2};
use super::shape::Similarity;
use super::warp::region::{RegionWarp, STILL, WarpOptions};
use super::warp::{Plane, Resampling};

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
    pull: Vec<f32>,
    /// The warp's buffers.
    warp: RegionWarp,
    /// Whether a warp's rows are shared with the helper thread, and how it samples
    /// between pixels.
    options: WarpOptions,
}

impl Compositor {
    /// A compositor for shapes of the bundle whose common reference is `reference`.
    pub fn new(reference: &[Vec2]) -> Result<Compositor, MeshError> {
        let ring = anchor_ring(reference, RING_POINTS, RING_SCALE);
        let anchored: Vec<Vec2> = reference.iter().chain(&ring).copied().collect();
        let lattice = Lattice::new(reference, &ring, &Mesh::delaunay(&anchored)?, RING_SCALE);
        let all: Vec<Vec2> = anchored.iter().chain(lattice.points()).copied().collect();
        let mesh = Mesh::delaunay(&all)?;
        // The warp's vector loop is timed once a process: here, not in a frame.
        super::warp::bilinear::vector_loop();
        Ok(Compositor {
            mesh,
            n_face: reference.len(),
            reference: reference.to_vec(),
            ring,
            lattice,
            source: Vec::with_capacity(all.len()),
            target: Vec::with_capacity(all.len()),
            pull: Vec::with_capacity(all.len()),
            warp: RegionWarp::default(),
            options: WarpOptions::default(),
        })
    }

    /// Whether a warp's lower rows go to the helper thread while the caller does the
    /// upper ones (the same bytes either way).
    pub fn set_parallel(&mut self, parallel: bool) {
        self.options.parallel = parallel;
    }

    /// How the warp samples between pixels.
    pub fn set_resampling(&mut self, resampling: Resampling) {
        self.options.resampling = resampling;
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

    /// Warps planes of one geometry (one or two).
    fn warp_shared(&mut self, planes: &mut [&mut Plane]) {
        let mut warp = std::mem::take(&mut self.warp);
        let moving = |w, h| self.moving_region(w, h);
        let (triangles, source, target) = (&self.mesh.triangles, &self.source, &self.target);
        warp.warp(triangles, source, target, moving, planes, self.options);
        self.warp = warp;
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
