//! What self-enrolment costs the element: the per-frame time (push one frame through a
//! Harness and pull it) with `enrol=true`, split by what enrolment was doing (collecting,
//! training in the background, enrolled), against an `enrol=false` twin fed the same
//! frames in the same loop, on the webcam clip
//! (640×480 I420, a person the default bundle does not know), frames restamped 40 ms
//! apart. A hundred frames after each enrolment two and a half seconds of blank frames
//! make the next frames a new person, so that several trainings are timed. Prints medians, the ratio
//! against enrolment off, and the slowest frame while training. Needs the clip at
//! ../shared/data (or $FACECOMPOSE_DATA).
//!
//!     cargo bench --bench enrolment

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use gst::prelude::*;
use gst_check::Harness;

#[path = "../tests/common/mod.rs"]
mod common;

/// Trainings to time.
const TRAININGS: usize = 8;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// One element in a harness, fed the same frames as its twin.
struct Element {
    h: Harness,
    element: gst::Element,
}

impl Element {
    fn new(caps: &gst::Caps, enrol: bool) -> Element {
        let mut h = Harness::new("facecompose");
        let element = h.element().expect("element");
        element.set_property("enrol", enrol);
        h.play();
        h.set_src_caps(caps.clone());
        Element { h, element }
    }

    fn tracking(&self) -> bool {
        self.element.property::<bool>("tracking")
    }

    /// Pushes and pulls one frame: the time (ms) when tracked before and after.
    fn frame(&mut self, buffer: gst::Buffer) -> Option<f64> {
        let was = self.tracking();
        let start = Instant::now();
        self.h.push(buffer).expect("push");
        let out = self.h.pull().expect("pull");
        let spent = start.elapsed().as_secs_f64() * 1e3;
        drop(out);
        (was && self.tracking()).then_some(spent)
    }
}

/// Pushes `frames` in ping-pong order through two elements, `enrol=false` and
/// `enrol=true`, each frame to both (which goes first alternating), so that the host's
/// noise falls on both alike; returns the paired times (ms, off and on) of frames both
/// tracked, by the enrolling element's phase.
fn run(
    caps: &gst::Caps,
    frames: &[gst::Buffer],
    blank: &gst::Buffer,
    max_frames: usize,
) -> BTreeMap<String, (Vec<f64>, Vec<f64>)> {
    let mut off = Element::new(caps, false);
    let mut on = Element::new(caps, true);
    let order: Vec<usize> = (0..frames.len())
        .chain((1..frames.len() - 1).rev())
        .collect();
    let mut times: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    let (mut pts, mut k, mut trainings) = (0u64, 0usize, 0usize);
    let mut was_training = false;
    let mut blank_left = 0;
    // Frames until the face goes (after a training: 100 tracked with the new identity).
    let mut until_gone: Option<usize> = None;
    while k < max_frames && trainings < TRAININGS {
        let source = if blank_left > 0 {
            blank_left -= 1;
            blank
        } else {
            k += 1;
            &frames[order[(k - 1) % order.len()]]
        };
        let stamped = |b: &gst::Buffer| {
            let mut b = b.copy_deep().expect("copy");
            b.make_mut()
                .set_pts(gst::ClockTime::from_mseconds(40 * pts));
            b
        };
        let (a, b) = (stamped(source), stamped(source));
        pts += 1;
        let (t_off, t_on) = if pts % 2 == 0 {
            let t = off.frame(a);
            (t, on.frame(b))
        } else {
            let t = on.frame(b);
            (off.frame(a), t)
        };
        let phase = on.element.property::<String>("enrolment");
        if let (Some(x), Some(y)) = (t_off, t_on) {
            let e = times.entry(phase.clone()).or_default();
            e.0.push(x);
            e.1.push(y);
        }
        let training = phase == "training";
        if was_training && !training {
            trainings += 1;
            until_gone = Some(100);
        }
        was_training = training;
        until_gone = until_gone.map(|n| n.saturating_sub(1));
        if until_gone == Some(0) {
            // A new person next: the face gone for longer than `new_person_after`.
            until_gone = None;
            blank_left = 62;
        }
        if !on.tracking() || !off.tracking() {
            // Detection runs on its own thread: give it time, as a camera would.
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    times
}

fn main() {
    common::init_gst();
    let Some(data) = common::bench_data() else {
        return;
    };
    let clip = data.join("clips/webcam-talking-head.webm");
    let (caps, frames) = common::decode(&clip, "format=I420,width=640,height=480", 0, 400);
    let mut blank = frames[0].copy_deep().expect("copy");
    {
        let b = blank.make_mut();
        let mut m = b.map_writable().expect("writable");
        let n = 640 * 480;
        m[..n].fill(16);
        m[n..].fill(128);
    }
    for (phase, (mut off, mut on)) in run(&caps, &frames, &blank, 20_000) {
        let n = on.len();
        let (m_off, m_on) = (median(&mut off), median(&mut on));
        let worst = on.last().copied().unwrap_or(f64::NAN);
        println!(
            "{phase:>10}: enrol=true median {m_on:.3} ms, enrol=false {m_off:.3} ms on the same \
             frames ({:.2}×); slowest enrol=true frame {worst:.2} ms; {n} frames",
            m_on / m_off
        );
    }
}
