//! Donor textures (the paper's future work; its Fig. 7 shows a donor's wrinkled skin):
//! a component drawn with its donor's mean texture instead of the tracked person's own,
//! laid on the synthesized shape through the mesh.
//!
//! Only the donor's detail is taken: the frame's own light, shade and colour over the
//! component stay, so that a photo lit from one side or of another skin tone does not
//! show as a patch. Both are split in the donor's reference frame into light and shade
//! (a blur over the mesh, 0.12 inter-ocular distances) and detail (what is left): the
//! donor's detail is precomputed, the frame's light and shade is its pixels laid into
//! that frame on each draw and blurred, and the value drawn is the second plus the
//! first. The mask, in the
//! same frame, fades from 1 inside each component to 0 at its edge and at the face's
//! outline, so no edge shows; the eyes' openings and the inner mouth are not in it
//! (their own pixels blink, look around and show teeth, which a mean texture cannot).
//! What is drawn, premultiplied by the mask, is laid on a grid of the plane about one
//! reference-frame pixel apart, through the mesh on the synthesized shape, and blended
//! into every pixel: `o·(1 − A) + A·v`.

use glam::Vec2;

use super::mesh::Mesh;
use super::model::{Bundle, Identity};
use super::scheme::{Component, Scheme};
use super::shape::{convex_hull, inside as in_hull};
use super::warp::frame::ReferenceFrame;
use super::warp::{Plane, rasterize, rasterize_rows};

/// How a plane's channels hold colour: channel `k`'s value is `c[0] + c[1]·R + c[2]·G +
/// c[3]·B` of an RGB colour (0..=255), or `None` for a channel that holds none (alpha,
/// padding), which is left as it is.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ColourMap {
    pub channels: [Option<[f32; 4]>; 4],
}

impl ColourMap {
    /// One grey channel (a grey frame, or the luma the tracker reads).
    pub const GREY: ColourMap = ColourMap {
        channels: [Some([0.0, 0.299, 0.587, 0.114]), None, None, None],
    };
    /// Red, green and blue in the first three channels (RGBx, RGBA).
    pub const RGB: ColourMap = ColourMap {
        channels: [
            Some([0.0, 1.0, 0.0, 0.0]),
            Some([0.0, 0.0, 1.0, 0.0]),
            Some([0.0, 0.0, 0.0, 1.0]),
            None,
        ],
    };
}

/// The mask's fade, from 1 inside a feature to 0 at its edge, and from 1 inside the
/// face to 0 at the mesh's outline, in inter-ocular distances of the donor's reference
/// frame.
const FEATHER: f32 = 0.12;
const FEATHER_OUTLINE: f32 = 0.3;
/// What is light and shade, not texture: detail finer than this (in inter-ocular
/// distances) is the donor's, coarser the frame's own.
const LOWPASS: f32 = 0.12;

/// A donor's texture over some of their components, ready to draw on any frame.
#[derive(Clone, Debug)]
pub struct DonorTexture {
    components: Vec<Component>,
    donor: String,
    /// The donor's reference frame (its mean shape's pixels).
    frame: ReferenceFrame,
    mesh: Mesh,
    /// Over the frame, dense: the donor's detail (its mean texture less its light and
    /// shade, RGB), the mask (0..=1; the components' together), and the blurred inside
    /// of the mesh (the weights of the frame's own light and shade).
    detail: Vec<[f32; 3]>,
    mask: Vec<f32>,
    inside: Vec<f32>,
    /// The mesh's triangles under the mask.
    triangles: Vec<usize>,
    /// The blur radius of the light and shade (frame pixels).
    radius: usize,
    /// The scheme's outer eye corners (the face's scale).
    eyes: (usize, usize),
}

/// The buffers a draw uses, kept between frames.
#[derive(Clone, Debug, Default)]
pub struct TextureScratch {
    /// Over the reference frame: the plane's own values, then their light and shade;
    /// then what is drawn, `[A, A·v₀, A·v₁, …]` for the mask A and the values v.
    own: Vec<[f32; SLOTS]>,
    line: Vec<[f32; SLOTS]>,
    field: Vec<[f32; SLOTS + 1]>,
    /// The field on a grid over the component's box in the plane.
    grid: Vec<[f32; SLOTS + 1]>,
}

impl DonorTexture {
    /// `donor`'s texture of `components` in `bundle` (whose mesh and scheme it uses);
    /// `None` where the donor has no texture or the mask covers nothing.
    pub fn new(bundle: &Bundle, donor: &Identity, components: &[Component]) -> Option<Self> {
        let frame = &donor.texture_frame;
        if donor.mean_texture.len() != frame.len() * 3
            || frame.shape.len() != bundle.scheme.n_points
            || components.is_empty()
        {
            return None;
        }
        let (w, h) = (frame.width, frame.height);
        let (r, l) = bundle.scheme.outer_eye_corners;
        let iod = frame.shape[r].distance(frame.shape[l]);
        let px = |f: f32| ((f * iod / 2.0).round() as usize).max(1);
        let mut inside = vec![0.0f32; w * h];
        let mut texture = vec![[0.0f32; 3]; w * h];
        for (p, t) in frame.pixels.iter().zip(donor.mean_texture.chunks_exact(3)) {
            let i = p.y as usize * w + p.x as usize;
            inside[i] = 1.0;
            texture[i] = [t[0], t[1], t[2]];
        }
        // The fades lie inside: blurred, then only where more than 60 % of the
        // neighbourhood is in (so that a bilinear sample just inside an edge, an eye's
        // opening say, reads nothing).
        let fade = |v: &[f32], radius: usize| {
            let mut b: Vec<[f32; 1]> = v.iter().map(|&x| [x]).collect();
            blur(&mut b, w, h, radius, &mut Vec::new());
            b.iter()
                .map(|x| ((x[0] - 0.6) / 0.4).clamp(0.0, 1.0))
                .collect::<Vec<f32>>()
        };
        // The components' masks together: 1 − Π(1 − mᵢ).
        let mut mask = vec![0.0f32; w * h];
        for &c in components {
            let indicator = component_indicator(&bundle.scheme, &frame.shape, c, &inside, w, h);
            for (m, a) in mask.iter_mut().zip(fade(&indicator, px(FEATHER))) {
                *m = 1.0 - (1.0 - *m) * (1.0 - a);
            }
        }
        for (m, o) in mask.iter_mut().zip(fade(&inside, px(FEATHER_OUTLINE))) {
            *m *= o;
        }
        let radius = px(LOWPASS);
        // The donor's light and shade, blurred over the mesh only (weighted by its
        // inside), and the detail above it.
        let mut shade: Vec<[f32; 4]> = texture
            .iter()
            .zip(&inside)
            .map(|(t, &i)| [t[0] * i, t[1] * i, t[2] * i, i])
            .collect();
        blur(&mut shade, w, h, radius, &mut Vec::new());
        let detail: Vec<[f32; 3]> = texture
            .iter()
            .zip(&shade)
            .map(|(t, s)| {
                let n = s[3].max(1e-6);
                [t[0] - s[0] / n, t[1] - s[1] / n, t[2] - s[2] / n]
            })
            .collect();
        let mesh = bundle.mesh.clone();
        let triangles: Vec<usize> = (0..mesh.triangles.len())
            .filter(|&t| {
                let mut any = false;
                rasterize(mesh.corners(t, &frame.shape), w, h, |x, y, _| {
                    any |= mask[y * w + x] > 0.0;
                });
                any
            })
            .collect();
        if triangles.is_empty() {
            return None;
        }
        Some(DonorTexture {
            components: components.to_vec(),
            donor: donor.name.clone(),
            frame: frame.clone(),
            mesh,
            detail,
            mask,
            // The inside, blurred with the shade (its fourth channel).
            inside: shade.iter().map(|s| s[3]).collect(),
            triangles,
            radius,
            eyes: (r, l),
        })
    }

    pub fn components(&self) -> &[Component] {
        &self.components
    }

    pub fn donor(&self) -> &str {
        &self.donor
    }

    /// Draws the texture into `planes` (each with what its channels hold) on the
    /// synthesized shape `shape` (frame pixels): the donor's detail over the frame's own
    /// light and shade, faded in by the mask. Planes of one geometry (a frame's two
    /// chroma planes) with four colour channels between them are drawn together: the
    /// frame laid into the reference frame, its blur and the grid once for all, the same
    /// values as one by one; others one by one.
    pub fn draw(
        &self,
        planes: &mut [(&mut Plane, &ColourMap)],
        shape: &[Vec2],
        scratch: &mut TextureScratch,
    ) {
        let Some(((first, _), rest)) = planes.split_first() else {
            return;
        };
        let channels: usize = planes.iter().map(|(p, c)| colour_slots(p, c)).sum();
        let together = channels <= SLOTS && rest.iter().all(|(p, _)| p.same_geometry(first));
        if !together {
            for one in planes.chunks_mut(1) {
                self.draw_together(one, shape, scratch);
            }
            return;
        }
        self.draw_together(planes, shape, scratch);
    }

    /// [`DonorTexture::draw`] on planes of one geometry whose colour channels fit in
    /// [`SLOTS`]: slot `s` of the frame's values is the `s`-th colour channel of the
    /// planes in turn.
    fn draw_together(
        &self,
        planes: &mut [(&mut Plane, &ColourMap)],
        shape: &[Vec2],
        scratch: &mut TextureScratch,
    ) {
        let Some((first, _)) = planes.first() else {
            return;
        };
        if shape.len() != self.frame.shape.len() || planes.iter().any(|(p, _)| !p.is_valid()) {
            return;
        }
        // Each slot's plane, channel and colour map.
        let mut slots = [(0usize, 0usize, [0.0f32; 4]); SLOTS];
        let mut n_slots = 0;
        for (j, (p, colour)) in planes.iter().enumerate() {
            for (k, map) in colour.channels.iter().enumerate().take(p.channels.min(4)) {
                if let (Some(c), true) = (map, n_slots < SLOTS) {
                    slots[n_slots] = (j, k, *c);
                    n_slots += 1;
                }
            }
        }
        let slots = &slots[..n_slots];
        let (w, h) = (self.frame.width, self.frame.height);
        // The planes' own values at the frame's pixels (laid on the shape), blurred
        // over the mesh: the light and shade kept.
        grow(&mut scratch.own, w * h);
        scratch.own.clear();
        scratch.own.resize(w * h, [0.0; SLOTS]);
        for px in &self.frame.pixels {
            let p = first.to_plane(self.frame.locate(px, &self.mesh, shape));
            let own = &mut scratch.own[px.y as usize * w + px.x as usize];
            let mut last = usize::MAX;
            let mut values = [0.0; 4];
            for (s, &(j, k, _)) in slots.iter().enumerate() {
                if j != last {
                    let plane = &planes[j].0;
                    values = sample(plane, p, plane.channels.min(4));
                    last = j;
                }
                own[s] = values[k];
            }
        }
        blur(&mut scratch.own, w, h, self.radius, &mut scratch.line);
        // What is drawn, premultiplied by the mask, over the frame.
        grow(&mut scratch.field, w * h);
        scratch.field.clear();
        scratch.field.resize(w * h, [0.0; SLOTS + 1]);
        for (i, f) in scratch.field.iter_mut().enumerate() {
            let a = self.mask[i];
            if a <= 0.0 {
                continue;
            }
            let (own, detail, n) = (scratch.own[i], self.detail[i], self.inside[i].max(1e-6));
            f[0] = a;
            for (s, &(_, _, c)) in slots.iter().enumerate() {
                let v = own[s] / n + c[1] * detail[0] + c[2] * detail[1] + c[3] * detail[2];
                f[1 + s] = a * v;
            }
        }
        // The component's box in the plane, and the grid the field is laid on: a node
        // every `step` pixels, about one per pixel of the reference frame (the field has
        // no finer detail).
        let mut lo = Vec2::splat(f32::MAX);
        let mut hi = Vec2::splat(f32::MIN);
        for &t in &self.triangles {
            for p in self.mesh.corners(t, shape) {
                let q = first.to_plane(p);
                lo = lo.min(q);
                hi = hi.max(q);
            }
        }
        if !(lo.is_finite() && hi.is_finite()) {
            return;
        }
        let x0 = lo.x.ceil().max(0.0) as usize;
        let y0 = lo.y.ceil().max(0.0) as usize;
        let x1 = (hi.x.floor() + 1.0).clamp(0.0, first.width as f32) as usize;
        let y1 = (hi.y.floor() + 1.0).clamp(0.0, first.height as f32) as usize;
        if x0 >= x1 || y0 >= y1 {
            return;
        }
        let (r, l) = self.eyes;
        let ratio = first.to_plane(shape[r]).distance(first.to_plane(shape[l]))
            / self.frame.shape[r].distance(self.frame.shape[l]).max(1e-6);
        let step = (ratio.floor() as usize).clamp(1, 16);
        let (gw, gh) = ((x1 - x0).div_ceil(step) + 1, (y1 - y0).div_ceil(step) + 1);
        grow(&mut scratch.grid, gw * gh);
        scratch.grid.clear();
        scratch.grid.resize(gw * gh, [0.0; SLOTS + 1]);
        // The field at every node inside the mesh: written, not added, so that a node on
        // an edge two triangles share is set once.
        let origin = Vec2::new(x0 as f32, y0 as f32);
        let inv = 1.0 / step as f32;
        let (field, grid) = (&scratch.field, &mut scratch.grid);
        for &t in &self.triangles {
            let corners = self
                .mesh
                .corners(t, shape)
                .map(|p| (first.to_plane(p) - origin) * inv);
            let [da, db, dc] = self.mesh.corners(t, &self.frame.shape);
            rasterize_rows(corners, gw, gh, |x, y, [w0, w1, w2]| {
                grid[y * gw + x] = bilinear(field, w, h, da * w0 + db * w1 + dc * w2, |v| *v);
            });
        }
        // Every pixel of every plane: `o·(1 − A) + A·v`, the field read bilinearly
        // between nodes (at a node per pixel, the node's).
        let mut blend = |x: usize, y: usize, f: &[f32; SLOTS + 1]| {
            let alpha = f[0];
            for (s, &(j, k, _)) in slots.iter().enumerate() {
                let plane = &mut planes[j].0;
                let o =
                    &mut plane.data[y * plane.stride + x * plane.pixel_stride + plane.offsets[k]];
                let v = *o as f32 * (1.0 - alpha) + f[1 + s];
                *o = (v.clamp(0.0, 255.0) + 0.5) as u8;
            }
        };
        for y in y0..y1 {
            if step == 1 {
                let nodes = &grid[(y - y0) * gw..(y - y0) * gw + (x1 - x0)];
                for (x, n) in (x0..x1).zip(nodes) {
                    if n[0] > 0.0 {
                        blend(x, y, n);
                    }
                }
                continue;
            }
            let gy = (y - y0) as f32 * inv;
            let j = gy as usize;
            let (fy, j1) = (gy - j as f32, (j + 1).min(gh - 1));
            // The field down this row at each node column, then stepped along the row
            // between two columns (bilinear: linear along x inside a cell).
            let column = |i: usize| {
                let (a, c) = (&grid[j * gw + i], &grid[j1 * gw + i]);
                std::array::from_fn::<f32, { SLOTS + 1 }, _>(|k| a[k] + (c[k] - a[k]) * fy)
            };
            let mut left = column(0);
            for i in 0..gw - 1 {
                let right = column(i + 1);
                let (start, end) = (x0 + i * step, (x0 + (i + 1) * step).min(x1));
                if left[0] > 0.0 || right[0] > 0.0 {
                    let slope: [f32; SLOTS + 1] =
                        std::array::from_fn(|k| (right[k] - left[k]) * inv);
                    let mut v = left;
                    for x in start..end {
                        if v[0] > 0.0 {
                            blend(x, y, &v);
                        }
                        for k in 0..=SLOTS {
                            v[k] += slope[k];
                        }
                    }
                }
                left = right;
            }
        }
    }
}

/// The colour channels of `plane` that `colour` says hold colour: the slots it takes.
fn colour_slots(plane: &Plane, colour: &ColourMap) -> usize {
    colour
        .channels
        .iter()
        .take(plane.channels.min(4))
        .filter(|c| c.is_some())
        .count()
}

/// The frame's values a draw carries per reference-frame pixel: the colour channels of
/// one plane (RGB) or of planes drawn together (a frame's two chroma planes).
const SLOTS: usize = 4;

/// Room for twice `n` when a buffer must grow past its capacity, so that a face coming
/// nearer does not grow it on every frame.
fn grow<T>(v: &mut Vec<T>, n: usize) {
    if v.capacity() < n {
        v.reserve(2 * n - v.len());
    }
}

/// The plane's channels' bilinear sample at `p` (plane pixels, clamped to the plane).
fn sample(plane: &Plane, p: Vec2, channels: usize) -> [f32; 4] {
    let (mw, mh) = ((plane.width - 1) as f32, (plane.height - 1) as f32);
    let (x, y) = (p.x.max(0.0).min(mw), p.y.max(0.0).min(mh));
    let (x0, y0) = (x as usize, y as usize);
    let (x1, y1) = (
        (x0 + 1).min(plane.width - 1),
        (y0 + 1).min(plane.height - 1),
    );
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |x: usize, y: usize, k: usize| {
        plane.data[y * plane.stride + x * plane.pixel_stride + plane.offsets[k]] as f32
    };
    let mut out = [0.0; 4];
    for (k, o) in out.iter_mut().enumerate().take(channels) {
        let top = at(x0, y0, k) + (at(x1, y0, k) - at(x0, y0, k)) * fx;
        let bottom = at(x0, y1, k) + (at(x1, y1, k) - at(x0, y1, k)) * fx;
        *o = top + (bottom - top) * fy;
    }
    out
}

/// The bilinear sample at `p` of a dense `w × h` field of `T`, each read as `N` values.
fn bilinear<T, const N: usize>(
    v: &[T],
    w: usize,
    h: usize,
    p: Vec2,
    f: impl Fn(&T) -> [f32; N],
) -> [f32; N] {
    let (x, y) = (
        p.x.max(0.0).min((w - 1) as f32),
        p.y.max(0.0).min((h - 1) as f32),
    );
    let (x0, y0) = (x as usize, y as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let (a, b, c, d) = (
        f(&v[y0 * w + x0]),
        f(&v[y0 * w + x1]),
        f(&v[y1 * w + x0]),
        f(&v[y1 * w + x1]),
    );
    std::array::from_fn(|k| {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bottom = c[k] + (d[k] - c[k]) * fx;
        top + (bottom - top) * fy
    })
}

/// 1 on the texels of `component` in the reference frame (`w × h`, `inside` the mesh),
/// 0 elsewhere: a feature's convex hull less the openings of the eyes and the mouth; the
/// bare face, the mesh less the features' hulls.
fn component_indicator(
    scheme: &Scheme,
    shape: &[Vec2],
    component: Component,
    inside: &[f32],
    w: usize,
    h: usize,
) -> Vec<f32> {
    let hulls: Vec<(Vec<Vec2>, Vec<usize>)> = Component::FEATURES
        .iter()
        .map(|&c| {
            let points: Vec<Vec2> = scheme.points(c).iter().map(|&i| shape[i]).collect();
            let hull = convex_hull(&points);
            (points, hull)
        })
        .collect();
    let openings: Vec<Vec<Vec2>> = scheme
        .openings
        .iter()
        .map(|o| o.iter().map(|&i| shape[i]).collect())
        .collect();
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if inside[i] == 0.0 {
                continue;
            }
            let p = Vec2::new(x as f32, y as f32);
            let in_feature = |c: Component| {
                let (points, hull) = &hulls[c.index()];
                in_hull(points, hull, p)
            };
            let on = match component {
                Component::BareFace => !Component::FEATURES.into_iter().any(in_feature),
                c => in_feature(c),
            };
            if on && !openings.iter().any(|o| contains(o, p)) {
                out[i] = 1.0;
            }
        }
    }
    out
}

/// Whether `p` lies inside the polygon `poly` (even-odd rule; an opening need not be
/// convex, as [`in_hull`]'s hulls are).
fn contains(poly: &[Vec2], p: Vec2) -> bool {
    let mut inside = false;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) / (b.y - a.y) * (b.x - a.x) {
            inside = !inside;
        }
    }
    inside
}

/// Two box blurs of radius `r` (about a Gaussian) along x then y, in place, outside the
/// field taken as zero; `line` is a buffer.
fn blur<const N: usize>(v: &mut [[f32; N]], w: usize, h: usize, r: usize, line: &mut Vec<[f32; N]>)
where
    [f32; N]: Default,
{
    for _ in 0..2 {
        for (count, len, horizontal) in [(h, w, true), (w, h, false)] {
            for a in 0..count {
                let index = |k: usize| if horizontal { a * w + k } else { k * w + a };
                line.clear();
                line.extend((0..len).map(|k| v[index(k)]));
                // A running sum over the window k − r ..= k + r.
                let mut sum = [0.0f32; N];
                for item in line.iter().take(r.min(len)) {
                    for c in 0..N {
                        sum[c] += item[c];
                    }
                }
                for k in 0..len {
                    if k + r < len {
                        for c in 0..N {
                            sum[c] += line[k + r][c];
                        }
                    }
                    if k > r {
                        for c in 0..N {
                            sum[c] -= line[k - r - 1][c];
                        }
                    }
                    let out = &mut v[index(k)];
                    for c in 0..N {
                        out[c] = sum[c] / (2 * r + 1) as f32;
                    }
                }
            }
        }
    }
}
