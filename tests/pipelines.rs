//! Every pipeline in `pipelines/` runs to the end with its source swapped for a file
//! (the webcam clip when the data is here, a test pattern otherwise) and its sink for
//! `fakesink`.

mod common;

use gst::prelude::*;

/// `description` with the first element replaced by `source` and the last by `fakesink`.
fn swapped(description: &str, source: &str) -> String {
    let parts: Vec<&str> = description.trim().split(" ! ").collect();
    assert!(
        parts.len() >= 3,
        "a pipeline of source ! … ! sink: {description}"
    );
    let middle = parts[1..parts.len() - 1].join(" ! ");
    format!("{source} ! {middle} ! fakesink")
}

#[test]
fn every_pipeline_runs_with_files_and_fakesink() {
    common::init_gst();
    let source = match common::data_dir() {
        Some(d) => format!(
            "filesrc location=\"{}\" ! decodebin ! videorate ! video/x-raw,framerate=25/1 ! identity eos-after=60",
            d.join("clips/webcam-talking-head.webm").display()
        ),
        None => {
            eprintln!("no face data: the pipelines run over a test pattern");
            "videotestsrc num-buffers=60".to_string()
        }
    };
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
    let mut ran = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "txt") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("facecompose"), "{}", path.display());
        let desc = swapped(&text, &source);
        let pipeline =
            gst::parse::launch(&desc).unwrap_or_else(|e| panic!("{}: {e}\n{desc}", path.display()));
        let fc = pipeline
            .downcast_ref::<gst::Bin>()
            .unwrap()
            .iterate_recurse()
            .into_iter()
            .flatten()
            .find(|e| e.factory().is_some_and(|f| f.name() == "facecompose"))
            .expect("the pipeline has facecompose");
        let frames = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let f = frames.clone();
        fc.static_pad("src")
            .unwrap()
            .add_probe(gst::PadProbeType::BUFFER, move |_, _| {
                f.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                gst::PadProbeReturn::Ok
            });
        pipeline.set_state(gst::State::Playing).unwrap();
        let bus = pipeline.bus().unwrap();
        for msg in bus.iter_timed(gst::ClockTime::from_seconds(120)) {
            match msg.view() {
                gst::MessageView::Eos(_) => break,
                gst::MessageView::Error(e) => {
                    panic!("{}: {} ({:?})", path.display(), e.error(), e.debug())
                }
                _ => {}
            }
        }
        pipeline.set_state(gst::State::Null).unwrap();
        let n = frames.load(std::sync::atomic::Ordering::Relaxed);
        assert!(
            n >= 50,
            "{}: {n} frames through facecompose",
            path.display()
        );
        ran += 1;
    }
    assert_eq!(ran, 3, "webcam, transcode and broadcast");
}
