//! Principal component analysis (paper eqs. 1–3) with variance-retained truncation.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// A linear model `x = mean + basis · p`: orthonormal columns, eigenvalues of the sample
/// covariance (eq. 1, 1/(N−1)) in descending order.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearModel {
    pub mean: DVector<f32>,
    pub basis: DMatrix<f32>,
    pub eigenvalues: Vec<f32>,
}

impl LinearModel {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    pub fn n_components(&self) -> usize {
        self.basis.ncols()
    }

    /// `basisᵀ (x − mean)`.
    pub fn project(&self, x: &DVector<f32>) -> DVector<f32> {
        self.basis.tr_mul(&(x - &self.mean))
    }

    /// `mean + basis · p`.
    pub fn reconstruct(&self, p: &DVector<f32>) -> DVector<f32> {
        &self.mean + &self.basis * p
    }
}

/// What PCA kept.
#[derive(Clone, Debug)]
pub struct PcaResult {
    pub model: LinearModel,
    /// Fraction of the total variance the kept components explain.
    pub variance_retained: f64,
}

/// PCA of the rows of `samples` (N × D), keeping the fewest components that explain
/// `variance` of the total (at most `max_components`, at most N − 1). Uses the N × N Gram
/// matrix when N < D.
pub fn pca(samples: &DMatrix<f64>, variance: f64, max_components: usize) -> PcaResult {
    let (n, d) = samples.shape();
    let mean = samples.row_mean().transpose();
    if n < 2 {
        return PcaResult {
            model: LinearModel {
                mean: mean.map(|v| v as f32),
                basis: DMatrix::zeros(d, 0),
                eigenvalues: Vec::new(),
            },
            variance_retained: 1.0,
        };
    }
    let mut centered = samples.clone();
    for mut row in centered.row_iter_mut() {
        row -= mean.transpose();
    }
    let denom = (n - 1) as f64;
    let (values, vectors) = if d <= n {
        let cov = centered.tr_mul(&centered) / denom;
        let eig = SymmetricEigen::new(cov);
        (eig.eigenvalues, eig.eigenvectors)
    } else {
        // Eigenvectors of X Xᵀ give those of Xᵀ X through Xᵀ v / ‖Xᵀ v‖.
        let gram = &centered * centered.transpose() / denom;
        let eig = SymmetricEigen::new(gram);
        let mut vecs = centered.tr_mul(&eig.eigenvectors);
        for mut c in vecs.column_iter_mut() {
            let norm = c.norm();
            if norm > 0.0 {
                c /= norm;
            }
        }
        (eig.eigenvalues, vecs)
    };
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let total: f64 = values.iter().filter(|v| **v > 0.0).sum();
    let limit = max_components.min(n - 1).min(d);
    let mut kept = Vec::new();
    let mut acc = 0.0;
    for &i in &order {
        if kept.len() >= limit || values[i] <= total * 1e-12 {
            break;
        }
        if total > 0.0 && acc / total >= variance {
            break;
        }
        acc += values[i];
        kept.push(i);
    }
    let mut basis = DMatrix::<f32>::zeros(d, kept.len());
    for (j, &i) in kept.iter().enumerate() {
        let col = vectors.column(i);
        // Sign convention: the largest-magnitude entry is positive, so that results are
        // reproducible.
        let imax = col.iamax();
        let sign = if col[imax] < 0.0 { -1.0 } else { 1.0 };
        for r in 0..d {
            basis[(r, j)] = (sign * col[r]) as f32;
        }
    }
    let eigenvalues = kept.iter().map(|&i| values[i] as f32).collect();
    PcaResult {
        model: LinearModel {
            mean: mean.map(|v| v as f32),
            basis,
            eigenvalues,
        },
        variance_retained: if total > 0.0 { acc / total } else { 1.0 },
    }
}

/// `basis` (orthonormal columns) with `columns` appended, each orthonormalized against
/// the basis and the columns before it by Gram–Schmidt (applied twice for stability);
/// one numerically in their span is dropped. The basis is taken as it is (the fitter's
/// comes from a bundle, whose loader checks it orthonormal), so only the new columns
/// cost anything: a product with the basis each, not the basis against itself.
pub fn extend_orthonormal(basis: &DMatrix<f64>, columns: &[DVector<f64>]) -> DMatrix<f64> {
    let mut out = basis.clone();
    for c in columns {
        let mut v = c.clone();
        for _ in 0..2 {
            // v −= Q (Qᵀ v), with the columns accepted so far.
            let d = out.tr_mul(&v);
            v.gemv(-1.0, &out, &d, 1.0);
        }
        let norm = v.norm();
        if norm > 1e-8 * c.norm().max(1e-30) && norm > 1e-12 {
            let k = out.ncols();
            out = out.insert_column(k, 0.0);
            out.set_column(k, &(v / norm));
        }
    }
    out
}

/// Largest deviation of `BᵀB` from the identity.
pub fn orthonormality_error(basis: &DMatrix<f32>) -> f32 {
    let b = basis.map(|v| v as f64);
    // (The product kernel, not `tr_mul`'s dot per entry: four times faster on a
    // texture basis, which makes this check a visible part of loading a bundle.)
    let g = b.transpose() * &b;
    let mut worst = 0.0f64;
    for i in 0..g.nrows() {
        for j in 0..g.ncols() {
            let target = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((g[(i, j)] - target).abs());
        }
    }
    worst as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> DMatrix<f64> {
        // 40 samples in 6-D on a 2-D plane plus small noise.
        DMatrix::from_fn(40, 6, |i, j| {
            let a = (i as f64 * 0.7).sin() * 3.0;
            let b = (i as f64 * 1.3).cos();
            let noise = ((i * 7 + j * 13) % 11) as f64 * 1e-3;
            a * [1.0, 0.5, 0.0, -1.0, 0.2, 0.1][j]
                + b * [0.0, 1.0, 1.0, 0.3, -0.5, 0.0][j]
                + noise
                + j as f64
        })
    }

    #[test]
    fn reconstructs_training_set_within_retained_variance() {
        let x = samples();
        let r = pca(&x, 0.999, 10);
        let m = &r.model;
        assert!(orthonormality_error(&m.basis) < 1e-5);
        let total_var: f64 = {
            let mean = x.row_mean();
            x.row_iter()
                .map(|row| (row - &mean).norm_squared())
                .sum::<f64>()
        };
        let mut resid = 0.0;
        for row in x.row_iter() {
            let v = row.transpose().map(|v| v as f32);
            let back = m.reconstruct(&m.project(&v));
            resid += (back - v).map(|e| e as f64).norm_squared();
        }
        assert!(resid / total_var <= 1.0 - r.variance_retained + 1e-4);
        assert!(m.eigenvalues.windows(2).all(|w| w[0] >= w[1]));
    }

    #[test]
    fn gram_path_matches_covariance_path() {
        let x = samples();
        let narrow = x.columns(0, 6).into_owned();
        let few = narrow.rows(0, 4).into_owned(); // N = 4 < D = 6: Gram
        let r = pca(&few, 1.0, 10).model;
        let mean = few.row_mean();
        let mut c = few.clone();
        for mut row in c.row_iter_mut() {
            row -= &mean;
        }
        let cov = c.tr_mul(&c) / 3.0;
        let eig = SymmetricEigen::new(cov);
        let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
        ev.sort_by(|a, b| b.total_cmp(a));
        for (a, b) in r.eigenvalues.iter().zip(ev) {
            assert!((*a as f64 - b).abs() < 1e-4 * b.max(1.0));
        }
    }

    /// New columns come out orthonormal to the basis and to each other, the basis
    /// unchanged, and a column in their span dropped; from an empty basis the result
    /// spans the columns given.
    #[test]
    fn extending_an_orthonormal_basis_keeps_it_and_orthonormalizes_the_rest() {
        // Pseudo-random columns of 12 entries.
        let x = DMatrix::from_fn(12, 7, |i, j| {
            ((i * 7919 + j * 104_729) % 1009) as f64 / 1009.0 - 0.5
        });
        let (d, n) = (x.nrows(), 5);
        let cols: Vec<DVector<f64>> = (0..n).map(|j| x.column(j).into_owned()).collect();
        let q = extend_orthonormal(&DMatrix::zeros(d, 0), &cols);
        assert_eq!(q.ncols(), n);
        assert!(orthonormality_error(&q.map(|v| v as f32)) < 1e-6);
        // Each column lies in the span: Q Qᵀ c = c.
        for c in &cols {
            assert!((&q * q.tr_mul(c) - c).norm() < 1e-9 * c.norm());
        }
        let basis = q.columns(0, 3).into_owned();
        let extra = [
            x.column(n).into_owned(),
            // In the span of the basis and the column before: dropped.
            basis.column(1) * 2.0 - x.column(n) * 0.5,
            x.column(n + 1).into_owned(),
        ];
        let e = extend_orthonormal(&basis, &extra);
        assert_eq!(e.ncols(), 5);
        assert_eq!(e.columns(0, 3), basis.columns(0, 3));
        assert!(orthonormality_error(&e.map(|v| v as f32)) < 1e-6);
    }
}
