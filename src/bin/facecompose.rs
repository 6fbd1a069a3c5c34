//! `facecompose`: builds, inspects and renders model bundles for the facecompose element.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use facecompose::engine::annotation::AnnotationFormat;
use facecompose::engine::fit::FitOptions;
use facecompose::engine::model::{Bundle, GENERIC, Identity};
use facecompose::engine::scheme::Component;
use facecompose::engine::track::TrackerOptions;
use facecompose::engine::train::{IdentitySamples, Progress, train};
use facecompose::trainer::eval::{normalized_error, reconstruct, summarize};
use facecompose::trainer::manifest::{
    Skipped, expand, expand_patterns, read_landmarks, read_manifest, read_set,
};
use facecompose::trainer::render::render_all;

#[derive(Parser)]
#[command(
    name = "facecompose",
    version,
    about = "Model bundles for the facecompose element"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a bundle from a TOML manifest of annotated images grouped by identity.
    Build {
        manifest: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Stop at the first bad image or annotation instead of skipping it.
        #[arg(long)]
        strict: bool,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// A new bundle with one more identity, trained from plain photos or videos
    /// landmarked by the engine (no annotation needed): a tracked identity and a donor.
    Enrol {
        bundle: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// The new identity's name.
        #[arg(long)]
        name: String,
        /// Image files, globs or video files.
        #[arg(required = true)]
        inputs: Vec<String>,
        /// Only frames A to B (inclusive) of each video.
        #[arg(long, value_parser = parse_range)]
        frames: Option<(u64, u64)>,
        /// Print the report as JSON, with a verdict for every image and frame.
        #[arg(long)]
        json: bool,
    },
    /// Show what a bundle holds.
    Inspect {
        bundle: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Draw each identity's mean shape and texture, and the generic shape modes, as PNGs.
    Render {
        bundle: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Run a video file through the facecompose element into an H.264 MP4 (and a
    /// side-by-side input | output MP4); print frames, tracked fraction and speed.
    Compose {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[arg(long)]
        side_by_side: Option<PathBuf>,
        /// An element property, `name=value` (repeatable), e.g. `--set nose=takeo`.
        #[arg(long = "set", value_name = "NAME=VALUE")]
        properties: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Save frames of a video run through the element as four-panel PNGs: input,
    /// tracked shape, synthesized shape, output.
    Figures {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Frame indices (0-based), comma-separated.
        #[arg(long, value_delimiter = ',', required = true)]
        frames: Vec<u64>,
        /// An element property, `name=value` (repeatable).
        #[arg(long = "set", value_name = "NAME=VALUE")]
        properties: Vec<String>,
    },
    /// Measure a bundle on annotated data.
    Eval {
        #[command(subcommand)]
        what: Eval,
    },
}

#[derive(Subcommand)]
enum Eval {
    /// Run a video through the element and measure what it drew: re-tracking of the
    /// output, plausibility of the synthesized shapes, each component's move, flicker,
    /// seams.
    Composition {
        bundle: PathBuf,
        video: PathBuf,
        /// An element property, `name=value` (repeatable).
        #[arg(long = "set", value_name = "NAME=VALUE")]
        properties: Vec<String>,
        /// A folder of annotated faces (`.pts`): the plausibility bound is their 99th
        /// percentile (default: the generic shape model's 99.9 % chi-square point).
        #[arg(long)]
        faces: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Track every frame of a video as the element does; score frames with ground truth.
    Video {
        bundle: PathBuf,
        video: PathBuf,
        /// Folder of points files; frame n goes with the file whose name ends in n.
        #[arg(long)]
        points: PathBuf,
        /// How the points files are read (fgnet68: scored on the 11 points shared with iBUG 68).
        #[arg(long, value_enum, default_value = "pts")]
        annotation: AnnotationArg,
        /// Points are mapped into the video as (S·x + DX, S·y + DY).
        #[arg(long, default_value_t = 1.0)]
        scale: f32,
        #[arg(long, default_value = "0,0", value_parser = parse_offset)]
        offset: (f32, f32),
        /// Who is tracked: a name, generic, or auto.
        #[arg(long, default_value = GENERIC)]
        identity: String,
        /// Score only frames A to B (inclusive); every frame is still tracked.
        #[arg(long, value_parser = parse_range)]
        frames: Option<(u64, u64)>,
        /// How decoded frames are numbered: `decode` (the n-th decoded frame is frame n,
        /// as ground truth made from a decoder's frames is) or `timestamp` (n / fps s).
        #[arg(long, value_enum, default_value = "decode")]
        numbering: facecompose::trainer::video::FrameNumbering,
        /// Self-enrolment of the person tracked, as the element's `enrol` does (with
        /// `--identity auto` only; default: the element's default).
        #[arg(long, value_enum)]
        enrol: Option<OnOff>,
        /// Leave this identity out of the bundle (repeatable): the person then is one the
        /// bundle does not know.
        #[arg(long, value_name = "NAME")]
        without: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Fit every annotated image of DIR from the detector's box.
    Images {
        bundle: PathBuf,
        dir: PathBuf,
        /// Whose AAM fits (default: generic).
        #[arg(long, default_value = GENERIC)]
        identity: String,
        /// Iterations per pyramid level, at most (0: score the starting shape; default:
        /// the tracker's on acquisition from that start).
        #[arg(long)]
        iterations: Option<u32>,
        /// Similarity-only iterations at the first level (default: the tracker's).
        #[arg(long)]
        pose_iterations: Option<u32>,
        /// The pyramid level the fit starts at (default: the tracker's; from the box the
        /// coarsest, from the regressor the finest).
        #[arg(long)]
        first_level: Option<usize>,
        /// Where a fit starts: `regression` (the bundle's box → shape regressor, where it
        /// has one) or `box` (the mean shape laid on the detector's box).
        #[arg(long, value_enum, default_value_t = Start::Regression)]
        start: Start,
        /// Only the images of DIR whose file name matches this glob.
        #[arg(long, default_value = "*")]
        pattern: String,
        #[arg(long)]
        json: bool,
    },
    /// Shape-model reconstruction error of every landmark file in DIR.
    Shape {
        bundle: PathBuf,
        dir: PathBuf,
        /// Whose shape model (default: generic).
        #[arg(long, default_value = GENERIC)]
        identity: String,
        /// How the landmark files are read.
        #[arg(long, value_enum, default_value = "pts")]
        annotation: AnnotationArg,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum OnOff {
    On,
    Off,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum AnnotationArg {
    Pts,
    Asf,
    Ljson,
    Fgnet68,
}

impl From<AnnotationArg> for AnnotationFormat {
    fn from(a: AnnotationArg) -> Self {
        match a {
            AnnotationArg::Pts => AnnotationFormat::Pts,
            AnnotationArg::Asf => AnnotationFormat::Asf,
            AnnotationArg::Ljson => AnnotationFormat::Ljson,
            AnnotationArg::Fgnet68 => AnnotationFormat::Fgnet68,
        }
    }
}

/// Progress bars on stderr (hidden when it is not a terminal).
struct Bars {
    bar: Mutex<Option<ProgressBar>>,
}

impl Progress for Bars {
    fn stage(&self, name: &str, total: u64) {
        let mut bar = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(b) = bar.take() {
            b.finish();
        }
        let b = ProgressBar::new(total).with_message(name.to_string());
        b.set_style(
            ProgressStyle::with_template("{msg:40} [{bar:30}] {pos}/{len} {elapsed}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        *bar = Some(b);
    }
    fn advance(&self, n: u64) {
        if let Some(b) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            b.inc(n);
        }
    }
}

impl Bars {
    fn done(&self) {
        if let Some(b) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
            b.finish_and_clear();
        }
    }
}

fn enrol(
    bundle: &Path,
    output: &Path,
    name: &str,
    inputs: &[String],
    frames: Option<(u64, u64)>,
    as_json: bool,
) -> Result<()> {
    use facecompose::trainer::enrol::{Enrol, MAX_FRAMES, enrol};
    let start = Instant::now();
    let b = Bundle::load(bundle)?;
    let bars = Bars {
        bar: Mutex::new(None),
    };
    bars.stage("landmarking", inputs.len() as u64);
    let o = Enrol {
        name,
        inputs,
        frames,
    };
    let result = enrol(&b, &o, &bars);
    bars.done();
    let (out, report) = result.map_err(anyhow::Error::msg)?;
    out.save(output)
        .with_context(|| format!("cannot write {}", output.display()))?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let mut reasons: std::collections::BTreeMap<String, usize> = Default::default();
    for v in &report.verdicts {
        match (&v.reason, v.frame) {
            (Some(r), None) => println!("  {}: not used: {r}", v.input),
            (None, None) => println!("  {}: used", v.input),
            (Some(r), Some(_)) => *reasons.entry(r.clone()).or_default() += 1,
            (None, Some(_)) => {}
        }
    }
    for (r, n) in reasons {
        println!("  {n} video frames not used: {r}");
    }
    let id = &report.identity;
    println!(
        "{}: '{}' from {} of {} images and frames ({} usable, at most {MAX_FRAMES} of the most varied kept): {}; {:.1} s",
        output.display(),
        report.name,
        report.used,
        report.looked_at,
        report.usable,
        if id.has_aam {
            format!("AAM with {} eigen-shapes", id.shape_components)
        } else {
            "no AAM (too few images), own component means".to_string()
        },
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn build(manifest: &Path, output: &Path, strict: bool, as_json: bool) -> Result<()> {
    let start = Instant::now();
    let loaded = read_manifest(manifest)?;
    let bars = Bars {
        bar: Mutex::new(None),
    };
    let mut skipped: Vec<Skipped> = Vec::new();
    let generic = match &loaded.manifest.generic {
        Some(set) => {
            let (s, k) = read_set(&loaded, set, strict, &bars)?;
            skipped.extend(k);
            if s.is_empty() {
                bail!("{}: no usable [generic] image", manifest.display());
            }
            Some(s)
        }
        None => None,
    };
    let mut identities = Vec::new();
    for id in &loaded.manifest.identities {
        let (samples, k) = read_set(&loaded, &id.set, strict, &bars)?;
        skipped.extend(k);
        if samples.is_empty() {
            bail!(
                "{}: identity '{}' has no usable image",
                manifest.display(),
                id.name
            );
        }
        identities.push(IdentitySamples {
            name: id.name.clone(),
            samples,
        });
    }
    let used = generic.as_ref().map_or(0, Vec::len)
        + identities.iter().map(|i| i.samples.len()).sum::<usize>();
    let (mut bundle, mut report) = train(
        &loaded.scheme,
        generic,
        identities,
        &loaded.manifest.options,
        &bars,
    )?;
    let mut enrolled = Vec::new();
    for e in &loaded.manifest.enrolled {
        use facecompose::trainer::enrol::{Enrol, enrol};
        let files = expand_patterns(&loaded.base, &e.images, manifest)?;
        let inputs: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
        bars.stage(&format!("enrolling {}", e.name), inputs.len() as u64);
        let o = Enrol {
            name: &e.name,
            inputs: &inputs,
            frames: e.frames.map(|[a, b]| (a, b)),
        };
        let (with, r) = enrol(&bundle, &o, &bars)
            .map_err(|why| anyhow::anyhow!("{}: enrol '{}': {why}", manifest.display(), e.name))?;
        bundle = with;
        report.identities.push(r.identity.clone());
        enrolled.push(json!({"name": r.name, "looked_at": r.looked_at, "usable": r.usable, "used": r.used, "verdicts": r.verdicts}));
    }
    bars.done();
    bundle
        .save(output)
        .with_context(|| format!("cannot write {}", output.display()))?;
    let size = std::fs::metadata(output).map(|m| m.len()).unwrap_or(0);
    let seconds = start.elapsed().as_secs_f64();
    let frame = &bundle.generic.texture_frame;
    let summary = json!({
        "bundle": output,
        "scheme": bundle.scheme.name,
        "images_used": used,
        "images_skipped": skipped.len(),
        "skipped": skipped,
        "reference_frame": {"width": frame.width, "height": frame.height, "pixels": frame.len(), "levels": bundle.levels},
        "generic": report.generic,
        "identities": report.identities,
        "enrolled": enrolled,
        "seconds": seconds,
        "file_bytes": size,
    });
    if as_json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "built {} in {seconds:.1} s ({:.1} MiB)",
        output.display(),
        size as f64 / 1048576.0
    );
    println!(
        "scheme {}, {} identities + generic, {used} images used, {} skipped",
        bundle.scheme.name,
        bundle.identities.len(),
        skipped.len()
    );
    for s in &skipped {
        println!("  skipped {}: {}", s.image.display(), s.reason);
    }
    for e in &enrolled {
        println!(
            "enrolled '{}' from {} of {} images and frames, landmarked by the generic model",
            e["name"].as_str().unwrap_or_default(),
            e["used"],
            e["looked_at"]
        );
        for v in e["verdicts"].as_array().into_iter().flatten() {
            if let Some(why) = v["reason"].as_str() {
                println!(
                    "  not used {}: {why}",
                    v["input"].as_str().unwrap_or_default()
                );
            }
        }
    }
    match &report.box_to_pose {
        Some(b) => println!(
            "detector box → pose from {} images: scale {:.3}·width, offset ({:.3}, {:.3})·width",
            b.images, b.scale, b.dx, b.dy
        ),
        None => println!("detector found no training face: box → pose uses the fallback"),
    }
    println!(
        "reference frame {}x{} ({} pixels) at level 0, {} levels, {} triangles",
        frame.width,
        frame.height,
        frame.len(),
        bundle.levels,
        bundle.mesh.triangles.len()
    );
    println!(
        "{:<16} {:>6} {:>4} {:>14} {:>20}  components (eigen-shapes)",
        "identity", "images", "aam", "shape (var)", "appearance (var)"
    );
    for r in std::iter::once(&report.generic).chain(&report.identities) {
        let app: Vec<String> = r
            .appearance_components
            .iter()
            .zip(&r.appearance_variance)
            .map(|(n, v)| format!("{n} ({v:.2})"))
            .collect();
        let comps: Vec<String> = r
            .component_eigen_shapes
            .iter()
            .map(|(c, n)| {
                if *n == 0 {
                    format!("{c}: generic")
                } else {
                    format!("{c}: {n}")
                }
            })
            .collect();
        let shape = if r.has_aam {
            format!("{} ({:.3})", r.shape_components, r.shape_variance)
        } else {
            "-".into()
        };
        println!(
            "{:<16} {:>6} {:>4} {:>14} {:>20}  {}",
            r.name,
            r.images,
            if r.has_aam { "yes" } else { "no" },
            shape,
            if app.is_empty() {
                "-".into()
            } else {
                app.join(" / ")
            },
            comps.join(", ")
        );
    }
    // Donors whose photos show a head turned too far for their geometry to be taken
    // free of pose.
    for r in &report.identities {
        if let Some(a) = r
            .asymmetry
            .filter(|&a| a > facecompose::engine::shape::TURNED_ASYMMETRY)
        {
            println!(
                "warning: identity '{}': its photos' head is turned (asymmetry {a:.2} inter-ocular distances, beyond {}); as a donor its component shapes keep some of the turn — give frontal photos",
                r.name,
                facecompose::engine::shape::TURNED_ASYMMETRY
            );
        }
    }
    Ok(())
}

fn identity_json(bundle: &Bundle, id: &Identity) -> serde_json::Value {
    let components: serde_json::Map<String, serde_json::Value> = Component::ALL
        .iter()
        .map(|&c| {
            let own = id.component(c).basis.is_some();
            let (b, _) = bundle.component_basis(id, c);
            (
                c.name().to_string(),
                json!({"eigen_shapes": b.ncols(), "own_basis": own, "points": bundle.scheme.component_len(c)}),
            )
        })
        .collect();
    let aam = id.aam.as_ref().map(|a| {
        json!({
            "shape_eigen_shapes": a.shape.pdm.n_components(),
            "appearance": a.levels.iter().map(|l| json!({
                "pixels": l.frame.len(), "width": l.frame.width, "height": l.frame.height,
                "eigen_textures": l.model.n_components()})).collect::<Vec<_>>(),
        })
    });
    json!({
        "name": id.name,
        "images": id.images,
        "has_aam": id.aam.is_some(),
        "aam": aam,
        "components": components,
    })
}

fn inspect(path: &Path, as_json: bool) -> Result<()> {
    let bundle = Bundle::load(path)?;
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let doc = json!({
        "file": path,
        "file_bytes": size,
        "format": facecompose::engine::bundle::FORMAT,
        "format_version": facecompose::engine::bundle::VERSION,
        "scheme": bundle.scheme.name,
        "points": bundle.scheme.n_points,
        "triangles": bundle.mesh.triangles.len(),
        "frame_scale": bundle.frame_scale,
        "levels": bundle.levels,
        "generic": identity_json(&bundle, &bundle.generic),
        "identities": bundle.identities.iter().map(|i| identity_json(&bundle, i)).collect::<Vec<_>>(),
        "box_to_pose": bundle.box_to_pose,
        "regressor": bundle.regressor.as_deref().map(|r| json!({
            "stages": r.stages.len(),
            "trees": r.n_trees(),
            "depth": r.depth,
            "coefficients": r.n_coeffs(),
            "images": r.images,
        })),
        "training": bundle.training,
    });
    if as_json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "{}: {} v{}, scheme {} ({} points, {} triangles), {} levels, {:.1} MiB",
        path.display(),
        facecompose::engine::bundle::FORMAT,
        facecompose::engine::bundle::VERSION,
        bundle.scheme.name,
        bundle.scheme.n_points,
        bundle.mesh.triangles.len(),
        bundle.levels,
        size as f64 / 1048576.0
    );
    for id in std::iter::once(&bundle.generic).chain(&bundle.identities) {
        let comps: Vec<String> = Component::ALL
            .iter()
            .map(|&c| {
                let (b, _) = bundle.component_basis(id, c);
                let own = if id.component(c).basis.is_some() {
                    ""
                } else {
                    "*"
                };
                format!("{} {}{own}", c.name(), b.ncols())
            })
            .collect();
        let aam = match &id.aam {
            Some(a) => format!(
                "AAM: {} eigen-shapes, eigen-textures {:?}",
                a.shape.pdm.n_components(),
                a.levels
                    .iter()
                    .map(|l| l.model.n_components())
                    .collect::<Vec<_>>()
            ),
            None => "no AAM".into(),
        };
        println!(
            "  {:<16} {:>5} images  {aam}; {}",
            id.name,
            id.images,
            comps.join(", ")
        );
    }
    println!("  (* = uses the generic basis)");
    match bundle.regressor.as_deref() {
        Some(r) => println!(
            "  box → shape regressor: {} stages × {} trees of depth {}, {} coefficients, from {} images",
            r.stages.len(),
            r.n_trees(),
            r.depth,
            r.n_coeffs(),
            r.images
        ),
        None => println!("  no box → shape regressor: fits start from the box's pose"),
    }
    Ok(())
}

/// The size of the image with the same stem as `landmarks`.
fn image_size_beside(landmarks: &Path) -> Option<(u32, u32)> {
    ["jpg", "jpeg", "png", "ppm", "bmp"]
        .iter()
        .find_map(|ext| image::image_dimensions(landmarks.with_extension(ext)).ok())
}

fn eval_shape(
    bundle: &Path,
    dir: &Path,
    identity: &str,
    format: AnnotationFormat,
    as_json: bool,
) -> Result<()> {
    let bundle = Bundle::load(bundle)?;
    let Some(id) = bundle.identity(identity) else {
        bail!(
            "no identity {} in the bundle (it has: {})",
            facecompose::engine::model::quoted(identity),
            bundle.names().join(", ")
        );
    };
    let Some(aam) = &id.aam else {
        bail!("identity '{identity}' has no AAM, so no shape model of its own");
    };
    let set = facecompose::trainer::manifest::ImageSet {
        images: vec![format!("*.{}", format.extension())],
        annotation: Some(format),
        landmarks: None,
    };
    let files = expand(dir, &set, dir)?;
    let mut errors = Vec::new();
    let mut bad = 0;
    for f in &files {
        // Relative coordinates (`.asf`) need the size of the image beside them.
        let size = match format {
            AnnotationFormat::Asf => match image_size_beside(f) {
                Some(s) => s,
                None => {
                    bad += 1;
                    eprintln!("skipped {}: no image beside it gives its size", f.display());
                    continue;
                }
            },
            _ => (1, 1),
        };
        match read_landmarks(&bundle.scheme, f, format, size) {
            Ok(truth) => errors.push(normalized_error(
                &bundle.scheme,
                &reconstruct(aam, &truth),
                &truth,
            )),
            Err(e) => {
                bad += 1;
                eprintln!("skipped {e}");
            }
        }
    }
    if errors.is_empty() {
        bail!(
            "{}: no readable {} landmark file ({} found, {bad} unreadable)",
            dir.display(),
            format.extension(),
            files.len()
        );
    }
    let s = summarize(&errors);
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"identity": identity, "eigen_shapes": aam.shape.pdm.n_components(), "summary": s, "unreadable": bad})
            )?
        );
    } else {
        println!(
            "{} shapes, {} eigen-shapes of '{identity}': reconstruction NME mean {:.4}, median {:.4}, max {:.4} ({} unreadable)",
            s.shapes,
            aam.shape.pdm.n_components(),
            s.nme_mean,
            s.nme_median,
            s.nme_max,
            bad
        );
    }
    Ok(())
}

fn parse_range(s: &str) -> Result<(u64, u64), String> {
    let (a, b) = s.split_once('-').ok_or("expected A-B")?;
    let a: u64 = a
        .trim()
        .parse()
        .map_err(|_| format!("'{a}' is not a frame number"))?;
    let b: u64 = b
        .trim()
        .parse()
        .map_err(|_| format!("'{b}' is not a frame number"))?;
    if a > b {
        return Err(format!("{a}-{b} is an empty range"));
    }
    Ok((a, b))
}

fn parse_offset(s: &str) -> Result<(f32, f32), String> {
    let (a, b) = s.split_once(',').ok_or("expected DX,DY")?;
    let x = a
        .trim()
        .parse()
        .map_err(|_| format!("'{a}' is not a number"))?;
    let y = b
        .trim()
        .parse()
        .map_err(|_| format!("'{b}' is not a number"))?;
    Ok((x, y))
}

fn eval_video(
    bundle: &Path,
    without: &[String],
    o: &facecompose::trainer::video::VideoEval,
    as_json: bool,
) -> Result<()> {
    let mut b = Bundle::load(bundle)?;
    for name in without {
        let before = b.identities.len();
        b.identities.retain(|i| &i.name != name);
        if b.identities.len() == before {
            anyhow::bail!(
                "--without {name}: the bundle has no such identity (it has {})",
                b.names().join(", ")
            );
        }
    }
    let r = facecompose::trainer::video::eval_video(&b, o).map_err(anyhow::Error::msg)?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!(
        "{} frames, {} scored, '{}': NME mean {:.4}, median {:.4}; {} scored frames untracked, {} losses; residual median {:.3}, max {:.3}; {:.0} frames/s",
        r.frames,
        r.scored,
        r.identity,
        r.nme_mean,
        r.nme_median,
        r.lost,
        r.losses,
        r.residual_median,
        r.residual_max,
        r.frames_per_second
    );
    if r.drift_checks > 0 {
        println!(
            "  drift checks {}, tracks recovered {}; disagreement median {:.3}, max {:.3}",
            r.drift_checks, r.drift_recoveries, r.disagreement_median, r.disagreement_max
        );
    } else {
        println!(
            "  no drift check compared shapes (the generic model did not track); tracks recovered {}",
            r.drift_recoveries
        );
    }
    let windows: Vec<String> = r
        .nme_windows
        .iter()
        .map(|w| format!("{:.3}", w.1))
        .collect();
    println!(
        "  NME per {} frames: {} (worst {:.4})",
        facecompose::trainer::video::WINDOW,
        windows.join(" "),
        r.nme_worst_window
    );
    for e in &r.enrolments {
        println!(
            "  enrolled '{}' from {} frames: training started at frame {}, {:.1} s, tracked with it from frame {}",
            e.identity, e.frames, e.training_started_at, e.training_seconds, e.adopted_at
        );
    }
    Ok(())
}

/// Where an image fit starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Start {
    Regression,
    Box,
}

fn eval_images(
    bundle: &Path,
    dir: &Path,
    pattern: &str,
    identity: &str,
    options: Option<&FitOptions>,
    regress: bool,
    as_json: bool,
) -> Result<()> {
    let b = Bundle::load(bundle)?;
    let r = facecompose::trainer::eval::eval_images(&b, identity, dir, pattern, options, regress)
        .map_err(anyhow::Error::msg)?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!(
        "{} images ({} detected), '{}' from the {}: NME mean {:.4}, median {:.4}, failures (>0.10) {:.1} %, AUC@0.08 {:.3}, {:.1} fits/s",
        r.images,
        r.detected,
        r.identity,
        r.start,
        r.nme_mean,
        r.nme_median,
        100.0 * r.failure_rate,
        r.auc_08,
        r.fits_per_second
    );
    if let Some(u) = &r.undetected {
        println!(
            "  {} undetected, fitted from the landmarks' box: NME mean {:.4}, median {:.4}",
            u.shapes, u.nme_mean, u.nme_median
        );
    }
    if r.unreadable > 0 {
        println!("  {} images unreadable", r.unreadable);
    }
    Ok(())
}

fn compose(
    input: &Path,
    output: &Path,
    side_by_side: Option<&Path>,
    properties: &[String],
    as_json: bool,
) -> Result<()> {
    for p in properties {
        if !p.contains('=') {
            bail!("--set takes name=value, got '{p}'");
        }
    }
    // A line that counts on a terminal (indicatif hides it elsewhere), as `build` shows.
    let bar = ProgressBar::new_spinner();
    bar.set_style(
        ProgressStyle::with_template("{spinner} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    let show = |p: facecompose::trainer::transcode::TranscodeProgress| {
        bar.set_message(format!(
            "{} frames, {} tracked, {:.1} frames/s",
            p.frames,
            p.tracked,
            p.frames as f64 / p.seconds.max(1e-9)
        ));
        bar.tick();
    };
    let r =
        facecompose::trainer::transcode::transcode(input, output, side_by_side, properties, &show);
    bar.finish_and_clear();
    let r = r.map_err(anyhow::Error::msg)?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!(
        "{}: {} frames at {}x{}, {} tracked ({:.1} %), {:.1} s ({:.1} frames/s), facecompose {:.2} ms per frame (median)",
        output.display(),
        r.frames,
        r.width,
        r.height,
        r.tracked,
        100.0 * r.tracked_fraction,
        r.seconds,
        r.frames_per_second,
        r.element_ms_median
    );
    if let Some(t) = r.first_tracked_seconds {
        println!("first tracked frame at {t:.2} s");
    }
    if let Some(s) = side_by_side {
        println!("side by side (input | output): {}", s.display());
    }
    Ok(())
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Build {
            manifest,
            output,
            strict,
            json,
        } => build(&manifest, &output, strict, json),
        Command::Inspect { bundle, json } => inspect(&bundle, json),
        Command::Enrol {
            bundle,
            output,
            name,
            inputs,
            frames,
            json,
        } => enrol(&bundle, &output, &name, &inputs, frames, json),
        Command::Figures {
            input,
            output,
            frames,
            properties,
        } => {
            let model = properties
                .iter()
                .find_map(|p| p.strip_prefix("model="))
                .map(|m| m.trim_matches('"').to_string());
            let bundle = match model {
                Some(m) => std::sync::Arc::new(Bundle::load(Path::new(&m))?),
                None => facecompose::facecompose::default_bundle().map_err(anyhow::Error::msg)?,
            };
            let files = facecompose::trainer::transcode::figures(
                &input,
                &output,
                &frames,
                &properties,
                &bundle.mesh,
            )
            .map_err(anyhow::Error::msg)?;
            for f in files {
                println!("{}", f.display());
            }
            Ok(())
        }
        Command::Compose {
            input,
            output,
            side_by_side,
            properties,
            json,
        } => compose(&input, &output, side_by_side.as_deref(), &properties, json),
        Command::Render { bundle, output } => {
            let b = Bundle::load(&bundle)?;
            for p in render_all(&b, &output).map_err(anyhow::Error::msg)? {
                println!("{}", p.display());
            }
            Ok(())
        }
        Command::Eval {
            what:
                Eval::Video {
                    bundle,
                    video,
                    points,
                    annotation,
                    scale,
                    offset,
                    identity,
                    frames,
                    numbering,
                    enrol,
                    without,
                    json,
                },
        } => {
            let enrol = match enrol {
                Some(OnOff::On) if identity != "auto" => {
                    anyhow::bail!("--enrol on needs --identity auto, as in the element")
                }
                Some(e) => e == OnOff::On,
                None => facecompose::engine::enrolment::ENROL_BY_DEFAULT && identity == "auto",
            };
            let o = facecompose::trainer::video::VideoEval {
                video: &video,
                points: &points,
                format: annotation.into(),
                scale,
                offset: glam::Vec2::new(offset.0, offset.1),
                identity: &identity,
                frames,
                numbering,
                enrol,
            };
            eval_video(&bundle, &without, &o, json)
        }
        Command::Eval {
            what:
                Eval::Images {
                    bundle,
                    dir,
                    identity,
                    iterations,
                    pose_iterations,
                    first_level,
                    start,
                    pattern,
                    json,
                },
        } => {
            let regress = start == Start::Regression;
            let tracker = TrackerOptions::default();
            let base = match (regress, identity == GENERIC) {
                (true, true) => tracker.generic_fit,
                (true, false) => Some(tracker.acquire_regressed),
                (false, _) => Some(tracker.acquire),
            };
            let asked = iterations.is_some() || pose_iterations.is_some() || first_level.is_some();
            // The tracker's own choice unless fit options are given (from the generic
            // model's defaults then: the regressor's acquisition fit).
            let options = match (base, asked) {
                (None, false) => None,
                (base, _) => {
                    let base = base.unwrap_or(tracker.acquire_regressed);
                    Some(FitOptions {
                        max_iterations: iterations.unwrap_or(base.max_iterations),
                        pose_iterations: pose_iterations.unwrap_or(base.pose_iterations),
                        first_level: first_level.or(base.first_level),
                        ..base
                    })
                }
            };
            eval_images(
                &bundle,
                &dir,
                &pattern,
                &identity,
                options.as_ref(),
                regress,
                json,
            )
        }
        Command::Eval {
            what:
                Eval::Composition {
                    bundle,
                    video,
                    properties,
                    faces,
                    json,
                },
        } => {
            let b = Bundle::load(&bundle)?;
            let r = facecompose::trainer::composition::eval_composition(
                &b,
                &bundle,
                &video,
                &properties,
                faces.as_deref(),
            )
            .map_err(anyhow::Error::msg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
                return Ok(());
            }
            println!(
                "{} frames, {} with a face; plausibility bound D² {:.1} ({}): tracked beyond {:.1} %, synthesized beyond {:.1} %; the element's bound moved {:.1} % of the frames (kept {:.3} on average)",
                r.frames,
                r.tracked,
                r.plausibility_bound,
                r.bound_source,
                100.0 * r.tracked_beyond,
                100.0 * r.synthesized_beyond,
                100.0 * r.bounded_frames,
                r.kept_mean
            );
            println!(
                "  re-tracked {} frames: input against the tracked landmarks NME {:.4}, output against the synthesized {:.4} (excess {:+.4})",
                r.retracked_frames, r.retrack_input_nme, r.retrack_output_nme, r.retrack_excess
            );
            let moves: Vec<String> = r
                .component_move
                .iter()
                .map(|(c, m)| format!("{c} {m:.3}"))
                .collect();
            println!(
                "  moved toward the donors (inter-ocular distances): {}",
                moves.join(", ")
            );
            println!(
                "  flicker over the face: input {:.2}, output {:.2} grey levels; seams (gradient excess): ring {:+.2}, face outline {:+.2}",
                r.flicker_input, r.flicker_output, r.seam_ring, r.seam_outline
            );
            Ok(())
        }
        Command::Eval {
            what:
                Eval::Shape {
                    bundle,
                    dir,
                    identity,
                    annotation,
                    json,
                },
        } => eval_shape(&bundle, &dir, &identity, annotation.into(), json),
    }
}

fn main() -> ExitCode {
    // Exit quietly when the reader of stdout goes away (`facecompose inspect B | head`),
    // as other command-line tools do, instead of failing a write.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
