//! `facecompose compose`: a file through the element, as a user's transcode pipeline runs
//! it (`filesrc ! decodebin ! videoconvert ! facecompose ! videoconvert ! x264enc !
//! mp4mux ! filesink`), optionally with a side-by-side (input | output) file, counting
//! frames, tracked frames and the element's own time per frame.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use gst::prelude::*;
use serde::Serialize;

/// What a transcode measured.
#[derive(Clone, Debug, Serialize)]
pub struct TranscodeReport {
    pub frames: u64,
    pub tracked: u64,
    pub tracked_fraction: f64,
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
    let pipeline = gst::parse::launch(&format!(
        "filesrc location={} ! decodebin ! videoconvert ! appsink name=sink sync=false max-buffers=1",
        quote(input)
    ))
    .map_err(|e| format!("cannot build the probing pipeline: {e}"))?
    .downcast::<gst::Pipeline>()
    .map_err(|_| "not a pipeline".to_string())?;
    let sink = pipeline
        .by_name("sink")
        .and_then(|s| s.downcast::<gst_app::AppSink>().ok())
        .ok_or("no appsink")?;
    pipeline
        .set_state(gst::State::Playing)
        .map_err(|e| format!("cannot play {}: {e}", input.display()))?;
    let caps = sink
        .pull_preroll()
        .ok()
        .and_then(|s| s.caps().map(|c| c.to_owned()));
    let _ = pipeline.set_state(gst::State::Null);
    let caps = caps.ok_or_else(|| format!("{}: no video could be decoded", input.display()))?;
    let info = gst_video::VideoInfo::from_caps(&caps)
        .map_err(|_| format!("{}: decoded caps are not raw video", input.display()))?;
    Ok((info.width(), info.height()))
}

/// Runs `input` through `facecompose` with `properties` (`name=value` as gst-launch
/// takes them) into the H.264 MP4 `output`, and into `side_by_side` when given.
pub fn transcode(
    input: &Path,
    output: &Path,
    side_by_side: Option<&Path>,
    properties: &[String],
) -> Result<TranscodeReport, String> {
    gst::init().map_err(|e| e.to_string())?;
    crate::plugin_register_static().map_err(|e| format!("cannot register the element: {e}"))?;
    let (width, height) = probe_size(input)?;
    let props = properties.join(" ");
    let encode = "videoconvert ! x264enc speed-preset=veryfast tune=zerolatency ! mp4mux";
    let mut desc = format!(
        "filesrc location={} ! decodebin ! videoconvert ! tee name=input \
         input. ! queue ! facecompose name=fc {props} ! tee name=output \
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
    let frames = Arc::new(AtomicU64::new(0));
    let tracked = Arc::new(AtomicU64::new(0));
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
                    }
                }
                gst::PadProbeReturn::Ok
            },
        );
    }
    let start = Instant::now();
    pipeline
        .set_state(gst::State::Playing)
        .map_err(|_| bus_error(&pipeline).unwrap_or_else(|| "cannot start the pipeline".into()))?;
    let bus = pipeline.bus().ok_or("no bus")?;
    let mut failure = None;
    for msg in bus.iter_timed(gst::ClockTime::NONE) {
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
        seconds,
        frames_per_second: frames as f64 / seconds.max(1e-9),
        element_ms_median: t.get(t.len() / 2).copied().unwrap_or(0.0),
        width,
        height,
    })
}

/// The first error message on the pipeline's bus, if any.
fn bus_error(pipeline: &gst::Pipeline) -> Option<String> {
    let bus = pipeline.bus()?;
    bus.pop_filtered(&[gst::MessageType::Error])
        .and_then(|m| match m.view() {
            gst::MessageView::Error(e) => Some(e.error().to_string()),
            _ => None,
        })
}
