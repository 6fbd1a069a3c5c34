//! Donor textures drawn on a synthesized shape (`engine::texture`): the donor's detail
//! over the frame's own light and colour, faded in with no edge, never inside the eyes'
//! openings or the mouth.

mod common;

use facecompose::engine::scheme::Component;
use facecompose::engine::shape::{Similarity, convex_hull};
use facecompose::engine::texture::{ColourMap, DonorTexture, TextureScratch};
use facecompose::engine::warp::Plane;
use glam::Vec2;

const W: usize = 320;
const H: usize = 320;

/// The bundle's reference shape laid in a `W × H` frame, 200 px between the outer eye
/// corners' x... about a face of 130 px inter-ocular distance.
fn face_shape(bundle: &facecompose::engine::model::Bundle) -> Vec<Vec2> {
    let r = &bundle.reference;
    let (lo, hi) = r.iter().fold((Vec2::MAX, Vec2::MIN), |(lo, hi), p| {
        (lo.min(*p), hi.max(*p))
    });
    let s = 220.0 / (hi - lo).max_element();
    let to = Similarity {
        a: s as f64,
        b: 0.0,
        tx: (W as f32 / 2.0 - s * (lo.x + hi.x) / 2.0) as f64,
        ty: (H as f32 / 2.0 - s * (lo.y + hi.y) / 2.0) as f64,
    };
    r.iter().map(|&p| to.apply(p)).collect()
}

/// Mean and standard deviation of the grey levels of `img` over the pixels `at` says.
fn stats(img: &[u8], at: impl Fn(usize, usize) -> bool) -> (f64, f64, usize) {
    let (mut s, mut s2, mut n) = (0.0, 0.0, 0usize);
    for y in 0..H {
        for x in 0..W {
            if at(x, y) {
                let v = img[y * W + x] as f64;
                s += v;
                s2 += v * v;
                n += 1;
            }
        }
    }
    let m = s / n.max(1) as f64;
    (m, (s2 / n.max(1) as f64 - m * m).max(0.0).sqrt(), n)
}

/// On a frame lit from one side with no texture of its own, `einstein`'s bare face
/// brings his skin's detail (wrinkles, the moustache's shade) and keeps the frame's
/// light: the left and right cheeks keep their brightness, the change fades out before
/// the face's outline, and the eyes' openings are left as they were.
#[test]
fn a_donor_texture_brings_its_detail_and_keeps_the_frames_light() {
    let data = require_data!();
    let bundle = common::with_einstein(common::default_bundle(), &data);
    let shape = face_shape(&bundle);
    let donor = bundle.identity("einstein").unwrap();
    let texture = DonorTexture::new(&bundle, donor, &[Component::BareFace]).unwrap();
    // Light from the left: 80 grey levels at the left edge, 180 at the right.
    let lit = |x: usize| 80.0 + 100.0 * x as f32 / (W - 1) as f32;
    let before: Vec<u8> = (0..W * H).map(|i| lit(i % W).round() as u8).collect();
    let mut after = before.clone();
    let mut scratch = TextureScratch::default();
    texture.draw(
        &mut [(&mut Plane::grey(&mut after, W, H), &ColourMap::GREY)],
        &shape,
        &mut scratch,
    );
    let changed = |x: usize, y: usize| after[y * W + x] != before[y * W + x];
    // The cheeks: below the eyes, beside the nose.
    let cheek = |side: usize| {
        let (eye, mouth) = (shape[[36, 45][side]], shape[[48, 54][side]]);
        let c = Vec2::new(eye.x * 0.7 + mouth.x * 0.3, (eye.y + mouth.y) / 2.0);
        move |x: usize, y: usize| Vec2::new(x as f32, y as f32).distance(c) < 12.0
    };
    for side in 0..2 {
        let (m_before, _, n) = stats(&before, cheek(side));
        let (m_after, sd_after, _) = stats(&after, cheek(side));
        eprintln!(
            "cheek {side}: {n} pixels, mean {m_before:.1} -> {m_after:.1}, spread 0 -> {sd_after:.2}"
        );
        assert!(
            (m_after - m_before).abs() < 8.0,
            "cheek {side} keeps its light: {m_before:.1} -> {m_after:.1}"
        );
    }
    // His detail: the whole face's pixels no longer lie on the light's ramp.
    let (mut detail, mut n) = (0.0f64, 0usize);
    for y in 0..H {
        for x in 0..W {
            if changed(x, y) {
                detail += (after[y * W + x] as f64 - lit(x) as f64).abs();
                n += 1;
            }
        }
    }
    eprintln!(
        "{n} pixels drawn, mean departure from the light {:.2}",
        detail / n as f64
    );
    assert!(n > 10_000, "{n} pixels drawn");
    assert!(detail / n as f64 > 1.5, "the donor's detail shows");
    // Nothing beyond the mesh (the shape's convex hull), nor in the eyes.
    let hull: Vec<Vec2> = convex_hull(&shape).iter().map(|&i| shape[i]).collect();
    let mut opening = 0;
    let eye: Vec<Vec2> = (36..42).map(|i| shape[i]).collect();
    let inside = |poly: &[Vec2], p: Vec2| {
        let mut c = false;
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x) {
                c = !c;
            }
        }
        c
    };
    for y in 0..H {
        for x in 0..W {
            let p = Vec2::new(x as f32, y as f32);
            if !inside(&hull, p) {
                assert!(!changed(x, y), "({x}, {y}) outside the outline changed");
            }
            if inside(&eye, p) {
                let d = (after[y * W + x] as i32 - before[y * W + x] as i32).abs();
                opening = opening.max(d);
            }
        }
    }
    // The field is drawn between nodes about a reference-frame pixel apart, so the
    // lids' fade reaches just over their line (measured: at most 1 grey level).
    eprintln!("largest change in the right eye's opening: {opening}");
    assert!(opening <= 3, "the right eye's opening changed by {opening}");
    // The fade: right at the outline's points the change is small.
    for (i, p) in shape.iter().enumerate().take(15).skip(2) {
        let (x, y) = (p.x.round() as usize, p.y.round() as usize);
        let d = (after[y * W + x] as i32 - before[y * W + x] as i32).abs();
        assert!(d <= 2, "jaw point {i}: changed by {d}");
    }
}

/// A colour frame keeps its own colour: `einstein`'s photo is grey, the nose drawn with
/// his texture on a skin-coloured frame stays skin-coloured, and a fourth (padding)
/// channel is left alone.
#[test]
fn a_donor_texture_keeps_the_frames_colour() {
    let data = require_data!();
    let bundle = common::with_einstein(common::default_bundle(), &data);
    let shape = face_shape(&bundle);
    let donor = bundle.identity("einstein").unwrap();
    let texture = DonorTexture::new(&bundle, donor, &[Component::Nose]).unwrap();
    let skin = [205u8, 150, 120, 7];
    let before: Vec<u8> = (0..W * H).flat_map(|_| skin).collect();
    let mut after = before.clone();
    texture.draw(
        &mut [(
            &mut common::rgbx_plane(&mut after, W, H, 4),
            &ColourMap::RGB,
        )],
        &shape,
        &mut TextureScratch::default(),
    );
    let mut sums = [0.0f64; 4];
    let mut n = 0;
    for (a, b) in after.chunks_exact(4).zip(before.chunks_exact(4)) {
        if a != b {
            n += 1;
            for c in 0..4 {
                sums[c] += a[c] as f64;
            }
        }
        assert_eq!(a[3], 7, "the padding byte is kept");
    }
    let mean = sums.map(|s| s / n.max(1) as f64);
    eprintln!("{n} pixels drawn, mean colour {mean:?}");
    assert!(n > 500, "{n} pixels drawn");
    for c in 0..3 {
        assert!(
            (mean[c] - skin[c] as f64).abs() < 10.0,
            "channel {c}: {:.1} against the frame's {}",
            mean[c],
            skin[c]
        );
    }
}

/// A frame's two chroma planes drawn together (one pass through the reference frame and
/// one grid for both) take the same bytes as each drawn alone; planes of different
/// geometries given together are drawn one by one, also the same bytes.
#[test]
fn planes_drawn_together_take_the_same_bytes_as_one_by_one() {
    let bundle = common::default_bundle();
    let shape = face_shape(&bundle);
    let donor = bundle.identity("imm-20").unwrap();
    let texture = DonorTexture::new(&bundle, donor, &Component::ALL).unwrap();
    // Two half-resolution planes with light from opposite sides, as U and V.
    let (w, h) = (W / 2, H / 2);
    let plane_of = |left: f32, right: f32| -> Vec<u8> {
        (0..w * h)
            .map(|i| (left + (right - left) * (i % w) as f32 / (w - 1) as f32).round() as u8)
            .collect()
    };
    let (u0, v0) = (plane_of(100.0, 140.0), plane_of(160.0, 130.0));
    // What each chroma channel holds of RGB (BT.601).
    let cu = ColourMap {
        channels: [Some([128.0, -0.169, -0.331, 0.5]), None, None, None],
    };
    let cv = ColourMap {
        channels: [Some([128.0, 0.5, -0.419, -0.081]), None, None, None],
    };
    let mut scratch = TextureScratch::default();
    let (mut u1, mut v1) = (u0.clone(), v0.clone());
    texture.draw(
        &mut [(&mut common::chroma_plane(&mut u1, W, H), &cu)],
        &shape,
        &mut scratch,
    );
    texture.draw(
        &mut [(&mut common::chroma_plane(&mut v1, W, H), &cv)],
        &shape,
        &mut scratch,
    );
    assert!(u1 != u0 && v1 != v0, "the texture draws on both planes");
    let (mut u2, mut v2) = (u0.clone(), v0.clone());
    texture.draw(
        &mut [
            (&mut common::chroma_plane(&mut u2, W, H), &cu),
            (&mut common::chroma_plane(&mut v2, W, H), &cv),
        ],
        &shape,
        &mut scratch,
    );
    assert!(u2 == u1 && v2 == v1, "together as one by one");
    // A luma plane of full resolution beside a chroma one: one by one.
    let mut y0: Vec<u8> = vec![128; W * H];
    let mut y1 = y0.clone();
    texture.draw(
        &mut [(&mut Plane::grey(&mut y0, W, H), &ColourMap::GREY)],
        &shape,
        &mut scratch,
    );
    let mut u3 = u0.clone();
    texture.draw(
        &mut [
            (&mut Plane::grey(&mut y1, W, H), &ColourMap::GREY),
            (&mut common::chroma_plane(&mut u3, W, H), &cu),
        ],
        &shape,
        &mut scratch,
    );
    assert!(y1 == y0 && u3 == u1, "different geometries: one by one");
}
