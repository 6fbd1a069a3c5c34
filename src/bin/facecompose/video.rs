//! `compose` and `figures`: video files through the element.

use std::path::Path;

use anyhow::{Result, bail};
use facecompose::engine::model::Bundle;
use indicatif::{ProgressBar, ProgressStyle};

pub(crate) fn compose(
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

/// `figures`: frames of a video run through the element, as four-panel PNGs.
pub(crate) fn figures(
    input: &Path,
    output: &Path,
    frames: &[u64],
    properties: &[String],
) -> Result<()> {
    let model = properties
        .iter()
        .find_map(|p| p.strip_prefix("model="))
        .map(|m| m.trim_matches('"').to_string());
    let bundle = match model {
        Some(m) => std::sync::Arc::new(Bundle::load(Path::new(&m))?),
        None => facecompose::facecompose::default_bundle().map_err(anyhow::Error::msg)?,
    };
    let files =
        facecompose::trainer::transcode::figures(input, output, frames, properties, &bundle.mesh)
            .map_err(anyhow::Error::msg)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}
