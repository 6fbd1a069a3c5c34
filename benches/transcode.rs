//! 1280×720 and 1920×1080 transcodes (decode, scale, [facecompose], H.264 encode, MP4
//! mux) of 300 talking-face frames, without facecompose, with it (by default on the
//! streaming thread alone) and with it at `threads=2`,
//! alternating in the same run: wall times (median of 5 runs each) and their ratios.
//! Needs the face data at ../shared/data (or $FACECOMPOSE_DATA).
//!
//!     cargo bench --bench transcode

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use gst::prelude::*;

/// One transcode's wall time; `element`: the element and its properties, or empty.
/// The picture is scaled with square pixels (letterboxed), as a camera's faces are.
fn run(video: &std::path::Path, element: &str, (width, height): (u32, u32)) -> f64 {
    let element = if element.is_empty() {
        String::new()
    } else {
        format!("{element} ! ")
    };
    let pipeline = gst::parse::launch(&format!(
        "filesrc location=\"{}\" ! decodebin ! videoconvert ! videoscale ! \
         video/x-raw,format=I420,width={width},height={height},pixel-aspect-ratio=1/1 ! \
         identity eos-after=300 ! {element}\
         x264enc speed-preset=veryfast ! mp4mux ! fakesink",
        video.display()
    ))
    .expect("pipeline");
    let start = Instant::now();
    pipeline.set_state(gst::State::Playing).expect("plays");
    let bus = pipeline.bus().expect("bus");
    for msg in bus.iter_timed(gst::ClockTime::NONE) {
        match msg.view() {
            gst::MessageView::Eos(_) => break,
            gst::MessageView::Error(e) => panic!("{}", e.error()),
            _ => {}
        }
    }
    let t = start.elapsed().as_secs_f64();
    pipeline.set_state(gst::State::Null).expect("stops");
    t
}

fn main() {
    common::init_gst();
    let Some(data) = common::bench_data() else {
        return;
    };
    let video = common::talking_face(&data);
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    for size in [(1280, 720), (1920, 1080)] {
        let (mut without, mut with, mut two) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..5 {
            without.push(run(&video, "", size));
            with.push(run(&video, "facecompose", size));
            two.push(run(&video, "facecompose threads=2", size));
        }
        let (a, b, c) = (median(without), median(with), median(two));
        println!(
            "{}x{} transcode of 300 frames: without facecompose {:.2} s ({:.1} frames/s), with {:.2} s ({:.1} frames/s), ratio {:.2}; with threads=2 {:.2} s, ratio {:.2}",
            size.0,
            size.1,
            a,
            300.0 / a,
            b,
            300.0 / b,
            b / a,
            c,
            c / a
        );
    }
}
