//! The shipped box → shape regressor on faces it was not trained on: where a fit starts
//! when a face is found.

mod common;

use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
use facecompose::engine::image::Pyramid;
use facecompose::engine::regress::{ACQUIRE_STARTS, RegressionWorkspace};
use facecompose::trainer::eval::normalized_error;
use facecompose::trainer::manifest::read_sample;

/// The JPEG photos of `dir`, in name order.
fn photos(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut paths: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
        .collect();
    paths.sort();
    paths
}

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
    let dir = photos(&data.join("faces68/test"));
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

/// A cascade trained with its instances' box frames jittered (`RegressionOptions::jitter`)
/// reads faces at poses its training boxes did not show: faces68/test faces presented
/// through boxes turned 15° (a head tilted in its box, as a track's box lags a quick
/// roll) are regressed nearer their landmarks than by the same cascade trained without,
/// and the upright faces no worse. A small cascade on a fifth of faces68/train.
#[test]
fn a_jittered_cascade_reads_turned_faces() {
    use facecompose::engine::detect::pose_from_landmark_box;
    use facecompose::engine::regress::{Jitter, RegressionOptions, RegressionSample, train};
    use facecompose::engine::shape::{Similarity, centroid};
    let data = require_data!();
    let bundle = common::default_bundle();
    let read = |dir: &str, step: usize| {
        photos(&data.join(dir))
            .iter()
            .step_by(step)
            .map(|p| {
                let s = read_sample(&bundle.scheme, p, None, None).unwrap();
                let pyramid = Pyramid::new(s.image.to_gray(), 5);
                (s.shape, pyramid)
            })
            .collect::<Vec<_>>()
    };
    let (training, test) = (read("faces68/train", 5), read("faces68/test", 4));
    let box_of = |shape: &[glam::Vec2]| {
        pose_from_landmark_box(&bundle.reference, &FaceBox::of_points(shape))
    };
    let inputs: Vec<RegressionSample> = training
        .iter()
        .map(|(shape, pyramid)| RegressionSample {
            pyramid: pyramid.octaves.iter().map(|o| o.view()).collect(),
            pose: box_of(shape),
            truth: shape,
        })
        .collect();
    let plain = RegressionOptions {
        stages: 6,
        trees: 40,
        depth: 4,
        features: 200,
        oversampling: 8,
        ..RegressionOptions::default()
    };
    let jittered = RegressionOptions {
        jitter: Jitter {
            rotation: 20.0,
            ..Jitter::default()
        },
        ..plain
    };
    // Median NME over the test faces, each box turned by ±`degrees` about the mean's
    // center.
    let score = |r: &facecompose::engine::regress::ShapeRegressor, degrees: f64| {
        let c = centroid(&r.mean);
        let mut ws = RegressionWorkspace::default();
        let mut shape = Vec::new();
        let mut errors: Vec<f64> = test
            .iter()
            .enumerate()
            .map(|(i, (truth, pyramid))| {
                let views: Vec<_> = pyramid.octaves.iter().map(|o| o.view()).collect();
                let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                let turn = Similarity::about(c, 1.0, (sign * degrees).to_radians(), (0.0, 0.0));
                r.predict_into(&views, &box_of(truth).compose(&turn), &mut ws, &mut shape);
                normalized_error(&bundle.scheme, &shape, truth)
            })
            .collect();
        errors.sort_by(f64::total_cmp);
        errors[errors.len() / 2]
    };
    let (a, _) = train(&inputs, &plain, &|| ()).unwrap();
    let (b, _) = train(&inputs, &jittered, &|| ()).unwrap();
    let (a0, a15, b0, b15) = (
        score(&a, 0.0),
        score(&a, 15.0),
        score(&b, 0.0),
        score(&b, 15.0),
    );
    println!(
        "{} training, {} test faces: median NME upright {a0:.4} plain, {b0:.4} jittered; \
         boxes turned 15° {a15:.4} plain, {b15:.4} jittered",
        training.len(),
        test.len()
    );
    assert!(
        b15 < 0.85 * a15,
        "turned: jittered {b15:.4}, plain {a15:.4}"
    );
    assert!(b0 < 1.05 * a0, "upright: jittered {b0:.4}, plain {a0:.4}");
}
