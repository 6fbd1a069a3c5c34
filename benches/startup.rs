//! Start-up, the fixed cost of every stream (a transcode pays it once, before its first
//! frame): reading the default bundle (`Bundle::from_bytes`: every check and
//! conversion) and precomputing every identity's fitter (`Tracker::fitters`), each
//! the median of 9 runs in one process.
//!
//!     cargo bench --bench startup

use std::time::{Duration, Instant};

use facecompose::engine::model::Bundle;
use facecompose::engine::track::Tracker;

fn main() {
    let bytes = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.fcb"))
        .expect("models/default.fcb reads");
    let (mut load, mut fitters) = (Vec::new(), Vec::new());
    let mut count = 0;
    for _ in 0..9 {
        let t = Instant::now();
        let bundle = Bundle::from_bytes(&bytes).expect("the default bundle loads");
        load.push(t.elapsed());
        let t = Instant::now();
        count = std::hint::black_box(Tracker::fitters(&bundle)).len();
        fitters.push(t.elapsed());
    }
    let median = |mut v: Vec<Duration>| {
        v.sort();
        v[v.len() / 2].as_secs_f64() * 1e3
    };
    println!(
        "default bundle ({} MB): read {:.1} ms, {count} fitters {:.1} ms (medians of 9)",
        bytes.len() >> 20,
        median(load),
        median(fitters)
    );
}
