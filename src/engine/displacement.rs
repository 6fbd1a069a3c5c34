//! How the face's motion fades into the fixed background (paper Sec. III-C).
//!
//! The render mesh's anchor ring does not move, so that the warp meets the untouched
//! frame with no seam. Between the face's outline and the ring, triangles from outline
//! points straight to the anchors move linearly with the outline: where the outline
//! moves (the brows of an eye donor, the jaw of a bare-face donor) the motion stops short
//! at the outline's edge and bends there, and the picture shows that edge (the tops of
//! the brows cut against a still forehead, the temple's hair dragged into a corner). So
//! the band between the outline and the ring holds a lattice of points that move with
//! the outline's nearest point (linearly along its edges), faded by a window that is 1 at
//! the outline and falls to 0 at the ring with zero slope at both ends (smoothstep): the
//! brows' hairs above their points move with them, and the motion dies out smoothly
//! before the ring. A still outline keeps everything beyond it still (ears, hair,
//! background). Inside the outline the warp stays piecewise affine over the face points,
//! as the paper's.
//!
//! Each lattice point's motion is a fixed blend of two outline points', computed once
//! for a bundle.

use glam::Vec2;

use super::mesh::{Mesh, signed_area2};
use super::shape::{centroid, convex_hull, inside};

/// The lattice's spacing as a fraction of the reference face's width.
const STEP: f32 = 1.0 / 12.0;
/// A lattice point this close (in steps) to a face or ring point, to the face's outline or
/// to the ring is left out: it would only make slivers.
const CLEARANCE: f32 = 0.5;

/// The render mesh's points in the band between the face's outline and the ring, and how
/// each one moves.
#[derive(Clone, Debug, Default)]
pub struct Lattice {
    /// The points in the reference frame.
    points: Vec<Vec2>,
    /// Per point: the corners (face and ring points) of the triangle of the face-and-ring
    /// mesh it lies in, and its barycentric weights there: where it sits on a shape.
    placement: Vec<([u32; 3], [f32; 3])>,
    /// Per point: the two outline points whose motion it takes, and their weights (the
    /// position of its nearest outline point between them, times the window).
    follows: Vec<([u32; 2], [f32; 2])>,
    n_face: usize,
}

impl Lattice {
    /// The lattice between the face `reference` (the reference frame) and `ring`, with
    /// `coarse` the Delaunay mesh of the face points followed by the ring's. `ring_scale`
    /// is how far out the ring sits, as a multiple of the face's reach from its center.
    pub fn new(reference: &[Vec2], ring: &[Vec2], coarse: &Mesh, ring_scale: f32) -> Lattice {
        let n_face = reference.len();
        let anchors: Vec<Vec2> = reference.iter().chain(ring).copied().collect();
        let lo = reference.iter().fold(f32::MAX, |m, p| m.min(p.x));
        let hi = reference.iter().fold(f32::MIN, |m, p| m.max(p.x));
        let step = (hi - lo) * STEP;
        if n_face < 3 || ring.len() < 3 || step.is_nan() || step <= 0.0 {
            return Lattice::default();
        }
        let c = centroid(reference);
        let window = |q: Vec2| falloff(reference, c, ring_scale, q);
        let outline = convex_hull(reference);
        let edges = || (0..outline.len()).map(|k| (outline[k], outline[(k + 1) % outline.len()]));
        let (rlo, rhi) = ring.iter().fold(
            (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN)),
            |(a, b), &p| (a.min(p), b.max(p)),
        );
        let (nx, ny) = (
            ((rhi.x - rlo.x) / step).ceil() as i32,
            ((rhi.y - rlo.y) / step).ceil() as i32,
        );
        let mut points = Vec::new();
        let mut placement = Vec::new();
        for j in 0..=ny {
            for i in 0..=nx {
                let q = c + Vec2::new((i - nx / 2) as f32, (j - ny / 2) as f32) * step;
                let far = |a: Vec2, b: Vec2| segment_distance(q, a, b).0 >= CLEARANCE * step;
                let clear = anchors.iter().all(|&p| p.distance(q) >= CLEARANCE * step)
                    && (0..ring.len()).all(|k| far(ring[k], ring[(k + 1) % ring.len()]))
                    && edges().all(|(a, b)| far(reference[a], reference[b]));
                if !clear || window(q) <= 0.0 || inside(reference, &outline, q) {
                    continue;
                }
                let Some(place) = locate(coarse, &anchors, q) else {
                    continue;
                };
                points.push(q);
                placement.push(place);
            }
        }
        let follows = points
            .iter()
            .map(|&q| {
                let w = window(q);
                let ((a, b), t) = edges()
                    .map(|(a, b)| ((a, b), segment_distance(q, reference[a], reference[b])))
                    .min_by(|x, y| x.1.0.total_cmp(&y.1.0))
                    .map(|(e, (_, t))| (e, t))
                    .unwrap_or(((0, 0), 0.0));
                ([a as u32, b as u32], [(1.0 - t) * w, t * w])
            })
            .collect();
        Lattice {
            points,
            placement,
            follows,
            n_face,
        }
    }

    /// The points in the reference frame.
    pub fn points(&self) -> &[Vec2] {
        &self.points
    }

    /// Appends the lattice laid on the source shape to `source` and its moved points to
    /// `target`: `source` and `target` hold the face points then the ring's (the ring
    /// unmoved), so that the face points' displacements are `target[i] − source[i]`.
    /// Leaves both as they are when the face has another number of points.
    pub fn extend(&self, source: &mut Vec<Vec2>, target: &mut Vec<Vec2>) {
        let base = source.len();
        if self.n_face == 0 || target.len() != base || base < self.n_face {
            return;
        }
        for ((corners, bary), (outline, weights)) in self.placement.iter().zip(&self.follows) {
            let s = corners
                .iter()
                .zip(bary)
                .fold(Vec2::ZERO, |acc, (&k, &b)| acc + source[k as usize] * b);
            let d = outline
                .iter()
                .zip(weights)
                .fold(Vec2::ZERO, |acc, (&i, &w)| {
                    let i = i as usize;
                    acc + (target[i] - source[i]) * w
                });
            source.push(s);
            target.push(s + d);
        }
    }
}

/// How far the face `points` reach from their center `c` in the direction `u` (a unit
/// vector): the farthest projection on it. The anchor ring and the window's end are both
/// this reach times the ring's scale.
fn reach(points: &[Vec2], c: Vec2, u: Vec2) -> f32 {
    points
        .iter()
        .map(|&p| (p - c).dot(u))
        .fold(0.0f32, f32::max)
}

/// `n` anchor points around the face `reference`, evenly spaced in angle about its
/// center, each at `scale` times the face's reach in its direction.
pub fn anchor_ring(reference: &[Vec2], n: usize, scale: f32) -> Vec<Vec2> {
    let c = centroid(reference);
    (0..n)
        .map(|k| {
            let a = std::f32::consts::TAU * k as f32 / n as f32;
            let u = Vec2::new(a.cos(), a.sin());
            c + u * reach(reference, c, u) * scale
        })
        .collect()
}

/// The window at `q`: 1 inside the face's reach from its center `c` (in q's direction),
/// falling to 0 at `ring_scale` times that reach, with zero slope at both ends.
fn falloff(reference: &[Vec2], c: Vec2, ring_scale: f32, q: Vec2) -> f32 {
    let r = q - c;
    let len = r.length();
    if len <= 0.0 {
        return 1.0;
    }
    let reach = reach(reference, c, r / len);
    if reach <= 0.0 {
        return 0.0;
    }
    let t = ((len - reach) / ((ring_scale - 1.0) * reach)).clamp(0.0, 1.0);
    1.0 - t * t * (3.0 - 2.0 * t)
}

/// The distance from `q` to the segment `a → b`, and where along it the nearest point is
/// (0 at `a`, 1 at `b`).
fn segment_distance(q: Vec2, a: Vec2, b: Vec2) -> (f32, f32) {
    let ab = b - a;
    let t = ((q - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (q.distance(a + ab * t), t)
}

/// The triangle of `mesh` over `points` holding `q`, and `q`'s barycentric weights in it.
fn locate(mesh: &Mesh, points: &[Vec2], q: Vec2) -> Option<([u32; 3], [f32; 3])> {
    mesh.triangles.iter().find_map(|tri| {
        let [a, b, c] = tri.map(|i| points[i as usize]);
        let area = signed_area2(a, b, c);
        if area.abs() < 1e-9 {
            return None;
        }
        let w0 = signed_area2(q, b, c) / area;
        let w1 = signed_area2(a, q, c) / area;
        let w2 = 1.0 - w0 - w1;
        (w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0).then_some((*tri, [w0, w1, w2]))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn face_and_ring() -> (Vec<Vec2>, Vec<Vec2>, Mesh) {
        let mut face = Vec::new();
        for k in 0..12 {
            let a = std::f32::consts::TAU * k as f32 / 12.0;
            face.push(Vec2::new(a.cos(), 1.2 * a.sin()) * 40.0);
        }
        face.push(Vec2::new(-12.0, -10.0));
        face.push(Vec2::new(12.0, -10.0));
        face.push(Vec2::new(0.0, 15.0));
        let ring = anchor_ring(&face, 20, 1.35);
        let all: Vec<Vec2> = face.iter().chain(&ring).copied().collect();
        let mesh = Mesh::delaunay(&all).unwrap();
        (face, ring, mesh)
    }

    /// All face points moved alike: the band moves with them at the outline and less
    /// toward the ring, never more than the face, never across the face's direction.
    #[test]
    fn the_band_follows_the_outline_and_fades_at_the_ring() {
        let (face, ring, mesh) = face_and_ring();
        let lattice = Lattice::new(&face, &ring, &mesh, 1.35);
        assert!(
            lattice.points().len() > 20,
            "{} points",
            lattice.points().len()
        );
        let outline = convex_hull(&face);
        assert_eq!(outline.len(), 12, "the ellipse's points: {outline:?}");
        let mut source: Vec<Vec2> = face.iter().chain(&ring).copied().collect();
        let shift = Vec2::new(3.0, -2.0);
        let mut target: Vec<Vec2> = face
            .iter()
            .map(|&p| p + shift)
            .chain(ring.clone())
            .collect();
        lattice.extend(&mut source, &mut target);
        let base = face.len() + ring.len();
        assert_eq!(source.len(), base + lattice.points().len());
        let c = centroid(&face);
        let (mut near, mut far) = (0, 0);
        for (k, &q) in lattice.points().iter().enumerate() {
            let (s, t) = (source[base + k], target[base + k]);
            assert!(s.distance(q) < 1e-3, "placed on the unmoved shape");
            assert!(
                !inside(&face, &outline, q),
                "{q}: the lattice is outside the outline"
            );
            let d = t - s;
            assert!(d.length() <= shift.length() * (1.0 + 1e-4), "{q}: {d}");
            assert!(
                d.perp_dot(shift).abs() < 1e-4,
                "{q}: {d} not along the face's motion"
            );
            let w = falloff(&face, c, 1.35, q);
            assert!(
                (d.length() - w * shift.length()).abs() < 1e-3,
                "{q}: {d}, window {w}"
            );
            near += (w > 0.9) as usize;
            far += (w < 0.3) as usize;
        }
        assert!(
            near > 0 && far > 0,
            "{near} points near the outline, {far} near the ring"
        );
    }

    /// Only the inner points moved: nothing beyond the still outline moves.
    #[test]
    fn a_still_outline_keeps_the_band_still() {
        let (face, ring, mesh) = face_and_ring();
        let lattice = Lattice::new(&face, &ring, &mesh, 1.35);
        let mut source: Vec<Vec2> = face.iter().chain(&ring).copied().collect();
        let mut target = source.clone();
        for p in &mut target[12..15] {
            *p += Vec2::new(0.0, 4.0);
        }
        lattice.extend(&mut source, &mut target);
        let base = face.len() + ring.len();
        assert!(
            source[base..]
                .iter()
                .zip(&target[base..])
                .all(|(s, t)| s == t)
        );
        // One outline point moved: its neighbourhood in the band follows, the far side
        // of the face does not.
        let mut source: Vec<Vec2> = face.iter().chain(&ring).copied().collect();
        let mut target = source.clone();
        target[0] += Vec2::new(4.0, 0.0);
        lattice.extend(&mut source, &mut target);
        let moved: Vec<Vec2> = (base..source.len())
            .filter(|&k| target[k] != source[k])
            .map(|k| lattice.points()[k - base])
            .collect();
        assert!(!moved.is_empty());
        assert!(
            moved.iter().all(|q| q.x > 0.0),
            "only beside point 0 (at +x): {moved:?}"
        );
    }
}
