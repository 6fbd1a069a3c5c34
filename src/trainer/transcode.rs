//! `facecompose compose`: a file through the element, as a user's transcode pipeline runs
//! it (`filesrc ! decodebin ! videoconvert ! facecompose ! videoconvert ! x264enc !
//! mp4mux ! filesink`), optionally with a side-by-side (input | output) file, counting
//! frames, tracked frames and the element's own time per frame.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use gst::glib;
use gst::prelude::*;
use serde::Serialize;

use super::video::{appsink_pipeline, bus_error, cannot_decode, next_sample};

/// What a transcode measured.
#[derive(Clone, Debug, Serialize)]
pub struct TranscodeReport {
    pub frames: u64,
    pub tracked: u64,
    pub tracked_fraction: f64,
    /// The timestamp (seconds) of the first frame with a tracked face.
    pub first_tracked_seconds: Option<f64>,
    pub seconds: f64,
    pub frames_per_second: f64,
    /// Median time of the element per frame, milliseconds.
    pub element_ms_median: f64,
    pub width: u32,
    pub height: u32,
}

fn quote(p: &Path) -> String {
    format!("\"{}\"", p.display().to_string().replace('"', "\\\""))
}

/// The width and height of the first decoded frame of `input`.
fn probe_size(input: &Path) -> Result<(u32, u32), String> {
    let (pipeline, sink) = appsink_pipeline(&format!(
        "filesrc location={} ! decodebin ! videoconvert ! appsink name=sink sync=false max-buffers=1",
        quote(input)
    ))?;
    if let Err(e) = play(&pipeline) {
        return Err(cannot_decode(input, &e));
    }
    // Bounded waits: input that does not decode posts an error instead of a frame.
    let first = next_sample(&pipeline, &sink);
    let _ = pipeline.set_state(gst::State::Null);
    let caps = match first {
        Ok(Some(sample)) => sample.caps().map(|c| c.to_owned()),
        Ok(None) => None,
        Err(e) => {
            return Err(cannot_decode(input, &e));
        }
    };
    let caps =
        caps.ok_or_else(|| format!("{}: no video frame could be decoded", input.display()))?;
    let info = gst_video::VideoInfo::from_caps(&caps)
        .map_err(|_| format!("{}: decoded caps are not raw video", input.display()))?;
    Ok((info.width(), info.height()))
}

/// Refuses an output that is the input itself (written before the input is read, it
/// would be truncated) or another output.
fn distinct_files(input: &Path, outputs: &[&Path]) -> Result<(), String> {
    // A path names the file it resolves to; one that does not exist yet is new.
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    for (i, out) in outputs.iter().enumerate() {
        if same(input, out) {
            return Err(format!(
                "{}: the output is the input; give another output file",
                out.display()
            ));
        }
        if outputs[..i].iter().any(|o| same(o, out)) {
            return Err(format!("{}: given as two outputs", out.display()));
        }
    }
    Ok(())
}

/// Sets `pipeline` playing; when it cannot start, the error it posted (the element's,
/// naming what to fix), with the pipeline stopped again so that no element is left to be
/// disposed of while not stopped.
fn play(pipeline: &gst::Pipeline) -> Result<(), String> {
    if pipeline.set_state(gst::State::Playing).is_ok() {
        return Ok(());
    }
    let error = bus_error(pipeline).unwrap_or_else(|| "cannot start the pipeline".into());
    let _ = pipeline.set_state(gst::State::Null);
    Err(error)
}

/// Sets `properties` (`name=value`, as `--set` gives them) on `element` through the
/// property API, so that a value is never read as pipeline syntax: a string property
/// takes the text after `=` as it is (empty included), others parse it as their type. An
/// unknown, read-only or unparsable property, or a value out of its range, is an error
/// that names the valid choice.
pub fn set_properties(element: &gst::Element, properties: &[String]) -> Result<(), String> {
    for p in properties {
        let (name, value) = p
            .split_once('=')
            .ok_or_else(|| format!("'{p}': give a property as NAME=VALUE"))?;
        let name = name.trim();
        let pspec = element.find_property(name).ok_or_else(|| {
            let writable: Vec<String> = element
                .list_properties()
                .iter()
                .filter(|s| s.flags().contains(glib::ParamFlags::WRITABLE))
                .filter(|s| s.owner_type() == element.type_())
                .map(|s| s.name().to_string())
                .collect();
            format!(
                "facecompose has no property '{name}' (it has {})",
                writable.join(", ")
            )
        })?;
        if !pspec.flags().contains(glib::ParamFlags::WRITABLE) {
            return Err(format!("property '{name}' is read-only"));
        }
        let v = if pspec.value_type() == String::static_type() {
            value.to_value()
        } else {
            <glib::Value as gst::prelude::GstValueExt>::deserialize_with_pspec(value, &pspec)
                .map_err(|_| {
                    format!(
                        "'{value}' is not a value of property '{name}' ({})",
                        pspec.value_type().name()
                    )
                })?
        };
        let range = |lo: f64, hi: f64, x: f64| {
            if (lo..=hi).contains(&x) {
                Ok(())
            } else {
                Err(format!("{name}={value} is out of range: {lo} to {hi}"))
            }
        };
        if let Some(d) = pspec.downcast_ref::<glib::ParamSpecDouble>() {
            range(d.minimum(), d.maximum(), v.get::<f64>().unwrap_or(f64::NAN))?;
        } else if let Some(u) = pspec.downcast_ref::<glib::ParamSpecUInt>() {
            range(
                u.minimum() as f64,
                u.maximum() as f64,
                v.get::<u32>().map_or(f64::NAN, f64::from),
            )?;
        }
        element.set_property_from_value(name, &v);
    }
    Ok(())
}

/// How far a transcode is, handed to its progress callback a few times a second.
#[derive(Clone, Copy, Debug)]
pub struct TranscodeProgress {
    pub frames: u64,
    pub tracked: u64,
    pub seconds: f64,
}

/// Runs `input` through `facecompose` with `properties` (`name=value`, set through the
/// property API) into the H.264 MP4 `output`, and into `side_by_side` when given;
/// `progress` hears how far it is every quarter of a second.
pub fn transcode(
    input: &Path,
    output: &Path,
    side_by_side: Option<&Path>,
    properties: &[String],
    progress: &dyn Fn(TranscodeProgress),
) -> Result<TranscodeReport, String> {
    gst::init().map_err(|e| e.to_string())?;
    crate::plugin_register_static().map_err(|e| format!("cannot register the element: {e}"))?;
    let outputs: Vec<&Path> = std::iter::once(output).chain(side_by_side).collect();
    distinct_files(input, &outputs)?;
    let (width, height) = probe_size(input)?;
    let encode = "videoconvert ! x264enc speed-preset=veryfast tune=zerolatency ! mp4mux";
    let mut desc = format!(
        "filesrc location={} ! decodebin ! videoconvert ! tee name=input \
         input. ! queue ! facecompose name=fc ! tee name=output \
         output. ! queue ! {encode} ! filesink location={}",
        quote(input),
        quote(output)
    );
    if let Some(sbs) = side_by_side {
        desc.push_str(&format!(
            " compositor name=mix sink_1::xpos={width} ! {encode} ! filesink location={} \
             input. ! queue ! mix.sink_0 output. ! queue ! mix.sink_1",
            quote(sbs)
        ));
    }
    let pipeline = gst::parse::launch(&desc)
        .map_err(|e| format!("cannot build the pipeline: {e}"))?
        .downcast::<gst::Pipeline>()
        .map_err(|_| "not a pipeline".to_string())?;
    let fc = pipeline
        .by_name("fc")
        .ok_or("no facecompose in the pipeline")?;
    set_properties(&fc, properties)?;
    let frames = Arc::new(AtomicU64::new(0));
    let tracked = Arc::new(AtomicU64::new(0));
    let first_tracked = Arc::new(Mutex::new(None::<f64>));
    let times = Arc::new(Mutex::new(Vec::<f64>::new()));
    let entered = Arc::new(Mutex::new(None::<Instant>));
    {
        let entered = entered.clone();
        fc.static_pad("sink").ok_or("no sink pad")?.add_probe(
            gst::PadProbeType::BUFFER,
            move |_, _| {
                *entered.lock().unwrap_or_else(|e| e.into_inner()) = Some(Instant::now());
                gst::PadProbeReturn::Ok
            },
        );
    }
    {
        let (frames, tracked, times) = (frames.clone(), tracked.clone(), times.clone());
        let first_tracked = first_tracked.clone();
        fc.static_pad("src").ok_or("no src pad")?.add_probe(
            gst::PadProbeType::BUFFER,
            move |_, info| {
                if let Some(t) = entered.lock().unwrap_or_else(|e| e.into_inner()).take() {
                    times
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push(t.elapsed().as_secs_f64() * 1e3);
                }
                frames.fetch_add(1, Ordering::Relaxed);
                if let Some(buffer) = info.buffer() {
                    let face = buffer
                        .iter_meta::<gst_video::VideoRegionOfInterestMeta>()
                        .any(|m| m.roi_type() == "face");
                    if face {
                        tracked.fetch_add(1, Ordering::Relaxed);
                        let mut first = first_tracked.lock().unwrap_or_else(|e| e.into_inner());
                        if first.is_none() {
                            *first = buffer.pts().map(|t| t.nseconds() as f64 * 1e-9);
                        }
                    }
                }
                gst::PadProbeReturn::Ok
            },
        );
    }
    let start = Instant::now();
    play(&pipeline)?;
    let bus = pipeline.bus().ok_or("no bus")?;
    let mut failure = None;
    loop {
        let Some(msg) = bus.timed_pop(gst::ClockTime::from_mseconds(250)) else {
            progress(TranscodeProgress {
                frames: frames.load(Ordering::Relaxed),
                tracked: tracked.load(Ordering::Relaxed),
                seconds: start.elapsed().as_secs_f64(),
            });
            continue;
        };
        match msg.view() {
            gst::MessageView::Eos(_) => break,
            gst::MessageView::Error(e) => {
                failure = Some(format!(
                    "{}{}",
                    e.error(),
                    e.debug().map(|d| format!(" ({d})")).unwrap_or_default()
                ));
                break;
            }
            gst::MessageView::Warning(w) => eprintln!("warning: {}", w.error()),
            _ => {}
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let _ = pipeline.set_state(gst::State::Null);
    if let Some(f) = failure {
        return Err(f);
    }
    let frames = frames.load(Ordering::Relaxed);
    let tracked = tracked.load(Ordering::Relaxed);
    let mut t = std::mem::take(&mut *times.lock().unwrap_or_else(|e| e.into_inner()));
    t.sort_by(f64::total_cmp);
    Ok(TranscodeReport {
        frames,
        tracked,
        tracked_fraction: if frames > 0 {
            tracked as f64 / frames as f64
        } else {
            0.0
        },
        first_tracked_seconds: *first_tracked.lock().unwrap_or_else(|e| e.into_inner()),
        seconds,
        frames_per_second: frames as f64 / seconds.max(1e-9),
        element_ms_median: t.get(t.len() / 2).copied().unwrap_or(0.0),
        width,
        height,
    })
}

/// One frame of a figure: its index, the input, the output, and the output's face meta
/// parameters (one per tracked face).
type FramePair = (u64, image::RgbImage, image::RgbImage, Vec<gst::Structure>);

/// Runs `input` through `facecompose` with `properties` as raw video of `format` (`RGB`,
/// `GRAY8`, …), handing each frame's index and its input and output samples to `f` until
/// it returns false or the stream ends; returns the frames handed over. Input that does
/// not decode is an error, not a wait.
pub fn for_each_pair(
    input: &Path,
    format: &str,
    properties: &[String],
    mut f: impl FnMut(u64, &gst::Sample, &gst::Sample) -> bool,
) -> Result<u64, String> {
    gst::init().map_err(|e| e.to_string())?;
    crate::plugin_register_static().map_err(|e| format!("cannot register the element: {e}"))?;
    let desc = format!(
        "filesrc location={} ! decodebin ! videoconvert ! video/x-raw,format={format} ! \
         tee name=t t. ! queue ! appsink name=in sync=false \
         t. ! queue ! facecompose name=fc ! appsink name=out sync=false",
        quote(input),
    );
    let pipeline = gst::parse::launch(&desc)
        .map_err(|e| format!("cannot build the pipeline: {e}"))?
        .downcast::<gst::Pipeline>()
        .map_err(|_| "not a pipeline".to_string())?;
    let fc = pipeline
        .by_name("fc")
        .ok_or("no facecompose in the pipeline")?;
    set_properties(&fc, properties)?;
    let sink = |name: &str| {
        pipeline
            .by_name(name)
            .and_then(|s| s.downcast::<gst_app::AppSink>().ok())
            .ok_or_else(|| format!("no appsink {name}"))
    };
    let (sin, sout) = (sink("in")?, sink("out")?);
    play(&pipeline)?;
    let mut index = 0;
    let result = loop {
        let pair =
            next_sample(&pipeline, &sin).and_then(|a| Ok(a.zip(next_sample(&pipeline, &sout)?)));
        match pair {
            Ok(Some((a, b))) => {
                let more = f(index, &a, &b);
                index += 1;
                if !more {
                    break Ok(index);
                }
            }
            Ok(None) => break Ok(index),
            Err(e) => {
                break Err(cannot_decode(input, &e));
            }
        }
    };
    let _ = pipeline.set_state(gst::State::Null);
    result
}

/// The face meta parameters of an output buffer, one per tracked face, in the order
/// the element added them (the lead face first).
pub fn face_metas(sample: &gst::Sample) -> Vec<gst::Structure> {
    sample.buffer().map_or_else(Vec::new, |buf| {
        buf.iter_meta::<gst_video::VideoRegionOfInterestMeta>()
            .filter(|m| m.roi_type() == "face")
            .filter_map(|m| m.param("facecompose").map(|p| p.to_owned()))
            .collect()
    })
}

/// The lead face's meta parameter of an output buffer, when a face was tracked.
pub fn face_meta(sample: &gst::Sample) -> Option<gst::Structure> {
    face_metas(sample).into_iter().next()
}

/// Frame pairs (input, output) of `input` run through `facecompose` with `properties`,
/// for the frames whose index is in `frames`, with the output's face meta parameters.
fn collect_pairs(
    input: &Path,
    frames: &[u64],
    properties: &[String],
) -> Result<Vec<FramePair>, String> {
    let last = frames.iter().copied().max().unwrap_or(0);
    let to_image = |s: &gst::Sample| -> Option<image::RgbImage> {
        let info = gst_video::VideoInfo::from_caps(s.caps()?).ok()?;
        let map = s.buffer()?.map_readable().ok()?;
        let (w, h, stride) = (info.width(), info.height(), info.stride()[0] as usize);
        let mut img = image::RgbImage::new(w, h);
        for y in 0..h as usize {
            let row = &map[y * stride..y * stride + 3 * w as usize];
            img.as_mut()[y * 3 * w as usize..(y + 1) * 3 * w as usize].copy_from_slice(row);
        }
        Some(img)
    };
    let mut out = Vec::new();
    let decoded = for_each_pair(input, "RGB", properties, |index, a, b| {
        if frames.contains(&index)
            && let (Some(ia), Some(ib)) = (to_image(a), to_image(b))
        {
            out.push((index, ia, ib, face_metas(b)));
        }
        index < last
    })?;
    let missing: Vec<String> = frames
        .iter()
        .filter(|f| !out.iter().any(|(i, ..)| i == *f))
        .map(|f| f.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(format!(
            "{}: no frame {} (it has {decoded} frames, numbered from 0)",
            input.display(),
            missing.join(", ")
        ));
    }
    Ok(out)
}

/// Points `field` (a flat x, y array) of a face meta parameter.
pub fn meta_points(meta: &gst::StructureRef, field: &str) -> Vec<glam::Vec2> {
    let v: Vec<f32> = meta
        .get::<gst::Array>(field)
        .map(|a| {
            a.iter()
                .filter_map(|x| x.get::<f64>().ok())
                .map(|x| x as f32)
                .collect()
        })
        .unwrap_or_default();
    v.chunks_exact(2)
        .map(|c| glam::Vec2::new(c[0], c[1]))
        .collect()
}

/// For each frame index in `frames`, a PNG in `dir` of four panels like the paper's
/// Figs. 4–9: the input, the tracked shapes on it, the synthesized shapes on the output
/// (of every face tracked), and the output. Returns the files written.
pub fn figures(
    input: &Path,
    dir: &Path,
    frames: &[u64],
    properties: &[String],
    mesh: &crate::engine::mesh::Mesh,
) -> Result<Vec<std::path::PathBuf>, String> {
    use image::{Rgb, imageops};
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let stem = input
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "video".into());
    let mut written = Vec::new();
    for (index, a, b, metas) in collect_pairs(input, frames, properties)? {
        let (w, h) = a.dimensions();
        let mut panel = image::RgbImage::new(4 * w, h);
        let mut tracked = a.clone();
        let mut synthesized = b.clone();
        for m in &metas {
            let t = meta_points(m, "landmarks");
            let s = meta_points(m, "synthesized");
            if t.len() == s.len() && !t.is_empty() {
                crate::trainer::render::draw_shape(&mut tracked, &t, mesh, Rgb([40, 220, 40]));
                crate::trainer::render::draw_shape(&mut synthesized, &s, mesh, Rgb([230, 40, 200]));
            }
        }
        for (k, img) in [&a, &tracked, &synthesized, &b].into_iter().enumerate() {
            imageops::replace(&mut panel, img, (k as u32 * w) as i64, 0);
        }
        let path = dir.join(format!("{stem}-{index:05}.png"));
        panel
            .save(&path)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}
