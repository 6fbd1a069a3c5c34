//! Facial components cut out of a full shape (paper Sec. III-A): each centered on its own
//! center, the bare face holding the jaw plus the four feature centers.

use glam::Vec2;

use super::scheme::{Component, Scheme};
use super::shape::centroid;

/// The points of component `c` of `shape` (bare face: jaw then the centers of
/// [`Component::FEATURES`]), and their center.
pub fn component_points(scheme: &Scheme, shape: &[Vec2], c: Component) -> (Vec<Vec2>, Vec2) {
    let mut pts: Vec<Vec2> = scheme.points(c).iter().map(|&i| shape[i]).collect();
    if c == Component::BareFace {
        for f in Component::FEATURES {
            let fp: Vec<Vec2> = scheme.points(f).iter().map(|&i| shape[i]).collect();
            pts.push(centroid(&fp));
        }
    }
    let center = centroid(&pts);
    (pts, center)
}

/// Component `c` of `shape` centered on its center, as `(x1, y1, …)`.
pub fn centered_component(scheme: &Scheme, shape: &[Vec2], c: Component) -> Vec<f64> {
    let (pts, center) = component_points(scheme, shape, c);
    pts.iter()
        .flat_map(|p| [(p.x - center.x) as f64, (p.y - center.y) as f64])
        .collect()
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
