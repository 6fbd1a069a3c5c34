//! The piecewise affine warp between two shapes of one mesh (eqs. 4–6's `W(x; p)`), in
//! one place, in its uses:
//!
//! - [`warp_piecewise_affine`]: an image into another, float samples; the reference, used
//!   to render models and test images. [`rasterize`] gives every pixel of a triangle with
//!   its barycentric weights.
//! - [`frame`]: the AAM's reference frame, the pixels of the mean shape's mesh with their
//!   triangles and weights, and `sampling`: an image warped into that frame each fit
//!   iteration (`I(W(x; p))`), portable and AVX2 with the same values.
//! - `region`: a frame region warped onto itself in place (the composition), in row
//!   spans whose fixed-point bilinear samples are `bilinear`'s, portable and AVX2 with
//!   the same bytes, optionally on two threads; onto [`Plane`]s of any layout and
//!   subsampling. Sampled sharp ([`Resampling`]), the region is first filtered by
//!   `prefilter`.

pub(crate) mod bilinear;
pub mod frame;
pub(crate) mod prefilter;
pub(crate) mod region;
pub(crate) mod sampling;

use glam::Vec2;

use super::image::{ImageView, ImageViewMut};
use super::mesh::{Mesh, signed_area2};

/// How the composition's warp samples the frame between its pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Resampling {
    /// Shifted linear interpolation (`prefilter`): the warped face keeps the frame's
    /// fine detail. Planes subsampled in either direction (a YUV format's chroma),
    /// whose softening does not show, are sampled bilinearly.
    #[default]
    Sharp,
    /// Bilinear samples of the frame's pixels: softer where a sample falls between
    /// pixels, and cheaper.
    Bilinear,
}

/// One plane of a frame, borrowed mutably: `channels` samples at byte offsets
/// `offsets[..channels]` inside each pixel, pixels `pixel_stride` bytes apart, rows
/// `stride` bytes apart. A plane subsampled by `2^log2_sub.0 × 2^log2_sub.1` holds one
/// pixel per that many frame pixels.
#[derive(Debug)]
pub struct Plane<'a> {
    pub data: &'a mut [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub pixel_stride: usize,
    pub offsets: [usize; 4],
    pub channels: usize,
    pub log2_sub: (u32, u32),
}

impl<'a> Plane<'a> {
    /// A packed one-channel `width × height` plane (a grey image, or a luma plane).
    pub fn grey(data: &'a mut [u8], width: usize, height: usize) -> Plane<'a> {
        Plane {
            data,
            width,
            height,
            stride: width,
            pixel_stride: 1,
            offsets: [0; 4],
            channels: 1,
            log2_sub: (0, 0),
        }
    }

    /// Whether `other` has this plane's size, layout and subsampling.
    pub fn same_geometry(&self, other: &Plane) -> bool {
        (self.width, self.height, self.stride, self.pixel_stride)
            == (other.width, other.height, other.stride, other.pixel_stride)
            && (self.offsets, self.channels, self.log2_sub)
                == (other.offsets, other.channels, other.log2_sub)
    }

    /// Whether the plane's layout fits its data.
    pub fn is_valid(&self) -> bool {
        self.width > 0
            && self.height > 0
            && self.channels > 0
            && self.channels <= 4
            && self.offsets[..self.channels]
                .iter()
                .all(|&o| o < self.pixel_stride)
            && self.stride >= self.width * self.pixel_stride
            && self.data.len() >= self.stride * (self.height - 1) + self.width * self.pixel_stride
    }

    /// Frame pixel coordinates to this plane's (pixel centers at integers; chroma sited
    /// at the center of the pixels it covers).
    #[inline]
    pub fn to_plane(&self, p: Vec2) -> Vec2 {
        let sx = 1.0 / (1u32 << self.log2_sub.0) as f32;
        let sy = 1.0 / (1u32 << self.log2_sub.1) as f32;
        Vec2::new((p.x + 0.5) * sx - 0.5, (p.y + 0.5) * sy - 0.5)
    }
}

/// The pixel box a triangle's pixels lie in (`lo ..= hi`, integer coordinates inside
/// `[0, width) × [0, height)`) and its signed doubled area; `None` where it has none.
fn triangle_box([a, b, c]: [Vec2; 3], width: usize, height: usize) -> Option<(Vec2, Vec2, f32)> {
    let area = signed_area2(a, b, c);
    if area.abs() < 1e-9 || !area.is_finite() || width == 0 || height == 0 {
        return None;
    }
    let lo = a.min(b).min(c).ceil().max(Vec2::ZERO);
    let hi = a
        .max(b)
        .max(c)
        .floor()
        .min(Vec2::new((width - 1) as f32, (height - 1) as f32));
    (lo.x <= hi.x && lo.y <= hi.y).then_some((lo, hi, area))
}

/// A barycentric weight counts as inside down to this (pixels on a shared edge belong
/// to both triangles).
const INSIDE_EPS: f32 = -1e-5;

/// Calls `f(x, y, [w0, w1, w2])` for every pixel whose center (integer coordinates) lies
/// in triangle (a, b, c) and in `[0, width) × [0, height)`, with its barycentric weights.
pub fn rasterize(
    [a, b, c]: [Vec2; 3],
    width: usize,
    height: usize,
    mut f: impl FnMut(usize, usize, [f32; 3]),
) {
    let Some((lo, hi, area)) = triangle_box([a, b, c], width, height) else {
        return;
    };
    let inv = 1.0 / area;
    for y in lo.y as usize..=hi.y as usize {
        for x in lo.x as usize..=hi.x as usize {
            let p = Vec2::new(x as f32, y as f32);
            let w0 = signed_area2(p, b, c) * inv;
            let w1 = signed_area2(a, p, c) * inv;
            let w2 = 1.0 - w0 - w1;
            if w0 >= INSIDE_EPS && w1 >= INSIDE_EPS && w2 >= INSIDE_EPS {
                f(x, y, [w0, w1, w2]);
            }
        }
    }
}

/// As [`rasterize`] (every pixel whose center lies in the triangle, with its
/// barycentric weights), row by row: each row's weights stepped along it, and only the
/// pixels between the row's crossings of the triangle's edges visited (for large
/// triangles; the weights' last bits may differ from [`rasterize`]'s).
pub fn rasterize_rows(
    [a, b, c]: [Vec2; 3],
    width: usize,
    height: usize,
    mut f: impl FnMut(usize, usize, [f32; 3]),
) {
    let Some((lo, hi, area)) = triangle_box([a, b, c], width, height) else {
        return;
    };
    let inv = 1.0 / area;
    // w0 and w1 are the areas of (p, b, c) and (a, p, c) over the triangle's: affine
    // in p, so w = w(lo) + x·dx + y·dy.
    let weight = |p: Vec2| {
        let w0 = (b - p).perp_dot(c - p) * inv;
        let w1 = (c - p).perp_dot(a - p) * inv;
        [w0, w1, 1.0 - w0 - w1]
    };
    let at0 = weight(lo);
    let (ax, ay) = (weight(lo + Vec2::X), weight(lo + Vec2::Y));
    let dx = [ax[0] - at0[0], ax[1] - at0[1], ax[2] - at0[2]];
    let dy = [ay[0] - at0[0], ay[1] - at0[1], ay[2] - at0[2]];
    const EPS: f32 = INSIDE_EPS;
    let (x_lo, x_hi) = (lo.x as usize, hi.x as usize);
    for y in lo.y as usize..=hi.y as usize {
        let fy = y as f32 - lo.y;
        let row = [0, 1, 2].map(|k| at0[k] + dy[k] * fy);
        // The span where all three weights are at least EPS: each weight is linear in x.
        let (mut first, mut last) = (0.0f32, (x_hi - x_lo) as f32);
        for k in 0..3 {
            if dx[k].abs() < 1e-12 {
                if row[k] < EPS {
                    first = f32::MAX;
                }
            } else {
                let cross = (EPS - row[k]) / dx[k];
                if dx[k] > 0.0 {
                    first = first.max(cross.ceil());
                } else {
                    last = last.min(cross.floor());
                }
            }
        }
        // (Neither end is NaN where the area is finite; a NaN one would draw nothing.)
        if first
            .partial_cmp(&last)
            .is_none_or(|o| o == std::cmp::Ordering::Greater)
        {
            continue;
        }
        for i in first as usize..=last as usize {
            let fx = i as f32;
            let w = [0, 1, 2].map(|k| row[k] + dx[k] * fx);
            // The span's ends by the formula above, checked again as the stepped weights
            // round: a pixel is drawn when [`rasterize`] would draw it.
            if w[0] >= EPS && w[1] >= EPS && w[2] >= EPS {
                f(x_lo + i, y, w);
            }
        }
    }
}

/// Piecewise affine warp: every pixel of `dst` inside the mesh laid on `dst_shape` takes
/// the bilinear sample of `src` at the corresponding point of the mesh laid on
/// `src_shape`. Pixels outside the mesh are left as they are.
pub fn warp_piecewise_affine(
    src: &ImageView,
    src_shape: &[Vec2],
    dst: &mut ImageViewMut,
    dst_shape: &[Vec2],
    mesh: &Mesh,
) {
    let ch = src.channels().min(dst.channels()).min(4);
    let mut value = [0.0f32; 4];
    for t in 0..mesh.triangles.len() {
        let [sa, sb, sc] = mesh.corners(t, src_shape);
        let corners = mesh.corners(t, dst_shape);
        let (w, h) = (dst.width(), dst.height());
        rasterize(corners, w, h, |x, y, [w0, w1, w2]| {
            let s = sa * w0 + sb * w1 + sc * w2;
            src.sample(s.x, s.y, &mut value[..ch]);
            for (o, v) in dst.pixel_mut(x, y).iter_mut().zip(&value[..ch]) {
                *o = v.round().clamp(0.0, 255.0) as u8;
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The row rasterizer visits the pixels [`rasterize`] does, with the same weights
    /// to rounding, for triangles of any orientation, partly outside the image, thin and
    /// large.
    #[test]
    fn row_rasterizing_visits_the_same_pixels() {
        let triangles = [
            [(3.2, 1.7), (40.6, 12.1), (11.5, 37.9)],
            [(11.5, 37.9), (40.6, 12.1), (3.2, 1.7)],
            [(-10.0, -5.0), (70.3, 20.0), (20.0, 90.0)],
            [(0.0, 0.0), (30.0, 0.5), (60.0, 1.0)],
            [(5.0, 5.0), (5.0, 25.0), (25.0, 5.0)],
        ]
        .map(|t| t.map(|(x, y)| Vec2::new(x, y)));
        for t in triangles {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            rasterize(t, 50, 40, |x, y, w| a.push((x, y, w)));
            rasterize_rows(t, 50, 40, |x, y, w| b.push((x, y, w)));
            let key = |v: &Vec<(usize, usize, [f32; 3])>| {
                v.iter().map(|&(x, y, _)| (y, x)).collect::<Vec<_>>()
            };
            assert_eq!(key(&a), key(&b), "{t:?}");
            for ((_, _, wa), (_, _, wb)) in a.iter().zip(&b) {
                for k in 0..3 {
                    assert!((wa[k] - wb[k]).abs() < 1e-4, "{t:?}: {wa:?} {wb:?}");
                }
            }
        }
    }

    #[test]
    fn rasterized_triangles_tile_without_gaps() {
        let pts = [
            Vec2::new(0.0, 0.0),
            Vec2::new(20.0, 0.0),
            Vec2::new(20.0, 20.0),
            Vec2::new(0.0, 20.0),
        ];
        let m = Mesh::delaunay(&pts).unwrap();
        let mut hits = vec![0u8; 21 * 21];
        for t in 0..m.triangles.len() {
            rasterize(m.corners(t, &pts), 21, 21, |x, y, _| hits[y * 21 + x] = 1);
        }
        assert!(hits.iter().all(|&h| h == 1));
    }
}
