//! How well a bundle's shape model explains held-out shapes: each shape is aligned to
//! the AAM's mean, projected onto its eigen-shapes (eq. 3), rebuilt, and taken back;
//! the error is the mean point distance over the inter-ocular distance (outer eye
//! corners).

use glam::Vec2;
use nalgebra::DVector;
use serde::Serialize;

use crate::engine::model::Aam;
use crate::engine::regress::ACQUIRE_STARTS;
use crate::engine::scheme::Scheme;
use crate::engine::shape::{Similarity, from_vector, normalized_distance, to_vector};

/// Mean point error of `a` against `truth`, over the truth's outer-eye-corner distance.
pub fn normalized_error(scheme: &Scheme, a: &[Vec2], truth: &[Vec2]) -> f64 {
    normalized_distance(a, truth, scheme.outer_eye_corners)
}

/// `shape` rebuilt from the AAM's shape model.
pub fn reconstruct(aam: &Aam, shape: &[Vec2]) -> Vec<Vec2> {
    let pdm = &aam.shape.pdm;
    let mean = from_vector(&pdm.mean.iter().map(|v| *v as f64).collect::<Vec<_>>());
    let t = Similarity::align(shape, &mean);
    let v: DVector<f32> = to_vector(&t.apply_all(shape)).map(|x| x as f32);
    let back = pdm.reconstruct(&pdm.project(&v));
    let pts = from_vector(&back.iter().map(|x| *x as f64).collect::<Vec<_>>());
    t.inverse().apply_all(&pts)
}

/// Summary of per-shape errors.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ErrorSummary {
    pub shapes: usize,
    pub nme_mean: f64,
    pub nme_median: f64,
    pub nme_max: f64,
}

pub fn summarize(errors: &[f64]) -> ErrorSummary {
    let mut s = errors.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    let median = match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => s[n / 2],
        _ => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    };
    ErrorSummary {
        shapes: n,
        nme_mean: if n > 0 {
            s.iter().sum::<f64>() / n as f64
        } else {
            f64::NAN
        },
        nme_median: median,
        nme_max: s.last().copied().unwrap_or(f64::NAN),
    }
}

/// Area under the cumulative error curve from 0 to `limit`, over `limit` (1 = every
/// error is 0; errors past `limit` count as failures).
pub fn auc(errors: &[f64], limit: f64) -> f64 {
    if errors.is_empty() {
        return f64::NAN;
    }
    let steps = 1000;
    let n = errors.len() as f64;
    (0..steps)
        .map(|k| {
            let e = limit * (k as f64 + 0.5) / steps as f64;
            errors.iter().filter(|&&x| x <= e).count() as f64 / n
        })
        .sum::<f64>()
        / steps as f64
}

/// Per-image fitting results of `facecompose eval images`.
#[derive(Clone, Debug, Serialize)]
pub struct ImagesReport {
    pub identity: String,
    /// Where the fits started.
    pub start: &'static str,
    pub images: usize,
    /// Images where the detector found the face (fitted from its box).
    pub detected: usize,
    pub nme_mean: f64,
    pub nme_median: f64,
    /// Fraction of detected images with NME over 0.10.
    pub failure_rate: f64,
    pub auc_08: f64,
    pub fits_per_second: f64,
    /// The images the detector missed, fitted from the ground-truth box.
    pub undetected: Option<ErrorSummary>,
    /// Images whose annotation or picture could not be read.
    pub unreadable: usize,
    /// With the regressor: its output coefficients, and the median NME of the detected
    /// images' truths projected onto them from the detector's box
    /// ([`ShapeRegressor::nearest_output`](crate::engine::regress::ShapeRegressor::nearest_output)),
    /// the error that more trees cannot take away.
    pub basis: Option<(usize, f64)>,
}

/// Fits `identity`'s AAM to every annotated image of `dir` from the detector's box
/// (from the landmarks' box where the detector misses the face). With `regress`, from the
/// regressor's shape; `options` `None` takes the regressor's shape as it is (no AAM
/// step), as the tracker does for the generic model.
pub fn eval_images(
    bundle: &crate::engine::model::Bundle,
    identity: &str,
    dir: &std::path::Path,
    pattern: &str,
    options: Option<&crate::engine::fit::FitOptions>,
    regress: bool,
) -> Result<ImagesReport, String> {
    let pattern =
        glob::Pattern::new(pattern).map_err(|e| format!("bad pattern '{pattern}': {e}"))?;
    use crate::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
    use crate::engine::fit::{FitWorkspace, Fitter};
    use rayon::prelude::*;
    use std::time::Instant;

    let id = bundle.identity(identity).ok_or_else(|| {
        format!(
            "no identity {} in the bundle (it has: {})",
            crate::engine::model::quoted(identity),
            bundle.names().join(", ")
        )
    })?;
    let aam = id
        .aam
        .as_ref()
        .ok_or_else(|| format!("identity '{identity}' has no AAM to fit"))?;
    let fitter = Fitter::new(aam, &bundle.mesh, bundle.frame_scale);
    let regressor = bundle.regressor.as_deref().filter(|_| regress);
    let symmetric = crate::engine::track::TrackerOptions::default().symmetric;
    let mut images: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| pattern.matches(n))
        })
        .filter(|p| {
            p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                ["jpg", "jpeg", "png", "ppm", "bmp"].contains(&x.to_ascii_lowercase().as_str())
            })
        })
        .collect();
    images.sort();
    struct One {
        nme: f64,
        detected: bool,
        seconds: f64,
        floor: Option<f64>,
    }
    let results: Vec<Option<One>> = images
        .par_chunks(16)
        .flat_map_iter(|chunk| {
            let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
            let mut ws = FitWorkspace::default();
            chunk
                .iter()
                .map(|p| {
                    let s = crate::trainer::manifest::read_sample(&bundle.scheme, p, None, None)
                        .ok()?;
                    let grey = s.image.to_gray();
                    let pyramid = crate::engine::image::Pyramid::new(grey, 6);
                    let views: Vec<_> = pyramid.octaves.iter().map(|o| o.view()).collect();
                    let truth_box = FaceBox::of_points(&s.shape);
                    let found = truth_box.best_match(&detector.detect(&views[0]));
                    let pose = match &found {
                        Some(b) => bundle.box_to_pose.pose(b),
                        None => {
                            crate::engine::detect::pose_from_landmark_box(&fitter.mean, &truth_box)
                        }
                    };
                    let start = Instant::now();
                    let mut params = Vec::new();
                    let regressed = match (&regressor, &found) {
                        (Some(r), Some(_)) => {
                            let mut shape = Vec::new();
                            let mut ws = Default::default();
                            let mirror = bundle.scheme.mirror.as_deref().filter(|_| symmetric);
                            // As the tracker does when a face is found.
                            r.predict_from_box_into(
                                &views,
                                &pose,
                                &ACQUIRE_STARTS,
                                mirror,
                                &mut ws,
                                &mut shape,
                            );
                            Some(shape)
                        }
                        _ => None,
                    };
                    let shape = match (options, regressed) {
                        (None, Some(shape)) => shape,
                        (options, regressed) => {
                            let pose = match &regressed {
                                Some(shape) => fitter.project(shape, &mut params),
                                None => pose,
                            };
                            let o = options.copied().unwrap_or_default();
                            fitter.fit(&views, pose, &params, &o, &mut ws).shape
                        }
                    };
                    let seconds = start.elapsed().as_secs_f64();
                    let floor = regressor.filter(|_| found.is_some()).map(|r| {
                        let nearest = r.nearest_output(&pose, &s.shape);
                        normalized_error(&bundle.scheme, &nearest, &s.shape)
                    });
                    Some(One {
                        nme: normalized_error(&bundle.scheme, &shape, &s.shape),
                        detected: found.is_some(),
                        seconds,
                        floor,
                    })
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let unreadable = results.iter().filter(|r| r.is_none()).count();
    let ok: Vec<&One> = results.iter().flatten().collect();
    let det: Vec<f64> = ok.iter().filter(|r| r.detected).map(|r| r.nme).collect();
    let undet: Vec<f64> = ok.iter().filter(|r| !r.detected).map(|r| r.nme).collect();
    if ok.is_empty() {
        return Err(format!(
            "{}: no annotated image{} ({unreadable} unreadable)",
            dir.display(),
            if pattern.as_str() == "*" {
                String::new()
            } else {
                format!(" matching '{}'", pattern.as_str())
            }
        ));
    }
    if det.is_empty() {
        return Err(format!(
            "{}: the detector found no face in any of its {} images",
            dir.display(),
            ok.len()
        ));
    }
    let s = summarize(&det);
    let seconds: f64 = ok.iter().map(|r| r.seconds).sum();
    Ok(ImagesReport {
        identity: identity.to_string(),
        start: match (regressor.is_some(), options.is_some()) {
            (true, true) => "box → shape regressor, then the AAM",
            (true, false) => "box → shape regressor alone",
            (false, _) => "detector box",
        },
        images: ok.len(),
        detected: det.len(),
        nme_mean: s.nme_mean,
        nme_median: s.nme_median,
        failure_rate: if det.is_empty() {
            f64::NAN
        } else {
            det.iter().filter(|&&e| e > 0.10).count() as f64 / det.len() as f64
        },
        auc_08: auc(&det, 0.08),
        fits_per_second: if seconds > 0.0 {
            ok.len() as f64 / seconds
        } else {
            f64::NAN
        },
        undetected: (!undet.is_empty()).then(|| summarize(&undet)),
        unreadable,
        basis: regressor.and_then(|r| {
            let floors: Vec<f64> = ok.iter().filter_map(|o| o.floor).collect();
            (!floors.is_empty()).then(|| (r.n_coeffs(), summarize(&floors).nme_median))
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_and_summary() {
        assert!((auc(&[0.0, 0.0], 0.08) - 1.0).abs() < 1e-9);
        assert_eq!(auc(&[0.5, 0.9], 0.08), 0.0);
        // Half the errors at 0, half past the limit: half the area.
        assert!((auc(&[0.0, 1.0], 0.08) - 0.5).abs() < 1e-9);
        // A uniform spread over [0, 0.08] has area ½.
        let spread: Vec<f64> = (0..1000)
            .map(|k| 0.08 * (k as f64 + 0.5) / 1000.0)
            .collect();
        assert!((auc(&spread, 0.08) - 0.5).abs() < 0.01);
        let s = summarize(&[3.0, 1.0, 2.0, 4.0]);
        assert_eq!((s.nme_median, s.nme_mean, s.nme_max), (2.5, 2.5, 4.0));
    }
}
