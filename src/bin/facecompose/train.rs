//! `build` and `enrol`: bundles from manifests, identities from plain photos.

use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde_json::json;

use facecompose::engine::model::Bundle;
use facecompose::engine::train::{IdentitySamples, Progress, Sample, train};
use facecompose::trainer::enrol::{markup_offset, markup_step};
use facecompose::trainer::manifest::{Skipped, expand_patterns, read_manifest, read_set};

use super::progress::Bars;

pub(crate) fn enrol(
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

pub(crate) fn build(manifest: &Path, output: &Path, strict: bool, as_json: bool) -> Result<()> {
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
    let mut converted: Vec<(usize, Vec<Sample>)> = Vec::new();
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
        // An identity annotated in another markup: the images its markup offset is
        // measured on once the generic model is trained.
        if id.set.annotation.is_some_and(|a| a.is_converted()) {
            let step = markup_step(samples.len());
            let kept: Vec<Sample> = samples.iter().step_by(step).cloned().collect();
            converted.push((identities.len(), kept));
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
    let mut markups = Vec::new();
    for (k, samples) in &converted {
        let name = bundle.identities[*k].name.clone();
        bars.stage(&format!("measuring {name}'s markup"), samples.len() as u64);
        let (offset, r) = markup_offset(&bundle, &name, samples)
            .map_err(|why| anyhow::anyhow!("{}: {why}", manifest.display()))?;
        bundle.identities[*k].markup_offset = Some(offset);
        markups.push(r);
    }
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
        enrolled.push(r);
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
        "markup_offsets": markups,
        "enrolled": enrolled.iter().map(|r| json!({"name": r.name, "looked_at": r.looked_at, "usable": r.usable, "used": r.used, "verdicts": r.verdicts})).collect::<Vec<_>>(),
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
    for r in &markups {
        println!(
            "'{}' annotated in another markup: offset from the generic model's landmarks on {} of {} images, mean {:.3}, largest {:.3} (point {}) inter-ocular distances",
            r.name, r.used, r.looked_at, r.mean, r.largest, r.largest_point
        );
    }
    for r in &enrolled {
        println!(
            "enrolled '{}' from {} of {} images and frames, landmarked by the generic model",
            r.name, r.used, r.looked_at
        );
        for v in &r.verdicts {
            if let Some(why) = &v.reason {
                println!("  not used {}: {why}", v.input);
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
                "warning: identity '{}': its photos' head is turned (asymmetry {a:.2} inter-ocular distances, beyond {}), too far for its geometry to be taken free of pose: the element refuses it as a donor — give frontal photos",
                r.name,
                facecompose::engine::shape::TURNED_ASYMMETRY
            );
        }
    }
    Ok(())
}
