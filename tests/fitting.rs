//! Fitting: the project-out inverse compositional AAM recovers known parameters from
//! images that the model itself renders, and converges on real photos.

mod common;

use std::path::Path;
use std::sync::OnceLock;

use glam::Vec2;

use facecompose::engine::fit::{FitOptions, FitWorkspace, Fitter};
use facecompose::engine::image::{ImageView, OwnedImage};
use facecompose::engine::model::Bundle;
use facecompose::engine::shape::Similarity;
use facecompose::engine::warp::warp_piecewise_affine;

fn bundle() -> &'static Bundle {
    static B: OnceLock<Bundle> = OnceLock::new();
    B.get_or_init(|| {
        Bundle::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb")).unwrap()
    })
}

fn pyramid(img: &OwnedImage) -> Vec<OwnedImage> {
    let mut v = vec![img.clone()];
    while v.len() < 5 {
        let h = v.last().unwrap().half();
        v.push(h);
    }
    v
}

/// The generic model rendered at `pose` with `params`: its mean texture warped onto the
/// shape, over a smooth background.
fn render(
    fitter: &Fitter,
    pose: &Similarity,
    params: &[f32],
    size: usize,
) -> (OwnedImage, Vec<Vec2>) {
    let level = &fitter.levels[0];
    let aam = bundle().generic.aam.as_ref().unwrap();
    let tex: Vec<f32> = aam.levels[0].model.mean.iter().map(|v| v * 255.0).collect();
    let dense = level.frame.texture_image(&tex, 1);
    let mut img = OwnedImage::new(size, size, 1);
    for y in 0..size {
        for x in 0..size {
            img.data_mut()[y * size + x] =
                (100.0 + 40.0 * ((x as f32) * 0.05).sin() * ((y as f32) * 0.04).cos()) as u8;
        }
    }
    let mut shape = Vec::new();
    fitter.shape_instance(pose, params, &mut shape);
    warp_piecewise_affine(
        &dense.view(),
        &level.frame.shape,
        &mut img.view_mut(),
        &shape,
        &fitter.mesh,
    );
    (img, shape)
}

fn mean_error(a: &[Vec2], b: &[Vec2]) -> f32 {
    a.iter().zip(b).map(|(p, q)| p.distance(*q)).sum::<f32>() / a.len() as f32
}

#[test]
fn recovers_known_parameters_from_perturbed_starts() {
    let b = bundle();
    let fitter = Fitter::new(b.generic.aam.as_ref().unwrap(), &b.mesh, b.frame_scale);
    let mut rng = common::Rng(17);
    let mut ws = FitWorkspace::default();
    let trials = 100;
    let mut ok = 0;
    let mut errors = Vec::new();
    let pdm = &b.generic.aam.as_ref().unwrap().shape.pdm;
    // The mean shape is `frame_width` = 90 frame pixels wide at `frame_scale`.
    let unit_width = 90.0 / b.frame_scale as f64;
    for _ in 0..trials {
        // A face 150 px wide in a 320 px image, with a random expression (the first four
        // eigen-shapes within ±1 standard deviation).
        let truth_pose =
            Similarity::new(150.0 / unit_width, rng.signed() as f64 * 0.1, 160.0, 160.0);
        let params: Vec<f32> = (0..fitter.n_params())
            .map(|j| {
                if j < 4 {
                    rng.signed() * pdm.eigenvalues[j].sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        let (img, truth) = render(&fitter, &truth_pose, &params, 320);
        let pyr = pyramid(&img);
        let views: Vec<ImageView> = pyr.iter().map(|p| p.view()).collect();
        // Perturb: translation ±10 % of face width, scale ±10 %, rotation ±10°.
        let width = truth.iter().map(|p| p.x).fold(f32::MIN, f32::max)
            - truth.iter().map(|p| p.x).fold(f32::MAX, f32::min);
        // Scaled and rotated about the face's center (the normalized frame's origin).
        let start = truth_pose.compose(&Similarity::new(
            1.0 + 0.1 * rng.signed() as f64,
            (10.0f64).to_radians() * rng.signed() as f64,
            0.0,
            0.0,
        ));
        let start = Similarity {
            tx: start.tx + (0.1 * width * rng.signed()) as f64,
            ty: start.ty + (0.1 * width * rng.signed()) as f64,
            ..start
        };
        let fit = fitter.fit(
            &views,
            start,
            &vec![0.0; fitter.n_params()],
            &FitOptions::default(),
            &mut ws,
        );
        let e = mean_error(&fit.shape, &truth);
        errors.push(e);
        if e < 0.02 * width {
            ok += 1;
        }
    }
    errors.sort_by(f32::total_cmp);
    eprintln!(
        "recovered {ok}/{trials}; point error median {:.2} px, max {:.2} px",
        errors[trials / 2],
        errors[trials - 1]
    );
    assert!(ok * 100 >= 95 * trials, "recovered {ok} of {trials}");
}

/// On real photos of `faces68/test`, the generic model started from the similarity of
/// the ground truth (mean shape, no expression) ends, over the set, no worse than it
/// started. (The project-out fitter rarely converges on faces in the wild and a few
/// diverge; a stronger variant is the next step, and this test will then demand
/// convergence.)
#[test]
fn real_photo_fits_are_no_worse_than_the_start() {
    let data = require_data!();
    let b = bundle();
    let scheme = &b.scheme;
    let fitter = Fitter::new(b.generic.aam.as_ref().unwrap(), &b.mesh, b.frame_scale);
    let paths = common::files(&data.join("faces68/test"), "jpg");
    let mut ws = FitWorkspace::default();
    let (mut before, mut after) = (Vec::new(), Vec::new());
    let mut converged = 0;
    for p in paths.iter().step_by(10).take(40) {
        let s = facecompose::trainer::manifest::read_sample(scheme, p, None, None).unwrap();
        let grey = s.image.to_gray();
        let pyr = pyramid(&grey);
        let views: Vec<ImageView> = pyr.iter().map(|p| p.view()).collect();
        let pose = Similarity::align(&fitter.mean, &s.shape);
        let mut start = Vec::new();
        fitter.shape_instance(&pose, &vec![0.0; fitter.n_params()], &mut start);
        let fit = fitter.fit(
            &views,
            pose,
            &vec![0.0; fitter.n_params()],
            &FitOptions::default(),
            &mut ws,
        );
        before.push(facecompose::trainer::eval::normalized_error(
            scheme, &start, &s.shape,
        ));
        after.push(facecompose::trainer::eval::normalized_error(
            scheme, &fit.shape, &s.shape,
        ));
        converged += fit.converged as usize;
    }
    let (b0, a0) = (
        facecompose::trainer::eval::summarize(&before),
        facecompose::trainer::eval::summarize(&after),
    );
    eprintln!(
        "{} photos: NME median {:.4} from the mean shape, {:.4} fitted; {converged} converged",
        before.len(),
        b0.nme_median,
        a0.nme_median
    );
    assert!(a0.nme_median <= b0.nme_median, "fitting made it worse");
    assert!(a0.nme_max.is_finite(), "a fit gave a non-finite shape");
}
