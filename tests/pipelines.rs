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
    assert_eq!(ran, 4, "webcam, transcode, broadcast and virtual camera");
}

/// Where cargo built the plugin's cdylib: beside this test's executable
/// (`target/<profile>/`, the executable being in its `deps/`).
fn cdylib_dir() -> std::path::PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent()
        .and_then(|deps| deps.parent())
        .unwrap()
        .to_path_buf()
}

/// The plugin file as `scripts/install.sh` installs it (`libgstfacecompose.so` in the
/// user's GStreamer plugin folder) is found by `gst-inspect-1.0` with no
/// `GST_PLUGIN_PATH`, and says whose data the embedded model comes from.
#[test]
fn the_installed_plugin_is_found_without_a_plugin_path() {
    let library = cdylib_dir().join("libfacecompose.so");
    if !library.exists() {
        eprintln!(
            "SKIPPED: no {} (the cdylib was not built)",
            library.display()
        );
        return;
    }
    let home = std::env::temp_dir().join(format!("facecompose-install-{}", std::process::id()));
    let plugins = home.join("gstreamer-1.0/plugins");
    std::fs::create_dir_all(&plugins).unwrap();
    std::fs::copy(&library, plugins.join("libgstfacecompose.so")).unwrap();
    let out = std::process::Command::new("gst-inspect-1.0")
        .arg("facecompose")
        .env_remove("GST_PLUGIN_PATH")
        .env("XDG_DATA_HOME", &home)
        .env("GST_REGISTRY", home.join("registry.bin"))
        .output()
        .expect("gst-inspect-1.0 runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("Face composer"), "{text}");
    assert!(text.contains("libgstfacecompose.so"), "{text}");
    assert!(text.contains("non-commercial"), "the data's terms: {text}");
    std::fs::remove_dir_all(&home).ok();
}

/// The Python example reads the element's messages and face metas.
#[test]
fn the_python_example_reads_messages_and_metas() {
    let data = require_data!();
    let libdir = cdylib_dir();
    let has_gi = std::process::Command::new("/usr/bin/python3")
        .args(["-c", "import gi; gi.require_version('GstVideo', '1.0')"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_gi || !libdir.join("libfacecompose.so").exists() {
        eprintln!(
            "SKIPPED: no PyGObject with GstVideo (python3-gi, gir1.2-gst-plugins-base-1.0) or no cdylib"
        );
        return;
    }
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/landmarks.py");
    let out = std::process::Command::new("/usr/bin/python3")
        .arg(&script)
        .arg(data.join("clips/webcam-talking-head.webm"))
        .env("GST_PLUGIN_PATH", &libdir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let last = text.lines().last().unwrap_or_default();
    assert!(last.starts_with("1316 frames, "), "{last}");
    let tracked: u64 = last["1316 frames, ".len()..]
        .split(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(tracked > 1200, "{last}");
    assert!(last.contains("'tracking': "), "{last}");
}
