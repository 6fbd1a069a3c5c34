//! The shipped box → shape regressor on faces it was not trained on: where a fit starts
//! when a face is found.

mod common;

use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
use facecompose::engine::image::Pyramid;
use facecompose::engine::regress::{ACQUIRE_STARTS, RegressionWorkspace};
use facecompose::trainer::eval::normalized_error;
use facecompose::trainer::manifest::read_sample;

/// On faces68/test, the regressed shape from the detector's box is far nearer the
/// landmarks than the mean shape laid on the box, and near enough for a fit; an
/// acquisition's starts (the boxes near it, then the box laid on their estimate) are
/// nearer still, with no more failures. (Every image: on a fifth of them, one face at
/// the failure threshold, 0.0998 from the box alone and 0.137 acquired, decided it.)
#[test]
fn regressed_shapes_start_near_the_face() {
    let data = require_data!();
    let bundle = common::default_bundle();
    let regressor = bundle
        .regressor
        .clone()
        .expect("the default bundle has a regressor");
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    let mut ws = RegressionWorkspace::default();
    let mut shape = Vec::new();
    let mut dir: Vec<_> = std::fs::read_dir(data.join("faces68/test"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
        .collect();
    dir.sort();
    let (mut from_box, mut regressed, mut acquired) = (Vec::new(), Vec::new(), Vec::new());
    for path in &dir {
        let s = read_sample(&bundle.scheme, path, None, None).unwrap();
        let pyramid = Pyramid::new(s.image.to_gray(), 6);
        let views: Vec<_> = pyramid.octaves.iter().map(|o| o.view()).collect();
        let Some(b) = FaceBox::of_points(&s.shape).best_match(&detector.detect(&views[0])) else {
            continue;
        };
        let pose = bundle.box_to_pose.pose(&b);
        let start = pose.apply_all(&regressor.mean);
        regressor.predict_into(&views, &pose, &mut ws, &mut shape);
        from_box.push(normalized_error(&bundle.scheme, &start, &s.shape));
        regressed.push(normalized_error(&bundle.scheme, &shape, &s.shape));
        regressor.predict_from_box_into(&views, &pose, &ACQUIRE_STARTS, None, &mut ws, &mut shape);
        acquired.push(normalized_error(&bundle.scheme, &shape, &s.shape));
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let n = regressed.len();
    let over = |v: &[f64]| v.iter().filter(|&&e| e > 0.10).count();
    let (failures, acquired_failures) = (over(&regressed), over(&acquired));
    let (b, r, a) = (
        median(&mut from_box),
        median(&mut regressed),
        median(&mut acquired),
    );
    println!(
        "{n} faces: NME median from the box {b:.4}, regressed {r:.4} ({failures} over 0.10), \
         acquired {a:.4} ({acquired_failures} over 0.10)"
    );
    assert!(n >= 500, "{n} faces detected");
    assert!(
        r < 0.045 && r < 0.4 * b,
        "regressed median {r:.4}, box {b:.4}"
    );
    assert!(failures * 100 <= 7 * n, "{failures} of {n} over 0.10");
    assert!(a < r, "acquired median {a:.4}, from the box alone {r:.4}");
    assert!(
        acquired_failures <= failures,
        "acquired {acquired_failures} over 0.10, from the box alone {failures}"
    );
}
