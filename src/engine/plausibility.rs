//! How plausible a shape is as a face, and the bound that keeps a synthesized shape one:
//! its squared Mahalanobis distance `D² = Σ b_j² / λ_j` in the generic shape model (the
//! PDM of the generic AAM, eq. 3), `b = Φᵀ(x − S0)` for the shape `x` laid on the mean
//! `S0` by the least-squares similarity (so that pose does not count).
//!
//! A composition that mixes components of different people can leave the space of faces
//! (a jaw too wide for the eyes, features pushed apart); [`Plausibility::bound`] moves it
//! back toward the tracked shape, along the straight line between the two, until its
//! distance is within the bound, so that the tracked expression and pose are kept and a
//! composition inside the bound is untouched.

use glam::Vec2;
use nalgebra::DMatrix;

use super::model::Bundle;
use super::shape::Similarity;

/// The share of a Gaussian shape model's faces inside the bound, and the standard normal
/// quantile of that share. Real faces are heavier-tailed than the model's Gaussian: with
/// the default bundle (31 eigen-shapes) this point, 61.1, is where the 99th percentile of
/// the held-out faces of faces68/test lies (62.2; its 99 % point, 52.2, left 2.7 % of them
/// beyond and moved half of the webcam clip's default compositions).
pub const PLAUSIBLE_SHARE: f64 = 0.999;
const PLAUSIBLE_Z: f64 = 3.090_232_3;

/// The [`PLAUSIBLE_SHARE`] quantile of the χ² distribution with `k` degrees of freedom
/// (Wilson–Hilferty: `(χ²/k)^(1/3)` is close to normal with mean `1 − 2/(9k)` and
/// variance `2/(9k)`; above the exact quantile by 0.6 % for k = 10, 0.3 % for k = 20,
/// 0.2 % for k = 31).
pub fn chi_square_quantile(k: usize) -> f64 {
    let k = k.max(1) as f64;
    let v = 2.0 / (9.0 * k);
    k * (1.0 - v + PLAUSIBLE_Z * v.sqrt()).powi(3)
}

/// The generic shape model as a plausibility measure. Allocates nothing after
/// [`Plausibility::new`].
#[derive(Clone, Debug)]
pub struct Plausibility {
    mean: Vec<Vec2>,
    /// 2n × k, orthonormal columns.
    basis: DMatrix<f32>,
    inv_variance: Vec<f32>,
    limit: f32,
    aligned: Vec<Vec2>,
    line: Vec<Vec2>,
}

impl Plausibility {
    /// The measure of `bundle`'s generic shape model (`None` when the generic identity
    /// has no AAM), with the bound at [`PLAUSIBLE_SHARE`] of the model's faces.
    pub fn new(bundle: &Bundle) -> Option<Plausibility> {
        let pdm = &bundle.generic.aam.as_ref()?.shape.pdm;
        let k = pdm.n_components();
        if k == 0 || pdm.dim() != 2 * bundle.scheme.n_points {
            return None;
        }
        let mean: Vec<Vec2> = pdm
            .mean
            .as_slice()
            .chunks_exact(2)
            .map(|c| Vec2::new(c[0], c[1]))
            .collect();
        Some(Plausibility {
            aligned: vec![Vec2::ZERO; mean.len()],
            line: vec![Vec2::ZERO; mean.len()],
            mean,
            basis: pdm.basis.clone(),
            inv_variance: pdm
                .eigenvalues
                .iter()
                .map(|&l| 1.0 / l.max(1e-12))
                .collect(),
            limit: chi_square_quantile(k) as f32,
        })
    }

    /// The bound on `D²`.
    pub fn limit(&self) -> f32 {
        self.limit
    }

    /// `D²` of `shape` (any pose); 0 for a shape of another point count.
    pub fn distance2(&mut self, shape: &[Vec2]) -> f32 {
        if shape.len() != self.mean.len() {
            return 0.0;
        }
        let t = Similarity::align(shape, &self.mean);
        for (a, &p) in self.aligned.iter_mut().zip(shape) {
            *a = t.apply(p);
        }
        let mut d2 = 0.0;
        for (j, w) in self.inv_variance.iter().enumerate() {
            let col = self.basis.column(j);
            let b: f32 = self
                .aligned
                .iter()
                .zip(&self.mean)
                .enumerate()
                .map(|(i, (a, m))| (a.x - m.x) * col[2 * i] + (a.y - m.y) * col[2 * i + 1])
                .sum();
            d2 += b * b * w;
        }
        d2
    }

    /// Moves `synthesized` toward `tracked` (same frame, same point count) until its `D²`
    /// is within the bound, or within the tracked shape's own where that is beyond it
    /// (an extreme expression is the person's, not the composition's). Returns the share
    /// of the move from `tracked` to `synthesized` that was kept (1: untouched).
    pub fn bound(&mut self, tracked: &[Vec2], synthesized: &mut [Vec2]) -> f32 {
        if tracked.len() != synthesized.len() {
            return 1.0;
        }
        // A relative margin, so that a composition equal to the tracked shape but for
        // rounding is not taken to be beyond it.
        const MARGIN: f32 = 1.0 + 1e-4;
        let ds = self.distance2(synthesized);
        if ds <= self.limit * MARGIN {
            return 1.0;
        }
        let limit = self.limit.max(self.distance2(tracked));
        if ds <= limit * MARGIN {
            return 1.0;
        }
        // D² along the line from the tracked shape is close to a quadratic with its
        // minimum near the tracked end: bisect for the largest share within the limit.
        let mut line = std::mem::take(&mut self.line);
        let (mut lo, mut hi) = (0.0f32, 1.0f32);
        for _ in 0..12 {
            let s = 0.5 * (lo + hi);
            for ((o, t), y) in line.iter_mut().zip(tracked).zip(synthesized.iter()) {
                *o = t.lerp(*y, s);
            }
            if self.distance2(&line) <= limit {
                lo = s;
            } else {
                hi = s;
            }
        }
        self.line = line;
        for (y, t) in synthesized.iter_mut().zip(tracked) {
            *y = t.lerp(*y, lo);
        }
        lo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against tabulated 99.9 % points of χ².
    #[test]
    fn chi_square_quantiles() {
        for (k, table) in [(10, 29.588), (20, 45.315), (31, 61.098), (40, 73.402)] {
            let q = chi_square_quantile(k);
            assert!(
                (q - table).abs() / table < 0.007,
                "k {k}: {q} against {table}"
            );
        }
    }
}
