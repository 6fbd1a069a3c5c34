//! Warping an image into a reference frame, `I(W(x; p))` for every frame pixel `x` (the
//! fitter's per-iteration warp, Matthews & Baker's step 1): the frame's pixels grouped by
//! triangle, so that each triangle's pixels are sampled with one affine map,
//! `a + (b − a)·w₁ + (c − a)·w₂` for the pixel's barycentric weights and the triangle's
//! corners `a, b, c` on the current shape. A portable loop, and on x86-64 with AVX2 the
//! same arithmetic on eight pixels at once, with the same values out.

use glam::Vec2;

use super::frame::ReferenceFrame;
use crate::engine::image::ImageView;

/// A reference frame's pixels in triangle order.
#[derive(Clone, Debug)]
pub struct TriangleRuns {
    /// Per triangle with pixels: the triangle, and its pixels' range in this order.
    runs: Vec<(u32, u32, u32)>,
    /// The barycentric weights of the second and third corner, per pixel in this order.
    w1: Vec<f32>,
    w2: Vec<f32>,
}

impl TriangleRuns {
    /// The frame's pixels grouped by triangle, and the order: `order[k]` is the frame
    /// pixel at position `k`. Every per-pixel vector that meets the samples (template,
    /// steepest-descent images, bases) has to be put in this order.
    pub fn new(frame: &ReferenceFrame) -> (TriangleRuns, Vec<usize>) {
        let mut order: Vec<usize> = (0..frame.pixels.len()).collect();
        order.sort_by_key(|&i| frame.pixels[i].triangle);
        let mut runs: Vec<(u32, u32, u32)> = Vec::new();
        for (k, &i) in order.iter().enumerate() {
            let t = frame.pixels[i].triangle;
            match runs.last_mut() {
                Some((last, _, end)) if *last == t => *end = k as u32 + 1,
                _ => runs.push((t, k as u32, k as u32 + 1)),
            }
        }
        let w1 = order.iter().map(|&i| frame.pixels[i].weights[1]).collect();
        let w2 = order.iter().map(|&i| frame.pixels[i].weights[2]).collect();
        (TriangleRuns { runs, w1, w2 }, order)
    }

    pub fn len(&self) -> usize {
        self.w1.len()
    }

    /// Writes to `out[k]` (in this order) channel 0 of `view` sampled bilinearly at pixel
    /// `k`'s point on its triangle's `corners` (image pixels of `view`), clamped to the
    /// border, scaled by `gain`.
    pub fn sample_into(&self, view: &ImageView, corners: &[[Vec2; 3]], gain: f32, out: &mut [f32]) {
        let out = &mut out[..self.len()];
        #[cfg(target_arch = "x86_64")]
        let vector = view.width() >= 2 && view.height() >= 2 && crate::engine::cpu::avx2();
        for &(t, start, end) in &self.runs {
            let r = start as usize..end as usize;
            let run = Run::new(
                corners[t as usize],
                &self.w1[r.clone()],
                &self.w2[r.clone()],
            );
            #[cfg(target_arch = "x86_64")]
            if vector {
                // SAFETY: AVX2 is present; the view is at least 2 × 2.
                unsafe { avx2::sample_run(view, &run, gain, &mut out[r]) };
                continue;
            }
            sample_run(view, &run, gain, &mut out[r]);
        }
    }
}

/// One triangle's pixels: the first corner, the two edges from it, the weights.
struct Run<'a> {
    a: Vec2,
    e1: Vec2,
    e2: Vec2,
    w1: &'a [f32],
    w2: &'a [f32],
}

impl<'a> Run<'a> {
    fn new([a, b, c]: [Vec2; 3], w1: &'a [f32], w2: &'a [f32]) -> Run<'a> {
        Run {
            a,
            e1: b - a,
            e2: c - a,
            w1,
            w2,
        }
    }

    /// Pixel `k`'s point, `(a + e₁w₁) + e₂w₂` per coordinate (the vector loop's order).
    #[inline(always)]
    fn point(&self, k: usize) -> (f32, f32) {
        let (w1, w2) = (self.w1[k], self.w2[k]);
        (
            (self.a.x + self.e1.x * w1) + self.e2.x * w2,
            (self.a.y + self.e1.y * w1) + self.e2.y * w2,
        )
    }
}

/// The portable loop.
fn sample_run(view: &ImageView, run: &Run, gain: f32, out: &mut [f32]) {
    if view.width() < 2 || view.height() < 2 {
        for (k, o) in out.iter_mut().enumerate() {
            let (x, y) = run.point(k);
            *o = view.sample1(x, y) * gain;
        }
        return;
    }
    let data = view.bytes();
    let (ch, stride) = (view.channels(), view.stride());
    let (maxx, maxy) = ((view.width() - 1) as f32, (view.height() - 1) as f32);
    let (lastx, lasty) = (view.width() - 2, view.height() - 2);
    for (k, o) in out.iter_mut().enumerate() {
        let (x, y) = run.point(k);
        // `max` then `min` maps NaN to 0. The left neighbour column stops one short of
        // the border, where the weight of the right one becomes 1: the same value as
        // clamping both to the border.
        let x = x.max(0.0).min(maxx);
        let y = y.max(0.0).min(maxy);
        let (x0, y0) = ((x as usize).min(lastx), (y as usize).min(lasty));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let i = y0 * stride + x0 * ch;
        let p00 = data[i] as f32;
        let p10 = data[i + ch] as f32;
        let p01 = data[i + stride] as f32;
        let p11 = data[i + stride + ch] as f32;
        let top = p00 + (p10 - p00) * fx;
        let bottom = p01 + (p11 - p01) * fx;
        *o = (top + (bottom - top) * fy) * gain;
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use std::arch::x86_64::*;

    use super::{ImageView, Run};

    /// Bilinear samples of channel 0 of a view at eight points, with the portable
    /// loop's arithmetic (the same values as [`ImageView::sample1`]).
    pub(crate) struct Bilinear8<'a> {
        data: &'a [u8],
        ch: usize,
        stride: usize,
        zero: __m256,
        max: (__m256, __m256),
        last: (__m256i, __m256i),
        steps: (__m256i, __m256i),
        byte: __m256i,
    }

    impl<'a> Bilinear8<'a> {
        /// # Safety
        /// AVX2 must be present and the caller compiled for it; the view must be at
        /// least 2 × 2.
        #[inline(always)]
        pub(crate) unsafe fn new(view: &ImageView<'a>) -> Bilinear8<'a> {
            let (ch, stride) = (view.channels(), view.stride());
            let (w, h) = (view.width(), view.height());
            unsafe {
                Bilinear8 {
                    data: view.bytes(),
                    ch,
                    stride,
                    zero: _mm256_setzero_ps(),
                    max: (
                        _mm256_set1_ps((w - 1) as f32),
                        _mm256_set1_ps((h - 1) as f32),
                    ),
                    last: (
                        _mm256_set1_epi32((w - 2) as i32),
                        _mm256_set1_epi32((h - 2) as i32),
                    ),
                    steps: (
                        _mm256_set1_epi32(stride as i32),
                        _mm256_set1_epi32(ch as i32),
                    ),
                    byte: _mm256_set1_epi32(0xff),
                }
            }
        }

        /// The samples at the points (`x`, `y`), clamped to the border (NaN reads the
        /// border's pixel 0, as `f32::max` makes it).
        ///
        /// # Safety
        /// As [`Bilinear8::new`].
        #[inline(always)]
        pub(crate) unsafe fn sample(&self, x: __m256, y: __m256) -> __m256 {
            let (data, ch, stride) = (self.data, self.ch, self.stride);
            unsafe {
                // max(v, 0) returns 0 for NaN, as the portable loop's `f32::max`.
                let x = _mm256_min_ps(_mm256_max_ps(x, self.zero), self.max.0);
                let y = _mm256_min_ps(_mm256_max_ps(y, self.zero), self.max.1);
                // The left neighbour column stops one short of the border, where the
                // weight of the right one becomes 1: the value of clamping both.
                let x0 = _mm256_min_epi32(_mm256_cvttps_epi32(x), self.last.0);
                let y0 = _mm256_min_epi32(_mm256_cvttps_epi32(y), self.last.1);
                let fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
                let fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
                let i = _mm256_add_epi32(
                    _mm256_mullo_epi32(y0, self.steps.0),
                    _mm256_mullo_epi32(x0, self.steps.1),
                );
                let mut at = [0i32; 8];
                _mm256_storeu_si256(at.as_mut_ptr() as *mut __m256i, i);
                // The four neighbours, two bytes a row (x0 + 1 and y0 + 1 stay inside).
                let (mut top, mut bottom) = ([0i32; 8], [0i32; 8]);
                for l in 0..8 {
                    let i = at[l] as usize;
                    top[l] =
                        *data.get_unchecked(i) as i32 | (*data.get_unchecked(i + ch) as i32) << 8;
                    bottom[l] = *data.get_unchecked(i + stride) as i32
                        | (*data.get_unchecked(i + stride + ch) as i32) << 8;
                }
                let t = _mm256_loadu_si256(top.as_ptr() as *const __m256i);
                let b = _mm256_loadu_si256(bottom.as_ptr() as *const __m256i);
                let p00 = _mm256_cvtepi32_ps(_mm256_and_si256(t, self.byte));
                let p10 = _mm256_cvtepi32_ps(_mm256_srli_epi32::<8>(t));
                let p01 = _mm256_cvtepi32_ps(_mm256_and_si256(b, self.byte));
                let p11 = _mm256_cvtepi32_ps(_mm256_srli_epi32::<8>(b));
                let top = _mm256_add_ps(p00, _mm256_mul_ps(_mm256_sub_ps(p10, p00), fx));
                let bottom = _mm256_add_ps(p01, _mm256_mul_ps(_mm256_sub_ps(p11, p01), fx));
                _mm256_add_ps(top, _mm256_mul_ps(_mm256_sub_ps(bottom, top), fy))
            }
        }
    }

    /// The run eight pixels at a time with the portable loop's arithmetic.
    ///
    /// # Safety
    /// AVX2 must be present; the view must be at least 2 × 2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn sample_run(view: &ImageView, run: &Run, gain: f32, out: &mut [f32]) {
        let n = out.len();
        unsafe {
            let sampler = Bilinear8::new(view);
            let (ax, ay) = (_mm256_set1_ps(run.a.x), _mm256_set1_ps(run.a.y));
            let (e1x, e1y) = (_mm256_set1_ps(run.e1.x), _mm256_set1_ps(run.e1.y));
            let (e2x, e2y) = (_mm256_set1_ps(run.e2.x), _mm256_set1_ps(run.e2.y));
            let vgain = _mm256_set1_ps(gain);
            for k in (0..n).step_by(8) {
                // The last group (fewer than eight) repeats its last pixel's weights.
                let (w1, w2) = if k + 8 <= n {
                    (
                        _mm256_loadu_ps(run.w1[k..k + 8].as_ptr()),
                        _mm256_loadu_ps(run.w2[k..k + 8].as_ptr()),
                    )
                } else {
                    let (mut a, mut b) = ([run.w1[n - 1]; 8], [run.w2[n - 1]; 8]);
                    a[..n - k].copy_from_slice(&run.w1[k..n]);
                    b[..n - k].copy_from_slice(&run.w2[k..n]);
                    (_mm256_loadu_ps(a.as_ptr()), _mm256_loadu_ps(b.as_ptr()))
                };
                let x = _mm256_add_ps(
                    _mm256_add_ps(ax, _mm256_mul_ps(e1x, w1)),
                    _mm256_mul_ps(e2x, w2),
                );
                let y = _mm256_add_ps(
                    _mm256_add_ps(ay, _mm256_mul_ps(e1y, w1)),
                    _mm256_mul_ps(e2y, w2),
                );
                let v = _mm256_mul_ps(sampler.sample(x, y), vgain);
                if k + 8 <= n {
                    _mm256_storeu_ps(out[k..k + 8].as_mut_ptr(), v);
                } else {
                    let mut last = [0.0f32; 8];
                    _mm256_storeu_ps(last.as_mut_ptr(), v);
                    out[k..n].copy_from_slice(&last[..n - k]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::image::OwnedImage;
    use crate::engine::mesh::Mesh;

    /// Both loops give the bilinear sample of the point the barycentric weights name, the
    /// vector loop (where the machine has it) the portable loop's values exactly, for
    /// shapes inside, across and outside the image, and non-finite ones.
    #[test]
    fn samples_match_the_barycentric_points_and_both_loops_agree() {
        eprintln!("triangle runs: {}", crate::engine::cpu::loops());
        let reference = vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.5, 1.0),
            Vec2::new(1.5, 1.0),
        ];
        let mesh = Mesh::delaunay(&reference).unwrap();
        let frame = ReferenceFrame::new(&reference, &mesh, 23.0).unwrap();
        let (runs, order) = TriangleRuns::new(&frame);
        assert_eq!(runs.len(), frame.len());
        for channels in [1, 2] {
            let mut img = OwnedImage::new(61, 47, channels);
            for (i, v) in img.data_mut().iter_mut().enumerate() {
                *v = (i.wrapping_mul(2654435761) >> 9) as u8;
            }
            let view = img.view();
            for shift in [
                Vec2::new(10.3, 7.7),
                Vec2::new(-20.0, 30.0),
                Vec2::new(45.0, -9.5),
                Vec2::splat(f32::NAN),
            ] {
                let shape: Vec<Vec2> = frame.shape.iter().map(|p| *p * 1.1 + shift).collect();
                let corners: Vec<[Vec2; 3]> = (0..mesh.triangles.len())
                    .map(|t| mesh.corners(t, &shape))
                    .collect();
                let mut fast = vec![0.0; runs.len()];
                runs.sample_into(&view, &corners, 0.5, &mut fast);
                let mut portable = vec![0.0; runs.len()];
                for &(t, start, end) in &runs.runs {
                    let r = start as usize..end as usize;
                    let run = Run::new(
                        corners[t as usize],
                        &runs.w1[r.clone()],
                        &runs.w2[r.clone()],
                    );
                    sample_run(&view, &run, 0.5, &mut portable[r]);
                }
                assert_eq!(fast, portable, "{channels} channel(s), shift {shift}");
                for (k, &i) in order.iter().enumerate() {
                    let p = frame.locate(&frame.pixels[i], &mesh, &shape);
                    let want = view.sample1(p.x, p.y) * 0.5;
                    assert!(
                        (fast[k] - want).abs() < 1e-2,
                        "pixel {i}: {} against {want}",
                        fast[k]
                    );
                }
            }
        }
    }
}
