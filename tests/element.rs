//! The facecompose element in real GStreamer pipelines and harnesses: every format,
//! the all-self composition, eqs. 7–8 against an independent computation, properties
//! while playing, renegotiation, messages and the bad-input cases.

mod common;

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use facecompose::engine::model::Bundle;
use facecompose::engine::scheme::Component;
use gst::glib;
use gst::prelude::*;
use gst_check::Harness;
use nalgebra::{DMatrix, DVector};

const FORMATS: [&str; 17] = [
    "RGBx", "BGRx", "xRGB", "xBGR", "RGBA", "BGRA", "ARGB", "ABGR", "RGB", "BGR", "I420", "YV12",
    "NV12", "NV21", "YUY2", "UYVY", "GRAY8",
];

fn harness(props: &[(&str, &str)]) -> Harness {
    common::init_gst();
    let mut h = Harness::new("facecompose");
    {
        let e = h.element().unwrap();
        for (k, v) in props {
            e.set_property_from_str(k, v);
        }
    }
    h.play();
    h
}

fn tracking(h: &Harness) -> bool {
    h.element().unwrap().property::<bool>("tracking")
}

/// Pushes `buffers` through `h`, giving the detection thread time while no face is
/// tracked; returns (input copy, output) pairs.
fn pump(h: &mut Harness, buffers: &[gst::Buffer]) -> Vec<(gst::Buffer, gst::Buffer)> {
    let mut out = Vec::new();
    for b in buffers {
        let input = b.copy_deep().unwrap();
        h.push(b.copy_deep().unwrap()).expect("push");
        let o = h.pull().expect("pull");
        out.push((input, o));
        if !tracking(h) {
            std::thread::sleep(Duration::from_millis(40));
        }
    }
    out
}

/// The face ROI rectangle and its `facecompose` parameter, if the buffer has one.
fn face_meta(b: &gst::BufferRef) -> Option<((u32, u32, u32, u32), gst::Structure)> {
    b.iter_meta::<gst_video::VideoRegionOfInterestMeta>()
        .find(|m| m.roi_type() == "face")
        .map(|m| {
            (
                m.rect(),
                m.param("facecompose")
                    .expect("the face meta has its parameter")
                    .to_owned(),
            )
        })
}

fn points(s: &gst::StructureRef, field: &str) -> Vec<f64> {
    s.get::<gst::Array>(field)
        .unwrap()
        .iter()
        .map(|v| v.get::<f64>().unwrap())
        .collect()
}

#[test]
fn every_format_tracks_and_touches_only_the_face() {
    let data = require_data!();
    let video = common::talking_face(&data);
    for format in FORMATS {
        let (caps, buffers) = common::decode(&video, &format!("format={format}"), 0, 30);
        let info = gst_video::VideoInfo::from_caps(&caps).unwrap();
        let mut h = harness(&[]);
        h.set_src_caps(caps.clone());
        let pairs = pump(&mut h, &buffers);
        let tracked: Vec<_> = pairs
            .iter()
            .filter_map(|(i, o)| face_meta(o).map(|m| (i, o, m)))
            .collect();
        assert!(
            tracked.len() >= 10,
            "{format}: only {} of 30 frames tracked",
            tracked.len()
        );
        let pstride = info.format_info().pixel_stride()[0] as usize;
        let mut changed_inside = 0usize;
        for (input, output, ((x, y, w, hh), params)) in &tracked {
            assert_eq!(points(params, "landmarks").len(), 136);
            assert_eq!(points(params, "synthesized").len(), 136);
            let fi =
                gst_video::VideoFrameRef::from_buffer_ref_readable(input.as_ref(), &info).unwrap();
            let fo =
                gst_video::VideoFrameRef::from_buffer_ref_readable(output.as_ref(), &info).unwrap();
            for p in 0..info.n_planes() {
                let (a, b) = (fi.plane_data(p).unwrap(), fo.plane_data(p).unwrap());
                let stride = info.stride()[p as usize] as usize;
                // The rectangle on this plane (formats subsample by 2 at most).
                let (sx, sy) = if p == 0 {
                    (0, 0)
                } else {
                    (
                        info.format_info().w_sub()[p as usize],
                        info.format_info().h_sub()[p as usize],
                    )
                };
                let ps = if p == 0 {
                    pstride
                } else {
                    info.format_info().pixel_stride()[p as usize] as usize
                };
                let rows = b.len() / stride;
                for row in 0..rows {
                    let py = row << sy;
                    for col in 0..stride / ps.max(1) {
                        let px = col << sx;
                        let inside = px >= *x as usize
                            && px < (*x + *w) as usize
                            && py >= *y as usize
                            && py < (*y + *hh) as usize;
                        let range = row * stride + col * ps..row * stride + (col + 1) * ps;
                        if range.end > a.len() {
                            continue;
                        }
                        if inside {
                            changed_inside += (a[range.clone()] != b[range]) as usize;
                        } else {
                            assert_eq!(
                                a[range.clone()],
                                b[range],
                                "{format}: plane {p} changed at ({col}, {row}), outside the face region"
                            );
                        }
                    }
                }
            }
        }
        assert!(
            changed_inside > 1000,
            "{format}: the default donors changed only {changed_inside} pixels"
        );
        eprintln!(
            "{format}: {} of 30 tracked, {changed_inside} samples changed in the face regions",
            tracked.len()
        );
    }
}

fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64;
    10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
}

#[test]
fn all_self_composition_leaves_the_face_unchanged() {
    let data = require_data!();
    let (caps, buffers) = common::decode(&common::talking_face(&data), "format=RGB", 1000, 150);
    let info = gst_video::VideoInfo::from_caps(&caps).unwrap();
    let mut h = harness(&[
        ("identity", "franck"),
        ("donor", "franck"),
        ("strength", "1"),
    ]);
    h.set_src_caps(caps);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    let mut tracked = 0;
    for (input, output) in pump(&mut h, &buffers) {
        let Some(((x, y, w, hh), _)) = face_meta(&output) else {
            continue;
        };
        tracked += 1;
        let (mi, mo) = (
            input.map_readable().unwrap(),
            output.map_readable().unwrap(),
        );
        let stride = info.stride()[0] as usize;
        for row in y..y + hh {
            let r = row as usize * stride + x as usize * 3
                ..row as usize * stride + (x + w) as usize * 3;
            a.extend_from_slice(&mi[r.clone()]);
            b.extend_from_slice(&mo[r]);
        }
    }
    assert!(tracked >= 140, "only {tracked} of 150 frames tracked");
    let p = psnr(&a, &b);
    eprintln!("all-self composition: PSNR {p:.1} dB over the face regions of {tracked} frames");
    assert!(p >= 40.0, "PSNR {p:.1} dB");
}

/// The least-squares similarity `[a, b, tx, ty]` (`x' = a x − b y + tx`, `y' = b x + a y +
/// ty`) taking `src` onto `dst`.
fn similarity(src: &[[f64; 2]], dst: &[[f64; 2]]) -> [f64; 4] {
    let n = src.len();
    let mut m = DMatrix::<f64>::zeros(2 * n, 4);
    let mut rhs = DVector::<f64>::zeros(2 * n);
    for i in 0..n {
        let [x, y] = src[i];
        m.row_mut(2 * i).copy_from_slice(&[x, -y, 1.0, 0.0]);
        m.row_mut(2 * i + 1).copy_from_slice(&[y, x, 0.0, 1.0]);
        rhs[2 * i] = dst[i][0];
        rhs[2 * i + 1] = dst[i][1];
    }
    let q = m.svd(true, true).solve(&rhs, 1e-12).unwrap();
    [q[0], q[1], q[2], q[3]]
}

fn apply(q: &[f64; 4], p: [f64; 2]) -> [f64; 2] {
    [
        q[0] * p[0] - q[1] * p[1] + q[2],
        q[1] * p[0] + q[0] * p[1] + q[3],
    ]
}

/// Eqs. 7–8 written out again with nalgebra, independently of the engine: the
/// least-squares similarity `q` of the reference onto the tracked shape, the components
/// cut from `q⁻¹(tracked)`, `ΔP = Φᵀ(F − S^tr_0)`, `F^new = S^new_0 + ΦΔP` with `S^new_0`
/// cut from the donor's mean shape free of pose (averaged with its mirror image laid back
/// on it, then laid on the reference), the features placed at the bare face's new
/// centers, and `q` applied.
fn expected_synthesis(
    bundle: &Bundle,
    tracked_id: &str,
    donors: &[&str; 5],
    tracked: &[f64],
) -> Vec<f64> {
    let n = tracked.len() / 2;
    let pts = |v: &[glam::Vec2]| -> Vec<[f64; 2]> {
        v.iter().map(|p| [p.x as f64, p.y as f64]).collect()
    };
    let reference = pts(&bundle.reference);
    let tracked_pts: Vec<[f64; 2]> = (0..n)
        .map(|i| [tracked[2 * i], tracked[2 * i + 1]])
        .collect();
    let q = similarity(&reference, &tracked_pts);
    let [a, b, tx, ty] = q;
    let det = a * a + b * b;
    let normalized: Vec<[f64; 2]> = tracked_pts
        .iter()
        .map(|&[x, y]| {
            let (x, y) = (x - tx, y - ty);
            [(a * x + b * y) / det, (-b * x + a * y) / det]
        })
        .collect();
    let scheme = &bundle.scheme;
    let mirror = scheme.mirror.as_ref().unwrap();
    let pose_free = |shape: &[[f64; 2]]| -> Vec<[f64; 2]> {
        let mirrored: Vec<[f64; 2]> = mirror
            .iter()
            .map(|&j| [-shape[j][0], shape[j][1]])
            .collect();
        let back = similarity(&mirrored, shape);
        let average: Vec<[f64; 2]> = shape
            .iter()
            .zip(&mirrored)
            .map(|(p, m)| {
                let m = apply(&back, *m);
                [0.5 * (p[0] + m[0]), 0.5 * (p[1] + m[1])]
            })
            .collect();
        let onto = similarity(&average, &reference);
        average.iter().map(|p| apply(&onto, *p)).collect()
    };
    let tr = bundle.identity(tracked_id).unwrap();
    let center = |pts: &[[f64; 2]]| {
        let k = pts.len() as f64;
        [
            pts.iter().map(|p| p[0]).sum::<f64>() / k,
            pts.iter().map(|p| p[1]).sum::<f64>() / k,
        ]
    };
    let cut = |shape: &[[f64; 2]], c: Component| -> (Vec<[f64; 2]>, [f64; 2]) {
        let mut pts: Vec<[f64; 2]> = scheme.points(c).iter().map(|&i| shape[i]).collect();
        if c == Component::BareFace {
            for f in Component::FEATURES {
                let fp: Vec<[f64; 2]> = scheme.points(f).iter().map(|&i| shape[i]).collect();
                pts.push(center(&fp));
            }
        }
        let cc = center(&pts);
        (pts, cc)
    };
    let centered = |shape: &[[f64; 2]], c: Component| -> DVector<f64> {
        let (pts, cc) = cut(shape, c);
        DVector::from_iterator(
            pts.len() * 2,
            pts.iter().flat_map(|p| [p[0] - cc[0], p[1] - cc[1]]),
        )
    };
    let retarget = |c: Component| -> Vec<[f64; 2]> {
        let donor = bundle.identity(donors[c.index()]).unwrap();
        let (basis, _) = bundle.component_basis(donor, c);
        let phi = basis.map(|v| v as f64);
        let s_tr = tr.component(c).mean.map(|v| v as f64);
        // The donor's mean in the generic model's markup (its offset out), free of pose,
        // then in the tracked identity's (its offset in).
        let offset =
            |id: &facecompose::engine::model::Identity, sign: f64, shape: &mut [[f64; 2]]| {
                for (p, d) in shape.iter_mut().zip(id.markup_offset.iter().flatten()) {
                    p[0] += sign * d.x as f64;
                    p[1] += sign * d.y as f64;
                }
            };
        let mut generic = pts(&donor.mean_shape);
        offset(donor, -1.0, &mut generic);
        let mut free = pose_free(&generic);
        offset(tr, 1.0, &mut free);
        let s_new = centered(&free, c);
        let f = centered(&normalized, c);
        let dp = phi.transpose() * (f - s_tr);
        let new = s_new + &phi * dp;
        (0..new.len() / 2)
            .map(|k| [new[2 * k], new[2 * k + 1]])
            .collect()
    };
    let mut out = vec![[0.0f64; 2]; n];
    let (_, bare_center) = cut(&normalized, Component::BareFace);
    let bare = retarget(Component::BareFace);
    let jaw = scheme.points(Component::BareFace);
    for (k, &i) in jaw.iter().enumerate() {
        out[i] = [bare_center[0] + bare[k][0], bare_center[1] + bare[k][1]];
    }
    for (m, f) in Component::FEATURES.iter().enumerate() {
        let c = [
            bare_center[0] + bare[jaw.len() + m][0],
            bare_center[1] + bare[jaw.len() + m][1],
        ];
        for (k, p) in retarget(*f).iter().enumerate() {
            out[scheme.points(*f)[k]] = [c[0] + p[0], c[1] + p[1]];
        }
    }
    // The upper bridge as the tracked face places it: the top in the frame of the eyes'
    // inner corners, the ridge in the frame of the line from the top to the tip.
    let frame_of = |origin: [f64; 2], axis: [f64; 2], p: [f64; 2]| {
        let (d, l2) = (
            [p[0] - origin[0], p[1] - origin[1]],
            axis[0] * axis[0] + axis[1] * axis[1],
        );
        [
            (d[0] * axis[0] + d[1] * axis[1]) / l2,
            (d[1] * axis[0] - d[0] * axis[1]) / l2,
        ]
    };
    let from_frame = |origin: [f64; 2], axis: [f64; 2], c: [f64; 2]| {
        [
            origin[0] + c[0] * axis[0] - c[1] * axis[1],
            origin[1] + c[0] * axis[1] + c[1] * axis[0],
        ]
    };
    let bridge = scheme.bridge.as_ref().unwrap();
    let (r, l) = bridge.inner_eye_corners;
    let corners = |s: &[[f64; 2]]| {
        (
            [(s[r][0] + s[l][0]) / 2.0, (s[r][1] + s[l][1]) / 2.0],
            [s[l][0] - s[r][0], s[l][1] - s[r][1]],
        )
    };
    let ((mt, at), (ms, as_)) = (corners(&normalized), corners(&out));
    out[bridge.top] = from_frame(ms, as_, frame_of(mt, at, normalized[bridge.top]));
    let line = |s: &[[f64; 2]]| {
        let (t, e) = (s[bridge.top], s[bridge.tip]);
        (t, [e[0] - t[0], e[1] - t[1]])
    };
    let ((tt, lt), (ts, ls)) = (line(&normalized), line(&out));
    for &i in &bridge.ridge {
        out[i] = from_frame(ts, ls, frame_of(tt, lt, normalized[i]));
    }
    out.iter().flat_map(|p| apply(&q, *p)).collect()
}

#[test]
fn synthesized_landmarks_are_eqs_7_and_8() {
    let data = require_data!();
    let bundle = Bundle::from_bytes(include_bytes!("../models/default.fcb")).unwrap();
    let donors = ["imm-05", "imm-27", "imm-12", "imm-20", "imm-33"];
    let (caps, buffers) = common::decode(&common::talking_face(&data), "format=I420", 1200, 60);
    let mut props = vec![("identity", "franck")];
    for (c, d) in Component::ALL.iter().zip(donors) {
        props.push((c.name(), d));
    }
    let mut h = harness(&props);
    h.set_src_caps(caps);
    let mut checked = 0;
    let mut worst = 0.0f64;
    for (_, output) in pump(&mut h, &buffers) {
        let Some((_, params)) = face_meta(&output) else {
            continue;
        };
        // Frames where fold prevention or the plausibility bound moved points are not
        // eqs. 7–8 alone.
        if params.get::<u32>("pulled").unwrap() != 0 || params.get::<f64>("kept").unwrap() < 1.0 {
            continue;
        }
        let tracked = points(&params, "landmarks");
        let synthesized = points(&params, "synthesized");
        let expected = expected_synthesis(&bundle, "franck", &donors, &tracked);
        for (s, e) in synthesized.iter().zip(&expected) {
            worst = worst.max((s - e).abs());
        }
        checked += 1;
    }
    eprintln!("eqs. 7–8: {checked} frames checked, largest difference {worst:.2e} px");
    assert!(
        checked >= 20,
        "only {checked} frames without fold prevention"
    );
    assert!(
        worst <= 1e-3,
        "synthesized landmarks differ from eqs. 7–8 by {worst} px"
    );
}

#[test]
fn properties_change_while_playing() {
    common::init_gst();
    // Real frames when the data is here (so the tracker and retargeter run), test
    // patterns otherwise.
    let (caps, buffers) = match common::data_dir() {
        Some(d) => common::decode(&common::talking_face(&d), "format=I420", 0, 100),
        None => {
            eprintln!("no face data: changing properties over test patterns");
            common::capture(
                "videotestsrc num-buffers=100 ! video/x-raw,format=I420,width=320,height=240",
                0,
                100,
            )
        }
    };
    let mut h = harness(&[]);
    h.set_src_caps(caps);
    let element = h.element().unwrap();
    let frames = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let bad_model = std::env::temp_dir().join("facecompose-not-a-bundle.fcb");
    std::fs::write(&bad_model, b"not a bundle").unwrap();
    let changer = {
        let (frames, done, element) = (frames.clone(), done.clone(), element.clone());
        let bad_model = bad_model.display().to_string();
        std::thread::spawn(move || {
            let names = [
                "franck",
                "imm-27",
                "imm-37",
                "",
                "no-such-donor",
                "imm-20",
                "imm-11",
            ];
            // What each property must read back: the last valid value set (the
            // unknown donor, identity and the bad model keep the one before).
            let mut nose = element.property::<String>("nose");
            let mut identity = element.property::<String>("identity");
            let mut strength = element.property::<f64>("strength");
            let mut smoothing = element.property::<f64>("smoothing");
            let mut seen = 0;
            let mut i = 0u64;
            while !done.load(Ordering::SeqCst) {
                let f = frames.load(Ordering::SeqCst);
                if f == seen {
                    std::thread::yield_now();
                    continue;
                }
                seen = f;
                i += 1;
                let name = names[(i % names.len() as u64) as usize];
                let valid = name != "no-such-donor";
                match i % 12 {
                    0 => {
                        strength = (i % 11) as f64 / 10.0;
                        element.set_property("strength", strength)
                    }
                    1 => {
                        element.set_property("donor", name);
                        if valid {
                            nose = name.to_string();
                        }
                    }
                    2 => {
                        let c = Component::ALL[(i % 5) as usize];
                        element.set_property(c.name(), name);
                        if valid && c == Component::Nose {
                            nose = name.to_string();
                        }
                    }
                    3 => element.set_property_from_str(
                        "overlay",
                        ["none", "tracked", "synthesized", "mesh"][(i % 4) as usize],
                    ),
                    4 => {
                        let id = ["auto", "generic", "franck", "nobody"][(i % 4) as usize];
                        element.set_property("identity", id);
                        if id != "nobody" {
                            identity = id.to_string();
                        }
                    }
                    5 => {
                        smoothing = (i % 7) as f64;
                        element.set_property("smoothing", smoothing)
                    }
                    6 => element.set_property("loss-threshold", 0.3 + (i % 5) as f64 * 0.1),
                    7 => element.set_property("detection-interval", (i % 300) as u32),
                    8 => element.set_property("post-messages", i % 2 == 0),
                    9 => element.set_property("mouth-strength", (i % 3) as f64 / 2.0),
                    10 => element.emit_by_name::<()>("calibrate", &[]),
                    _ => {
                        if i % 1200 == 11 {
                            element.set_property("model", &bad_model);
                        }
                        let _ = element.property::<f64>("residual");
                    }
                }
                // Each change took effect (or, refused, left the value before).
                assert_eq!(element.property::<String>("nose"), nose, "set {i}");
                assert_eq!(element.property::<String>("identity"), identity, "set {i}");
                assert_eq!(element.property::<f64>("strength"), strength, "set {i}");
                assert_eq!(element.property::<f64>("smoothing"), smoothing, "set {i}");
            }
            i
        })
    };
    let n = 10_000;
    for k in 0..n {
        let mut b = buffers[k % buffers.len()].copy_deep().unwrap();
        {
            let b = b.get_mut().unwrap();
            b.set_pts(gst::ClockTime::from_mseconds(40 * k as u64));
            b.unset_flags(gst::BufferFlags::DISCONT);
        }
        h.push(b).expect("every frame passes");
        h.pull().expect("every frame comes out");
        frames.fetch_add(1, Ordering::SeqCst);
        // Drain the bus of messages and warnings so that it does not grow.
        while h.try_pull_event().is_some() {}
    }
    done.store(true, Ordering::SeqCst);
    let changes = changer.join().unwrap();
    assert!(changes > 1000, "{changes} changes");
    // The bad model was refused: the property still names the bundle in use.
    assert_ne!(
        element.property::<Option<String>>("model").as_deref(),
        Some(bad_model.to_str().unwrap())
    );
    let _ = std::fs::remove_file(bad_model);
}

/// Two threads changing two donors at once: neither change is lost (each change reads,
/// modifies and writes the names as one step).
#[test]
fn concurrent_donor_changes_both_take_effect() {
    let h = harness(&[]);
    let element = h.element().unwrap();
    let lost = Arc::new(AtomicU64::new(0));
    let threads: Vec<_> = [
        ("nose", ["imm-12", "imm-11"]),
        ("mouth", ["imm-27", "franck"]),
    ]
    .into_iter()
    .map(|(property, names)| {
        let (element, lost) = (element.clone(), lost.clone());
        std::thread::spawn(move || {
            for k in 0..20_000 {
                let name = names[k % 2];
                element.set_property(property, name);
                if element.property::<String>(property) != name {
                    lost.fetch_add(1, Ordering::SeqCst);
                }
            }
        })
    })
    .collect();
    for t in threads {
        t.join().unwrap();
    }
    assert_eq!(lost.load(Ordering::SeqCst), 0, "changes lost");
    assert_eq!(element.property::<String>("nose"), "imm-11");
    assert_eq!(element.property::<String>("mouth"), "franck");
}

fn bus_messages(pipeline: &gst::Element) -> Vec<gst::Message> {
    let bus = pipeline.bus().unwrap();
    std::iter::from_fn(|| bus.pop()).collect()
}

#[test]
fn a_bad_model_at_start_is_an_error_naming_the_file() {
    common::init_gst();
    let missing = "/nonexistent/folder/model.fcb";
    let garbage = std::env::temp_dir().join("facecompose-garbage.fcb");
    std::fs::write(&garbage, vec![0x5a; 4096]).unwrap();
    for path in [missing, garbage.to_str().unwrap()] {
        let p = gst::parse::launch(&format!(
            "videotestsrc num-buffers=3 ! facecompose model=\"{path}\" ! fakesink"
        ))
        .unwrap();
        assert!(
            p.set_state(gst::State::Playing).is_err() || {
                std::thread::sleep(Duration::from_millis(200));
                true
            }
        );
        let error = bus_messages(&p)
            .into_iter()
            .find_map(|m| match m.view() {
                gst::MessageView::Error(e) => Some(format!("{} {:?}", e.error(), e.debug())),
                _ => None,
            })
            .expect("an error message");
        assert!(error.contains(path), "the error names the file: {error}");
        p.set_state(gst::State::Null).unwrap();
    }
    // The error a pipeline with `nose=NAME` (and `model=`, when given) stops with at
    // start.
    let nose_error = |name: &str, model: Option<&Path>| {
        let model = model.map_or(String::new(), |m| format!("model=\"{}\"", m.display()));
        let p = gst::parse::launch(&format!(
            "videotestsrc num-buffers=3 ! facecompose {model} nose={name} ! fakesink"
        ))
        .unwrap();
        let _ = p.set_state(gst::State::Playing);
        std::thread::sleep(Duration::from_millis(200));
        let error = bus_messages(&p).into_iter().find_map(|m| match m.view() {
            gst::MessageView::Error(e) => Some(e.error().to_string()),
            _ => None,
        });
        p.set_state(gst::State::Null).unwrap();
        error.unwrap_or_else(|| panic!("nose={name} at start is an error"))
    };
    let error = nose_error("nobody", None);
    assert!(
        error.contains("nobody") && error.contains("imm-20"),
        "{error}"
    );
    // A donor of the bundle photographed with the head turned too far: refused at start,
    // saying why and which donors serve.
    let turned = std::env::temp_dir().join(format!(
        "facecompose-turned-donor-{}.fcb",
        std::process::id()
    ));
    common::with_turned_donor(common::default_bundle())
        .save(&turned)
        .unwrap();
    let error = nose_error(common::TURNED_DONOR, Some(&turned));
    assert!(
        error.contains(&format!("'{}' for nose", common::TURNED_DONOR))
            && error.contains("turned too far")
            && error.contains("imm-20"),
        "{error}"
    );
    let _ = std::fs::remove_file(turned);
    let _ = std::fs::remove_file(garbage);
}

/// `model=` a bundle of one's own that lacks the default donors: the element starts with
/// the tracked person's own components for them and a warning (not an element error),
/// `identities` lists the bundle's names and `donor` reads back.
#[test]
fn a_bundle_without_the_default_donors_starts() {
    use facecompose::engine::train::{IdentitySamples, Quiet, TrainOptions, train};
    common::init_gst();
    let options = TrainOptions {
        frame_width: 24.0,
        levels: 2,
        ..TrainOptions::default()
    };
    let (bundle, _) = train(
        &facecompose::engine::scheme::Scheme::ibug68(),
        Some(common::synthetic_samples(12, 7)),
        vec![IdentitySamples {
            name: "alice".into(),
            samples: common::synthetic_samples(6, 11),
        }],
        &options,
        &Quiet,
    )
    .unwrap();
    let path = std::env::temp_dir().join(format!("facecompose-own-{}.fcb", std::process::id()));
    bundle.save(&path).unwrap();
    let p = gst::parse::launch(&format!(
        "videotestsrc num-buffers=5 ! facecompose name=fc model=\"{}\" ! fakesink",
        path.display()
    ))
    .unwrap();
    let fc = p.downcast_ref::<gst::Bin>().unwrap().by_name("fc").unwrap();
    // Before start, with a model named: not read yet. Without one: the embedded bundle's.
    assert_eq!(fc.property::<String>("identities"), "");
    let fresh = gst::ElementFactory::make("facecompose").build().unwrap();
    let embedded = fresh.property::<String>("identities");
    assert!(
        embedded.starts_with("generic,") && embedded.contains("imm-20"),
        "{embedded}"
    );
    // The default donors are the embedded bundle's, and the element starts with them.
    let listed: Vec<&str> = embedded.split(',').collect();
    for d in facecompose::facecompose::DEFAULT_DONORS {
        assert!(
            d.is_empty() || listed.contains(&d),
            "default donor {d} not in {embedded}"
        );
    }
    assert_eq!(
        fresh.property::<String>("donor"),
        facecompose::facecompose::DEFAULT_DONORS.join(",")
    );
    p.set_state(gst::State::Playing).unwrap();
    let _ = p.state(gst::ClockTime::from_seconds(5));
    assert_eq!(fc.property::<String>("identities"), "generic,alice");
    let messages = bus_messages(&p);
    assert!(
        !messages
            .iter()
            .any(|m| matches!(m.view(), gst::MessageView::Error(_))),
        "no error"
    );
    assert!(messages.iter().any(|m| match m.view() {
        gst::MessageView::Warning(w) => w.error().to_string().contains("no default donor"),
        _ => false,
    }));
    for c in Component::ALL {
        assert_eq!(fc.property::<String>(c.name()), "", "{}", c.name());
    }
    assert_eq!(fc.property::<String>("donor"), "");
    fc.set_property("mouth", "alice");
    assert_eq!(fc.property::<String>("donor"), ",,,alice,");
    fc.set_property("donor", "alice");
    assert_eq!(fc.property::<String>("donor"), "alice");
    p.set_state(gst::State::Null).unwrap();
    std::fs::remove_file(&path).ok();
}

#[test]
fn unknown_donor_while_playing_is_a_warning_and_keeps_the_setting() {
    common::init_gst();
    let p =
        gst::parse::launch("videotestsrc is-live=false ! facecompose name=fc ! fakesink").unwrap();
    p.set_state(gst::State::Playing).unwrap();
    let _ = p.state(gst::ClockTime::from_seconds(5));
    let fc = p.downcast_ref::<gst::Bin>().unwrap().by_name("fc").unwrap();
    fc.set_property("nose", "nobody");
    fc.set_property("model", "/nonexistent/other.fcb");
    // A name pasted by mistake is not echoed whole.
    fc.set_property("mouth", "m".repeat(100_000));
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(
        fc.property::<String>("nose"),
        facecompose::facecompose::DEFAULT_DONORS[Component::Nose.index()]
    );
    assert_eq!(fc.property::<Option<String>>("model"), None);
    let warnings: Vec<String> = bus_messages(&p)
        .into_iter()
        .filter_map(|m| match m.view() {
            gst::MessageView::Warning(w) => Some(w.error().to_string()),
            gst::MessageView::Error(e) => panic!("no error expected: {}", e.error()),
            _ => None,
        })
        .collect();
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("nobody") && w.contains("imm-37")),
        "a warning names the valid donors: {warnings:?}"
    );
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("/nonexistent/other.fcb")),
        "{warnings:?}"
    );
    let long = warnings
        .iter()
        .find(|w| w.contains("(100000 bytes)"))
        .expect("a warning for the long name");
    assert!(long.len() < 1000, "{} bytes of warning", long.len());
    p.set_state(gst::State::Null).unwrap();
}

#[test]
fn frames_without_a_face_pass_unchanged() {
    common::init_gst();
    for format in FORMATS {
        let mut h = harness(&[]);
        h.set_src_caps_str(&format!(
            "video/x-raw,format={format},width=160,height=120,framerate=25/1"
        ));
        let mut src = Harness::new_parse(&format!(
            "videotestsrc pattern=smpte ! capsfilter caps=video/x-raw,format={format},width=160,height=120,framerate=25/1"
        ));
        src.play();
        for _ in 0..5 {
            let b = src.pull().unwrap();
            let input = b.copy_deep().unwrap();
            h.push(b).unwrap();
            let out = h.pull().unwrap();
            assert_eq!(
                input.map_readable().unwrap().as_slice(),
                out.map_readable().unwrap().as_slice(),
                "{format}"
            );
            assert!(face_meta(&out).is_none());
        }
    }
}

/// A buffer's video meta may give any stride and offset: a row stride shorter than a row,
/// a negative one or planes past the buffer's end are refused with an error that says so
/// (before, the RGB luma copy panicked and the element stayed failed), and the next good
/// buffer passes.
#[test]
fn buffers_whose_planes_do_not_fit_are_refused() {
    common::init_gst();
    let (w, h) = (160u32, 120u32);
    use gst_video::VideoFormat::{Gray8, Rgbx};
    // What, format, plane 0's offset and stride, the buffer's size.
    let cases = [
        ("a stride shorter than a row", Rgbx, 0, 320, 320 * 120),
        ("a negative stride", Rgbx, 640 * 119, -640, 640 * 120),
        ("a plane past the buffer's end", Rgbx, 0, 640, 640 * 60),
        ("a luma stride shorter than a row", Gray8, 0, 100, 160 * 120),
        ("an offset past the end", Gray8, 160 * 100, 160, 160 * 120),
    ];
    for (what, format, offset, stride, size) in cases {
        let mut hh = harness(&[]);
        hh.set_src_caps_str(&format!(
            "video/x-raw,format={},width={w},height={h},framerate=25/1",
            format.to_str()
        ));
        let mut b = gst::Buffer::with_size(size).unwrap();
        {
            let b = b.get_mut().unwrap();
            gst_video::VideoMeta::add_full(
                b,
                gst_video::VideoFrameFlags::empty(),
                format,
                w,
                h,
                &[offset],
                &[stride],
            )
            .unwrap();
        }
        assert_eq!(hh.push(b), Err(gst::FlowError::Error), "{what}");
        // A buffer laid out as the caps say passes.
        let info = gst_video::VideoInfo::builder(format, w, h).build().unwrap();
        let good = gst::Buffer::with_size(info.size()).unwrap();
        assert!(hh.push(good).is_ok(), "{what}: the next good buffer");
        assert!(hh.pull().is_ok(), "{what}");
    }
}

#[test]
fn a_face_partly_outside_the_frame_is_clamped() {
    let data = require_data!();
    let video = common::talking_face(&data);
    // The face shifted so that its right half leaves the frame.
    let (caps, buffers) = common::capture(
        &format!(
            "filesrc location=\"{}\" ! decodebin ! videoconvert ! videobox left=-120 right=120 ! video/x-raw,format=BGRx",
            video.display()
        ),
        0,
        40,
    );
    let mut h = harness(&[]);
    h.set_src_caps(caps);
    let pairs = pump(&mut h, &buffers);
    let mut tracked = 0;
    for (_, o) in &pairs {
        if let Some(((x, _, w, _), _)) = face_meta(o) {
            assert!(x + w <= 360, "the region is clamped to the frame");
            tracked += 1;
        }
    }
    // The half face is tracked: the clamping was exercised.
    assert!(
        tracked >= pairs.len() / 2,
        "{tracked} of {} frames tracked",
        pairs.len()
    );
}

#[test]
fn renegotiation_mid_stream() {
    let data = require_data!();
    let video = common::talking_face(&data);
    let (caps_a, a) = common::decode(&video, "format=RGBx", 0, 30);
    let (caps_b, b) = common::decode(&video, "format=NV12,width=720,height=576", 30, 30);
    let mut h = harness(&[]);
    h.set_src_caps(caps_a);
    let first = pump(&mut h, &a);
    assert!(first.iter().any(|(_, o)| face_meta(o).is_some()));
    h.set_src_caps(caps_b);
    let second = pump(&mut h, &b);
    let tracked: Vec<_> = second.iter().filter_map(|(_, o)| face_meta(o)).collect();
    assert!(
        tracked.len() >= 10,
        "tracking resumes after new caps: {}",
        tracked.len()
    );
    // Landmarks are in the new frame's pixels.
    let l = points(&tracked.last().unwrap().1, "landmarks");
    assert!(l.iter().step_by(2).any(|&x| x > 360.0));
}

#[test]
fn found_and_lost_messages() {
    let data = require_data!();
    let video = common::talking_face(&data);
    let (caps, face) = common::decode(&video, "format=I420", 0, 25);
    // Blank frames: the face leaves.
    let mut blank = face[0].copy_deep().unwrap();
    {
        let mut m = blank.make_mut().map_writable().unwrap();
        let n = 360 * 288;
        m[..n].fill(16);
        m[n..].fill(128);
    }
    let mut h = harness(&[]);
    h.set_src_caps(caps);
    let bus = gst::Bus::new();
    h.element().unwrap().set_bus(Some(&bus));
    let mut sequence: Vec<gst::Buffer> = face.clone();
    sequence.extend((0..5).map(|_| blank.copy_deep().unwrap()));
    sequence.extend(face.iter().cloned());
    for (k, b) in sequence.iter_mut().enumerate() {
        b.make_mut()
            .set_pts(gst::ClockTime::from_mseconds(40 * k as u64));
    }
    pump(&mut h, &sequence);
    let states: Vec<(String, usize)> = std::iter::from_fn(|| bus.pop())
        .filter_map(|m| match m.view() {
            gst::MessageView::Element(e) => {
                let s = e.structure()?;
                (s.name() == "facecompose").then(|| {
                    assert!(s.get::<f64>("residual").is_ok());
                    assert!(s.get::<String>("identity").is_ok());
                    assert!(s.has_field("running-time"));
                    (
                        s.get::<String>("state").unwrap(),
                        points(s, "landmarks").len(),
                    )
                })
            }
            _ => None,
        })
        .collect();
    let names: Vec<&str> = states.iter().map(|(s, _)| s.as_str()).collect();
    assert!(
        names
            .windows(3)
            .any(|w| w[0] == "tracking" && w[1] != "tracking" && w[2] == "tracking"),
        "found, lost, found again: {names:?}"
    );
    for (s, n) in &states {
        assert_eq!(*n, if s == "tracking" { 136 } else { 0 });
    }
}

/// A flushing seek is a discontinuity: the track is dropped and the face found again,
/// with a message on the first frame after it.
#[test]
fn a_flushing_seek_resets_the_track() {
    let data = require_data!();
    common::init_gst();
    let p = gst::parse::launch(&format!(
        "filesrc location=\"{}\" ! decodebin ! videoconvert ! facecompose name=fc ! fakesink sync=true",
        common::talking_face(&data).display()
    ))
    .unwrap();
    let bus = p.bus().unwrap();
    // The states the messages say until `until`, and the lead face's id in the last.
    let states = |bus: &gst::Bus, until: &str, secs: u64| -> (Vec<String>, u32) {
        let (mut seen, mut id) = (Vec::new(), 0);
        for m in bus.iter_timed(gst::ClockTime::from_seconds(secs)) {
            match m.view() {
                gst::MessageView::Element(e) => {
                    if let Some(s) = e.structure().filter(|s| s.name() == "facecompose") {
                        let st = s.get::<String>("state").unwrap();
                        id = s.get::<u32>("id").unwrap();
                        let done = st == until;
                        seen.push(st);
                        if done {
                            break;
                        }
                    }
                }
                gst::MessageView::Error(e) => panic!("{}", e.error()),
                _ => {}
            }
        }
        (seen, id)
    };
    p.set_state(gst::State::Playing).unwrap();
    let (before, first_id) = states(&bus, "tracking", 10);
    assert_eq!(before.last().map(String::as_str), Some("tracking"));
    p.seek_simple(
        gst::SeekFlags::FLUSH | gst::SeekFlags::KEY_UNIT,
        gst::ClockTime::from_seconds(60),
    )
    .unwrap();
    // Not live (a file): the first frame after the seek waits for its own detection and
    // is found anew at once, which the element says; a live pipeline says `searching`
    // first.
    let (after, id) = states(&bus, "tracking", 10);
    assert_ne!(
        id, first_id,
        "a face found anew after the seek has a new id"
    );
    assert_eq!(
        after.first().map(String::as_str),
        Some("tracking"),
        "{after:?}"
    );
    assert_eq!(after.len(), 1, "{after:?}");
    assert_eq!(
        after.last().map(String::as_str),
        Some("tracking"),
        "{after:?}"
    );
    p.set_state(gst::State::Null).unwrap();
}

/// With `post-messages`, every frame posts its message, found or not.
#[test]
fn post_messages_posts_every_frame() {
    let data = require_data!();
    let (caps, frames) = common::decode(&common::talking_face(&data), "format=NV12", 0, 20);
    let mut h = harness(&[("post-messages", "true")]);
    h.set_src_caps(caps);
    let bus = gst::Bus::new();
    h.element().unwrap().set_bus(Some(&bus));
    pump(&mut h, &frames);
    let messages: Vec<String> = std::iter::from_fn(|| bus.pop())
        .filter_map(|m| match m.view() {
            gst::MessageView::Element(e) => e
                .structure()
                .filter(|s| s.name() == "facecompose")
                .map(|s| s.get::<String>("state").unwrap()),
            _ => None,
        })
        .collect();
    assert_eq!(messages.len(), frames.len(), "{messages:?}");
    assert!(messages.iter().any(|s| s == "searching"));
    assert!(messages.iter().any(|s| s == "tracking"));
}

/// `overlay` draws the tracked landmarks (green) or the synthesized ones (magenta) where
/// the meta says they are.
#[test]
fn overlay_draws_the_landmarks() {
    let data = require_data!();
    let (caps, frames) = common::decode(&common::talking_face(&data), "format=RGB", 0, 20);
    let info = gst_video::VideoInfo::from_caps(&caps).unwrap();
    for (overlay, field, colour) in [
        ("tracked", "landmarks", [0u8, 255, 0]),
        ("synthesized", "synthesized", [255, 0, 255]),
    ] {
        let mut h = harness(&[("overlay", overlay)]);
        h.set_src_caps(caps.clone());
        let (_, out) = pump(&mut h, &frames)
            .into_iter()
            .rev()
            .find(|(_, o)| face_meta(o).is_some())
            .expect("a tracked frame");
        let (_, params) = face_meta(&out).unwrap();
        let map = out.map_readable().unwrap();
        let stride = info.stride()[0] as usize;
        let pts = points(&params, field);
        let hits = pts
            .chunks_exact(2)
            .filter(|p| {
                let (x, y) = (p[0].round() as usize, p[1].round() as usize);
                map[y * stride + 3 * x..y * stride + 3 * x + 3] == colour
            })
            .count();
        assert!(hits >= 60, "{overlay}: {hits} of 68 landmarks drawn");
    }
}

/// The composition does not flicker: with the default donors, frame to frame, the face
/// region of the output changes hardly more than the input's does (a synthesized shape
/// that jittered, or a warp that jumped, would add temporal change of its own), and the
/// synthesized landmarks move with the tracked ones, on the talking face and on the
/// webcam clip. With the helper thread (`threads=2`), the path with more to get wrong
/// (the other element tests, run beside this one, take the default).
#[test]
fn the_composition_does_not_flicker() {
    let data = require_data!();
    for (clip, first) in [
        (common::talking_face(&data), 1000),
        (data.join("clips/webcam-talking-head.webm"), 100),
    ] {
        let (caps, buffers) = common::decode(&clip, "format=GRAY8", first, 200);
        let info = gst_video::VideoInfo::from_caps(&caps).unwrap();
        let stride = info.stride()[0] as usize;
        let mut h = harness(&[("threads", "2")]);
        h.set_src_caps(caps);
        let frames = pump(&mut h, &buffers);
        let (mut din, mut dout, mut pairs, mut pixels) = (0u64, 0u64, 0usize, 0f64);
        let mut worst = 0.0f64;
        let (mut mt, mut ms) = (0.0f64, 0.0f64);
        for w in frames.windows(2) {
            let (Some((r0, p0)), Some((r1, p1))) = (face_meta(&w[0].1), face_meta(&w[1].1)) else {
                continue;
            };
            // How far the landmarks move, tracked and synthesized.
            let motion = |field: &str| {
                let (a, b) = (points(&p0, field), points(&p1, field));
                a.chunks(2)
                    .zip(b.chunks(2))
                    .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
                    .sum::<f64>()
                    / (a.len() / 2) as f64
            };
            mt += motion("landmarks");
            ms += motion("synthesized");
            // The union of the two frames' face rectangles.
            let (x0, y0) = (r0.0.min(r1.0) as usize, r0.1.min(r1.1) as usize);
            let x1 = ((r0.0 + r0.2).max(r1.0 + r1.2) as usize).min(info.width() as usize);
            let y1 = ((r0.1 + r0.3).max(r1.1 + r1.3) as usize).min(info.height() as usize);
            let (i0, i1) = (
                w[0].0.map_readable().unwrap(),
                w[1].0.map_readable().unwrap(),
            );
            let (o0, o1) = (
                w[0].1.map_readable().unwrap(),
                w[1].1.map_readable().unwrap(),
            );
            let (mut a, mut b) = (0u64, 0u64);
            for y in y0..y1 {
                for x in x0..x1 {
                    let k = y * stride + x;
                    a += (i1[k] as i32 - i0[k] as i32).unsigned_abs() as u64;
                    b += (o1[k] as i32 - o0[k] as i32).unsigned_abs() as u64;
                }
            }
            let n = ((x1 - x0) * (y1 - y0)).max(1) as f64;
            pixels += n;
            worst = worst.max((b as f64 - a as f64) / n);
            din += a;
            dout += b;
            pairs += 1;
        }
        let ratio = dout as f64 / din.max(1) as f64;
        eprintln!(
            "{}: {pairs} tracked frame pairs, temporal change per pixel input {:.2}, output \
             {:.2} (ratio {ratio:.3}), worst excess {worst:.2} grey levels; landmark motion \
             per frame tracked {:.3} px, synthesized {:.3} px",
            clip.display(),
            din as f64 / pixels,
            dout as f64 / pixels,
            mt / pairs as f64,
            ms / pairs as f64,
        );
        // Measured: 0.09 and 0.14 grey levels of excess on average, 0.74 and 0.67 at
        // worst; the tracker before the box → shape regressor jumped once on the webcam
        // clip (5.05 at worst), a flicker anyone sees.
        let excess = (dout as f64 - din as f64) / pixels;
        assert!(pairs >= 150, "{pairs} tracked pairs");
        assert!(
            excess <= 0.5,
            "the output changes {excess:.2} grey levels more per pixel"
        );
        assert!(
            worst <= 2.0,
            "one frame changes by {worst:.2} more than the input"
        );
        assert!(
            ms <= 1.5 * mt + 0.05 * pairs as f64,
            "synthesized landmarks move {:.3} px a frame, tracked {:.3}",
            ms / pairs as f64,
            mt / pairs as f64
        );
    }
}

/// What the element said over one run of the webcam clip with `props`: for each frame,
/// (identity, enrolment) from its `facecompose` message, and the `facecompose-enrolment`
/// events with the frame they followed. `after_enrolled(element, frames since)` runs on
/// the streaming thread at each frame message after the `enrolled` event. Frames pass
/// at 30 per second at most while a training runs, as from a camera.
#[allow(clippy::type_complexity)]
fn run_webcam_clip(
    clip: &std::path::Path,
    props: &str,
    after_enrolled: impl Fn(&gst::Element, usize) + Send + Sync + 'static,
) -> (Vec<(String, String)>, Vec<(usize, gst::Structure)>) {
    common::init_gst();
    let pipeline = gst::parse::launch(&format!(
        "filesrc location=\"{}\" ! decodebin ! videoconvert ! \
         facecompose name=f post-messages=true {props} ! fakesink sync=false",
        clip.display()
    ))
    .unwrap()
    .downcast::<gst::Pipeline>()
    .unwrap();
    type Seen = (Vec<(String, String)>, Vec<(usize, gst::Structure)>);
    let seen: Arc<std::sync::Mutex<Seen>> = Arc::default();
    let s = seen.clone();
    pipeline.bus().unwrap().set_sync_handler(move |_, m| {
        if let gst::MessageView::Element(e) = m.view()
            && let Some(st) = e.structure()
        {
            let mut seen = s.lock().unwrap();
            let element = m
                .src()
                .and_then(|o| o.downcast_ref::<gst::Element>().cloned());
            match st.name().as_str() {
                "facecompose" => {
                    let phase = st.get::<String>("enrolment").unwrap();
                    if phase == "training" {
                        // At a live source's pace while training (the clip decodes
                        // faster than that): a training takes its time in frames.
                        std::thread::sleep(Duration::from_millis(30));
                    }
                    seen.0.push((st.get::<String>("identity").unwrap(), phase));
                    let frames = seen.0.len();
                    let since = seen
                        .1
                        .iter()
                        .find(|(_, e)| e.get::<&str>("event") == Ok("enrolled"))
                        .map(|(at, _)| frames - at);
                    if let (Some(since), Some(el)) = (since, element) {
                        drop(seen);
                        after_enrolled(&el, since);
                    }
                }
                "facecompose-enrolment" => {
                    let at = seen.0.len();
                    seen.1.push((at, st.to_owned()));
                }
                _ => {}
            }
        }
        gst::BusSyncReply::Pass
    });
    pipeline.set_state(gst::State::Playing).unwrap();
    let bus = pipeline.bus().unwrap();
    let end = bus
        .timed_pop_filtered(
            gst::ClockTime::from_seconds(120),
            &[gst::MessageType::Eos, gst::MessageType::Error],
        )
        .expect("the clip ends");
    assert!(
        matches!(end.view(), gst::MessageView::Eos(_)),
        "the clip plays to its end: {end:?}"
    );
    pipeline.set_state(gst::State::Null).unwrap();
    std::mem::take(&mut *seen.lock().unwrap())
}

/// `enrol=true`: the person of the webcam clip, whom the bundle does not know, is enrolled
/// while the generic model tracks them and tracked with their own identity from then on;
/// turning `enrol` off while playing drops it. Off by default: no enrolment at all.
#[test]
fn self_enrolment_in_a_pipeline() {
    let data = require_data!();
    let clip = data.join("clips/webcam-talking-head.webm");
    let (frames, events) = run_webcam_clip(&clip, "", |_, _| {});
    assert!(events.is_empty(), "enrolment is off by default: {events:?}");
    assert!(frames.iter().all(|(_, e)| e == "off"));

    const KEEP: usize = 60;
    let (frames, events) = run_webcam_clip(&clip, "enrol=true", |element, since| {
        if since == KEEP {
            element.set_property("enrol", false);
        }
    });
    let kinds: Vec<&str> = events
        .iter()
        .map(|(_, e)| e.get::<&str>("event").unwrap())
        .collect();
    assert_eq!(kinds, ["training", "enrolled"], "{events:?}");
    let (at, enrolled) = &events[1];
    let identity = enrolled.get::<String>("identity").unwrap();
    assert_eq!(identity, "enrolled");
    assert!(enrolled.get::<u32>("frames").unwrap() >= 25);
    assert!(enrolled.get::<f64>("seconds").unwrap() > 0.0);
    eprintln!(
        "enrolled at frame {at} of {} from {} frames in {:.2} s",
        frames.len(),
        enrolled.get::<u32>("frames").unwrap(),
        enrolled.get::<f64>("seconds").unwrap()
    );
    // Collecting from the first tracked frames; tracked as the new identity once enrolled.
    assert!(frames[..*at].iter().any(|(_, e)| e == "collecting"));
    for (id, e) in &frames[*at..*at + KEEP] {
        assert_eq!((id.as_str(), e.as_str()), ("enrolled", "enrolled"));
    }
    // `enrol=false` while playing: forgotten at the next frame.
    for (id, e) in &frames[*at + KEEP + 1..] {
        assert_eq!(e, "off");
        assert_ne!(id, "enrolled");
    }
    assert!(frames.len() > *at + KEEP + 100, "the clip went on");
}

/// `resampling`: the default sharp warp keeps the face's fine detail where bilinear
/// samples soften it. Talking-face frames through the element as I420 with the default
/// donors, both ways; over the face box of the frames both runs track, the output's
/// Laplacian energy of the luma against the input's (measured: 0.98 sharp, 0.82
/// bilinear, the box holding parts of the face that do not move; `eval composition`
/// measures 0.93 and 0.54 over the whole clip's inner face).
#[test]
fn the_sharp_resampling_keeps_the_faces_detail() {
    let data = require_data!();
    let (caps, buffers) = common::decode(&common::talking_face(&data), "format=I420", 1000, 60);
    let info = gst_video::VideoInfo::from_caps(&caps).unwrap();
    let stride = info.stride()[0] as usize;
    let laplacian = |b: &gst::Buffer, (x, y, w, h): (u32, u32, u32, u32)| {
        let m = b.map_readable().unwrap();
        let at = |x: usize, y: usize| m[y * stride + x] as f64;
        let mut e = 0.0;
        for y in y as usize + 1..(y + h) as usize - 1 {
            for x in x as usize + 1..(x + w) as usize - 1 {
                let l = 4.0 * at(x, y) - at(x - 1, y) - at(x + 1, y) - at(x, y - 1) - at(x, y + 1);
                e += l * l;
            }
        }
        e
    };
    let runs: Vec<Vec<_>> = ["sharp", "bilinear"]
        .iter()
        .map(|r| {
            let mut h = harness(&[("resampling", r)]);
            h.set_src_caps(caps.clone());
            pump(&mut h, &buffers)
        })
        .collect();
    let (mut input, mut kept) = (0.0, [0.0; 2]);
    let mut frames = 0;
    for (k, (i, sharp)) in runs[0].iter().enumerate() {
        let bilinear = &runs[1][k].1;
        let (Some((rect, _)), Some(_)) = (face_meta(sharp), face_meta(bilinear)) else {
            continue;
        };
        frames += 1;
        input += laplacian(i, rect);
        kept[0] += laplacian(sharp, rect);
        kept[1] += laplacian(bilinear, rect);
    }
    assert!(frames >= 50, "{frames} of 60 frames tracked both ways");
    let [sharp, bilinear] = kept.map(|e| e / input);
    eprintln!("detail kept over the face box: sharp {sharp:.3}, bilinear {bilinear:.3}");
    assert!(
        (0.9..1.1).contains(&sharp),
        "sharp keeps {sharp:.3} of the detail"
    );
    assert!(
        bilinear < sharp - 0.1,
        "bilinear keeps {bilinear:.3}, sharp {sharp:.3}"
    );
}

/// `texture` reaches the drawing: talking-face frames through the element (RGBx, the
/// whole donor `einstein`, in a bundle of one's own that adds him to the default one)
/// with his bare face's texture and without. With it the cheeks
/// get his skin's folds (measured: their luma departs from the run without by 4.3 grey
/// levels on average), their colour stays the frame's (the mean within 3 levels), and
/// pixels far from the face are the same bytes.
#[test]
fn a_texture_brings_the_donors_skin_and_keeps_the_frames_colour() {
    let data = require_data!();
    let (caps, buffers) = common::decode(&common::talking_face(&data), "format=RGBx", 1000, 30);
    let info = gst_video::VideoInfo::from_caps(&caps).unwrap();
    let (stride, width) = (info.stride()[0] as usize, info.width() as usize);
    let model =
        std::env::temp_dir().join(format!("facecompose-einstein-{}.fcb", std::process::id()));
    common::with_einstein(common::default_bundle(), &data)
        .save(&model)
        .unwrap();
    let model_path = model.display().to_string();
    let runs: Vec<Vec<_>> = ["", "bare-face"]
        .iter()
        .map(|t| {
            let mut props = vec![("model", model_path.as_str()), ("donor", "einstein")];
            props.extend((!t.is_empty()).then_some(("texture", *t)));
            let mut h = harness(&props);
            h.set_src_caps(caps.clone());
            pump(&mut h, &buffers)
        })
        .collect();
    let grey = |p: &[u8]| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64;
    let (mut departure, mut mean, mut n) = (0.0f64, [[0.0f64; 3]; 2], 0usize);
    let mut frames = 0;
    for (k, (_, without)) in runs[0].iter().enumerate() {
        let with = &runs[1][k].1;
        let (Some(((x, y, w, h), _)), Some(_)) = (face_meta(without), face_meta(with)) else {
            continue;
        };
        frames += 1;
        let (a, b) = (
            without.map_readable().unwrap(),
            with.map_readable().unwrap(),
        );
        // The cheeks: the middle third of the face box's width, its middle rows, either
        // side of the nose (the box's second and fourth fifths).
        let (x, y, w, h) = (x as usize, y as usize, w as usize, h as usize);
        for yy in y + h * 2 / 5..y + h * 3 / 5 {
            for xx in (x + w / 5..x + 2 * w / 5).chain(x + 3 * w / 5..x + 4 * w / 5) {
                let at = yy * stride + 4 * xx;
                departure += (grey(&b[at..]) - grey(&a[at..])).abs();
                for c in 0..3 {
                    mean[0][c] += a[at + c] as f64;
                    mean[1][c] += b[at + c] as f64;
                }
                n += 1;
            }
        }
        // Far from the face (the frame's left tenth): the same bytes.
        for yy in 0..info.height() as usize {
            let row = yy * stride;
            assert_eq!(
                a[row..row + 4 * (width / 10)],
                b[row..row + 4 * (width / 10)],
                "frame {k}, row {yy}: beyond the face"
            );
        }
    }
    let _ = std::fs::remove_file(&model);
    assert!(frames >= 25, "{frames} of 30 frames tracked both ways");
    let departure = departure / n as f64;
    let colour = [0, 1, 2].map(|c| (mean[1][c] - mean[0][c]) / n as f64);
    eprintln!(
        "cheeks with einstein's texture: luma departs {departure:.2}; colour moved {colour:?}"
    );
    assert!(departure > 2.0, "the texture shows: {departure:.2}");
    for c in colour {
        assert!(c.abs() < 3.0, "the face's colour moved {colour:?}");
    }
}

/// Every writable property reads back what was set (a setter without its case would
/// silently keep the default).
#[test]
fn every_writable_property_reads_back() {
    common::init_gst();
    let fc = gst::ElementFactory::make("facecompose").build().unwrap();
    let mut checked = 0;
    for pspec in fc.list_properties().iter() {
        let flags = pspec.flags();
        if pspec.owner_type() != fc.type_()
            || !flags.contains(glib::ParamFlags::WRITABLE)
            || !flags.contains(glib::ParamFlags::READABLE)
        {
            continue;
        }
        let name = pspec.name();
        let value: glib::Value = if let Some(d) = pspec.downcast_ref::<glib::ParamSpecDouble>() {
            (d.minimum() + 0.37 * (d.maximum() - d.minimum()).min(10.0)).to_value()
        } else if let Some(u) = pspec.downcast_ref::<glib::ParamSpecUInt>() {
            (u.minimum() + 123).min(u.maximum()).to_value()
        } else if let Some(b) = pspec.downcast_ref::<glib::ParamSpecBoolean>() {
            (!b.default_value()).to_value()
        } else if pspec.value_type() == String::static_type() {
            match name {
                "model" => "/some/bundle.fcb",
                "identity" => "generic",
                _ => "imm-20",
            }
            .to_value()
        } else if name == "overlay" {
            facecompose::facecompose::Overlay::Mesh.to_value()
        } else if name == "resampling" {
            facecompose::facecompose::Resampling::Bilinear.to_value()
        } else if name == "texture" {
            use facecompose::facecompose::Texture;
            (Texture::NOSE | Texture::BARE_FACE).to_value()
        } else {
            panic!("no test value for property {name}");
        };
        fc.set_property_from_value(name, &value);
        let back = fc.property_value(name);
        assert_eq!(
            format!("{back:?}"),
            format!("{value:?}"),
            "property {name} reads back what was set"
        );
        checked += 1;
    }
    assert!(checked >= 20, "{checked} properties checked");
}

/// The `state` of the element's per-frame messages over a pipeline `launch` (its
/// facecompose posting every frame), up to the end of the stream.
fn states_of(pipeline: &gst::Pipeline) -> Vec<String> {
    pipeline.set_state(gst::State::Playing).unwrap();
    let bus = pipeline.bus().unwrap();
    let mut states = Vec::new();
    for m in bus.iter_timed(gst::ClockTime::from_seconds(60)) {
        match m.view() {
            gst::MessageView::Element(e) => {
                if let Some(s) = e.structure().filter(|s| s.name() == "facecompose") {
                    states.push(s.get::<String>("state").unwrap());
                }
            }
            gst::MessageView::Eos(_) => break,
            gst::MessageView::Error(e) => panic!("{}", e.error()),
            _ => {}
        }
    }
    pipeline.set_state(gst::State::Null).unwrap();
    states
}

/// A file transcode (upstream not live) changes every frame a live run would: the face is
/// tracked from the first frame, which waits for its detection; from a live source no
/// frame waits, so the first frame passes before the face is found.
#[test]
fn offline_frames_wait_for_detection_and_live_ones_do_not() {
    let data = require_data!();
    common::init_gst();
    let clip = common::talking_face(&data);
    let offline = gst::parse::launch(&format!(
        "filesrc location=\"{}\" ! decodebin ! videoconvert ! \
         facecompose post-messages=true ! fakesink sync=false",
        clip.display()
    ))
    .unwrap()
    .downcast::<gst::Pipeline>()
    .unwrap();
    let states = states_of(&offline);
    assert_eq!(states[0], "tracking", "not live: {:?}", &states[..5]);
    assert!(states.iter().all(|s| s == "tracking"));

    let (caps, buffers) = common::decode(&clip, "format=I420", 0, 10);
    let live = gst::parse::launch(
        "appsrc name=src is-live=true format=time ! facecompose post-messages=true ! \
         fakesink sync=false",
    )
    .unwrap()
    .downcast::<gst::Pipeline>()
    .unwrap();
    let src = live
        .by_name("src")
        .unwrap()
        .downcast::<gst_app::AppSrc>()
        .unwrap();
    src.set_caps(Some(&caps));
    for (k, mut b) in buffers.into_iter().enumerate() {
        b.make_mut()
            .set_pts(gst::ClockTime::from_mseconds(40 * k as u64));
        src.push_buffer(b).unwrap();
    }
    src.end_of_stream().unwrap();
    let states = states_of(&live);
    assert_eq!(states.len(), 10);
    assert_eq!(states[0], "searching", "live: {states:?}");
}

/// The ROI metas of one output buffer: (id, rect) of each face.
fn face_metas(b: &gst::BufferRef) -> Vec<(i32, (u32, u32, u32, u32))> {
    b.iter_meta::<gst_video::VideoRegionOfInterestMeta>()
        .filter(|m| m.roi_type() == "face")
        .map(|m| {
            let p = m
                .param("facecompose")
                .expect("the face meta has its parameter");
            assert_eq!(p.get::<u32>("id").unwrap() as i32, m.id());
            (m.id(), m.rect())
        })
        .collect()
}

/// Two people side by side (the talking face beside the webcam clip, as `compositor`
/// makes it): with the default `max-faces` both are tracked and changed, each with its
/// own ROI meta whose id stays the same over its track, and the messages list both;
/// `max-faces=1` changes one.
#[test]
fn every_face_in_the_frame_is_tracked_and_composed() {
    let data = require_data!();
    common::init_gst();
    let run = |props: &str| -> (Vec<gst::Buffer>, Vec<gst::Structure>) {
        let pipeline = gst::parse::launch(&format!(
            "compositor name=c sink_1::xpos=360 ! video/x-raw,width=760,height=300 ! \
             videoconvert ! video/x-raw,format=I420 ! tee name=t \
             t. ! queue ! appsink name=input sync=false \
             t. ! queue ! facecompose post-messages=true {props} ! appsink name=output sync=false \
             filesrc location=\"{}\" ! decodebin ! videoconvert ! c.sink_0 \
             filesrc location=\"{}\" ! decodebin ! videoconvert ! c.sink_1",
            common::talking_face(&data).display(),
            data.join("clips/webcam-talking-head.webm").display()
        ))
        .unwrap()
        .downcast::<gst::Pipeline>()
        .unwrap();
        let sink = |name: &str| {
            pipeline
                .by_name(name)
                .unwrap()
                .downcast::<gst_app::AppSink>()
                .unwrap()
        };
        let (input, output) = (sink("input"), sink("output"));
        pipeline.set_state(gst::State::Playing).unwrap();
        let mut pairs = Vec::new();
        for _ in 0..100 {
            let i = input.pull_sample().unwrap().buffer_owned().unwrap();
            let o = output.pull_sample().unwrap().buffer_owned().unwrap();
            pairs.push((i, o));
        }
        let bus = pipeline.bus().unwrap();
        let messages: Vec<gst::Structure> = std::iter::from_fn(|| bus.pop())
            .filter_map(|m| match m.view() {
                gst::MessageView::Element(e) => e
                    .structure()
                    .filter(|s| s.name() == "facecompose")
                    .map(|s| s.to_owned()),
                _ => None,
            })
            .collect();
        pipeline.set_state(gst::State::Null).unwrap();
        // The output's pixels changed on each side where its face is.
        {
            let (last_in, last_out) = pairs.last().unwrap();
            let (a, b) = (
                last_in.map_readable().unwrap(),
                last_out.map_readable().unwrap(),
            );
            let changed = |x0: usize, x1: usize| {
                (0..300)
                    .flat_map(|y| (x0..x1).map(move |x| y * 760 + x))
                    .filter(|&i| a[i] != b[i])
                    .count()
            };
            let sides = (changed(0, 360), changed(360, 760));
            eprintln!("{props}: luma changed left {} right {}", sides.0, sides.1);
            assert!(sides.0 > 300, "the left face changed: {sides:?}");
            if props.is_empty() {
                assert!(sides.1 > 300, "the right face changed: {sides:?}");
            }
        }
        (pairs.into_iter().map(|(_, o)| o).collect(), messages)
    };

    let (out, messages) = run("");
    let metas: Vec<_> = out.iter().map(|b| face_metas(b)).collect();
    // Both found from the first frame (a file: frames wait for their detection) and
    // kept apart, one each side, each id the same over the whole run.
    for (k, m) in metas.iter().enumerate() {
        assert_eq!(m.len(), 2, "frame {k}: {m:?}");
        let mut ids: Vec<i32> = m.iter().map(|(id, _)| *id).collect();
        ids.sort();
        let mut first: Vec<i32> = metas[0].iter().map(|(id, _)| *id).collect();
        first.sort();
        assert_eq!(ids, first, "frame {k}: ids stay");
        let left = m.iter().filter(|(_, r)| r.0 + r.2 / 2 < 360).count();
        assert_eq!(left, 1, "frame {k}: one face each side: {m:?}");
    }
    let last = messages.last().expect("messages posted");
    let faces = last.get::<gst::Array>("faces").unwrap();
    assert_eq!(faces.len(), 2, "{last:?}");
    for f in faces.iter() {
        let f = f.get::<gst::Structure>().unwrap();
        assert_eq!(f.get::<&str>("state").unwrap(), "tracking");
        assert_eq!(points(&f, "landmarks").len(), 136);
    }

    let (out, _) = run("max-faces=1");
    assert!(out.iter().all(|b| face_metas(b).len() == 1));
}

/// Four people in a 640×480 frame (a 2×2 grid of the two clips): all four tracked and
/// changed, four ROI metas with four ids, the same ids frame after frame.
#[test]
fn four_faces_are_four_tracks() {
    let data = require_data!();
    let (caps, frames) = common::capture(&common::faces_grid(&data, 4), 0, 60);
    let mut h = harness(&[]);
    h.set_src_caps(caps);
    let mut ids = Vec::new();
    for (k, f) in frames.iter().enumerate() {
        h.push(f.copy_deep().unwrap()).unwrap();
        let out = h.pull().unwrap();
        let metas = face_metas(&out);
        if metas.len() < 4 {
            assert!(k < 30, "frame {k}: {metas:?}");
            std::thread::sleep(Duration::from_millis(40));
            continue;
        }
        let mut now: Vec<i32> = metas.iter().map(|(id, _)| *id).collect();
        now.sort();
        now.dedup();
        assert_eq!(now.len(), 4, "frame {k}: {metas:?}");
        if ids.is_empty() {
            ids = now;
            // One face per cell.
            let mut cells: Vec<u32> = metas
                .iter()
                .map(|(_, r)| (r.0 + r.2 / 2) / 320 + 2 * ((r.1 + r.3 / 2) / 240))
                .collect();
            cells.sort();
            assert_eq!(cells, [0, 1, 2, 3], "{metas:?}");
        } else {
            assert_eq!(now, ids, "frame {k}");
        }
    }
    assert!(!ids.is_empty(), "four faces were tracked");
}
