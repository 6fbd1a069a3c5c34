//! 1280×720 and 1920×1080 transcodes (decode, scale, [facecompose], H.264 encode, MP4
//! mux) of 300 talking-face frames, without facecompose, with it (by default on the
//! streaming thread alone) and with it at `threads=2`, alternating in the same run:
//! wall times (median of the rounds) and the median of each round's ratios.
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

/// Rounds of the three transcodes, each size.
const ROUNDS: usize = 7;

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
        // Each round runs the three one after the other, and each ratio is taken within
        // its round: a load that comes and goes over the minutes of the run then moves
        // a round's three together, not one side of the ratio.
        let (mut without, mut with, mut two) = (Vec::new(), Vec::new(), Vec::new());
        let (mut ratio, mut ratio_two) = (Vec::new(), Vec::new());
        for _ in 0..ROUNDS {
            let a = run(&video, "", size);
            let b = run(&video, "facecompose", size);
            let c = run(&video, "facecompose threads=2", size);
            ratio.push(b / a);
            ratio_two.push(c / a);
            without.push(a);
            with.push(b);
            two.push(c);
        }
        let (a, b, c) = (median(without), median(with), median(two));
        println!(
            "{}x{} transcode of 300 frames, median of {ROUNDS} rounds: without facecompose {:.2} s ({:.1} frames/s), with {:.2} s ({:.1} frames/s), with threads=2 {:.2} s; ratio within a round, median {:.3} (threads=2 {:.3})",
            size.0,
            size.1,
            a,
            300.0 / a,
            b,
            300.0 / b,
            c,
            median(ratio),
            median(ratio_two)
        );
    }
}
