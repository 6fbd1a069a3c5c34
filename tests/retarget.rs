//! Retargeting (eqs. 7–8) against an independent computation, and the compositor.

mod common;

use facecompose::engine::model::Bundle;
use facecompose::engine::retarget::{Donors, Retargeter};
use facecompose::engine::scheme::Component;
use facecompose::engine::shape::Similarity;

fn bundle() -> Bundle {
    Bundle::from_bytes(include_bytes!("../models/default.fcb")).unwrap()
}

#[test]
fn no_donor_leaves_the_shape_alone() {
    let b = bundle();
    let franck = b.identity("franck").unwrap();
    let q = Similarity::new(120.0, 0.1, 200.0, 150.0);
    let tracked = q.apply_all(&franck.mean_shape);
    let mut r = Retargeter::new(&b, "franck", &Donors::default()).unwrap();
    let mut out = Vec::new();
    r.retarget(&tracked, true, &mut out);
    let err = tracked
        .iter()
        .zip(&out)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0f32, f32::max);
    assert!(err < 1e-3, "max {err}");
    let donors: Donors = Component::ALL.map(|_| Some("franck".to_string()));
    let mut r = Retargeter::new(&b, "franck", &donors).unwrap();
    r.retarget(&tracked, true, &mut out);
    let err = tracked
        .iter()
        .zip(&out)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0f32, f32::max);
    assert!(
        err < 1e-3,
        "the tracked identity as its own donor keeps the shape: {err} px"
    );
}

/// The tracked identity's own neutral (its mean) takes a single-photo donor's mean in
/// every component: ΔF = 0 in eq. 7, so eq. 8 gives `S^new_0`, placed by the donor's bare
/// face: the whole shape is the donor's mean up to the tracked similarity.
#[test]
fn a_neutral_face_takes_the_donors_mean_shape() {
    let b = bundle();
    let franck = b.identity("franck").unwrap();
    let ein = b.identity("einstein").unwrap();
    let q = Similarity::new(100.0, 0.0, 200.0, 150.0);
    let tracked = q.apply_all(&franck.mean_shape);
    let donors: Donors = Component::ALL.map(|_| Some("einstein".to_string()));
    let mut r = Retargeter::new(&b, "franck", &donors).unwrap();
    let mut out = Vec::new();
    r.retarget(&tracked, true, &mut out);
    let e = Similarity::align(&ein.mean_shape, &out).apply_all(&ein.mean_shape);
    let err = e
        .iter()
        .zip(&out)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0f32, f32::max);
    // Not exact: a component's mean is the mean of its centered points, which is not
    // the centered mean shape's component when the similarity varies across photos.
    assert!(
        err < 0.25,
        "largest distance to the donor's mean {err} px on a 100 px face"
    );
    let moved = tracked
        .iter()
        .zip(&out)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0f32, f32::max);
    assert!(
        moved > 2.0,
        "the donor's geometry differs visibly: {moved} px"
    );
}
