//! Training faces warped toward other training faces' shapes: more faces for the box →
//! shape regressor, each with its own pixels and a shape those pixels show.
//!
//! A training image is warped by the composition's own warp ([`Compositor`], the
//! element's: the tracked shape, its anchor ring and lattice, folds prevented) from its
//! landmarks to a shape part of the way toward another training face's, both aligned in
//! the bundle's normalized frame (so only the other face's geometry comes, not its pose):
//! the eyes, nose, mouth and jaw move with their pixels, the background stays. The same
//! appearance then comes with more than one shape, and the trees cannot learn a face's
//! shape from what its pixels are rather than from where its features lie; and the
//! regressor sees faces whose components have moved as the element moves them.
//!
//! With `mix`, each group of points (the caller's: the eyes, the nose, the mouth, the
//! bare face) goes toward a face of its own, by a fraction of its own: a copy is then a
//! mix of components from different people, as the element's composition is, and the
//! trees cannot learn one component's shape from another's.

use glam::Vec2;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::compose::Compositor;
use super::image::OwnedImage;
use super::shape::Similarity;
use super::train::normalize;
use super::warp::Plane;

/// How many warped copies of each training image the regressor is also trained on, and
/// how far toward another face's shape each goes (a fraction drawn uniform in
/// `[0, toward]`: 0 is the face itself, 1 the other face's geometry); `mix`: each group
/// of points toward a face and by a fraction of its own.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Morph {
    pub copies: usize,
    pub toward: f32,
    pub mix: bool,
}

impl Default for Morph {
    fn default() -> Self {
        Morph {
            copies: 0,
            toward: 0.5,
            mix: false,
        }
    }
}

/// A training face: its grey image and its landmarks in its pixels.
pub struct Face<'a> {
    pub grey: &'a OwnedImage,
    pub shape: &'a [Vec2],
}

/// One warped copy: which face it came from, its grey image and its landmarks.
pub struct Morphed {
    pub from: usize,
    pub grey: OwnedImage,
    pub shape: Vec<Vec2>,
}

/// `morph.copies` warped copies of each of `faces` (`reference`: the bundle's reference
/// shape, which the compositor's ring is laid from), each toward another face drawn at
/// random, or with `morph.mix` each of `groups` (point indices; together every point)
/// toward its own; `seed` makes the draws reproducible. Empty when no copies are asked
/// for, with fewer than two faces, or where the reference cannot be meshed.
pub fn morph_faces(
    faces: &[Face],
    reference: &[Vec2],
    groups: &[&[usize]],
    morph: &Morph,
    seed: u64,
) -> Vec<Morphed> {
    if morph.copies == 0 || faces.len() < 2 {
        return Vec::new();
    }
    // Each point's group: one for the whole face unless mixed.
    let mut group = vec![0usize; reference.len()];
    let n_groups = if morph.mix {
        for (g, points) in groups.iter().enumerate() {
            for &k in points.iter() {
                if let Some(at) = group.get_mut(k) {
                    *at = g;
                }
            }
        }
        groups.len().max(1)
    } else {
        1
    };
    let Ok(compositor) = Compositor::new(reference) else {
        return Vec::new();
    };
    // Each face in the normalized frame, and the similarity back to its pixels.
    let aligned: Vec<(Vec<Vec2>, Similarity)> = faces
        .par_iter()
        .map(|f| {
            let (aligned, to_reference) = normalize(f.shape, reference);
            (aligned, to_reference.inverse())
        })
        .collect();
    // The draws first, in order, so that the copies do not depend on the threads.
    let mut rng = super::regress::Rng::new(seed ^ 0x3c6e_f372_fe94_f82b);
    let mut draws = Vec::with_capacity(faces.len() * morph.copies);
    for i in 0..faces.len() {
        for _ in 0..morph.copies {
            let toward: Vec<(usize, f32)> = (0..n_groups)
                .map(|_| {
                    let mut other = rng.below(faces.len() - 1);
                    if other >= i {
                        other += 1;
                    }
                    (other, rng.unit() * morph.toward)
                })
                .collect();
            draws.push((i, toward));
        }
    }
    draws
        .par_iter()
        .map_init(
            || compositor.clone(),
            |compositor, (i, toward)| {
                let face = &faces[*i];
                let (own, back) = &aligned[*i];
                // The face's own points moved by the aligned difference, in its pixels
                // (the back similarity's linear part: what is not geometry stays).
                let mut shape: Vec<Vec2> = face
                    .shape
                    .iter()
                    .zip(own)
                    .zip(&group)
                    .enumerate()
                    .map(|(k, ((&p, &a), &g))| {
                        let (other, t) = toward[g];
                        let b = aligned[other].0[k];
                        p + back.apply(a + t * (b - a)) - back.apply(a)
                    })
                    .collect();
                let mut grey = face.grey.clone();
                let (w, h) = (grey.width(), grey.height());
                compositor.prepare(face.shape, &mut shape);
                compositor.warp(&mut Plane::grey(grey.data_mut(), w, h));
                Morphed {
                    from: *i,
                    grey,
                    shape,
                }
            },
        )
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 5 × 5 grid of points, about the origin, a unit apart from edge to edge.
    fn grid() -> Vec<Vec2> {
        (0..25)
            .map(|i| Vec2::new((i % 5) as f32 * 0.25 - 0.5, (i / 5) as f32 * 0.25 - 0.5))
            .collect()
    }

    /// The grid as a face's landmarks in a 200 × 200 image.
    fn grid_face(reference: &[Vec2]) -> Vec<Vec2> {
        reference
            .iter()
            .map(|p| Vec2::new(100.0, 100.0) + 80.0 * *p)
            .collect()
    }

    /// A face with a dark dot at its middle point, the other face's middle point further
    /// right and down: each warped copy's dot lies at its new landmark, which moved toward
    /// the other's; a copy toward the face itself is the face.
    #[test]
    fn a_morphed_face_shows_its_new_shape_in_its_pixels() {
        let reference = grid();
        let (w, h) = (200usize, 200usize);
        let a = grid_face(&reference);
        let mut b = a.clone();
        b[12] += Vec2::new(8.0, 5.0);
        let mut grey = OwnedImage::new(w, h, 1);
        grey.data_mut().fill(200);
        for y in 98..=102 {
            for x in 98..=102 {
                grey.data_mut()[y * w + x] = 20;
            }
        }
        let other = OwnedImage::new(w, h, 1);
        let faces = [
            Face {
                grey: &grey,
                shape: &a,
            },
            Face {
                grey: &other,
                shape: &b,
            },
        ];
        let full = Morph {
            copies: 4,
            toward: 1.0,
            mix: false,
        };
        let copies = morph_faces(&faces, &reference, &[], &full, 7);
        assert_eq!(copies.len(), 8);
        let mut furthest = 0.0f32;
        for c in copies.iter().filter(|c| c.from == 0) {
            let moved = c.shape[12] - a[12];
            furthest = furthest.max(moved.length());
            // Toward b's point, no further; the others as good as still (the alignment
            // of b with one point moved turns and shifts it a little).
            assert!(moved.length() <= (b[12] - a[12]).length() + 0.1, "{moved}");
            assert!(moved.dot(b[12] - a[12]) >= 0.0, "{moved}");
            for i in (0..25).filter(|&i| i != 12) {
                assert!((c.shape[i] - a[i]).length() < 0.6, "point {i}");
            }
            // The dot is where the point now is.
            let p = c.shape[12];
            let at = c.grey.data()[p.y.round() as usize * w + p.x.round() as usize];
            assert!(at < 60, "grey {at} at the moved point {p}");
        }
        assert!(furthest > 2.0, "no copy moved far: {furthest}");
        let none = Morph {
            copies: 1,
            toward: 0.0,
            mix: false,
        };
        let same = morph_faces(&faces, &reference, &[], &none, 7);
        assert_eq!(same[0].grey.data(), grey.data());
        assert!(
            same[0]
                .shape
                .iter()
                .zip(&a)
                .all(|(p, q)| (*p - *q).length() < 1e-3)
        );
        assert!(morph_faces(&faces, &reference, &[], &Morph::default(), 7).is_empty());
    }

    /// Two points of different groups, each moved in the other face: a whole-face copy
    /// moves both by one fraction of their way, a mixed copy each group by its own.
    #[test]
    fn a_mixed_copy_moves_each_group_by_its_own_fraction() {
        let reference = grid();
        let (w, h) = (200usize, 200usize);
        let a = grid_face(&reference);
        let mut b = a.clone();
        b[6] += Vec2::new(0.0, 6.0);
        b[18] += Vec2::new(0.0, -6.0);
        let grey = OwnedImage::new(w, h, 1);
        let faces = [
            Face {
                grey: &grey,
                shape: &a,
            },
            Face {
                grey: &grey,
                shape: &b,
            },
        ];
        let upper: Vec<usize> = (0..13).collect();
        let lower: Vec<usize> = (13..25).collect();
        let groups = [&upper[..], &lower[..]];
        // Each copy's fractions of point 6's and point 18's ways (vertical moves).
        let fractions = |mix: bool| -> Vec<(f32, f32)> {
            let morph = Morph {
                copies: 8,
                toward: 1.0,
                mix,
            };
            morph_faces(&faces, &reference, &groups, &morph, 11)
                .iter()
                .filter(|c| c.from == 0)
                .map(|c| {
                    let f = |k: usize| (c.shape[k].y - a[k].y) / (b[k].y - a[k].y);
                    (f(6), f(18))
                })
                .collect()
        };
        let whole = fractions(false);
        assert_eq!(whole.len(), 8);
        for (f6, f18) in &whole {
            assert!((f6 - f18).abs() < 0.02, "one fraction: {f6} and {f18}");
        }
        let mixed = fractions(true);
        let apart = mixed
            .iter()
            .map(|(f6, f18)| (f6 - f18).abs())
            .fold(0.0, f32::max);
        assert!(apart > 0.2, "the groups moved together: {mixed:?}");
        for (f6, f18) in &mixed {
            assert!((-0.02..=1.02).contains(f6) && (-0.02..=1.02).contains(f18));
        }
    }
}
