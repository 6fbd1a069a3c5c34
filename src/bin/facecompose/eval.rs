//! `eval shape`, `eval images`, `eval video`, `eval composition`: how well the models fit
//! and what the element draws.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::Subcommand;
use serde_json::json;

use facecompose::engine::annotation::AnnotationFormat;
use facecompose::engine::fit::FitOptions;
use facecompose::engine::model::{Bundle, GENERIC, TrackedIdentity};
use facecompose::engine::track::TrackerOptions;
use facecompose::trainer::eval::{normalized_error, reconstruct, summarize};
use facecompose::trainer::manifest::{expand, read_landmarks};

use super::{AnnotationArg, parse_range};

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
    println!(
        "  NME mean with each point's mean offset taken out: {:.4}",
        r.nme_unbiased_mean
    );
    if r.points.len() <= 20 {
        // A markup with few scored points: where the error is a bias.
        let points: Vec<String> = r
            .points
            .iter()
            .map(|p| {
                format!(
                    "{} {:.3} ({:+.3}, {:+.3})",
                    p.index, p.error, p.offset[0], p.offset[1]
                )
            })
            .collect();
        println!(
            "  per point (index: mean error (mean offset x, y)): {}",
            points.join(", ")
        );
    }
    for e in &r.enrolments {
        println!(
            "  enrolled '{}' from {} frames: training started at frame {}, {:.1} s, tracked with it from frame {}",
            e.identity, e.frames, e.training_started_at, e.training_seconds, e.adopted_at
        );
    }
    Ok(())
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
    if let Some((k, floor)) = r.basis {
        println!(
            "  the regressor's {k} output coefficients come no closer to the detected faces than NME median {floor:.4} (their truths projected onto them)"
        );
    }
    if r.unreadable > 0 {
        println!("  {} images unreadable", r.unreadable);
    }
    Ok(())
}

#[derive(Subcommand)]
pub(crate) enum Eval {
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
pub(crate) enum OnOff {
    On,
    Off,
}

/// Where an image fit starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Start {
    Regression,
    Box,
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

/// Runs one `eval` subcommand.
pub(crate) fn run(what: Eval) -> Result<()> {
    match what {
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
        } => {
            let enrol = match enrol {
                Some(OnOff::On) if !TrackedIdentity::parse(&identity).is_auto() => {
                    anyhow::bail!("--enrol on needs --identity auto, as in the element")
                }
                Some(e) => e == OnOff::On,
                None => {
                    facecompose::engine::enrolment::ENROL_BY_DEFAULT
                        && TrackedIdentity::parse(&identity).is_auto()
                }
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
        Eval::Composition {
            bundle,
            video,
            properties,
            faces,
            json,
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
                "  landmarked afresh on {} frames: input against the tracked landmarks NME {:.4}, output against the synthesized {:.4} (excess {:+.4})",
                r.retracked_frames, r.retrack_input_nme, r.retrack_output_nme, r.retrack_excess
            );
            let parts: Vec<String> = r
                .retrack_components
                .iter()
                .map(|(c, i, o)| format!("{c} {i:.3}/{o:.3}"))
                .collect();
            println!(
                "  per component, input/output (inter-ocular distances): {}",
                parts.join(", ")
            );
            let follow: Vec<String> = r
                .retrack_follow
                .iter()
                .map(|(c, f)| match f {
                    Some(f) => format!("{c} {f:.2}"),
                    None => format!("{c} -"),
                })
                .collect();
            println!(
                "  share of each component's move that re-tracking found (- unmoved): {}",
                follow.join(", ")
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
            println!(
                "  sharpness over the inner face (output's Laplacian energy against the input's): {:.3}",
                r.sharpness
            );
            Ok(())
        }
        Eval::Shape {
            bundle,
            dir,
            identity,
            annotation,
            json,
        } => eval_shape(&bundle, &dir, &identity, annotation.into(), json),
    }
}
