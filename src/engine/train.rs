//! Training a bundle from annotated images grouped by identity: Procrustes alignment,
//! PDMs, AAMs (shape + appearance per pyramid level), component ASMs.

use glam::Vec2;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::component::centered_component;
use super::detect::{BoxToPose, DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
use super::image::{OwnedImage, Pyramid};
use super::mesh::{Mesh, MeshError};
use super::model::{
    Aam, AppearanceLevel, Bundle, ComponentAsm, GENERIC, Identity, ShapeModel, level_scale,
};
use super::morph::{Face, morph_faces};
use super::pca::{LinearModel, extend_orthonormal, pca};
use super::regress::{
    RegressionOptions, RegressionReport, RegressionSample, ShapeRegressor, Thresholds,
};
use super::scheme::{Component, Scheme};
use super::shape::{Similarity, procrustes, to_vector};
use super::warp::frame::{FrameError, ReferenceFrame};

/// Training options; the defaults suit faces of 100–300 px.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TrainOptions {
    /// Fraction of shape variance the AAM shape models keep.
    pub shape_variance: f64,
    /// Fraction of texture variance the appearance models keep.
    pub appearance_variance: f64,
    /// Fraction of variance each component ASM keeps.
    pub component_variance: f64,
    pub max_shape_components: usize,
    pub max_appearance_components: usize,
    /// Width of the reference shape in level-0 frame pixels.
    pub frame_width: f32,
    /// Pyramid levels, each half the scale of the one before.
    pub levels: usize,
    /// An identity with fewer images has no AAM of its own.
    pub min_aam_images: usize,
    /// An identity with fewer images uses the generic component bases.
    pub min_component_images: usize,
    /// A cascaded shape regressor from the detector box to the starting shape, trained
    /// on the generic images (none when unset).
    pub regression: Option<RegressionOptions>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            shape_variance: 0.98,
            appearance_variance: 0.95,
            component_variance: 0.95,
            max_shape_components: 40,
            max_appearance_components: 150,
            frame_width: 90.0,
            levels: 3,
            min_aam_images: 5,
            min_component_images: 3,
            regression: None,
        }
    }
}

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("no training images")]
    NoImages,
    #[error("identity '{0}' has no usable images")]
    EmptyIdentity(String),
    #[error("option {name} = {value} is out of range: {why}")]
    BadOption {
        name: &'static str,
        value: String,
        why: &'static str,
    },
    #[error(
        "a box → shape regressor was asked for, but the detector found the face in {detected} of the {images} generic images (it needs at least 2); add images or drop [options.regression]"
    )]
    NoRegressor { detected: usize, images: usize },
    // Not `#[from]`: the message holds the cause already, so that a printed chain of
    // causes does not repeat it.
    #[error("the reference shape cannot be meshed: {0}")]
    Mesh(MeshError),
    #[error("the reference frame cannot be built: {0}")]
    Frame(FrameError),
}

impl From<MeshError> for TrainError {
    fn from(e: MeshError) -> Self {
        TrainError::Mesh(e)
    }
}

impl From<FrameError> for TrainError {
    fn from(e: FrameError) -> Self {
        TrainError::Frame(e)
    }
}

/// One annotated image.
#[derive(Clone, Debug)]
pub struct Sample {
    /// Landmarks in image pixels, in the bundle's scheme.
    pub shape: Vec<Vec2>,
    /// RGB image.
    pub image: OwnedImage,
}

/// The images of one named identity.
pub struct IdentitySamples {
    pub name: String,
    pub samples: Vec<Sample>,
}

/// Stage reporting for a progress display; the engine knows nothing of terminals.
pub trait Progress: Sync {
    fn stage(&self, name: &str, total: u64);
    fn advance(&self, n: u64);
}

/// Reports nothing.
pub struct Quiet;
impl Progress for Quiet {
    fn stage(&self, _: &str, _: u64) {}
    fn advance(&self, _: u64) {}
}

/// What training did, per identity.
#[derive(Clone, Debug, Serialize)]
pub struct IdentityReport {
    pub name: String,
    pub images: usize,
    pub has_aam: bool,
    pub shape_components: usize,
    pub shape_variance: f64,
    pub appearance_components: Vec<usize>,
    pub appearance_variance: Vec<f64>,
    /// Eigen-shapes per component (0: uses the generic basis).
    pub component_eigen_shapes: Vec<(String, usize)>,
    /// [`super::shape::asymmetry`] of the identity's mean shape: beyond
    /// [`super::shape::TURNED_ASYMMETRY`] its photos' head is turned too far to take its
    /// geometry free of pose.
    pub asymmetry: Option<f64>,
}

fn check_options(o: &TrainOptions) -> Result<(), TrainError> {
    let frac = |name, v: f64| {
        if v > 0.0 && v <= 1.0 {
            Ok(())
        } else {
            Err(TrainError::BadOption {
                name,
                value: v.to_string(),
                why: "a variance fraction must be in (0, 1]",
            })
        }
    };
    frac("shape_variance", o.shape_variance)?;
    frac("appearance_variance", o.appearance_variance)?;
    frac("component_variance", o.component_variance)?;
    if !(16.0..=1024.0).contains(&o.frame_width) {
        return Err(TrainError::BadOption {
            name: "frame_width",
            value: o.frame_width.to_string(),
            why: "must be 16 to 1024 pixels",
        });
    }
    if !(1..=5).contains(&o.levels) {
        return Err(TrainError::BadOption {
            name: "levels",
            value: o.levels.to_string(),
            why: "must be 1 to 5",
        });
    }
    if let Some(r) = &o.regression {
        check_regression(r)?;
    }
    if o.min_aam_images < 2 || o.min_component_images < 2 {
        return Err(TrainError::BadOption {
            name: "min_aam_images / min_component_images",
            value: format!("{} / {}", o.min_aam_images, o.min_component_images),
            why: "a basis needs at least 2 images",
        });
    }
    Ok(())
}

/// The regressor's options within what trains in bounded time and loads back.
fn check_regression(r: &RegressionOptions) -> Result<(), TrainError> {
    let bad = |name, value: String, why| Err(TrainError::BadOption { name, value, why });
    let count = |name, v: usize, lo: usize, hi: usize, why| {
        if (lo..=hi).contains(&v) {
            Ok(())
        } else {
            bad(name, v.to_string(), why)
        }
    };
    count("regression.stages", r.stages, 1, 50, "must be 1 to 50")?;
    count("regression.trees", r.trees, 1, 2000, "must be 1 to 2000")?;
    count("regression.depth", r.depth as usize, 1, 8, "must be 1 to 8")?;
    count(
        "regression.features",
        r.features,
        2,
        4096,
        "must be 2 to 4096",
    )?;
    count(
        "regression.candidates",
        r.candidates,
        1,
        1000,
        "must be 1 to 1000",
    )?;
    count(
        "regression.oversampling",
        r.oversampling,
        1,
        100,
        "must be 1 to 100",
    )?;
    let binned = r.candidates << (r.depth - 1);
    if r.thresholds == Thresholds::Best && binned > MAX_BINNED_CANDIDATES {
        return bad(
            "regression.candidates × 2^(depth − 1)",
            binned.to_string(),
            "must be at most 2560 with thresholds = \"best\" (each candidate of a tree's deepest level keeps 64 bins of residual sums); fewer candidates, a smaller depth, or thresholds = \"random\"",
        );
    }
    if r.stages * r.trees > MAX_REGRESSION_TREES {
        return bad(
            "regression.stages × trees",
            (r.stages * r.trees).to_string(),
            "must be at most 20000 trees (4 times the default bundle's, about an hour on two cores)",
        );
    }
    let leaves = (r.stages * r.trees) << r.depth;
    if leaves > MAX_REGRESSION_LEAVES {
        return bad(
            "regression.stages × trees × 2^depth",
            leaves.to_string(),
            "must be at most 2097152 leaves (the bundle's size limit)",
        );
    }
    let unit = |name, v: f64, why| {
        if v > 0.0 && v <= 1.0 {
            Ok(())
        } else {
            bad(name, v.to_string(), why)
        }
    };
    unit(
        "regression.shrinkage",
        r.shrinkage as f64,
        "must be in (0, 1]",
    )?;
    unit("regression.variance", r.variance, "must be in (0, 1]")?;
    unit(
        "regression.subsample",
        r.subsample as f64,
        "must be in (0, 1]",
    )?;
    count(
        "regression.morph.copies",
        r.morph.copies,
        0,
        8,
        "must be 0 to 8",
    )?;
    let ranged = [
        (
            "regression.morph.toward",
            r.morph.toward,
            1.0,
            "must be 0 to 1 (the other face's shape)",
        ),
        (
            "regression.jitter.rotation",
            r.jitter.rotation,
            45.0,
            "must be 0 to 45 degrees",
        ),
        (
            "regression.jitter.scale",
            r.jitter.scale,
            0.5,
            "must be 0 to 0.5",
        ),
        (
            "regression.jitter.shift",
            r.jitter.shift,
            0.5,
            "must be 0 to 0.5 widths",
        ),
        (
            "regression.jitter.contrast",
            r.jitter.contrast,
            0.5,
            "must be 0 to 0.5",
        ),
    ];
    for (name, v, hi, why) in ranged {
        if !(0.0..=hi).contains(&v) {
            return bad(name, v.to_string(), why);
        }
    }
    if !(r.locality > 0.0 && r.locality <= 10.0) {
        return bad(
            "regression.locality",
            r.locality.to_string(),
            "must be in (0, 10]",
        );
    }
    Ok(())
}

/// Split candidates of a tree's deepest level at most, where best thresholds bin them:
/// 64 bins of up to 137 sums each, some 90 MB (the default bundle's 16 × 20: 3 MB).
const MAX_BINNED_CANDIDATES: usize = 2560;

/// Trees and leaves of a regressor at most: the default bundle's 10 stages × 500 trees of
/// depth 5 are 5000 trees, 160 000 leaves.
const MAX_REGRESSION_TREES: usize = 20_000;
const MAX_REGRESSION_LEAVES: usize = 1 << 21;

/// Rows of a matrix from vectors of one length.
fn rows(vectors: &[Vec<f64>]) -> DMatrix<f64> {
    let d = vectors.first().map_or(0, |v| v.len());
    DMatrix::from_fn(vectors.len(), d, |i, j| vectors[i][j])
}

/// Matthews & Baker's similarity eigen-shapes of `mean`, orthonormalized, and the PDM's
/// eigen-shapes orthonormalized against them (their eigenvalues re-estimated as the
/// variance of the aligned shapes along each new direction).
fn shape_model(aligned: &[Vec<Vec2>], o: &TrainOptions) -> (ShapeModel, f64) {
    let vectors: Vec<Vec<f64>> = aligned
        .iter()
        .map(|s| to_vector(s).as_slice().to_vec())
        .collect();
    let x = rows(&vectors);
    let r = pca(&x, o.shape_variance, o.max_shape_components);
    let mean = r.model.mean.map(|v| v as f64);
    let l = mean.len() / 2;
    let sim: Vec<DVector<f64>> = vec![
        mean.clone(),
        DVector::from_fn(2 * l, |i, _| {
            if i % 2 == 0 {
                -mean[i + 1]
            } else {
                mean[i - 1]
            }
        }),
        DVector::from_fn(2 * l, |i, _| if i % 2 == 0 { 1.0 } else { 0.0 }),
        DVector::from_fn(2 * l, |i, _| if i % 2 == 1 { 1.0 } else { 0.0 }),
    ];
    let mut all = sim;
    all.extend(
        r.model
            .basis
            .column_iter()
            .map(|c| c.map(|v| v as f64).into_owned()),
    );
    let ortho = extend_orthonormal(&DMatrix::zeros(2 * l, 0), &all);
    let similarity = ortho.columns(0, 4).map(|v| v as f32);
    let shape_cols = ortho.columns(4, ortho.ncols() - 4);
    let n = aligned.len().max(2) as f64;
    let eigenvalues = shape_cols
        .column_iter()
        .map(|c| {
            let ss: f64 = x
                .row_iter()
                .map(|row| (row.transpose() - &mean).dot(&c).powi(2))
                .sum();
            (ss / (n - 1.0)) as f32
        })
        .collect();
    (
        ShapeModel {
            pdm: LinearModel {
                mean: r.model.mean.clone(),
                basis: shape_cols.map(|v| v as f32),
                eigenvalues,
            },
            similarity,
        },
        r.variance_retained,
    )
}

fn mean_shape(aligned: &[Vec<Vec2>]) -> Vec<Vec2> {
    let n = aligned.len() as f32;
    let mut m = vec![Vec2::ZERO; aligned[0].len()];
    for s in aligned {
        for (a, p) in m.iter_mut().zip(s) {
            *a += *p / n;
        }
    }
    m
}

struct Prepared<'a> {
    image_shape: &'a [Vec2],
    aligned: Vec<Vec2>,
    rgb: Pyramid,
    grey: Pyramid,
}

/// What every identity of one bundle is trained with.
struct Common<'a> {
    scheme: &'a Scheme,
    mesh: &'a Mesh,
    frame_scale: f32,
    options: &'a TrainOptions,
    progress: &'a dyn Progress,
}

/// Trains one identity; `generic` is `None` when this is the generic identity.
fn train_identity(
    name: &str,
    samples: &[Prepared],
    generic: Option<&Identity>,
    common: &Common,
) -> Result<(Identity, IdentityReport), TrainError> {
    let Common {
        scheme,
        mesh,
        frame_scale,
        options: o,
        progress,
    } = *common;
    if samples.is_empty() {
        return Err(TrainError::EmptyIdentity(name.to_string()));
    }
    let aligned: Vec<Vec<Vec2>> = samples.iter().map(|s| s.aligned.clone()).collect();
    let n = samples.len();
    let mut report = IdentityReport {
        name: name.to_string(),
        images: n,
        has_aam: false,
        shape_components: 0,
        shape_variance: 0.0,
        appearance_components: Vec::new(),
        appearance_variance: Vec::new(),
        component_eigen_shapes: Vec::new(),
        asymmetry: None,
    };
    let has_aam = generic.is_none() || n >= o.min_aam_images;
    let (mean, shape) = if has_aam {
        let (sm, var) = shape_model(&aligned, o);
        report.shape_components = sm.pdm.n_components();
        report.shape_variance = var;
        (
            sm.pdm
                .mean
                .as_slice()
                .chunks_exact(2)
                .map(|c| Vec2::new(c[0], c[1]))
                .collect(),
            Some(sm),
        )
    } else {
        (mean_shape(&aligned), None)
    };
    report.asymmetry =
        super::shape::asymmetry(&mean, scheme.mirror.as_deref(), scheme.outer_eye_corners);

    // Textures: grey per level for the appearance model, RGB at level 0 for display.
    let texture_frame = ReferenceFrame::new(&mean, mesh, frame_scale)?;
    progress.stage(&format!("warping textures: {name}"), n as u64);
    let colour: Vec<Vec<f32>> = samples
        .par_iter()
        .map(|s| {
            let mut t = vec![0.0; texture_frame.len() * 3];
            texture_frame.sample_pyramid(&s.rgb, s.image_shape, mesh, &mut t);
            progress.advance(1);
            t
        })
        .collect();
    let mut mean_texture = vec![0.0f32; texture_frame.len() * 3];
    for t in &colour {
        for (m, v) in mean_texture.iter_mut().zip(t) {
            *m += v / n as f32;
        }
    }
    drop(colour);

    let aam = match shape {
        Some(shape) => {
            let mut levels = Vec::new();
            for level in 0..o.levels {
                let frame = ReferenceFrame::new(&mean, mesh, level_scale(frame_scale, level))?;
                progress.stage(&format!("appearance level {level}: {name}"), n as u64);
                let textures: Vec<Vec<f64>> = samples
                    .par_iter()
                    .map(|s| {
                        let mut t = vec![0.0f32; frame.len()];
                        frame.sample_pyramid(&s.grey, s.image_shape, mesh, &mut t);
                        progress.advance(1);
                        t.iter().map(|v| *v as f64 / 255.0).collect()
                    })
                    .collect();
                let r = pca(
                    &rows(&textures),
                    o.appearance_variance,
                    o.max_appearance_components,
                );
                report.appearance_components.push(r.model.n_components());
                report.appearance_variance.push(r.variance_retained);
                levels.push(AppearanceLevel {
                    frame,
                    model: r.model,
                });
            }
            report.has_aam = true;
            Some(Aam { shape, levels })
        }
        None => None,
    };

    let mut components = Vec::new();
    for c in Component::ALL {
        let vectors: Vec<Vec<f64>> = aligned
            .iter()
            .map(|s| centered_component(scheme, s, c))
            .collect();
        let r = pca(&rows(&vectors), o.component_variance, usize::MAX);
        let own = generic.is_none() || n >= o.min_component_images;
        let basis = (own && r.model.n_components() > 0)
            .then(|| (r.model.basis.clone(), r.model.eigenvalues.clone()));
        report.component_eigen_shapes.push((
            c.name().to_string(),
            basis.as_ref().map_or(0, |b| b.0.ncols()),
        ));
        components.push(ComponentAsm {
            mean: r.model.mean,
            basis,
        });
    }
    Ok((
        Identity {
            name: name.to_string(),
            images: n as u32,
            mean_shape: mean,
            texture_frame,
            mean_texture,
            aam,
            components,
            markup_offset: None,
        },
        report,
    ))
}

/// Everything `train` reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub generic: IdentityReport,
    pub identities: Vec<IdentityReport>,
    /// The detector box → pose relation, if the detector found faces to learn it from.
    pub box_to_pose: Option<BoxToPose>,
    /// The box → shape regressor's training, if one was trained.
    pub regressor: Option<RegressionReport>,
}

/// At most this many generic images (evenly spread) teach the box → pose relation when
/// no regressor is trained (a regressor needs every image's box).
const DETECTOR_SAMPLES: usize = 400;

/// Runs the face detector on every `step`-th sample and keeps, per sample where it finds
/// the face, the detection overlapping the landmarks' box most (IoU ≥ 0.3).
fn detect_samples(
    samples: &[Prepared],
    step: usize,
    progress: &dyn Progress,
) -> Vec<(usize, FaceBox)> {
    let chosen: Vec<usize> = (0..samples.len()).step_by(step.max(1)).collect();
    chosen
        .par_chunks(32)
        .flat_map_iter(|chunk| {
            let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
            let found: Vec<(usize, FaceBox)> = chunk
                .iter()
                .filter_map(|&i| {
                    let s = &samples[i];
                    let truth = FaceBox::of_points(s.image_shape);
                    let faces = detector.detect(&s.grey.octaves[0].view());
                    progress.advance(1);
                    Some((i, truth.best_match(&faces)?))
                })
                .collect();
            found
        })
        .collect()
}

/// Relates the detector's box to the pose that takes `reference` onto each detected
/// sample's landmarks.
fn learn_box_to_pose(
    samples: &[Prepared],
    found: &[(usize, FaceBox)],
    reference: &[Vec2],
) -> Option<BoxToPose> {
    let pairs: Vec<(FaceBox, Similarity)> = found
        .iter()
        .map(|&(i, b)| (b, Similarity::align(reference, samples[i].image_shape)))
        .collect();
    BoxToPose::learn(&pairs)
}

/// A detected sample flipped left to right: its grey pyramid, its landmarks renumbered by
/// the scheme's `mirror` permutation, and its detector box.
struct Mirrored {
    grey: Pyramid,
    shape: Vec<Vec2>,
    face: FaceBox,
}

fn mirror_sample(s: &Prepared, face: &FaceBox, mirror: &[usize]) -> Mirrored {
    let image = &s.grey.octaves[0];
    let w = image.width() as f32;
    Mirrored {
        grey: Pyramid::new(image.mirrored(), s.grey.octaves.len()),
        shape: mirror
            .iter()
            .map(|&j| {
                let p = s.image_shape[j];
                Vec2::new(w - 1.0 - p.x, p.y)
            })
            .collect(),
        face: FaceBox {
            x: w - face.x - face.width,
            ..*face
        },
    }
}

/// Trains the box → shape regressor on the detected samples, each laid in its box's frame
/// (and on their mirror images, when the options and the scheme allow, and on the warped
/// copies of both that `o.morph` asks for; `reference` is the bundle's reference shape).
fn learn_regressor(
    scheme: &Scheme,
    samples: &[Prepared],
    found: &[(usize, FaceBox)],
    (box_to_pose, reference): (&BoxToPose, &[Vec2]),
    o: &RegressionOptions,
    progress: &dyn Progress,
) -> Option<(ShapeRegressor, RegressionReport)> {
    let mirrored: Vec<Mirrored> = match (&scheme.mirror, o.mirror) {
        (Some(m), true) => found
            .par_iter()
            .map(|(i, b)| mirror_sample(&samples[*i], b, m))
            .collect(),
        _ => Vec::new(),
    };
    // Every face so far, with its detector box: the images, then their mirror images.
    let bases: Vec<(&Pyramid, &[Vec2], FaceBox)> = found
        .iter()
        .map(|&(i, b)| (&samples[i].grey, samples[i].image_shape, b))
        .chain(mirrored.iter().map(|m| (&m.grey, &m.shape[..], m.face)))
        .collect();
    let faces: Vec<Face> = bases
        .iter()
        .map(|&(grey, shape, _)| Face {
            grey: &grey.octaves[0],
            shape,
        })
        .collect();
    // A mixed copy's groups: the eyes (one person's pair, as the element's eyes donor
    // gives), the nose, the mouth and the bare face.
    let eyes = [
        scheme.points(Component::LeftEye),
        scheme.points(Component::RightEye),
    ]
    .concat();
    let groups = [
        &eyes[..],
        scheme.points(Component::Nose),
        scheme.points(Component::Mouth),
        scheme.points(Component::BareFace),
    ];
    let morphed: Vec<(Pyramid, Vec<Vec2>, FaceBox)> =
        morph_faces(&faces, reference, &groups, &o.morph, o.seed)
            .into_par_iter()
            .map(|m| {
                let octaves = bases[m.from].0.octaves.len();
                (Pyramid::new(m.grey, octaves), m.shape, bases[m.from].2)
            })
            .collect();
    let inputs: Vec<RegressionSample> = bases
        .iter()
        .copied()
        .chain(
            morphed
                .iter()
                .map(|(grey, shape, face)| (grey, &shape[..], *face)),
        )
        .map(|(grey, truth, face)| RegressionSample {
            pyramid: grey.octaves.iter().map(|o| o.view()).collect(),
            pose: box_to_pose.pose(&face),
            truth,
        })
        .collect();
    progress.stage("box → shape regressor", (o.stages * o.trees) as u64);
    super::regress::train(&inputs, o, &|| progress.advance(1))
}

/// Trains a bundle. Without `generic` samples, the generic models use every identity's.
pub fn train(
    scheme: &Scheme,
    generic: Option<Vec<Sample>>,
    identities: Vec<IdentitySamples>,
    o: &TrainOptions,
    progress: &dyn Progress,
) -> Result<(Bundle, TrainReport), TrainError> {
    check_options(o)?;
    for id in &identities {
        if id.samples.is_empty() {
            return Err(TrainError::EmptyIdentity(id.name.clone()));
        }
    }
    let generic_samples = generic.unwrap_or_default();
    let all: Vec<&Sample> = generic_samples
        .iter()
        .chain(identities.iter().flat_map(|i| i.samples.iter()))
        .collect();
    if all.is_empty() {
        return Err(TrainError::NoImages);
    }
    progress.stage("aligning shapes", all.len() as u64);
    let shapes: Vec<Vec<Vec2>> = all.iter().map(|s| s.shape.clone()).collect();
    let gpa = procrustes(&shapes, scheme.outer_eye_corners);
    progress.advance(all.len() as u64);
    let mesh = Mesh::delaunay(&gpa.mean)?;
    let lo = gpa.mean.iter().fold(f32::MAX, |m, p| m.min(p.x));
    let hi = gpa.mean.iter().fold(f32::MIN, |m, p| m.max(p.x));
    let frame_scale = o.frame_width / (hi - lo).max(1e-6);

    progress.stage("building pyramids", all.len() as u64);
    let octaves = o.levels + 4;
    let prepared: Vec<Prepared> = all
        .par_iter()
        .zip(gpa.aligned.par_iter())
        .map(|(s, a)| {
            let p = Prepared {
                image_shape: &s.shape,
                aligned: a.clone(),
                rgb: Pyramid::new(s.image.clone(), octaves),
                grey: Pyramid::new(s.image.to_gray(), octaves),
            };
            progress.advance(1);
            p
        })
        .collect();
    let (generic_part, named_part) = prepared.split_at(generic_samples.len());
    let generic_set: &[Prepared] = if generic_part.is_empty() {
        named_part
    } else {
        generic_part
    };
    let common = Common {
        scheme,
        mesh: &mesh,
        frame_scale,
        options: o,
        progress,
    };
    let (generic_identity, generic_report) = train_identity(GENERIC, generic_set, None, &common)?;
    let mut out = Vec::new();
    let mut reports = Vec::new();
    let mut offset = 0;
    for id in &identities {
        let part = &named_part[offset..offset + id.samples.len()];
        offset += id.samples.len();
        let (identity, report) = train_identity(&id.name, part, Some(&generic_identity), &common)?;
        out.push(identity);
        reports.push(report);
    }
    let step = if o.regression.is_some() {
        1
    } else {
        generic_set.len().div_ceil(DETECTOR_SAMPLES)
    };
    progress.stage(
        "detector boxes",
        generic_set.len().div_ceil(step.max(1)) as u64,
    );
    let found = detect_samples(generic_set, step, progress);
    let box_to_pose = learn_box_to_pose(generic_set, &found, &gpa.mean);
    let regression = match (&o.regression, &box_to_pose) {
        (Some(ro), Some(b2p)) => {
            learn_regressor(scheme, generic_set, &found, (b2p, &gpa.mean), ro, progress)
        }
        _ => None,
    };
    if o.regression.is_some() && regression.is_none() {
        return Err(TrainError::NoRegressor {
            detected: found.len(),
            images: generic_set.len(),
        });
    }
    let (regressor, regression_report) = regression.unzip();
    let report = TrainReport {
        generic: generic_report,
        identities: reports,
        box_to_pose,
        regressor: regression_report,
    };
    let training = serde_json::json!({
        "options": o,
        "report": &report,
    });
    Ok((
        Bundle {
            scheme: scheme.clone(),
            reference: gpa.mean,
            mesh,
            frame_scale,
            levels: o.levels,
            generic: generic_identity,
            identities: out,
            box_to_pose: box_to_pose.unwrap_or(BoxToPose::FALLBACK),
            regressor: regressor.map(std::sync::Arc::new),
            training,
        },
        report,
    ))
}

/// Trains one more identity for `bundle` from `samples` (their landmarks in the bundle's
/// scheme): aligned into the bundle's normalized frame, on its mesh, reference-frame
/// scale and pyramid levels, with the options it was built with, the generic identity
/// lending its eigen-shapes where the samples are too few, as `train` trains a named
/// identity. `facecompose enrol` adds it to the bundle.
pub fn train_added_identity(
    bundle: &Bundle,
    name: &str,
    samples: &[Sample],
    progress: &dyn Progress,
) -> Result<(Identity, IdentityReport), TrainError> {
    if samples.is_empty() {
        return Err(TrainError::EmptyIdentity(name.to_string()));
    }
    let built: TrainOptions = bundle
        .training
        .get("options")
        .and_then(|v| serde_json::from_value(v.clone()).ok())
        .unwrap_or_default();
    let o = TrainOptions {
        levels: bundle.levels,
        regression: None,
        ..built
    };
    check_options(&o)?;
    let octaves = o.levels + 4;
    let prepared: Vec<Prepared> = samples
        .par_iter()
        .map(|s| Prepared {
            image_shape: &s.shape,
            aligned: normalize(&s.shape, &bundle.reference).0,
            rgb: Pyramid::new(s.image.clone(), octaves),
            grey: Pyramid::new(s.image.to_gray(), octaves),
        })
        .collect();
    let common = Common {
        scheme: &bundle.scheme,
        mesh: &bundle.mesh,
        frame_scale: bundle.frame_scale,
        options: &o,
        progress,
    };
    train_identity(name, &prepared, Some(&bundle.generic), &common)
}

/// A shape of `scheme` aligned into the bundle's normalized frame (by the similarity that
/// best maps it onto the reference), with that similarity.
pub fn normalize(shape: &[Vec2], reference: &[Vec2]) -> (Vec<Vec2>, Similarity) {
    let t = Similarity::align(shape, reference);
    (t.apply_all(shape), t)
}
