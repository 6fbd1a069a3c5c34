//! The composition warp's resampling: shifted linear interpolation. Bilinear sampling
//! of the plane itself averages a pixel with its neighbours wherever a sample falls
//! between pixels, and the warped face comes out softer than the frame around it (a
//! quarter to a half of its fine detail lost, as `eval composition`'s sharpness
//! measures). Here the region copy the warp samples holds coefficients `c`, not pixels,
//! and each sample is the bilinear one of `c` at the point moved by [`SHIFT`] along both
//! axes; with
//!
//! `s[k] = (1 − τ) c[k] + τ c[k + 1]`, so `c[k] = (s[k] − τ c[k + 1]) / (1 − τ)`,
//!
//! a sample at a pixel is that pixel, and between pixels the face keeps its detail
//! (about as a cubic interpolation does), with the bilinear loops as they are and one
//! more pass over the region's bytes. The recursion's pole is `−τ / (1 − τ) ≈ −0.27`;
//! four terms of it ([`TAPS`]) are within half a percent, and reading only pixels to
//! the right and below keeps the rows above, which the in-place warp has already drawn,
//! out of the copy. Integer arithmetic throughout, so that every loop and thread split
//! gives the same bytes.

use super::Plane;

/// `τ = (3 − √3) / 6`: the shift with the smallest interpolation error for the linear
/// kernel; with it `τ (1 − τ) = 1/6`, and the interpolation's gain, averaged over where
/// a sample falls between pixels, is 1 at every frequency.
pub const SHIFT: f32 = 0.211_324_87;

/// `c[k] = Σ_t TAPS[t] · s[k + t] / 2⁶`: the recursion's first four terms
/// `(1 / (1 − τ)) · (−τ / (1 − τ))^t`, scaled so that they sum to exactly 2⁶ (a flat
/// area stays as it is), small enough that a row filtered along `x` holds 16-bit values.
const TAPS: [i16; 4] = [81, -22, 6, -1];
const BITS: u32 = 6;

/// Slots of [`Rows`]: a paired row needs five plane rows.
const SLOTS: usize = 8;
/// Bytes the vector loops filter at a time; a slot's length is a multiple of it.
pub const BLOCK: usize = 32;

/// The blocks ([`BLOCK`] bytes each, from the row's first pixel) of each plane row that
/// a copy needs, the rest of a row left as it was (a warp's samples lie in an oval, not
/// in its box): `coefficients[j]`, of plane row `first + j`'s coefficients;
/// `along_x[j]`, of its values filtered along `x` (what the coefficients of the rows
/// that read it need). Half-open `[from, to)`, none where `from` is not below `to`; a
/// row past a list needs none.
#[derive(Clone, Copy, Debug)]
pub struct Needed<'a> {
    pub first: usize,
    pub coefficients: &'a [[u32; 2]],
    pub along_x: &'a [[u32; 2]],
}

impl Needed<'_> {
    fn of(list: &[[u32; 2]], first: usize, y: usize) -> [usize; 2] {
        let [a, b] = y
            .checked_sub(first)
            .and_then(|j| list.get(j))
            .copied()
            .unwrap_or([0, 0]);
        if a >= b {
            return [0, 0];
        }
        [a as usize, b as usize]
    }
}

/// Rows of a plane filtered along `x` ([`Rows::filtered`] filters them along `y`), kept
/// for the next rows: each plane row is filtered along `x` once per copy.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    /// `SLOTS` rows of `len` values; plane row `y` in slot `y % SLOTS`.
    values: Vec<i16>,
    /// The plane row each slot holds.
    held: [usize; SLOTS],
    /// A slot's length, and the bytes of a row.
    len: usize,
    bytes: usize,
    /// Two rows filtered along `y`, and the plane row each holds (a paired copy row
    /// holds two, and each row goes into two copy rows).
    pair: [Vec<u8>; 2],
    pair_held: [usize; 2],
    /// Whether the AVX2 loops run (they lay the rows filtered along `x` out their own
    /// way, so both directions take them or neither).
    vector: bool,
}

impl Rows {
    /// Ready for rows of `pixels` pixels of `source`; keeps its buffers (no allocation
    /// once they have been that long, see [`Rows::reserve`]).
    pub fn start(&mut self, source: &Plane, pixels: usize) {
        self.bytes = pixels * source.pixel_stride;
        self.len = self.reserve(self.bytes);
        #[cfg(target_arch = "x86_64")]
        {
            self.vector = crate::engine::cpu::avx2() && source.pixel_stride <= avx2::PIXEL_STRIDE;
        }
        self.held = [usize::MAX; SLOTS];
        self.pair_held = [usize::MAX; 2];
    }

    /// Grows the buffers for rows of `bytes` bytes, with room for a face that comes
    /// nearer; returns a slot's length.
    pub fn reserve(&mut self, bytes: usize) -> usize {
        let len = bytes.next_multiple_of(BLOCK);
        grow(&mut self.values, SLOTS * len);
        for row in &mut self.pair {
            grow(row, len);
        }
        len
    }

    /// Writes into `out` (up to the `pixels` pixels [`Rows::start`] was given) the
    /// coefficients of plane row `y` from column `x0` on: the filter along `x`, then
    /// along `y`, over the plane's pixels (its last row and column repeated beyond its
    /// edge); with `needed`, only the blocks it names. One `x0` and one `needed`
    /// between two starts.
    pub fn filtered(
        &mut self,
        source: &Plane,
        x0: usize,
        y: usize,
        needed: Option<&Needed>,
        out: &mut [u8],
    ) {
        let whole = [0, self.len / BLOCK];
        let rows: [usize; 4] = std::array::from_fn(|t| (y + t).min(source.height - 1));
        for &r in &rows {
            let blocks = needed.map_or(whole, |n| Needed::of(n.along_x, n.first, r));
            self.along_x(source, x0, r, blocks);
        }
        let [from, to] = needed.map_or(whole, |n| Needed::of(n.coefficients, n.first, y));
        let (len, slot_len) = (self.bytes.min(out.len()), self.len);
        let (start, end) = ((from * BLOCK).min(len), (to * BLOCK).min(len));
        if start >= end {
            return;
        }
        let rows = rows.map(|r| &self.values[r % SLOTS * slot_len..][start..slot_len]);
        #[cfg(target_arch = "x86_64")]
        if self.vector {
            // SAFETY: the CPU has AVX2 (`start` checked).
            unsafe { avx2::along_y(rows, &mut out[start..end]) };
            return;
        }
        along_y(rows, &mut out[start..end]);
    }

    /// The coefficients of plane rows `upper` and `lower`, as [`Rows::filtered`] gives
    /// them: a paired copy row's two rows (the lower one is the next copy row's upper
    /// one, and is not filtered again).
    pub fn pair(
        &mut self,
        source: &Plane,
        x0: usize,
        (upper, lower): (usize, usize),
        needed: Option<&Needed>,
    ) -> (&[u8], &[u8]) {
        let u = self.held_pair(source, x0, upper, usize::MAX, needed);
        let l = self.held_pair(source, x0, lower, upper, needed);
        (&self.pair[u][..self.bytes], &self.pair[l][..self.bytes])
    }

    /// Which of the pair's rows holds plane row `y`, filtered into the one that does not
    /// hold `keep` where neither does.
    fn held_pair(
        &mut self,
        source: &Plane,
        x0: usize,
        y: usize,
        keep: usize,
        needed: Option<&Needed>,
    ) -> usize {
        if let Some(i) = self.pair_held.iter().position(|&r| r == y) {
            return i;
        }
        let i = usize::from(self.pair_held[0] == keep);
        let mut row = std::mem::take(&mut self.pair[i]);
        self.filtered(source, x0, y, needed, &mut row);
        self.pair[i] = row;
        self.pair_held[i] = y;
        i
    }

    /// Plane row `y` filtered along `x` into its slot (the blocks `[from, to)`), unless
    /// it is there.
    fn along_x(&mut self, source: &Plane, x0: usize, y: usize, [from, to]: [usize; 2]) {
        let slot = y % SLOTS;
        if self.held[slot] == y {
            return;
        }
        self.held[slot] = y;
        let (start, end) = ((from * BLOCK).min(self.len), (to * BLOCK).min(self.len));
        if start >= end {
            return;
        }
        let out = &mut self.values[slot * self.len..][start..end];
        #[cfg(target_arch = "x86_64")]
        if self.vector {
            // SAFETY: the CPU has AVX2 (`start` checked).
            unsafe { avx2::along_x(source, x0, start, y, out) };
            return;
        }
        along_x(source, x0, start, y, out);
    }
}

/// Plane row `y` of `source` from byte `start` of the row's bytes from column `x0` on,
/// filtered along `x`, into `out`.
#[inline(always)]
fn along_x(source: &Plane, x0: usize, start: usize, y: usize, out: &mut [i16]) {
    let ps = source.pixel_stride;
    let line = &source.data[y * source.stride..][..source.width * ps];
    // The pixels whose taps all lie inside the row, a tap at a time over the row (the
    // compiler vectorizes it); the last ones with the last pixel repeated.
    let inside = (source.width.saturating_sub(x0 + TAPS.len() - 1) * ps)
        .saturating_sub(start)
        .min(out.len());
    for (t, &w) in TAPS.iter().enumerate() {
        let taps = &line[((x0 + t) * ps + start).min(line.len())..];
        let out = &mut out[..inside];
        if t == 0 {
            for (o, &s) in out.iter_mut().zip(taps) {
                *o = w * s as i16;
            }
        } else {
            for (o, &s) in out.iter_mut().zip(taps) {
                *o += w * s as i16;
            }
        }
    }
    for (b, o) in out.iter_mut().enumerate().skip(inside) {
        let b = b + start;
        let (x, byte) = (x0 + b / ps, b % ps);
        *o = TAPS
            .iter()
            .enumerate()
            .map(|(t, &w)| w * line[(x + t).min(source.width - 1) * ps + byte] as i16)
            .sum();
    }
}

/// Bits below the grey level that the sum along `y` keeps: each tap's product `h · w`
/// (`h` a row's value along `x`, 2⁶ to a grey level) taken to 2⁵ to a grey level by a
/// rounded high multiply with `w · 2⁸` (16 bits: `(h · w · 2⁸ + 2¹⁴) >> 15`), four
/// roundings of 1/64 of a grey level at most; the sum fits 16 bits.
const SUM_BITS: u32 = BITS - 1;
const WIDE: u32 = 14 - BITS;
const WIDE_TAPS: [i16; 4] = [
    TAPS[0] << WIDE,
    TAPS[1] << WIDE,
    TAPS[2] << WIDE,
    TAPS[3] << WIDE,
];

/// One tap's rounded high multiply (see [`SUM_BITS`]).
#[inline(always)]
fn high(h: i16, w: i16) -> i16 {
    ((h as i32 * w as i32 + (1 << 14)) >> 15) as i16
}

/// Four rows filtered along `x` (plane rows `y` to `y + 3`), filtered along `y` into
/// `out`: the coefficients, rounded and clamped to bytes.
#[inline(always)]
fn along_y([a, b, c, d]: [&[i16]; 4], out: &mut [u8]) {
    let w = WIDE_TAPS;
    for ((((o, &a), &b), &c), &d) in out.iter_mut().zip(a).zip(b).zip(c).zip(d) {
        let v = high(a, w[0]) + high(b, w[1]) + high(c, w[2]) + high(d, w[3]);
        *o = ((v + (1 << (SUM_BITS - 1))) >> SUM_BITS).clamp(0, 255) as u8;
    }
}

/// [`along_x`] and [`along_y`] on 32 bytes at a time. A block of 32 bytes' values
/// filtered along `x` is kept as the byte multiply-add leaves it (bytes 0–7 and 16–23,
/// then 8–15 and 24–31), which the final pack puts back in order.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{BLOCK, Plane, SUM_BITS, TAPS, WIDE_TAPS};
    use std::arch::x86_64::*;

    /// The widest pixel [`along_x`] takes.
    pub const PIXEL_STRIDE: usize = 4;

    /// [`super::along_x`] into `out` (a multiple of [`BLOCK`] long, blocks laid out as
    /// the module says) from byte `from` (a multiple of [`BLOCK`]) of the row's bytes.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn along_x(source: &Plane, x0: usize, from: usize, y: usize, out: &mut [i16]) {
        let ps = source.pixel_stride;
        let line = &source.data[y * source.stride..][..source.width * ps];
        let start = x0 * ps + from;
        let pair = |a: i16, b: i16| (b as u8 as i16) << 8 | a as u8 as i16;
        let w01 = _mm256_set1_epi16(pair(TAPS[0], TAPS[1]));
        let w23 = _mm256_set1_epi16(pair(TAPS[2], TAPS[3]));
        for (k, out) in out.chunks_exact_mut(BLOCK).enumerate() {
            let b = k * BLOCK;
            // The block's bytes and their three taps to the right: read in place where
            // they lie inside the row, else from a copy with the last pixel repeated.
            let mut tail = [0u8; BLOCK + 3 * PIXEL_STRIDE];
            let at = if start + b + 3 * ps + BLOCK <= line.len() {
                line[start + b..].as_ptr()
            } else {
                for (i, t) in tail[..BLOCK + 3 * ps].iter_mut().enumerate() {
                    let (x, byte) = (x0 + (from + b + i) / ps, (from + b + i) % ps);
                    *t = line[x.min(source.width - 1) * ps + byte];
                }
                tail.as_ptr()
            };
            // SAFETY: `at` holds BLOCK + 3 ps bytes; `out` holds BLOCK values.
            unsafe {
                let load = |t: usize| _mm256_loadu_si256(at.add(t * ps) as *const __m256i);
                let (s0, s1, s2, s3) = (load(0), load(1), load(2), load(3));
                let lo = _mm256_add_epi16(
                    _mm256_maddubs_epi16(_mm256_unpacklo_epi8(s0, s1), w01),
                    _mm256_maddubs_epi16(_mm256_unpacklo_epi8(s2, s3), w23),
                );
                let hi = _mm256_add_epi16(
                    _mm256_maddubs_epi16(_mm256_unpackhi_epi8(s0, s1), w01),
                    _mm256_maddubs_epi16(_mm256_unpackhi_epi8(s2, s3), w23),
                );
                _mm256_storeu_si256(out.as_mut_ptr() as *mut __m256i, lo);
                _mm256_storeu_si256(out.as_mut_ptr().add(16) as *mut __m256i, hi);
            }
        }
    }

    /// [`super::along_y`] from rows that [`along_x`] filtered (each as long as `out`
    /// rounded up to [`BLOCK`]).
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn along_y(rows: [&[i16]; 4], out: &mut [u8]) {
        let w = WIDE_TAPS.map(|t| _mm256_set1_epi16(t));
        let round = _mm256_set1_epi16(1 << (SUM_BITS - 1));
        // Sixteen values of the four rows to sixteen 16-bit coefficients, as the
        // portable loop's `high` sums them.
        let sixteen = |o: usize| {
            // SAFETY: every row holds `o + 16` values.
            unsafe {
                let load = |r: &[i16]| _mm256_loadu_si256(r.as_ptr().add(o) as *const __m256i);
                let [a, b, c, d] = rows.map(load);
                let v = _mm256_add_epi16(
                    _mm256_add_epi16(_mm256_mulhrs_epi16(a, w[0]), _mm256_mulhrs_epi16(b, w[1])),
                    _mm256_add_epi16(_mm256_mulhrs_epi16(c, w[2]), _mm256_mulhrs_epi16(d, w[3])),
                );
                _mm256_srai_epi16::<{ SUM_BITS as i32 }>(_mm256_add_epi16(v, round))
            }
        };
        let blocks = out.len().div_ceil(BLOCK);
        for k in 0..blocks {
            let o = k * BLOCK;
            let bytes = _mm256_packus_epi16(sixteen(o), sixteen(o + 16));
            let n = (out.len() - o).min(BLOCK);
            if n == BLOCK {
                // SAFETY: `out` holds BLOCK bytes from `o`.
                unsafe { _mm256_storeu_si256(out.as_mut_ptr().add(o) as *mut __m256i, bytes) };
            } else {
                let mut last = [0u8; BLOCK];
                // SAFETY: `last` holds BLOCK bytes.
                unsafe { _mm256_storeu_si256(last.as_mut_ptr() as *mut __m256i, bytes) };
                out[o..].copy_from_slice(&last[..n]);
            }
        }
    }
}

/// `v` at least `len` long, grown with room for a face that comes nearer.
fn grow<T: Clone + Default>(v: &mut Vec<T>, len: usize) {
    if v.capacity() < len {
        v.reserve_exact(len + len / 2 - v.len());
    }
    if v.len() < len {
        v.resize(len, T::default());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The recursion `c[k] = (s[k] − τ c[k + 1]) / (1 − τ)` in floating point, along
    /// one axis of a constant-extended signal.
    fn recursion(s: &[f64]) -> Vec<f64> {
        let tau = SHIFT as f64;
        let mut c = vec![0.0; s.len()];
        let mut next = s[s.len() - 1];
        for k in (0..s.len()).rev() {
            c[k] = (s[k] - tau * next) / (1.0 - tau);
            next = c[k];
        }
        c
    }

    #[test]
    fn the_taps_are_the_recursions_first_terms_and_keep_a_flat_area() {
        assert_eq!(TAPS.iter().map(|&t| t as i32).sum::<i32>(), 1 << BITS);
        let tau = SHIFT as f64;
        assert!((tau - (3.0 - 3f64.sqrt()) / 6.0).abs() < 1e-7);
        let pole = -tau / (1.0 - tau);
        let terms: Vec<f64> = (0..4).map(|t| pole.powi(t) / (1.0 - tau)).collect();
        let sum: f64 = terms.iter().sum();
        for (t, &w) in TAPS.iter().enumerate() {
            let want = terms[t] / sum * (1 << BITS) as f64;
            assert!(
                (w as f64 - want).abs() <= 1.0,
                "tap {t}: {w} against {want:.2}"
            );
        }
    }

    /// Rows filtered through the slots equal the separable filter written out, at the
    /// plane's edges too, in any order of rows.
    #[test]
    fn filtered_rows_are_the_separable_filter_to_the_planes_edges() {
        let (w, h, ps) = (37usize, 23usize, 2usize);
        let mut data: Vec<u8> = (0..w * h * ps)
            .map(|i| ((i * 97 + i / 7 * 13) % 256) as u8)
            .collect();
        let pixels = data.clone();
        let source = Plane {
            data: &mut data,
            width: w,
            height: h,
            stride: w * ps,
            pixel_stride: ps,
            offsets: [0, 1, 2, 3],
            channels: ps,
            log2_sub: (0, 0),
        };
        let at = |x: usize, y: usize, b: usize| {
            pixels[y.min(h - 1) * w * ps + x.min(w - 1) * ps + b] as i64
        };
        let x0 = 5;
        let pixels = w - x0;
        let mut rows = Rows::default();
        rows.start(&source, pixels);
        let mut out = vec![0u8; pixels * ps];
        for (y, lower) in [
            (0, 1),
            (1, 2),
            (2, 2),
            (2, 3),
            (7, 3),
            (3, 20),
            (20, 21),
            (22, 22),
            (0, 22),
        ] {
            rows.filtered(&source, x0, y, None, &mut out);
            let (u, l) = rows.pair(&source, x0, (y, lower), None);
            assert_eq!(u, &out[..]);
            let l = l.to_vec();
            rows.filtered(&source, x0, lower, None, &mut out);
            assert_eq!(l, out);
            rows.filtered(&source, x0, y, None, &mut out);
            for x in 0..pixels {
                for b in 0..ps {
                    let mut v = 0i16;
                    for (i, &wi) in WIDE_TAPS.iter().enumerate() {
                        let h: i64 = (0..4)
                            .map(|j| TAPS[j] as i64 * at(x0 + x + j, y + i, b))
                            .sum();
                        v += high(h as i16, wi);
                    }
                    let want = ((v + 16) >> 5).clamp(0, 255) as u8;
                    assert_eq!(out[x * ps + b], want, "row {y} pixel {x} byte {b}");
                }
            }
        }
    }

    /// On a smooth picture the coefficients are the whole recursion's, and a pixel,
    /// interpolated from them at the shift, is that pixel.
    #[test]
    fn the_coefficients_interpolate_the_pixels_at_the_shift() {
        let (w, h) = (41usize, 29usize);
        let smooth: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                (128.0 + 60.0 * (x * 0.9).sin() * (y * 0.7).cos()).round() as u8
            })
            .collect();
        let mut data = smooth.clone();
        let source = Plane::grey(&mut data, w, h);
        let mut rows = Rows::default();
        rows.start(&source, w);
        let mut c = vec![vec![0u8; w]; h];
        for (y, c) in c.iter_mut().enumerate() {
            rows.filtered(&source, 0, y, None, c);
        }
        let mut exact: Vec<Vec<f64>> = (0..h)
            .map(|y| {
                recursion(
                    &smooth[y * w..][..w]
                        .iter()
                        .map(|&v| v as f64)
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        for x in 0..w {
            let column: Vec<f64> = exact.iter().map(|row| row[x]).collect();
            for (row, v) in exact.iter_mut().zip(recursion(&column)) {
                row[x] = v;
            }
        }
        let tau = SHIFT as f64;
        let lerp = |a: f64, b: f64| (1.0 - tau) * a + tau * b;
        let (mut off_recursion, mut off_pixel) = (0.0f64, 0.0f64);
        for y in 0..h - 1 {
            for x in 0..w - 1 {
                let v = |x: usize, y: usize| c[y][x] as f64;
                off_recursion = off_recursion.max((v(x, y) - exact[y][x]).abs());
                let back = lerp(
                    lerp(v(x, y), v(x + 1, y)),
                    lerp(v(x, y + 1), v(x + 1, y + 1)),
                );
                off_pixel = off_pixel.max((back - smooth[y * w + x] as f64).abs());
            }
        }
        assert!(
            off_recursion <= 2.0,
            "the taps {off_recursion:.2} off the recursion"
        );
        assert!(
            off_pixel <= 2.0,
            "a pixel back from its coefficients {off_pixel:.2} off"
        );
    }
}
