//! The triangle mesh of the reference shape (Delaunay, by spade): its triangles, their
//! corners on a shape and which of them fold over (the warps over it: [`super::warp`]).

use glam::Vec2;
use spade::{DelaunayTriangulation, Point2, Triangulation};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum MeshError {
    #[error("the mesh needs at least 3 distinct points, got {0}")]
    TooFewPoints(usize),
    #[error("point {index} ({x}, {y}) cannot be triangulated: {why}")]
    BadPoint {
        index: usize,
        x: f32,
        y: f32,
        why: String,
    },
    #[error("triangle {triangle} names point {point}, but the shape has {n_points} points")]
    IndexOutOfRange {
        triangle: usize,
        point: u32,
        n_points: usize,
    },
    #[error("triangle {0} repeats a point")]
    Degenerate(usize),
}

/// Triangles over the points of a shape, counter-clockwise in the reference shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    pub triangles: Vec<[u32; 3]>,
}

/// Twice the signed area of (a, b, c); positive when counter-clockwise (y down: clockwise
/// on screen).
#[inline]
pub fn signed_area2(a: Vec2, b: Vec2, c: Vec2) -> f32 {
    (b - a).perp_dot(c - a)
}

impl Mesh {
    /// Delaunay triangulation of `points`.
    pub fn delaunay(points: &[Vec2]) -> Result<Mesh, MeshError> {
        if points.len() < 3 {
            return Err(MeshError::TooFewPoints(points.len()));
        }
        let mut tri: DelaunayTriangulation<Point2<f64>> = DelaunayTriangulation::new();
        let mut handle_to_point = Vec::new();
        for (index, p) in points.iter().enumerate() {
            let h = tri
                .insert(Point2::new(p.x as f64, p.y as f64))
                .map_err(|e| MeshError::BadPoint {
                    index,
                    x: p.x,
                    y: p.y,
                    why: format!("{e:?}"),
                })?;
            if h.index() != handle_to_point.len() {
                return Err(MeshError::BadPoint {
                    index,
                    x: p.x,
                    y: p.y,
                    why: "it coincides with an earlier point".into(),
                });
            }
            handle_to_point.push(index as u32);
        }
        let mut triangles: Vec<[u32; 3]> = tri
            .inner_faces()
            .map(|f| {
                let v = f.vertices();
                [
                    handle_to_point[v[0].fix().index()],
                    handle_to_point[v[1].fix().index()],
                    handle_to_point[v[2].fix().index()],
                ]
            })
            .collect();
        for t in &mut triangles {
            let [a, b, c] = t.map(|i| points[i as usize]);
            if signed_area2(a, b, c) < 0.0 {
                t.swap(1, 2);
            }
            // Canonical order: smallest index first, orientation kept.
            let m = (0..3).min_by_key(|&k| t[k]).unwrap_or(0);
            t.rotate_left(m);
        }
        triangles.sort();
        if triangles.is_empty() {
            return Err(MeshError::TooFewPoints(points.len()));
        }
        Ok(Mesh { triangles })
    }

    pub fn validate(&self, n_points: usize) -> Result<(), MeshError> {
        for (i, t) in self.triangles.iter().enumerate() {
            for &p in t {
                if p as usize >= n_points {
                    return Err(MeshError::IndexOutOfRange {
                        triangle: i,
                        point: p,
                        n_points,
                    });
                }
            }
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return Err(MeshError::Degenerate(i));
            }
        }
        Ok(())
    }

    #[inline]
    pub fn corners(&self, t: usize, shape: &[Vec2]) -> [Vec2; 3] {
        self.triangles[t].map(|i| shape[i as usize])
    }

    /// Triangles whose orientation in `shape` differs from the reference orientation
    /// (counter-clockwise), i.e. that fold over.
    pub fn folded<'a>(&'a self, shape: &'a [Vec2]) -> impl Iterator<Item = usize> + 'a {
        (0..self.triangles.len()).filter(move |&t| {
            let [a, b, c] = self.corners(t, shape);
            signed_area2(a, b, c) <= 0.0
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delaunay_of_a_square_with_center() {
        let pts = [
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(10.0, 10.0),
            Vec2::new(0.0, 10.0),
            Vec2::new(5.0, 5.0),
        ];
        let m = Mesh::delaunay(&pts).unwrap();
        assert_eq!(m.triangles.len(), 4);
        m.validate(5).unwrap();
        assert_eq!(m.folded(&pts).count(), 0);
        let mut flipped = pts;
        flipped[4] = Vec2::new(15.0, 5.0);
        assert!(m.folded(&flipped).count() > 0);
        assert!(Mesh::delaunay(&pts[..2]).is_err());
    }
}
