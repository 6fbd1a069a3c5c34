//! The element's per-frame cost while tracking (push one frame through a Harness and
//! pull it, the faces tracked, retargeted to the default donors and re-rendered): on
//! talking-face frames scaled to 640×480, 1280×720 and 1920×1080, I420 and RGBx; and
//! with 1, 2 and 4 people in one 640×480 I420 frame (the talking face and the webcam clip
//! in a 2×2 grid), where the cost should grow with the faces, not the frame. Needs the
//! face data at ../shared/data (or $FACECOMPOSE_DATA).
//!
//!     cargo bench --bench element
//!     cargo bench --bench element -- '1920x1080 (I420|RGBx) generic$'
//!
//! A filter (criterion's, a regular expression over `element/NAME`) sets up only the
//! cases it selects: a run of one case decodes and acquires nothing else.

use std::cell::OnceCell;
use std::time::{Duration, Instant};

use criterion::measurement::WallTime;
use criterion::{BenchmarkGroup, Criterion, criterion_group, criterion_main};
use gst::prelude::*;
use gst_check::Harness;

#[path = "../tests/common/mod.rs"]
mod common;

/// Tracked faces of an output buffer (its face ROI metas).
fn faces_of(b: &gst::BufferRef) -> usize {
    b.iter_meta::<gst_video::VideoRegionOfInterestMeta>()
        .filter(|m| m.roi_type() == "face")
        .count()
}

/// The cases that criterion's command line selects, as criterion selects them: its
/// filter (the first argument that is not an option or an option's value) a regular
/// expression over `element/NAME`, or with `--exact` the whole id; without a filter,
/// every case. The cases it leaves out are not set up (no decoding, no acquisition), so
/// that a filtered run, and an instruction count of one, holds that case's frames only.
enum Selection {
    All,
    Matching(regex::Regex),
    Exact(String),
}

impl Selection {
    fn from_args() -> Selection {
        // Criterion's options that take a value.
        const VALUED: [&str; 18] = [
            "--color",
            "-c",
            "--save-baseline",
            "-s",
            "--baseline",
            "-b",
            "--baseline-lenient",
            "--load-baseline",
            "--sample-size",
            "--warm-up-time",
            "--measurement-time",
            "--nresamples",
            "--noise-threshold",
            "--confidence-level",
            "--significance-level",
            "--profile-time",
            "--plotting-backend",
            "--output-format",
        ];
        let args: Vec<String> = std::env::args().skip(1).collect();
        let mut free = None;
        let mut i = 0;
        while i < args.len() {
            let a = args[i].as_str();
            if VALUED.contains(&a) {
                i += 2;
            } else if a.starts_with('-') {
                i += 1;
            } else {
                free = Some(a.to_string());
                break;
            }
        }
        match free {
            None => Selection::All,
            Some(f) if args.iter().any(|a| a == "--exact") => Selection::Exact(f),
            // A filter criterion cannot parse selects nothing there either.
            Some(f) => {
                Selection::Matching(regex::Regex::new(&f).unwrap_or_else(|_| {
                    regex::Regex::new("^$").expect("an empty pattern is valid")
                }))
            }
        }
    }

    fn wants(&self, name: &str) -> bool {
        let id = format!("element/{name}");
        match self {
            Selection::All => true,
            Selection::Matching(r) => r.is_match(&id),
            Selection::Exact(e) => *e == id,
        }
    }
}

/// A case's caps and frames, decoded on first use: a size and format whose cases are all
/// left out is not decoded.
struct Frames<F> {
    decoded: OnceCell<(gst::Caps, Vec<gst::Buffer>)>,
    decode: F,
}

impl<F: Fn() -> (gst::Caps, Vec<gst::Buffer>)> Frames<F> {
    fn new(decode: F) -> Frames<F> {
        Frames {
            decoded: OnceCell::new(),
            decode,
        }
    }

    fn get(&self) -> &(gst::Caps, Vec<gst::Buffer>) {
        self.decoded.get_or_init(&self.decode)
    }
}

/// Times `frames` (in ping-pong order, so that the motion stays continuous) through a
/// facecompose with `properties` (name and value, as gst-launch-1.0 takes them),
/// counting only frames whose output and the one before have `faces` tracked faces;
/// after a lost face, frames are pushed untimed until it is found again.
fn bench_frames(
    group: &mut BenchmarkGroup<WallTime>,
    (selection, name): (&Selection, &str),
    input: &Frames<impl Fn() -> (gst::Caps, Vec<gst::Buffer>)>,
    properties: &[(&str, &str)],
    faces: usize,
) {
    if !selection.wants(name) {
        return;
    }
    let (caps, frames) = input.get();
    let mut harness = Harness::new("facecompose");
    let element = harness.element().expect("element");
    for (name, value) in properties {
        element.set_property_from_str(name, value);
    }
    harness.play();
    harness.set_src_caps(caps.clone());
    // Each frame pushed gets the next frame time, as in a stream (the ping-pong order
    // below would otherwise send time backwards, which the element takes as a jump and
    // answers with a detection).
    let mut pushed = 0u64;
    let mut stamped = |b: &gst::Buffer| {
        let mut b = b.copy_deep().expect("copy");
        let buffer = b.get_mut().expect("a fresh copy is writable");
        buffer.set_pts(gst::ClockTime::from_mseconds(40 * pushed));
        buffer.set_dts(gst::ClockTime::NONE);
        pushed += 1;
        b
    };
    let push = |h: &mut Harness, b: gst::Buffer| {
        h.push(b).expect("push");
        faces_of(&h.pull().expect("pull"))
    };
    // Acquire the faces first (detection runs on its own thread).
    let mut found = 0;
    for f in frames.iter().cycle().take(200) {
        found = push(&mut harness, stamped(f));
        if found == faces {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        found, faces,
        "{name}: the faces are tracked before measuring"
    );
    let order: Vec<usize> = (0..frames.len())
        .chain((1..frames.len() - 1).rev())
        .collect();
    let mut next = 0usize;
    let mut last = found;
    // Every timed frame's time, for the median: a frame that another process delays
    // moves criterion's mean estimate, not the median.
    let mut times: Vec<Duration> = Vec::new();
    group.bench_function(name, |b| {
        b.iter_custom(|iterations| {
            let mut total = Duration::ZERO;
            let (mut timed, mut untimed) = (0, 0);
            while timed < iterations {
                // A face that stays lost would never give a timed frame.
                assert!(untimed < 2000, "{name}: the faces are not kept tracked");
                let buffer = stamped(&frames[order[next]]);
                next = (next + 1) % order.len();
                let start = Instant::now();
                harness.push(buffer).expect("push");
                let out = harness.pull().expect("pull");
                let spent = start.elapsed();
                let now = faces_of(&out);
                drop(out);
                if last == faces && now == faces {
                    total += spent;
                    timed += 1;
                    times.push(spent);
                } else {
                    untimed += 1;
                    std::thread::sleep(Duration::from_millis(20));
                }
                last = now;
            }
            total
        })
    });
    if times.is_empty() {
        // Filtered out: criterion ran nothing.
        return;
    }
    times.sort();
    let at = |q: f64| {
        let i = ((times.len() as f64 * q) as usize).min(times.len().saturating_sub(1));
        times.get(i).map_or(f64::NAN, |t| t.as_secs_f64() * 1e3)
    };
    eprintln!(
        "{name}: {last} faces tracked at the end; per timed frame median {:.3} ms, p90 {:.3} ms ({} frames, criterion's warm-up too)",
        at(0.5),
        at(0.9),
        times.len()
    );
}

fn bench(c: &mut Criterion) {
    common::init_gst();
    let Some(data) = common::bench_data() else {
        return;
    };
    let video = common::talking_face(&data);
    let selection = Selection::from_args();
    let mut group = c.benchmark_group("element");
    group.measurement_time(Duration::from_secs(5));
    for (w, h) in [(640, 480), (1280, 720), (1920, 1080)] {
        for format in ["I420", "RGBx"] {
            // Square pixels, the 5:4 picture letterboxed: without them the scaler keeps
            // its shape with a 45:64 pixel aspect at 16:9 sizes, and every face is 42 %
            // wider than it is (a face no camera gives; a person's own AAM loses it).
            let input = Frames::new(|| {
                common::decode(
                    &video,
                    &format!("format={format},width={w},height={h},pixel-aspect-ratio=1/1"),
                    0,
                    100,
                )
            });
            for identity in ["franck", "generic"] {
                let name = format!("{w}x{h} {format} {identity}");
                let one = [("identity", identity), ("threads", "1")];
                bench_frames(&mut group, (&selection, &name), &input, &one, 1);
                if w == 1920 {
                    // The same with the helper thread: its gain, or its cost.
                    let two = [("identity", identity), ("threads", "2")];
                    let name_two = format!("{name} threads=2");
                    bench_frames(&mut group, (&selection, &name_two), &input, &two, 1);
                    // The same with bilinear samples: what the sharp resampling costs.
                    let bilinear = [one[0], one[1], ("resampling", "bilinear")];
                    let name_bilinear = format!("{name} resampling=bilinear");
                    bench_frames(
                        &mut group,
                        (&selection, &name_bilinear),
                        &input,
                        &bilinear,
                        1,
                    );
                }
                if identity == "generic" && w != 1280 {
                    // A whole donor, and the same drawing her texture on every
                    // component: what the texture costs.
                    let donor = [one[0], one[1], ("donor", "imm-20")];
                    bench_frames(
                        &mut group,
                        (&selection, &format!("{name} donor=imm-20")),
                        &input,
                        &donor,
                        1,
                    );
                    let all = "left-eye+right-eye+nose+mouth+bare-face";
                    let texture = [donor[0], donor[1], donor[2], ("texture", all)];
                    let name_texture = format!("{name} donor=imm-20 texture=all");
                    bench_frames(&mut group, (&selection, &name_texture), &input, &texture, 1);
                }
            }
        }
    }
    for n in [1, 2, 4] {
        let input = Frames::new(|| common::capture(&common::faces_grid(&data, n), 0, 100));
        let name = format!("640x480 I420 {n} faces");
        let auto = [("identity", "auto"), ("threads", "1")];
        bench_frames(&mut group, (&selection, &name), &input, &auto, n);
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
