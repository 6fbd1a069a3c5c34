//! How each raw format lays out its samples: the planes the compositor warps (at their
//! subsampling), where the tracker reads luma, and the overlay's colours.

use gst_video::VideoFormat;

use crate::engine::texture::ColourMap;
use crate::engine::warp::Plane;

/// What a sample holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sample {
    R,
    G,
    B,
    A,
    Y,
    U,
    V,
}

/// One warpable view of a frame plane.
#[derive(Clone, Copy, Debug)]
pub struct PlaneLayout {
    pub plane: u32,
    pub pixel_stride: usize,
    pub samples: &'static [(usize, Sample)],
    pub log2_sub: (u32, u32),
}

/// Where the tracker finds luma.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Luma {
    /// Plane 0, one byte per pixel every `pixel_stride` bytes from its start.
    Direct { pixel_stride: usize },
    /// Computed from RGB samples at these offsets (R, G, B) of a `pixel_stride` pixel.
    FromRgb {
        pixel_stride: usize,
        rgb: [usize; 3],
    },
    /// Copied from plane 0 at `offset` inside each `pixel_stride` pixel.
    Copy { pixel_stride: usize, offset: usize },
}

/// The formats the element takes, natively.
pub const FORMATS: [VideoFormat; 17] = [
    VideoFormat::Rgbx,
    VideoFormat::Bgrx,
    VideoFormat::Xrgb,
    VideoFormat::Xbgr,
    VideoFormat::Rgba,
    VideoFormat::Bgra,
    VideoFormat::Argb,
    VideoFormat::Abgr,
    VideoFormat::Rgb,
    VideoFormat::Bgr,
    VideoFormat::I420,
    VideoFormat::Yv12,
    VideoFormat::Nv12,
    VideoFormat::Nv21,
    VideoFormat::Yuy2,
    VideoFormat::Uyvy,
    VideoFormat::Gray8,
];

use Sample::*;

const fn packed(pixel_stride: usize, samples: &'static [(usize, Sample)]) -> PlaneLayout {
    PlaneLayout {
        plane: 0,
        pixel_stride,
        samples,
        log2_sub: (0, 0),
    }
}

const fn planar(
    plane: u32,
    pixel_stride: usize,
    samples: &'static [(usize, Sample)],
    sub: u32,
) -> PlaneLayout {
    PlaneLayout {
        plane,
        pixel_stride,
        samples,
        log2_sub: (sub, sub),
    }
}

/// The warpable views and the luma source of `format`; `None` for formats the element
/// does not take.
pub fn layout(format: VideoFormat) -> Option<(&'static [PlaneLayout], Luma)> {
    const fn rgb4(r: usize, g: usize, b: usize, a: usize) -> [(usize, Sample); 4] {
        let mut s = [(0, R); 4];
        s[r] = (r, R);
        s[g] = (g, G);
        s[b] = (b, B);
        s[a] = (a, A);
        s
    }
    // With alpha, all four samples are warped; the padding byte of the x formats is not.
    static RGBA: [PlaneLayout; 1] = [packed(4, &rgb4(0, 1, 2, 3))];
    static BGRA: [PlaneLayout; 1] = [packed(4, &rgb4(2, 1, 0, 3))];
    static ARGB: [PlaneLayout; 1] = [packed(4, &rgb4(1, 2, 3, 0))];
    static ABGR: [PlaneLayout; 1] = [packed(4, &rgb4(3, 2, 1, 0))];
    static RGBX: [PlaneLayout; 1] = [packed(4, &[(0, R), (1, G), (2, B)])];
    static BGRX: [PlaneLayout; 1] = [packed(4, &[(0, B), (1, G), (2, R)])];
    static XRGB: [PlaneLayout; 1] = [packed(4, &[(1, R), (2, G), (3, B)])];
    static XBGR: [PlaneLayout; 1] = [packed(4, &[(1, B), (2, G), (3, R)])];
    static RGB: [PlaneLayout; 1] = [packed(3, &[(0, R), (1, G), (2, B)])];
    static BGR: [PlaneLayout; 1] = [packed(3, &[(0, B), (1, G), (2, R)])];
    static I420: [PlaneLayout; 3] = [
        planar(0, 1, &[(0, Y)], 0),
        planar(1, 1, &[(0, U)], 1),
        planar(2, 1, &[(0, V)], 1),
    ];
    static YV12: [PlaneLayout; 3] = [
        planar(0, 1, &[(0, Y)], 0),
        planar(1, 1, &[(0, V)], 1),
        planar(2, 1, &[(0, U)], 1),
    ];
    static NV12: [PlaneLayout; 2] = [
        planar(0, 1, &[(0, Y)], 0),
        planar(1, 2, &[(0, U), (1, V)], 1),
    ];
    static NV21: [PlaneLayout; 2] = [
        planar(0, 1, &[(0, Y)], 0),
        planar(1, 2, &[(0, V), (1, U)], 1),
    ];
    static YUY2: [PlaneLayout; 2] = [
        packed(2, &[(0, Y)]),
        PlaneLayout {
            plane: 0,
            pixel_stride: 4,
            samples: &[(1, U), (3, V)],
            log2_sub: (1, 0),
        },
    ];
    static UYVY: [PlaneLayout; 2] = [
        packed(2, &[(1, Y)]),
        PlaneLayout {
            plane: 0,
            pixel_stride: 4,
            samples: &[(0, U), (2, V)],
            log2_sub: (1, 0),
        },
    ];
    static GRAY8: [PlaneLayout; 1] = [packed(1, &[(0, Y)])];
    let direct1 = Luma::Direct { pixel_stride: 1 };
    let rgb = |ps: usize, r: usize, g: usize, b: usize| Luma::FromRgb {
        pixel_stride: ps,
        rgb: [r, g, b],
    };
    Some(match format {
        VideoFormat::Rgbx => (&RGBX[..], rgb(4, 0, 1, 2)),
        VideoFormat::Rgba => (&RGBA[..], rgb(4, 0, 1, 2)),
        VideoFormat::Bgrx => (&BGRX[..], rgb(4, 2, 1, 0)),
        VideoFormat::Bgra => (&BGRA[..], rgb(4, 2, 1, 0)),
        VideoFormat::Xrgb => (&XRGB[..], rgb(4, 1, 2, 3)),
        VideoFormat::Argb => (&ARGB[..], rgb(4, 1, 2, 3)),
        VideoFormat::Xbgr => (&XBGR[..], rgb(4, 3, 2, 1)),
        VideoFormat::Abgr => (&ABGR[..], rgb(4, 3, 2, 1)),
        VideoFormat::Rgb => (&RGB[..], rgb(3, 0, 1, 2)),
        VideoFormat::Bgr => (&BGR[..], rgb(3, 2, 1, 0)),
        VideoFormat::I420 => (&I420[..], direct1),
        VideoFormat::Yv12 => (&YV12[..], direct1),
        VideoFormat::Nv12 => (&NV12[..], direct1),
        VideoFormat::Nv21 => (&NV21[..], direct1),
        VideoFormat::Yuy2 => (&YUY2[..], Luma::Direct { pixel_stride: 2 }),
        VideoFormat::Uyvy => (
            &UYVY[..],
            Luma::Copy {
                pixel_stride: 2,
                offset: 1,
            },
        ),
        VideoFormat::Gray8 => (&GRAY8[..], direct1),
        _ => return None,
    })
}

/// A [`Plane`] over `data` (one plane of a `width × height` frame, rows `stride` apart).
pub fn plane<'a>(
    layout: &PlaneLayout,
    data: &'a mut [u8],
    width: usize,
    height: usize,
    stride: usize,
) -> Plane<'a> {
    let mut offsets = [0usize; 4];
    for (o, (off, _)) in offsets.iter_mut().zip(layout.samples) {
        *o = *off;
    }
    let (sx, sy) = layout.log2_sub;
    Plane {
        data,
        width: width.div_ceil(1 << sx),
        height: height.div_ceil(1 << sy),
        stride,
        pixel_stride: layout.pixel_stride,
        offsets,
        channels: layout.samples.len(),
        log2_sub: layout.log2_sub,
    }
}

/// What `layout`'s samples hold, as the linear maps from an sRGB colour that the
/// engine's texture drawing takes (BT.601 limited range for YUV; alpha holds none).
pub fn colour_map(layout: &PlaneLayout) -> ColourMap {
    let mut map = ColourMap::default();
    for (m, (_, s)) in map.channels.iter_mut().zip(layout.samples) {
        *m = match s {
            R => Some([0.0, 1.0, 0.0, 0.0]),
            G => Some([0.0, 0.0, 1.0, 0.0]),
            B => Some([0.0, 0.0, 0.0, 1.0]),
            A => None,
            Y => Some([16.0, 65.481 / 255.0, 128.553 / 255.0, 24.966 / 255.0]),
            U => Some([128.0, -37.797 / 255.0, -74.203 / 255.0, 112.0 / 255.0]),
            V => Some([128.0, 112.0 / 255.0, -93.786 / 255.0, -18.214 / 255.0]),
        };
    }
    map
}

/// The sample values of an sRGB colour in `layout`'s samples ([`colour_map`]; alpha
/// opaque).
pub fn colour(layout: &PlaneLayout, rgb: [u8; 3]) -> [u8; 4] {
    let [r, g, b] = rgb.map(|v| v as f32);
    let mut out = [255u8; 4];
    for (o, m) in out.iter_mut().zip(colour_map(layout).channels) {
        if let Some(c) = m {
            *o = (c[0] + c[1] * r + c[2] * g + c[3] * b)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// Luma of an RGB pixel (BT.601 weights, full range).
#[inline]
pub fn grey(r: u8, g: u8, b: u8) -> u8 {
    ((77 * r as u32 + 150 * g as u32 + 29 * b as u32 + 128) >> 8) as u8
}

/// One row of grey levels ([`grey`]) from `pixel_stride`-byte RGB pixels with red,
/// green and blue at byte offsets `rgb`: where the machine has AVX2, four-byte pixels
/// sixteen at a time ([`grey_row4_avx2`]); else, and for the rest, the formats' layouts
/// compiled each with their offsets, so that the loop vectorizes.
pub fn grey_row(src: &[u8], out: &mut [u8], pixel_stride: usize, rgb: [usize; 3]) {
    #[cfg(target_arch = "x86_64")]
    if crate::engine::cpu::avx2() {
        // SAFETY: AVX2 is present (`cpu::avx2` asks the CPU).
        return unsafe { grey_row_avx2(src, out, pixel_stride, rgb) };
    }
    grey_row_layouts(src, out, pixel_stride, rgb);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn grey_row_avx2(src: &[u8], out: &mut [u8], pixel_stride: usize, rgb: [usize; 3]) {
    let [r, g, b] = rgb;
    if pixel_stride == 4 && r.max(g).max(b) < 4 && r != g && g != b && r != b {
        // SAFETY: compiled for AVX2.
        let done = unsafe { grey_row4_avx2(src, out, rgb) };
        grey_row_layouts(&src[done * 4..], &mut out[done..], pixel_stride, rgb);
        return;
    }
    grey_row_layouts(src, out, pixel_stride, rgb);
}

/// Sixteen four-byte pixels at a time: each pixel's bytes widened to 16 bits and
/// multiplied by its layout's weights (77, 150, 29 at the red, green and blue offsets,
/// 0 at the fourth), the pairs summed, rounded and narrowed: [`grey`]'s integers.
/// Returns how many pixels it wrote (a multiple of sixteen; the caller does the rest).
///
/// # Safety
/// AVX2 must be present and the caller compiled for it.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn grey_row4_avx2(src: &[u8], out: &mut [u8], rgb: [usize; 3]) -> usize {
    use std::arch::x86_64::*;
    let n = (src.len() / 4).min(out.len()) / 16 * 16;
    let mut w = [0i16; 4];
    for (&o, weight) in rgb.iter().zip([77, 150, 29]) {
        w[o] = weight;
    }
    unsafe {
        let weights = _mm256_setr_epi16(
            w[0], w[1], w[2], w[3], w[0], w[1], w[2], w[3], w[0], w[1], w[2], w[3], w[0], w[1],
            w[2], w[3],
        );
        let zero = _mm256_setzero_si256();
        let half = _mm256_set1_epi32(128);
        for i in (0..n).step_by(16) {
            let a = _mm256_loadu_si256(src.as_ptr().add(i * 4) as *const __m256i);
            let b = _mm256_loadu_si256(src.as_ptr().add(i * 4 + 32) as *const __m256i);
            let (a, b) = (grey8(a, weights, zero, half), grey8(b, weights, zero, half));
            // 16-bit: pixels 0–3, 8–11 | 4–7, 12–15; the quarters reordered, then bytes.
            let words = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi32(a, b));
            let bytes = _mm256_packus_epi16(words, words);
            let bytes = _mm256_permute4x64_epi64::<0b00_00_10_00>(bytes);
            _mm_storeu_si128(
                out.as_mut_ptr().add(i) as *mut __m128i,
                _mm256_castsi256_si128(bytes),
            );
        }
    }
    n
}

/// Eight pixels' grey levels, one a 32-bit lane, in pixel order (the unpacks take
/// pixels 0, 1 | 4, 5 and 2, 3 | 6, 7; the horizontal add puts them back).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn grey8(
    v: std::arch::x86_64::__m256i,
    weights: std::arch::x86_64::__m256i,
    zero: std::arch::x86_64::__m256i,
    half: std::arch::x86_64::__m256i,
) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    unsafe {
        let lo = _mm256_madd_epi16(_mm256_unpacklo_epi8(v, zero), weights);
        let hi = _mm256_madd_epi16(_mm256_unpackhi_epi8(v, zero), weights);
        _mm256_srli_epi32::<8>(_mm256_add_epi32(_mm256_hadd_epi32(lo, hi), half))
    }
}

#[inline(always)]
fn grey_row_layouts(src: &[u8], out: &mut [u8], pixel_stride: usize, rgb: [usize; 3]) {
    match (pixel_stride, rgb) {
        (4, [0, 1, 2]) => grey_row_of::<4, 0, 1, 2>(src, out),
        (4, [2, 1, 0]) => grey_row_of::<4, 2, 1, 0>(src, out),
        (4, [1, 2, 3]) => grey_row_of::<4, 1, 2, 3>(src, out),
        (4, [3, 2, 1]) => grey_row_of::<4, 3, 2, 1>(src, out),
        (3, [0, 1, 2]) => grey_row_of::<3, 0, 1, 2>(src, out),
        (3, [2, 1, 0]) => grey_row_of::<3, 2, 1, 0>(src, out),
        (ps, [r, g, b]) => {
            for (o, p) in out.iter_mut().zip(src.chunks_exact(ps.max(1))) {
                *o = grey(p[r], p[g], p[b]);
            }
        }
    }
}

#[inline(always)]
fn grey_row_of<const PS: usize, const R: usize, const G: usize, const B: usize>(
    src: &[u8],
    out: &mut [u8],
) {
    for (o, p) in out.iter_mut().zip(src.chunks_exact(PS)) {
        *o = grey(p[R], p[G], p[B]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every layout's row conversion gives each pixel's [`grey`].
    #[test]
    fn grey_rows_match_each_pixels_grey() {
        eprintln!("grey rows: {}", crate::engine::cpu::loops());
        let src: Vec<u8> = (0..4 * 77).map(|i| (i * 89 % 256) as u8).collect();
        for (ps, rgb) in [
            (4, [0, 1, 2]),
            (4, [2, 1, 0]),
            (4, [1, 2, 3]),
            (4, [3, 2, 1]),
            (3, [0, 1, 2]),
            (3, [2, 1, 0]),
            (4, [0, 2, 1]),
        ] {
            let n = src.len() / ps;
            let mut out = vec![0u8; n];
            grey_row(&src[..n * ps], &mut out, ps, rgb);
            for (x, &o) in out.iter().enumerate() {
                let p = &src[x * ps..];
                assert_eq!(
                    o,
                    grey(p[rgb[0]], p[rgb[1]], p[rgb[2]]),
                    "{ps} {rgb:?} pixel {x}"
                );
            }
        }
    }
}
