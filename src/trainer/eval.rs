//! How well a bundle's shape model explains held-out shapes: each shape is aligned to
//! the AAM's mean, projected onto its eigen-shapes (eq. 3), rebuilt, and taken back;
//! the error is the mean point distance over the inter-ocular distance (outer eye
//! corners).

use glam::Vec2;
use nalgebra::DVector;
use serde::Serialize;

use crate::engine::model::Aam;
use crate::engine::scheme::Scheme;
use crate::engine::shape::{Similarity, from_vector, to_vector};

/// Mean point error of `a` against `truth`, over the truth's outer-eye-corner distance.
pub fn normalized_error(scheme: &Scheme, a: &[Vec2], truth: &[Vec2]) -> f64 {
    let (r, l) = scheme.outer_eye_corners;
    let iod = truth[r].distance(truth[l]).max(1e-6) as f64;
    let sum: f64 = a
        .iter()
        .zip(truth)
        .map(|(p, q)| p.distance(*q) as f64)
        .sum();
    sum / a.len().max(1) as f64 / iod
}

/// `shape` rebuilt from the AAM's shape model.
pub fn reconstruct(aam: &Aam, shape: &[Vec2]) -> Vec<Vec2> {
    let pdm = &aam.shape.pdm;
    let mean = from_vector(&pdm.mean.iter().map(|v| *v as f64).collect::<Vec<_>>());
    let t = Similarity::align(shape, &mean);
    let v: DVector<f32> = to_vector(&t.apply_all(shape)).map(|x| x as f32);
    let back = pdm.reconstruct(&pdm.project(&v));
    let pts = from_vector(&back.iter().map(|x| *x as f64).collect::<Vec<_>>());
    t.inverse().apply_all(&pts)
}

/// Summary of per-shape errors.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ErrorSummary {
    pub shapes: usize,
    pub nme_mean: f64,
    pub nme_median: f64,
    pub nme_max: f64,
}

pub fn summarize(errors: &[f64]) -> ErrorSummary {
    let mut s = errors.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    let median = match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => s[n / 2],
        _ => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    };
    ErrorSummary {
        shapes: n,
        nme_mean: if n > 0 {
            s.iter().sum::<f64>() / n as f64
        } else {
            f64::NAN
        },
        nme_median: median,
        nme_max: s.last().copied().unwrap_or(f64::NAN),
    }
}
