//! The training manifest (TOML) and the annotated images it names.
//!
//! ```toml
//! scheme = "ibug68"
//! [options]                 # optional, see `TrainOptions`
//! frame_width = 90
//! [generic]                 # optional; without it the generic models use every identity
//! images = ["faces68/train/*.jpg"]
//! [[identity]]
//! name = "franck"
//! images = ["talking-face/images/franck_00[0-9]*.jpg"]
//! annotation = "fgnet68"    # pts, asf, ljson or fgnet68; default by scheme and extension
//! landmarks = "talking-face/points"  # optional; default: beside each image
//! ```
//!
//! Paths are relative to the manifest; `images` are globs; each image's landmarks have
//! the image's stem.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use glam::Vec2;
use rayon::prelude::*;
use serde::Deserialize;

use crate::engine::annotation::{self, AnnotationError, AnnotationFormat};
use crate::engine::image::OwnedImage;
use crate::engine::model::check_identity_name;
use crate::engine::scheme::Scheme;
use crate::engine::train::{Progress, Sample, TrainOptions};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub scheme: String,
    #[serde(default)]
    pub options: TrainOptions,
    pub generic: Option<ImageSet>,
    #[serde(default, rename = "identity")]
    pub identities: Vec<NamedSet>,
    /// Identities from plain photos or videos, landmarked by the bundle just trained and
    /// added after it, as `facecompose enrol` adds them.
    #[serde(default, rename = "enrol")]
    pub enrolled: Vec<EnrolSet>,
}

/// An identity to enrol: its name and its photos or videos (files or globs).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnrolSet {
    pub name: String,
    pub images: Vec<String>,
    /// Only frames A to B (inclusive) of each video.
    pub frames: Option<[u64; 2]>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSet {
    pub images: Vec<String>,
    pub annotation: Option<AnnotationFormat>,
    pub landmarks: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NamedSet {
    pub name: String,
    #[serde(flatten)]
    pub set: ImageSet,
}

/// A manifest that cannot be used, with what to fix.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: {what}")]
    Invalid { path: PathBuf, what: String },
    #[error("{0}")]
    Annotation(#[from] AnnotationError),
}

fn invalid(path: &Path, what: impl Into<String>) -> ManifestError {
    ManifestError::Invalid {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

/// A manifest read and checked, with its folder.
pub struct LoadedManifest {
    pub path: PathBuf,
    pub base: PathBuf,
    pub scheme: Scheme,
    pub manifest: Manifest,
}

pub fn read_manifest(path: &Path) -> Result<LoadedManifest, ManifestError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| invalid(path, format!("cannot read: {e}")))?;
    let manifest: Manifest = toml::from_str(&text).map_err(|e| invalid(path, e.to_string()))?;
    let Some(scheme) = Scheme::by_name(&manifest.scheme) else {
        return Err(invalid(
            path,
            format!(
                "unknown scheme '{}' (known: {})",
                manifest.scheme,
                Scheme::NAMES.join(", ")
            ),
        ));
    };
    let mut names = BTreeSet::new();
    let listed = manifest.identities.iter().map(|id| &id.name);
    for name in listed.chain(manifest.enrolled.iter().map(|e| &e.name)) {
        check_identity_name(name).map_err(|e| invalid(path, e.to_string()))?;
        if !names.insert(name.clone()) {
            return Err(invalid(path, format!("identity '{name}' is listed twice")));
        }
    }
    if !manifest.enrolled.is_empty() && manifest.generic.is_none() {
        return Err(invalid(
            path,
            "[[enrol]] needs [generic] images: the generic model landmarks the photos",
        ));
    }
    for e in &manifest.enrolled {
        if let Some([a, b]) = e.frames.filter(|[a, b]| a > b) {
            return Err(invalid(
                path,
                format!("enrol '{}': frames {a}-{b} run backwards", e.name),
            ));
        }
    }
    if manifest.generic.is_none() && manifest.identities.is_empty() {
        return Err(invalid(
            path,
            "no [generic] images and no [[identity]]: nothing to train",
        ));
    }
    let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
    Ok(LoadedManifest {
        path: path.to_path_buf(),
        base,
        scheme,
        manifest,
    })
}

/// An image left out of training, and why.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Skipped {
    pub image: PathBuf,
    pub reason: String,
}

/// The images of one set matched by its globs, sorted, without duplicates.
pub fn expand(base: &Path, set: &ImageSet, at: &Path) -> Result<Vec<PathBuf>, ManifestError> {
    expand_patterns(base, &set.images, at)
}

/// The files matched by `patterns` (globs relative to `base`), sorted, without
/// duplicates; a pattern matching nothing is an error.
pub fn expand_patterns(
    base: &Path,
    patterns: &[String],
    at: &Path,
) -> Result<Vec<PathBuf>, ManifestError> {
    let mut out = BTreeSet::new();
    for pattern in patterns {
        let full = base.join(pattern);
        let full = full.to_string_lossy();
        let paths =
            glob::glob(&full).map_err(|e| invalid(at, format!("bad glob '{pattern}': {e}")))?;
        let before = out.len();
        for p in paths.flatten() {
            if p.is_file() {
                out.insert(p);
            }
        }
        if out.len() == before {
            return Err(invalid(
                at,
                format!("'{pattern}' matches no image (looked for {full})"),
            ));
        }
    }
    Ok(out.into_iter().collect())
}

/// The landmark format for an image of `scheme`, when the manifest does not say.
fn default_format(scheme: &Scheme, image: &Path, landmarks: &Path) -> AnnotationFormat {
    if scheme.name == "imm58" {
        return AnnotationFormat::Asf;
    }
    let stem = image.file_stem().unwrap_or_default();
    for f in [
        AnnotationFormat::Pts,
        AnnotationFormat::Ljson,
        AnnotationFormat::Asf,
    ] {
        if landmarks.join(stem).with_extension(f.extension()).exists() {
            return f;
        }
    }
    AnnotationFormat::Pts
}

/// Reads one annotated image: the landmarks in `scheme` and the RGB image.
pub fn read_sample(
    scheme: &Scheme,
    image: &Path,
    format: Option<AnnotationFormat>,
    landmarks_dir: Option<&Path>,
) -> Result<Sample, String> {
    let dir = landmarks_dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| image.parent().map(Path::to_path_buf).unwrap_or_default());
    let format = format.unwrap_or_else(|| default_format(scheme, image, &dir));
    let stem = image.file_stem().unwrap_or_default();
    let lm = dir.join(stem).with_extension(format.extension());
    if !lm.exists() {
        return Err(format!("no landmarks: {} does not exist", lm.display()));
    }
    let decoded = image::open(image).map_err(|e| format!("cannot read the image: {e}"))?;
    let rgb = decoded.to_rgb8();
    let size = (rgb.width(), rgb.height());
    let points = read_landmarks(scheme, &lm, format, size).map_err(|e| e.to_string())?;
    let margin = 0.25 * size.0.max(size.1) as f32;
    let lo = Vec2::splat(-margin);
    let hi = Vec2::new(size.0 as f32 + margin, size.1 as f32 + margin);
    if let Some(i) = points
        .iter()
        .position(|p| p.cmplt(lo).any() || p.cmpgt(hi).any())
    {
        return Err(format!(
            "{}: point {i} ({:.1}, {:.1}) is far outside the {}x{} image",
            lm.display(),
            points[i].x,
            points[i].y,
            size.0,
            size.1
        ));
    }
    Ok(Sample {
        shape: points,
        image: OwnedImage::from_rgb(&rgb),
    })
}

/// Reads a landmark file of `format` into `scheme`'s points (converting FGNet).
pub fn read_landmarks(
    scheme: &Scheme,
    path: &Path,
    format: AnnotationFormat,
    image_size: (u32, u32),
) -> Result<Vec<Vec2>, AnnotationError> {
    let bad_count = |n: usize| AnnotationError {
        path: path.to_path_buf(),
        line: None,
        reason: format!(
            "{n} points, but scheme {} has {}",
            scheme.name, scheme.n_points
        ),
    };
    let points = match format {
        AnnotationFormat::Pts => annotation::read_pts(path, true)?,
        AnnotationFormat::Asf => annotation::read_asf(path, image_size)?,
        AnnotationFormat::Ljson => annotation::read_ljson(path, scheme.n_points)?,
        AnnotationFormat::Fgnet68 => {
            let raw = annotation::read_pts(path, false)?;
            if scheme.name != "ibug68" {
                return Err(AnnotationError {
                    path: path.to_path_buf(),
                    line: None,
                    reason: format!("fgnet68 converts to ibug68, not {}", scheme.name),
                });
            }
            annotation::fgnet_to_ibug68(&raw).ok_or_else(|| bad_count(raw.len()))?
        }
    };
    if points.len() != scheme.n_points {
        return Err(bad_count(points.len()));
    }
    Ok(points)
}

/// Reads every image of a set in parallel. Returns the samples (in path order) and the
/// images skipped; with `strict`, the first bad image is an error.
pub fn read_set(
    loaded: &LoadedManifest,
    set: &ImageSet,
    strict: bool,
    progress: &dyn Progress,
) -> Result<(Vec<Sample>, Vec<Skipped>), ManifestError> {
    let paths = expand(&loaded.base, set, &loaded.path)?;
    let landmarks = set.landmarks.as_ref().map(|l| loaded.base.join(l));
    progress.stage("reading images", paths.len() as u64);
    let results: Vec<Result<Sample, String>> = paths
        .par_iter()
        .map(|p| {
            let r = read_sample(&loaded.scheme, p, set.annotation, landmarks.as_deref());
            progress.advance(1);
            r
        })
        .collect();
    let mut samples = Vec::new();
    let mut skipped = Vec::new();
    for (p, r) in paths.into_iter().zip(results) {
        match r {
            Ok(s) => samples.push(s),
            Err(reason) if strict => {
                return Err(invalid(&p, reason));
            }
            Err(reason) => skipped.push(Skipped { image: p, reason }),
        }
    }
    Ok((samples, skipped))
}
