//! Per-frame cost of tracking: one fit of a tracked frame, and one tracker step (pyramid,
//! fit, checks, smoothing; no detection) and one composition (retargeting and the warp
//! of a luma plane, and of an RGBx frame) on 640×480 frames. Uses the talking-face frames
//! from ../shared/data (or $FACECOMPOSE_DATA), scaled to 640×480; without them, the
//! generic model's mean face rendered into a 640×480 frame.
//!
//!     cargo bench --bench tracking

use std::path::{Path, PathBuf};

use criterion::{Criterion, criterion_group, criterion_main};
use facecompose::engine::detect::{DETECTOR_MAX_SIDE, FaceDetector};
use facecompose::engine::image::OwnedImage;
use facecompose::engine::model::Bundle;
use facecompose::engine::shape::Similarity;
use facecompose::engine::track::{TrackState, Tracker, TrackerOptions};
use facecompose::engine::warp::warp_piecewise_affine;

fn data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("FACECOMPOSE_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    dir.join("talking-face/images").exists().then_some(dir)
}

fn frames(bundle: &Bundle) -> Vec<OwnedImage> {
    if let Some(data) = data_dir() {
        return (0..10)
            .map(|n| {
                let g =
                    image::open(data.join(format!("talking-face/images/franck_{:05}.jpg", n * 3)))
                        .expect("talking-face frame")
                        .to_luma8();
                let g =
                    image::imageops::resize(&g, 640, 480, image::imageops::FilterType::Triangle);
                OwnedImage::from_raw(g.into_raw(), 640, 480, 1).expect("640×480 grey")
            })
            .collect();
    }
    eprintln!("talking-face frames not found: benchmarking a rendered face");
    let aam = bundle.generic.aam.as_ref().expect("generic AAM");
    let level = &aam.levels[0];
    let tex: Vec<f32> = level.model.mean.iter().map(|v| v * 255.0).collect();
    let dense = level.frame.texture_image(&tex, 1);
    let mut img = OwnedImage::new(640, 480, 1);
    img.data_mut()
        .iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = (90 + (i % 640) / 8) as u8);
    let pose = Similarity::new(200.0 * bundle.frame_scale as f64 / 90.0, 0.0, 320.0, 240.0);
    let shape = pose.apply_all(&bundle.generic.mean_shape);
    warp_piecewise_affine(
        &dense.view(),
        &level.frame.shape,
        &mut img.view_mut(),
        &shape,
        &bundle.mesh,
    );
    vec![img]
}

fn bench(c: &mut Criterion) {
    let bundle = Bundle::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.fcb"))
        .expect("bundle");
    let frames = frames(&bundle);
    let boxes = FaceDetector::new(DETECTOR_MAX_SIDE).detect(&frames[0].view());
    for identity in ["franck", "generic"] {
        let mut tracker =
            Tracker::new(&bundle, identity, TrackerOptions::default()).expect("tracker");
        let mut t = 0.0;
        if tracker.step(&frames[0].view(), t, Some(&boxes)) != TrackState::Tracking {
            eprintln!("{identity}: no face tracked in the benchmark frames; skipped");
            continue;
        }
        let mut k = 0;
        c.bench_function(&format!("tracker step 640x480 ({identity})"), |b| {
            b.iter(|| {
                k = (k + 1) % frames.len();
                t += 0.04;
                let s = tracker.step(&frames[k].view(), t, None);
                if s != TrackState::Tracking {
                    tracker.step(&frames[k].view(), t, Some(&boxes));
                }
            })
        });
    }
    // One fit of a tracked frame: the fitter alone, from the pose of the previous frame.
    let aam = bundle
        .identity("franck")
        .and_then(|i| i.aam.as_ref())
        .expect("franck AAM");
    let fitter = facecompose::engine::fit::Fitter::new(aam, &bundle.mesh, bundle.frame_scale);
    let mut tracker = Tracker::new(&bundle, "franck", TrackerOptions::default()).expect("tracker");
    tracker.step(&frames[0].view(), 0.0, Some(&boxes));
    let start = tracker.fit().clone();
    let options = TrackerOptions::default().track;
    let mut octaves = vec![frames[frames.len() / 2].clone()];
    while octaves.len() < 5 {
        let h = octaves.last().expect("octave").half();
        octaves.push(h);
    }
    let views: Vec<_> = octaves.iter().map(|o| o.view()).collect();
    let mut ws = Default::default();
    let mut out = Default::default();
    c.bench_function("fit of a tracked frame 640x480 (franck)", |b| {
        b.iter(|| {
            fitter.fit_into(
                &views,
                start.pose,
                &start.params,
                &options,
                &mut ws,
                &mut out,
            )
        })
    });
    // The composition of that tracked face with the element's default donors: the
    // retargeting (eqs. 7–8), the fold check, and the warp of a 640×480 luma plane.
    {
        use facecompose::engine::compose::Compositor;
        use facecompose::engine::retarget::{Donors, Retargeter};
        use facecompose::engine::warp::Plane;
        let donors: Donors = facecompose::facecompose::DEFAULT_DONORS.map(|d| Some(d.to_string()));
        let mut retargeter = Retargeter::new(&bundle, "franck", &donors).expect("retargeter");
        let mut compositor = Compositor::new(&bundle.reference).expect("compositor");
        let mut synthesized = Vec::new();
        let mut luma = frames[frames.len() / 2].clone();
        c.bench_function("composition 640x480 luma (franck, default donors)", |b| {
            b.iter(|| {
                retargeter.retarget(&start.shape, false, &mut synthesized);
                compositor.prepare(&start.shape, &mut synthesized);
                let (width, height) = (luma.width(), luma.height());
                compositor.warp(&mut Plane::grey(luma.data_mut(), width, height));
            })
        });
        // The same warp of a four-byte RGBx frame (three channels written, the fourth
        // kept).
        let mut rgbx: Vec<u8> = luma.data().iter().flat_map(|&v| [v, v, v, 255]).collect();
        c.bench_function("composition 640x480 RGBx (franck, default donors)", |b| {
            b.iter(|| {
                retargeter.retarget(&start.shape, false, &mut synthesized);
                compositor.prepare(&start.shape, &mut synthesized);
                let (width, height) = (luma.width(), luma.height());
                compositor.warp(&mut Plane {
                    data: &mut rgbx,
                    width,
                    height,
                    stride: width * 4,
                    pixel_stride: 4,
                    offsets: [0, 1, 2, 3],
                    channels: 3,
                    log2_sub: (0, 0),
                });
            })
        });
    }
    // The regressor from the box frame of a tracked face.
    if let Some(regressor) = bundle.regressor.clone() {
        let pose = facecompose::engine::shape::Similarity::align(&regressor.mean, &start.shape);
        let mut ws = Default::default();
        let mut shape = Vec::new();
        c.bench_function("shape regression 640x480", |b| {
            b.iter(|| regressor.predict_into(&views, &pose, &mut ws, &mut shape))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
