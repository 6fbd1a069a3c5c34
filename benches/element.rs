//! The element's per-frame cost while tracking (push one frame through a Harness and
//! pull it, the face tracked, retargeted to the default donors and re-rendered), on
//! talking-face frames scaled to 640×480, 1280×720 and 1920×1080, I420 and RGBx. Needs the face
//! data at ../shared/data (or $FACECOMPOSE_DATA).
//!
//!     cargo bench --bench element

use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use gst::prelude::*;
use gst_check::Harness;

#[path = "../tests/common/mod.rs"]
mod common;

fn bench(c: &mut Criterion) {
    common::init_gst();
    let Some(data) = common::bench_data() else {
        return;
    };
    let video = common::talking_face(&data);
    let mut group = c.benchmark_group("element");
    group.measurement_time(Duration::from_secs(5));
    for (w, h) in [(640, 480), (1280, 720), (1920, 1080)] {
        for format in ["I420", "RGBx"] {
            let (caps, frames) = common::decode(
                &video,
                &format!("format={format},width={w},height={h}"),
                0,
                100,
            );
            for identity in ["franck", "generic"] {
                let mut harness = Harness::new("facecompose");
                harness
                    .element()
                    .expect("element")
                    .set_property("identity", identity);
                harness.play();
                harness.set_src_caps(caps.clone());
                // Acquire the face first (detection runs on its own thread).
                for f in frames.iter().cycle().take(200) {
                    harness.push(f.copy_deep().expect("copy")).expect("push");
                    harness.pull().expect("pull");
                    if harness
                        .element()
                        .expect("element")
                        .property::<bool>("tracking")
                    {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                assert!(
                    harness
                        .element()
                        .expect("element")
                        .property::<bool>("tracking"),
                    "the face is tracked before measuring"
                );
                // Frames in ping-pong order, so that the motion stays continuous.
                let order: Vec<usize> = (0..frames.len())
                    .chain((1..frames.len() - 1).rev())
                    .collect();
                let mut next = 0usize;
                let is_tracking =
                    |h: &Harness| h.element().expect("element").property::<bool>("tracking");
                group.bench_function(format!("{w}x{h} {format} {identity}"), |b| {
                    // Only frames tracked before and after are timed; after a lost track,
                    // frames are pushed untimed until the face is found again.
                    b.iter_custom(|iterations| {
                        let mut total = Duration::ZERO;
                        let mut timed = 0;
                        let mut untimed = 0;
                        while timed < iterations {
                            // A face that stays lost would never give a timed frame.
                            assert!(
                                untimed < 2000,
                                "{w}x{h} {format} {identity}: the face is not kept tracked"
                            );
                            let buffer = frames[order[next]].copy_deep().expect("copy");
                            next = (next + 1) % order.len();
                            let was = is_tracking(&harness);
                            let start = Instant::now();
                            harness.push(buffer).expect("push");
                            let out = harness.pull().expect("pull");
                            let spent = start.elapsed();
                            drop(out);
                            let is = is_tracking(&harness);
                            if was && is {
                                total += spent;
                                timed += 1;
                            } else {
                                untimed += 1;
                            }
                            if !is {
                                std::thread::sleep(Duration::from_millis(20));
                            }
                        }
                        total
                    })
                });
                let tracked = harness
                    .element()
                    .expect("element")
                    .property::<bool>("tracking");
                eprintln!("{w}x{h} {format} {identity}: tracking at the end: {tracked}");
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
