//! Shapes (L landmarks, `s = (x1, y1, …, xL, yL)`), similarity transforms, and
//! generalized Procrustes analysis into the bundle's normalized frame.

use glam::Vec2;
use nalgebra::DVector;

use super::mesh::signed_area2;

/// A similarity transform `x ↦ [a −b; b a]·x + t` (scale·rotation, then translation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub a: f64,
    pub b: f64,
    pub tx: f64,
    pub ty: f64,
}

impl Default for Similarity {
    fn default() -> Self {
        Similarity::IDENTITY
    }
}

impl Similarity {
    pub const IDENTITY: Similarity = Similarity {
        a: 1.0,
        b: 0.0,
        tx: 0.0,
        ty: 0.0,
    };

    pub fn new(scale: f64, angle: f64, tx: f64, ty: f64) -> Similarity {
        Similarity {
            a: scale * angle.cos(),
            b: scale * angle.sin(),
            tx,
            ty,
        }
    }

    /// `p ↦ center + scale · R(angle) (p − center) + shift`: a turn and scaling about
    /// `center`, then a shift.
    pub fn about(center: Vec2, scale: f64, angle: f64, shift: (f64, f64)) -> Similarity {
        let t = Similarity::new(scale, angle, 0.0, 0.0);
        let (cx, cy) = (center.x as f64, center.y as f64);
        Similarity {
            tx: cx - (t.a * cx - t.b * cy) + shift.0,
            ty: cy - (t.b * cx + t.a * cy) + shift.1,
            ..t
        }
    }

    #[inline]
    pub fn apply(&self, p: Vec2) -> Vec2 {
        let (x, y) = (p.x as f64, p.y as f64);
        Vec2::new(
            (self.a * x - self.b * y + self.tx) as f32,
            (self.b * x + self.a * y + self.ty) as f32,
        )
    }

    pub fn apply_all(&self, shape: &[Vec2]) -> Vec<Vec2> {
        shape.iter().map(|&p| self.apply(p)).collect()
    }

    pub fn scale(&self) -> f64 {
        self.a.hypot(self.b)
    }

    pub fn angle(&self) -> f64 {
        self.b.atan2(self.a)
    }

    pub fn inverse(&self) -> Similarity {
        let d = self.a * self.a + self.b * self.b;
        let (ia, ib) = (self.a / d, -self.b / d);
        Similarity {
            a: ia,
            b: ib,
            tx: -(ia * self.tx - ib * self.ty),
            ty: -(ib * self.tx + ia * self.ty),
        }
    }

    /// `self ∘ other`: apply `other` first.
    pub fn compose(&self, other: &Similarity) -> Similarity {
        Similarity {
            a: self.a * other.a - self.b * other.b,
            b: self.b * other.a + self.a * other.b,
            tx: self.a * other.tx - self.b * other.ty + self.tx,
            ty: self.b * other.tx + self.a * other.ty + self.ty,
        }
    }

    /// The least-squares similarity taking `src` onto `dst` (same point count).
    pub fn align(src: &[Vec2], dst: &[Vec2]) -> Similarity {
        let cs = centroid(src);
        let cd = centroid(dst);
        let (mut sxx, mut sxy, mut norm) = (0.0f64, 0.0f64, 0.0f64);
        for (s, d) in src.iter().zip(dst) {
            let (sx, sy) = ((s.x - cs.x) as f64, (s.y - cs.y) as f64);
            let (dx, dy) = ((d.x - cd.x) as f64, (d.y - cd.y) as f64);
            sxx += sx * dx + sy * dy;
            sxy += sx * dy - sy * dx;
            norm += sx * sx + sy * sy;
        }
        if norm <= f64::MIN_POSITIVE {
            return Similarity {
                a: 1.0,
                b: 0.0,
                tx: (cd.x - cs.x) as f64,
                ty: (cd.y - cs.y) as f64,
            };
        }
        let a = sxx / norm;
        let b = sxy / norm;
        let (cx, cy) = (cs.x as f64, cs.y as f64);
        Similarity {
            a,
            b,
            tx: cd.x as f64 - (a * cx - b * cy),
            ty: cd.y as f64 - (b * cx + a * cy),
        }
    }
}

/// `shape` free of head pose: averaged with its mirror image (points swapped by the
/// scheme's left-right permutation `mirror`, reflected, and laid back on `shape` by the
/// least-squares similarity), then aligned onto `reference`. A turned head (yaw) makes a
/// face's two halves unequal and a tilt (roll) turns its axis; the average has neither.
/// Pitch, which keeps the halves equal, stays. The person's own asymmetry goes too.
pub fn pose_free(shape: &[Vec2], mirror: &[usize], reference: &[Vec2]) -> Vec<Vec2> {
    if mirror.len() != shape.len() || reference.len() != shape.len() {
        return shape.to_vec();
    }
    let mirrored = mirror_image(shape, mirror);
    let average: Vec<Vec2> = shape
        .iter()
        .zip(&mirrored)
        .map(|(&p, &m)| 0.5 * (p + m))
        .collect();
    Similarity::align(&average, reference).apply_all(&average)
}

/// `shape`'s mirror image (points swapped by `mirror`, reflected) laid back on `shape`
/// by the least-squares similarity.
fn mirror_image(shape: &[Vec2], mirror: &[usize]) -> Vec<Vec2> {
    let mirrored: Vec<Vec2> = mirror
        .iter()
        .map(|&j| Vec2::new(-shape[j].x, shape[j].y))
        .collect();
    Similarity::align(&mirrored, shape).apply_all(&mirrored)
}

/// How far `shape` is from its own mirror image, in inter-ocular distances (`eyes`):
/// the mean distance of its points from their mirror-image counterparts laid back on it.
/// A frontal face measures its person's own asymmetry (faces68/train: median 0.09, 10th
/// percentile 0.03); a turned head more (`einstein` 0.21, `breakingbad` 0.38, the
/// training faces' 90th percentile 0.24). `None` without a mirror permutation of the
/// shape's length.
pub fn asymmetry(shape: &[Vec2], mirror: Option<&[usize]>, eyes: (usize, usize)) -> Option<f64> {
    let mirror = mirror.filter(|m| m.len() == shape.len() && !shape.is_empty())?;
    // Over the shape's own inter-ocular distance (the laid-back mirror image is smaller
    // the more the two differ).
    Some(normalized_distance(
        &mirror_image(shape, mirror),
        shape,
        eyes,
    ))
}

/// Beyond this [`asymmetry`] a donor's photos show a head turned too far for
/// [`pose_free`] to correct: its mirror average keeps the turn's foreshortening.
pub const TURNED_ASYMMETRY: f64 = 0.25;

/// The mean distance of `a`'s points from `truth`'s, over the distance between `truth`'s
/// outer eye corners `eyes` (the normalized mean error, NME).
pub fn normalized_distance(a: &[Vec2], truth: &[Vec2], eyes: (usize, usize)) -> f64 {
    let iod = truth[eyes.0].distance(truth[eyes.1]).max(1e-6) as f64;
    let sum: f64 = a
        .iter()
        .zip(truth)
        .map(|(p, q)| p.distance(*q) as f64)
        .sum();
    sum / a.len().max(1) as f64 / iod
}

pub fn centroid(points: &[Vec2]) -> Vec2 {
    if points.is_empty() {
        return Vec2::ZERO;
    }
    let mut sx = 0.0f64;
    let mut sy = 0.0f64;
    for p in points {
        sx += p.x as f64;
        sy += p.y as f64;
    }
    let n = points.len() as f64;
    Vec2::new((sx / n) as f32, (sy / n) as f32)
}

/// `(x1, y1, …, xL, yL)`.
pub fn to_vector(shape: &[Vec2]) -> DVector<f64> {
    DVector::from_iterator(
        shape.len() * 2,
        shape.iter().flat_map(|p| [p.x as f64, p.y as f64]),
    )
}

pub fn from_vector(v: &[f64]) -> Vec<Vec2> {
    v.chunks_exact(2)
        .map(|c| Vec2::new(c[0] as f32, c[1] as f32))
        .collect()
}

/// Root of the summed squared distances of the points from their centroid.
pub fn centroid_size(shape: &[Vec2]) -> f64 {
    let c = centroid(shape);
    shape
        .iter()
        .map(|p| ((p.x - c.x) as f64).powi(2) + ((p.y - c.y) as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// The result of generalized Procrustes analysis.
pub struct Procrustes {
    /// The common reference: centered, unit centroid size, canonically oriented.
    pub mean: Vec<Vec2>,
    /// Every input shape aligned onto the mean.
    pub aligned: Vec<Vec<Vec2>>,
    /// For each input, the similarity taking it into the normalized frame.
    pub transforms: Vec<Similarity>,
}

/// Generalized Procrustes analysis (translation, rotation, scale). The mean is centered
/// at the origin with unit centroid size and rotated so that `orient.0 → orient.1` points
/// along +x, which makes the result independent of the pose of the inputs.
pub fn procrustes(shapes: &[Vec<Vec2>], orient: (usize, usize)) -> Procrustes {
    assert!(!shapes.is_empty(), "procrustes needs at least one shape");
    let canonical = |shape: &[Vec2]| -> Vec<Vec2> {
        let c = centroid(shape);
        let size = centroid_size(shape).max(f64::MIN_POSITIVE);
        let d = shape[orient.1] - shape[orient.0];
        let angle = (d.y as f64).atan2(d.x as f64);
        let t = Similarity::new(1.0 / size, -angle, 0.0, 0.0).compose(&Similarity::new(
            1.0,
            0.0,
            -c.x as f64,
            -c.y as f64,
        ));
        t.apply_all(shape)
    };
    let mut mean = canonical(&shapes[0]);
    for _ in 0..100 {
        let aligned: Vec<Vec<Vec2>> = shapes
            .iter()
            .map(|s| Similarity::align(s, &mean).apply_all(s))
            .collect();
        let n = aligned.len() as f64;
        let mut next = vec![Vec2::ZERO; mean.len()];
        for s in &aligned {
            for (m, p) in next.iter_mut().zip(s) {
                *m += *p;
            }
        }
        for m in &mut next {
            *m = (m.as_dvec2() / n).as_vec2();
        }
        let next = canonical(&next);
        let change: f64 = next
            .iter()
            .zip(&mean)
            .map(|(a, b)| (*a - *b).length_squared() as f64)
            .sum::<f64>()
            .sqrt();
        mean = next;
        if change < 1e-7 {
            break;
        }
    }
    let transforms: Vec<Similarity> = shapes.iter().map(|s| Similarity::align(s, &mean)).collect();
    let aligned = shapes
        .iter()
        .zip(&transforms)
        .map(|(s, t)| t.apply_all(s))
        .collect();
    Procrustes {
        mean,
        aligned,
        transforms,
    }
}

/// The indices of `points` on their convex hull, counter-clockwise (y down: as the
/// mesh's triangles), by the monotone chain.
pub fn convex_hull(points: &[Vec2]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| {
        let (p, q) = (points[a], points[b]);
        p.x.total_cmp(&q.x).then(p.y.total_cmp(&q.y))
    });
    let mut hull: Vec<usize> = Vec::with_capacity(2 * points.len());
    for pass in 0..2 {
        let start = hull.len();
        for &i in order.iter() {
            while hull.len() >= start + 2
                && signed_area2(
                    points[hull[hull.len() - 2]],
                    points[hull[hull.len() - 1]],
                    points[i],
                ) <= 0.0
            {
                hull.pop();
            }
            hull.push(i);
        }
        hull.pop();
        if pass == 0 {
            order.reverse();
        }
    }
    hull
}

/// Whether `q` is inside the convex polygon `hull` (indices into `points`, in
/// [`convex_hull`]'s order).
pub fn inside(points: &[Vec2], hull: &[usize], q: Vec2) -> bool {
    hull.len() >= 3
        && (0..hull.len())
            .all(|k| signed_area2(points[hull[k]], points[hull[(k + 1) % hull.len()]], q) >= 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn similarity_inverse_and_compose() {
        let t = Similarity::new(2.5, 0.3, 10.0, -4.0);
        let p = Vec2::new(3.0, 7.0);
        let q = t.inverse().apply(t.apply(p));
        assert!((p - q).length() < 1e-4);
        let u = Similarity::new(0.5, -1.0, 1.0, 2.0);
        let a = t.compose(&u).apply(p);
        let b = t.apply(u.apply(p));
        assert!((a - b).length() < 1e-4);
    }

    #[test]
    fn align_recovers_a_similarity() {
        let src = vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.0, 2.0),
            Vec2::new(3.0, 1.0),
        ];
        let t = Similarity::new(1.7, -0.4, 5.0, 6.0);
        let dst = t.apply_all(&src);
        let est = Similarity::align(&src, &dst);
        assert!((est.a - t.a).abs() < 1e-5 && (est.b - t.b).abs() < 1e-5);
        assert!((est.tx - t.tx).abs() < 1e-4 && (est.ty - t.ty).abs() < 1e-4);
    }
}
