//! The reference frame of an AAM: the pixels inside the mesh of the mean shape `S0`
//! drawn at a fixed model scale, each with its triangle and barycentric weights, so that
//! the piecewise affine warp of an image into the frame is a table lookup (eqs. 4–6 sum
//! over `x ∈ S0`).

use glam::Vec2;
use thiserror::Error;

use super::rasterize;
use crate::engine::image::{ImageView, OwnedImage, Pyramid};
use crate::engine::mesh::Mesh;
use crate::engine::shape::centroid_size;

#[derive(Debug, Error, PartialEq)]
pub enum FrameError {
    #[error("reference frame scale {0} is not a positive finite number")]
    BadScale(f32),
    #[error("reference frame of {width}x{height} pixels exceeds the limit of {limit} pixels")]
    TooLarge {
        width: usize,
        height: usize,
        limit: usize,
    },
    #[error("the reference shape has non-finite coordinates")]
    NonFinite,
    #[error("the mesh covers no pixel of the reference frame")]
    Empty,
}

/// One pixel of the frame inside the mesh.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FramePixel {
    pub x: u16,
    pub y: u16,
    pub triangle: u32,
    pub weights: [f32; 3],
}

/// Pixels of `S0` at one scale; `shape` is `S0` in frame pixel coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceFrame {
    pub width: usize,
    pub height: usize,
    /// Pixels per unit of the normalized frame.
    pub scale: f32,
    pub shape: Vec<Vec2>,
    pub pixels: Vec<FramePixel>,
}

/// A frame never holds more pixels than this (a hostile bundle cannot ask for more).
pub const MAX_FRAME_PIXELS: usize = 1 << 20;
/// Empty border around the shape, in frame pixels.
const MARGIN: f32 = 1.0;

impl ReferenceFrame {
    /// The frame of `normalized` (a shape in the normalized frame) at `scale` pixels per
    /// normalized unit.
    pub fn new(normalized: &[Vec2], mesh: &Mesh, scale: f32) -> Result<Self, FrameError> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(FrameError::BadScale(scale));
        }
        if normalized.iter().any(|p| !p.is_finite()) {
            return Err(FrameError::NonFinite);
        }
        let lo = normalized
            .iter()
            .fold(Vec2::splat(f32::MAX), |m, p| m.min(*p));
        let hi = normalized
            .iter()
            .fold(Vec2::splat(f32::MIN), |m, p| m.max(*p));
        let size = (hi - lo) * scale + Vec2::splat(2.0 * MARGIN + 1.0);
        let (width, height) = (size.x.ceil() as usize, size.y.ceil() as usize);
        if !(size.x.is_finite() && size.y.is_finite())
            || width.saturating_mul(height) > MAX_FRAME_PIXELS
            || width > u16::MAX as usize
            || height > u16::MAX as usize
        {
            return Err(FrameError::TooLarge {
                width,
                height,
                limit: MAX_FRAME_PIXELS,
            });
        }
        let shape: Vec<Vec2> = normalized
            .iter()
            .map(|p| (*p - lo) * scale + Vec2::splat(MARGIN))
            .collect();
        // Each pixel belongs to the first triangle that covers it.
        let mut owner = vec![u32::MAX; width * height];
        let mut weights = vec![[0.0f32; 3]; width * height];
        for t in 0..mesh.triangles.len() {
            rasterize(mesh.corners(t, &shape), width, height, |x, y, w| {
                let i = y * width + x;
                if owner[i] == u32::MAX {
                    owner[i] = t as u32;
                    weights[i] = w;
                }
            });
        }
        let pixels: Vec<FramePixel> = (0..width * height)
            .filter(|&i| owner[i] != u32::MAX)
            .map(|i| FramePixel {
                x: (i % width) as u16,
                y: (i / width) as u16,
                triangle: owner[i],
                weights: weights[i],
            })
            .collect();
        if pixels.is_empty() {
            return Err(FrameError::Empty);
        }
        Ok(ReferenceFrame {
            width,
            height,
            scale,
            shape,
            pixels,
        })
    }

    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Where frame pixel `px` lands on `shape` (a shape of the same mesh).
    #[inline]
    pub fn locate(&self, px: &FramePixel, mesh: &Mesh, shape: &[Vec2]) -> Vec2 {
        let [a, b, c] = mesh.corners(px.triangle as usize, shape);
        a * px.weights[0] + b * px.weights[1] + c * px.weights[2]
    }

    /// The texture `I(W(x; p))` for `x` in the frame: `image` sampled at the points of
    /// `shape` (in image pixels), `image.channels` values per frame pixel, interleaved.
    pub fn sample(&self, image: &ImageView, shape: &[Vec2], mesh: &Mesh, out: &mut [f32]) {
        let ch = image.channels();
        for (px, o) in self.pixels.iter().zip(out.chunks_exact_mut(ch)) {
            let p = self.locate(px, mesh, shape);
            image.sample(p.x, p.y, o);
        }
    }

    /// As [`ReferenceFrame::sample`], from the pyramid octave that matches the size of
    /// `shape` to the frame, so that a large face is not aliased.
    pub fn sample_pyramid(&self, pyramid: &Pyramid, shape: &[Vec2], mesh: &Mesh, out: &mut [f32]) {
        let ratio = (centroid_size(shape) / centroid_size(&self.shape)) as f32;
        let (view, f) = pyramid.octave_for(ratio);
        // Octave o holds pixel (x, y) of the original at ((x + 0.5)·f − 0.5, …).
        let scaled: Vec<Vec2> = shape
            .iter()
            .map(|p| (*p + Vec2::splat(0.5)) * f - Vec2::splat(0.5))
            .collect();
        self.sample(&view, &scaled, mesh, out);
    }

    /// A dense image of a texture (`channels` values per frame pixel, on the scale of
    /// 0..=255): pixels outside the mesh take the value of their nearest inside neighbours
    /// so that bilinear sampling near the mesh border does not bleed black.
    pub fn texture_image(&self, texture: &[f32], channels: usize) -> OwnedImage {
        let (w, h) = (self.width, self.height);
        let mut img = OwnedImage::new(w, h, channels);
        let mut filled = vec![false; w * h];
        for (px, v) in self.pixels.iter().zip(texture.chunks_exact(channels)) {
            let i = px.y as usize * w + px.x as usize;
            for (o, x) in img.data_mut()[i * channels..(i + 1) * channels]
                .iter_mut()
                .zip(v)
            {
                *o = x.round().clamp(0.0, 255.0) as u8;
            }
            filled[i] = true;
        }
        // Three rings of dilation: enough for bilinear sampling at the border.
        let mut sum = vec![0u32; channels];
        for _ in 0..3 {
            let before = filled.clone();
            for i in (0..w * h).filter(|&i| !before[i]) {
                let (x, y) = (i % w, i / w);
                sum.iter_mut().for_each(|s| *s = 0);
                let mut n = 0u32;
                let neighbours = [
                    (x > 0).then(|| i - 1),
                    (x + 1 < w).then(|| i + 1),
                    (y > 0).then(|| i - w),
                    (y + 1 < h).then(|| i + w),
                ];
                for j in neighbours.into_iter().flatten().filter(|&j| before[j]) {
                    n += 1;
                    for (s, v) in sum
                        .iter_mut()
                        .zip(&img.data()[j * channels..(j + 1) * channels])
                    {
                        *s += *v as u32;
                    }
                }
                if n > 0 {
                    for (o, s) in img.data_mut()[i * channels..(i + 1) * channels]
                        .iter_mut()
                        .zip(&sum)
                    {
                        *o = ((s + n / 2).checked_div(n).unwrap_or(0)) as u8;
                    }
                    filled[i] = true;
                }
            }
        }
        img
    }
}
