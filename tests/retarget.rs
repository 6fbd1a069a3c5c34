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

fn max_distance(a: &[glam::Vec2], b: &[glam::Vec2]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(p, q)| p.distance(*q))
        .fold(0.0, f32::max)
}

/// Tracked by the generic model, a person's own geometry must not reach the donor: after
/// the neutral is estimated from the person's first frames, their neutral face takes the
/// donor's mean, as it does when the person's own model tracks.
#[test]
fn generic_tracking_estimates_the_neutral_online() {
    let b = bundle();
    let franck = b.identity("franck").unwrap();
    let q = Similarity::new(150.0, -0.05, 320.0, 240.0);
    let neutral = q.apply_all(&franck.mean_shape);
    let donors: Donors = Component::ALL.map(|_| Some("takeo".to_string()));
    let mut own = Retargeter::new(&b, "franck", &donors).unwrap();
    let mut expected = Vec::new();
    own.retarget(&neutral, true, &mut expected);

    let mut generic = Retargeter::new(&b, "generic", &donors).unwrap();
    assert!(generic.estimates_neutral());
    let mut out = Vec::new();
    for _ in 0..facecompose::engine::retarget::NEUTRAL_FRAMES {
        generic.retarget(&neutral, true, &mut out);
    }
    assert!(generic.neutral().is_complete());
    // Not exact: the own model's component means are means of centered components over
    // its frames, a little off the components of its mean shape (see above).
    let err = max_distance(&out, &expected);
    assert!(
        err < 0.5,
        "estimated neutral: {err} px from the own-model result"
    );

    // The generic mean in place of the estimate lets franck's identity through.
    let mut no_estimate = Retargeter::new(&b, "generic", &donors).unwrap();
    let generic_mean = q.apply_all(&b.generic.mean_shape);
    for _ in 0..facecompose::engine::retarget::NEUTRAL_FRAMES {
        no_estimate.retarget(&generic_mean, true, &mut out);
    }
    no_estimate.retarget(&neutral, false, &mut out);
    let leak = max_distance(&out, &expected);
    eprintln!("own-model vs estimated neutral: {err:.2} px; generic mean as neutral: {leak:.2} px");
    assert!(
        leak > 4.0 * err,
        "without the estimate the identity leaks: {leak} px"
    );

    // New donors for the same person keep the estimate.
    let other: Donors = Component::ALL.map(|_| Some("big-eyes".to_string()));
    let mut renamed = Retargeter::new(&b, "generic", &other).unwrap();
    renamed.adopt_neutral(&generic);
    assert!(renamed.neutral().is_complete());

    // Calibrating again starts over from the next frames.
    generic.calibrate();
    assert_eq!(generic.neutral().frames(), 0);
    generic.retarget(&generic_mean, true, &mut out);
    assert_eq!(generic.neutral().frames(), 1);
}

/// Strength 0 keeps the tracked geometry, 1 gives the donor's, ½ lies halfway; a
/// component's own strength scales only its points.
#[test]
fn strength_blends_overall_and_per_component() {
    use facecompose::engine::retarget::Strength;
    let b = bundle();
    let franck = b.identity("franck").unwrap();
    let tracked = Similarity::new(150.0, 0.0, 320.0, 240.0).apply_all(&franck.mean_shape);
    let donors: Donors = Component::ALL.map(|_| Some("round-face".to_string()));
    let mut r = Retargeter::new(&b, "franck", &donors).unwrap();
    let mut full = Vec::new();
    r.retarget(&tracked, false, &mut full);
    let mut out = Vec::new();
    r.set_strength(Strength {
        overall: 0.0,
        component: [1.0; 5],
    });
    r.retarget(&tracked, false, &mut out);
    assert!(max_distance(&out, &tracked) < 1e-3);
    r.set_strength(Strength {
        overall: 0.5,
        component: [1.0; 5],
    });
    r.retarget(&tracked, false, &mut out);
    let half: Vec<glam::Vec2> = tracked
        .iter()
        .zip(&full)
        .map(|(a, b)| a.lerp(*b, 0.5))
        .collect();
    assert!(max_distance(&out, &half) < 1e-2);
    // Only the nose's shape: the other components stay where they were tracked.
    let mut only_nose = [0.0; 5];
    only_nose[Component::Nose.index()] = 1.0;
    r.set_strength(Strength {
        overall: 1.0,
        component: only_nose,
    });
    r.retarget(&tracked, false, &mut out);
    for c in Component::ALL {
        let moved = b
            .scheme
            .points(c)
            .iter()
            .map(|&i| out[i].distance(tracked[i]))
            .fold(0.0f32, f32::max);
        if c == Component::Nose {
            assert!(moved > 0.5, "the nose takes the donor's shape ({moved} px)");
        } else {
            assert!(moved < 1e-3, "{} stays ({moved} px)", c.name());
        }
    }
}
