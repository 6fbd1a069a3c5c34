//! Facial components cut out of a full shape (paper Sec. III-A): each centered on its own
//! center, the bare face holding the jaw plus the four feature centers.

use glam::Vec2;

use super::scheme::{Component, Scheme};

/// The center of component `c` of `shape`: the centroid of its points (bare face: of the
/// jaw points then the centers of [`Component::FEATURES`]), summed in f64 as
/// [`centroid`](super::shape::centroid) does. Allocates nothing.
pub fn component_center(scheme: &Scheme, shape: &[Vec2], c: Component) -> Vec2 {
    let (mut sx, mut sy, mut n) = (0.0f64, 0.0f64, 0usize);
    for &i in scheme.points(c) {
        sx += shape[i].x as f64;
        sy += shape[i].y as f64;
        n += 1;
    }
    if c == Component::BareFace {
        for f in Component::FEATURES {
            let p = component_center(scheme, shape, f);
            sx += p.x as f64;
            sy += p.y as f64;
            n += 1;
        }
    }
    if n == 0 {
        return Vec2::ZERO;
    }
    Vec2::new((sx / n as f64) as f32, (sy / n as f64) as f32)
}

/// Component `c` of `shape` centered on its center, as `(x1, y1, …)` in the first
/// `2 · scheme.component_len(c)` values of `out` (bare face: the jaw, then the feature
/// centers); returns the center. Allocates nothing.
pub fn centered_component_into(
    scheme: &Scheme,
    shape: &[Vec2],
    c: Component,
    out: &mut [f32],
) -> Vec2 {
    let center = component_center(scheme, shape, c);
    let idx = scheme.points(c);
    for (k, &i) in idx.iter().enumerate() {
        let p = shape[i] - center;
        out[2 * k] = p.x;
        out[2 * k + 1] = p.y;
    }
    if c == Component::BareFace {
        for (m, f) in Component::FEATURES.iter().enumerate() {
            let p = component_center(scheme, shape, *f) - center;
            out[2 * (idx.len() + m)] = p.x;
            out[2 * (idx.len() + m) + 1] = p.y;
        }
    }
    center
}

/// Component `c` of `shape` centered on its center, as `(x1, y1, …)`.
pub fn centered_component(scheme: &Scheme, shape: &[Vec2], c: Component) -> Vec<f64> {
    let mut out = vec![0.0f32; 2 * scheme.component_len(c)];
    centered_component_into(scheme, shape, c, &mut out);
    out.into_iter().map(f64::from).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_are_centered() {
        let scheme = Scheme::ibug68();
        let shape: Vec<Vec2> = (0..68)
            .map(|i| Vec2::new((i * 7 % 13) as f32, (i * 5 % 11) as f32))
            .collect();
        for c in Component::ALL {
            let v = centered_component(&scheme, &shape, c);
            assert_eq!(v.len(), 2 * scheme.component_len(c));
            let sx: f64 = v.iter().step_by(2).sum();
            let sy: f64 = v.iter().skip(1).step_by(2).sum();
            assert!(sx.abs() < 1e-3 && sy.abs() < 1e-3);
        }
    }
}
