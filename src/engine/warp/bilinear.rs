//! The warp's inner loop: one row span of fixed-point bilinear samples, the source point
//! stepped by a constant 16.16 increment (the map is affine on a triangle). A portable
//! loop, and on x86-64 with AVX2 the same arithmetic on eight pixels at once, with the
//! same bytes out.

/// Fixed-point bits of the bilinear weights: seven, so that a weight pair (1 − f, f)
/// fits the vector loop's byte multiply-add and every partial sum 16 bits.
const FRAC_BITS: u32 = 7;
const ONE: u32 = 1 << FRAC_BITS;
/// Bytes a sampled region keeps after its last pixel, so that the vector loop's reads
/// (four bytes at a sample's neighbours, or sixteen pixels from the leftmost of eight)
/// stay inside it.
pub const PADDING: usize = 64;

/// The pixels a span reads: `width × height` pixels, `pixel_stride` bytes apart, rows
/// `stride` bytes apart, with one more row and column than that (the bilinear neighbours
/// of the last pixels) and [`PADDING`] bytes after. `paired` (one-byte pixels): each row
/// holds its pixels interleaved with the row below's, byte `2x` pixel `x` and byte
/// `2x + 1` the pixel under it (see [`pair_rows`]), so that one four-byte read has all
/// four neighbours of a sample; `stride` is then two rows' bytes, and the rows' extra
/// row is in the last one.
pub struct Region<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub pixel_stride: usize,
    pub paired: bool,
}

impl<'a> Region<'a> {
    /// The paired region of `width × height` one-byte pixels in `data`, as
    /// [`pair_region`] lays them.
    fn paired_of(data: &'a [u8], width: usize, height: usize) -> Region<'a> {
        Region {
            data,
            width,
            height,
            stride: 2 * (width + 1),
            pixel_stride: 1,
            paired: true,
        }
    }

    /// The bytes its rows take, without the padding.
    pub fn rows_len(&self) -> usize {
        self.stride * (self.height + !self.paired as usize)
    }
}

/// Writes `upper` and `lower` (two rows of `n` one-byte pixels) into `out` (`2n + 2`
/// bytes) interleaved: a row of a paired [`Region`], its last pixel repeated once (the
/// bilinear neighbours of the edge pixels).
pub fn pair_rows(upper: &[u8], lower: &[u8], out: &mut [u8]) {
    for ((o, &a), &b) in out.chunks_exact_mut(2).zip(upper).zip(lower) {
        o[0] = a;
        o[1] = b;
    }
    let n = upper.len().min(lower.len());
    if n > 0 && out.len() >= 2 * n + 2 {
        out[2 * n] = upper[n - 1];
        out[2 * n + 1] = lower[n - 1];
    }
}

/// The rows of a `w × h` one-byte region laid out plainly (rows `w + 1` bytes apart,
/// with the extra row and column) paired, as a paired [`Region`] holds them, with the
/// padding.
fn pair_region(data: &[u8], w: usize, h: usize) -> Vec<u8> {
    let stride = w + 1;
    let mut out = vec![0u8; h * 2 * stride + PADDING];
    for (y, row) in out.chunks_exact_mut(2 * stride).take(h).enumerate() {
        let (upper, lower) = (&data[y * stride..][..w], &data[(y + 1) * stride..][..w]);
        pair_rows(upper, lower, row);
    }
    out
}

/// One span: `count` destination pixels `out_stride` bytes apart from the start of `row`,
/// the first sampled at the 16.16 fixed-point region point (`x`, `y`), each next one
/// `(dx, dy)` further. Every sampled point lies inside the region (the caller checks the
/// span's two ends; the points in between lie on the segment).
pub struct Span {
    pub x: i64,
    pub y: i64,
    pub dx: i64,
    pub dy: i64,
    pub count: usize,
    pub out_stride: usize,
}

/// The loops a span can take. `PORTABLE` runs everywhere. On x86-64 with AVX2,
/// `ROWS` picks a group's neighbours out of row loads where its eight points lie on
/// one source row (two for one-byte and four-byte pixels) and reads them lane by lane
/// where they do not, and `GATHER` reads them with gather instructions (a four-byte
/// pixel with its right neighbour as one eight-byte element), but for four-byte pixels
/// on one or two source rows, which it picks out of row loads as `ROWS` does; gathers
/// are slow on some CPUs, so [`vector_loop`] times the two once. All three write the
/// same bytes.
pub const PORTABLE: u8 = 0;
pub const ROWS: u8 = 1;
pub const GATHER: u8 = 2;

/// The vector loop spans take on this machine: `GATHER` or `ROWS`, whichever
/// [`time_vector_loops`] measured faster (or `FACECOMPOSE_GATHER` chose), `PORTABLE`
/// without AVX2. Measured once a process, a few milliseconds; the compositor asks for
/// it when it is made so that no frame waits on it.
pub fn vector_loop() -> u8 {
    static CHOSEN: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
    *CHOSEN.get_or_init(|| {
        if !crate::engine::cpu::avx2() {
            return PORTABLE;
        }
        let gather = crate::engine::cpu::gather_forced().unwrap_or_else(|| {
            let (rows, gather) = time_vector_loops();
            gather < rows
        });
        if gather { GATHER } else { ROWS }
    })
}

/// Whether gathers are the fast way to read scattered pixels here: the warp's chosen
/// loop is `GATHER` (AVX2 present, the portable loops not forced, and gathers timed
/// faster or asked for). The warp's paired row copies and the regressor's eight-tree
/// walk take them only then.
pub fn gathers_fast() -> bool {
    vector_loop() == GATHER
}

/// The time the `ROWS` and the `GATHER` loop take on one synthetic warp, the least of
/// several alternating rounds: luma and four-byte pixels, spans of 5 to 45 pixels (a
/// triangle's rows) of a map turned by up to ±0.2 rad and scaled by 1.02, so that
/// some groups lie on one source row and others cross rows, as a face's warp has them.
/// The gather loop reads luma from a paired copy, as the warp makes it for that loop.
#[cfg(target_arch = "x86_64")]
pub fn time_vector_loops() -> (std::time::Duration, std::time::Duration) {
    use std::time::{Duration, Instant};
    const SIDE: usize = 96;
    let mut best = [[Duration::MAX; 2]; 2];
    for (p, ps) in [1usize, 4].into_iter().enumerate() {
        let stride = (SIDE + 1) * ps;
        let data: Vec<u8> = (0..stride * (SIDE + 1) + PADDING)
            .map(|i| (i.wrapping_mul(2654435761) >> 9) as u8)
            .collect();
        let region = Region {
            data: &data,
            width: SIDE,
            height: SIDE,
            stride,
            pixel_stride: ps,
            paired: false,
        };
        let pairs = (ps == 1).then(|| pair_region(&data, SIDE, SIDE));
        let paired = pairs.as_deref().map(|d| Region::paired_of(d, SIDE, SIDE));
        let spans: Vec<Span> = (0..240)
            .map(|r| {
                let angle = ((r % 9) as f32 - 4.0) * 0.05;
                let (sin, cos) = angle.sin_cos();
                let fix = |v: f32| (v * 65536.0) as i64;
                Span {
                    x: fix(4.3 + (r % 5) as f32 * 7.1),
                    y: fix(16.0 + (r % 64) as f32 + 0.37),
                    dx: fix(1.02 * cos),
                    dy: fix(1.02 * sin),
                    count: 5 + r * 7 % 41,
                    out_stride: ps,
                }
            })
            .collect();
        let mut row = vec![0u8; 48 * ps];
        for _ in 0..15 {
            for (k, best) in best[p].iter_mut().enumerate() {
                let start = Instant::now();
                for span in &spans {
                    let source = match &paired {
                        Some(paired) if k == 1 => paired,
                        _ => &region,
                    };
                    let (regions, rows) = (std::slice::from_ref(source), &mut [&mut row[..]]);
                    // SAFETY: AVX2 is present (the caller asked `cpu::avx2`), the regions
                    // suit the vector loop (96 pixels a side, padded), and each span's
                    // ends lie inside them and its row.
                    unsafe {
                        match (ps, k) {
                            (1, 0) => avx2::blend_span_avx2::<1, ROWS>(regions, rows, [0], span),
                            (1, _) => avx2::blend_span_avx2::<1, GATHER>(regions, rows, [0], span),
                            (_, 0) => {
                                avx2::blend_span_avx2::<3, ROWS>(regions, rows, [0, 1, 2], span)
                            }
                            _ => avx2::blend_span_avx2::<3, GATHER>(regions, rows, [0, 1, 2], span),
                        }
                    }
                }
                std::hint::black_box(&mut row);
                *best = (*best).min(start.elapsed());
            }
        }
    }
    (best[0][0] + best[1][0], best[0][1] + best[1][1])
}

#[cfg(not(target_arch = "x86_64"))]
pub fn time_vector_loops() -> (std::time::Duration, std::time::Duration) {
    (std::time::Duration::ZERO, std::time::Duration::ZERO)
}

/// Whether spans over `region` take the vector loop on this machine.
pub fn vector_usable(region: &Region) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        avx2::usable(region) && crate::engine::cpu::avx2()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = region;
        false
    }
}

/// Writes the span's samples of channels at byte `offsets` inside each pixel: the
/// vector loop where [`vector_usable`] and the span is checked to lie inside the region
/// and `row`, else the portable one (whose slice indexing panics on a span that does
/// not, rather than reading outside). The warp calls the kernels directly; this is
/// what the tests hold them to.
#[cfg(test)]
pub fn blend_span<const N: usize, const LOOP: u8>(
    region: &Region,
    row: &mut [u8],
    offsets: [usize; N],
    span: &Span,
) {
    #[cfg(target_arch = "x86_64")]
    if LOOP != PORTABLE && vector_usable(region) && span_inside(region, row.len(), &offsets, span) {
        let (regions, rows) = (std::slice::from_ref(region), &mut [row]);
        // SAFETY: AVX2 is present, the region suits the vector loop and every point of
        // the span lies inside it (its two ends do, the rest lie between them).
        unsafe { avx2::blend_span_avx2::<N, LOOP>(regions, rows, offsets, span) };
        return;
    }
    blend_span_portable(region, row, offsets, span);
}

/// Whether both ends of `span` sample inside `region` (a pixel and its right and lower
/// neighbours) and its last pixel's channels lie inside a row of `row_len` bytes.
#[cfg(test)]
fn span_inside(region: &Region, row_len: usize, offsets: &[usize], span: &Span) -> bool {
    if span.count == 0 {
        return true;
    }
    let last = (span.count - 1) as i64;
    let inside = |x: i64, y: i64| {
        x >= 0
            && y >= 0
            && ((x >> 16) as usize) < region.width
            && ((y >> 16) as usize) < region.height
    };
    let written = (span.count - 1)
        .checked_mul(span.out_stride)
        .and_then(|o| o.checked_add(offsets.iter().copied().max().unwrap_or(0)));
    let end = |start: i64, step: i64| last.checked_mul(step).and_then(|d| start.checked_add(d));
    let ends = end(span.x, span.dx).zip(end(span.y, span.dy));
    inside(span.x, span.y)
        && ends.is_some_and(|(x, y)| inside(x, y))
        && written.is_some_and(|w| w < row_len)
}

/// The span of each of `regions` (of one layout) into its row of `rows`, the loop
/// `LOOP`, for callers that check [`vector_usable`] once for many spans and compile
/// themselves for AVX2: a vector loop computes the points and weights once for all the
/// regions (I420's U and V planes). `PS`: the regions' pixel stride where it is known
/// when compiling (the loop is then made for it), else 0.
///
/// # Safety
/// With a vector `LOOP`, [`vector_usable`] must hold for every region, the regions
/// must share one layout (size, stride and pixel stride), every point of the span must
/// lie inside them and each row must hold the span; the caller must be compiled with
/// AVX2 enabled (it inlines the vector loop).
#[inline(always)]
pub unsafe fn blend_span_with<const N: usize, const LOOP: u8, const PS: usize>(
    regions: &[Region],
    rows: &mut [&mut [u8]],
    offsets: [usize; N],
    span: &Span,
) {
    #[cfg(target_arch = "x86_64")]
    if LOOP != PORTABLE {
        // SAFETY: as the caller promised.
        unsafe { avx2::blend_span::<N, LOOP, PS>(regions, rows, offsets, span) };
        return;
    }
    for (region, row) in regions.iter().zip(rows.iter_mut()) {
        blend_span_portable(region, row, offsets, span);
    }
}

/// The portable loop.
#[inline(always)]
fn blend_span_portable<const N: usize>(
    region: &Region,
    row: &mut [u8],
    offsets: [usize; N],
    span: &Span,
) {
    let (ps, stride) = (region.pixel_stride, region.stride);
    let (mut x, mut y) = (span.x, span.y);
    for k in 0..span.count {
        blend::<N>(region, row, k * span.out_stride, offsets, x, y, ps, stride);
        x += span.dx;
        y += span.dy;
    }
}

/// Writes `row[o + offset]` for each channel with the bilinear sample of `region` at
/// the 16.16 fixed-point point (`cx`, `cy`), which lies inside the region.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn blend<const N: usize>(
    region: &Region,
    row: &mut [u8],
    o: usize,
    offsets: [usize; N],
    cx: i64,
    cy: i64,
    ps: usize,
    stride: usize,
) {
    let (ix, iy) = ((cx >> 16) as usize, (cy >> 16) as usize);
    let fx = ((cx >> (16 - FRAC_BITS)) as u32) & (ONE - 1);
    let fy = ((cy >> (16 - FRAC_BITS)) as u32) & (ONE - 1);
    let (fx, fy) = (fx as i32, fy as i32);
    if region.paired {
        // (Pixel and the one below, then the right neighbour and the one below it.)
        let i = iy * stride + 2 * ix;
        let q = &region.data[i..i + 4];
        let v = lerp2(q[0] as i32, q[2] as i32, q[1] as i32, q[3] as i32, fx, fy) as u8;
        for off in offsets {
            row[o + off] = v;
        }
        return;
    }
    // The region has one more row and column than its size, so the neighbours of the
    // last pixel exist.
    let i = iy * stride + ix * ps;
    let r = &region.data[i..i + stride + 2 * ps];
    let (r0, r1) = r.split_at(stride);
    for off in offsets {
        row[o + off] = lerp2(
            r0[off] as i32,
            r0[off + ps] as i32,
            r1[off] as i32,
            r1[off + ps] as i32,
            fx,
            fy,
        ) as u8;
    }
}

/// Bilinear interpolation of four samples with 7-bit weights: each row exactly
/// (p00·(1 − fx) + p10·fx, 15 bits), between the rows the difference times fy rounded
/// to the rows' scale, and the sum rounded to 8 bits: the vector loop's 16-bit
/// arithmetic (a rounding high multiply), integer for integer.
#[inline(always)]
fn lerp2(p00: i32, p10: i32, p01: i32, p11: i32, fx: i32, fy: i32) -> i32 {
    let top = (p00 << FRAC_BITS) + (p10 - p00) * fx;
    let bottom = (p01 << FRAC_BITS) + (p11 - p01) * fx;
    let step = ((bottom - top) * (fy << 8) + (1 << 14)) >> 15;
    (top + step + (1 << (FRAC_BITS - 1))) >> FRAC_BITS
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{FRAC_BITS, GATHER, PADDING, Region, Span};

    /// Whether the region's layout suits the vector loop: four-byte reads at a
    /// sample's neighbours reach every channel of a pixel of at most four bytes, and
    /// 16.16 coordinates and byte indices fit 32-bit lanes.
    pub fn usable(region: &Region) -> bool {
        let ps = region.pixel_stride;
        (1..=4).contains(&ps)
            && (!region.paired || ps == 1)
            && region.width < 1 << 14
            && region.height < 1 << 14
            && region.rows_len() < 1 << 30
            && region.data.len() >= region.rows_len() + PADDING
    }

    /// [`blend_span`] compiled for AVX2.
    ///
    /// # Safety
    /// As [`blend_span`].
    #[target_feature(enable = "avx2")]
    pub unsafe fn blend_span_avx2<const N: usize, const LOOP: u8>(
        regions: &[Region],
        rows: &mut [&mut [u8]],
        offsets: [usize; N],
        span: &Span,
    ) {
        unsafe { blend_span::<N, LOOP, 0>(regions, rows, offsets, span) }
    }

    /// The whole span of each of `regions` into its row of `rows`, eight pixels at a
    /// time, with [`super::blend`]'s integers, the neighbours read as `LOOP` says; a span
    /// longer than eight ends with its last eight pixels, one shorter is one group that
    /// repeats its last point in the spare lanes and writes only its own pixels.
    ///
    /// # Safety
    /// AVX2 must be present, the caller compiled for it, and [`usable`] must hold for
    /// every region; the regions must share one layout (size, stride and pixel stride);
    /// every point of the span must lie inside them, and each row must hold the span.
    #[inline(always)]
    pub unsafe fn blend_span<const N: usize, const LOOP: u8, const PS: usize>(
        regions: &[Region],
        rows: &mut [&mut [u8]],
        offsets: [usize; N],
        span: &Span,
    ) {
        // The points fit 32 bits: the span's ends lie inside a region under 2^14 pixels
        // a side, so does every point in between, and a step is at most the region's
        // size.
        let (dx, dy) = (span.dx as i32, span.dy as i32);
        let count = span.count;
        // The first and last point of a group, in 16.16.
        let ends = |first: usize, last: usize| {
            let (x, y) = (span.x as i32, span.y as i32);
            let (a, b) = (first as i32, last as i32);
            [x + a * dx, y + a * dy, x + b * dx, y + b * dy]
        };
        let out = span.out_stride;
        if count == 0 {
            return;
        }
        unsafe {
            if count < 8 {
                // One partial group: the lanes past the last point repeat it.
                let (vx, vy) = points(span, 0, count as i32 - 1);
                blend8::<N, LOOP, PS>(
                    regions,
                    rows,
                    offsets,
                    out,
                    0,
                    count,
                    vx,
                    vy,
                    ends(0, count - 1),
                );
                return;
            }
            let (mut vx, mut vy) = points(span, 0, 7);
            let (step_x, step_y) = (_mm256_set1_epi32(dx * 8), _mm256_set1_epi32(dy * 8));
            let full = count / 8;
            // The groups' ends, stepped as their points are.
            let mut e = ends(0, 7);
            for c in 0..full {
                blend8::<N, LOOP, PS>(regions, rows, offsets, out, c * 8, 8, vx, vy, e);
                vx = _mm256_add_epi32(vx, step_x);
                vy = _mm256_add_epi32(vy, step_y);
                for (v, d) in e.iter_mut().zip([dx, dy, dx, dy]) {
                    *v = v.wrapping_add(d.wrapping_mul(8));
                }
            }
            if count > full * 8 {
                // The last eight pixels, overlapping the group before: the same points
                // give the same bytes, and every store is whole.
                let first = count - 8;
                let (vx, vy) = points(span, first as i32, count as i32 - 1);
                blend8::<N, LOOP, PS>(
                    regions,
                    rows,
                    offsets,
                    out,
                    first,
                    8,
                    vx,
                    vy,
                    ends(first, count - 1),
                );
            }
        }
    }

    /// The span's points `first + lane`, the lanes past `last` repeating it.
    /// (A function, not a closure: closures do not inherit the caller's AVX2.)
    #[inline(always)]
    unsafe fn points(span: &Span, first: i32, last: i32) -> (__m256i, __m256i) {
        unsafe {
            let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let k = _mm256_min_epi32(
                _mm256_add_epi32(lanes, _mm256_set1_epi32(first)),
                _mm256_set1_epi32(last),
            );
            (
                _mm256_add_epi32(
                    _mm256_set1_epi32(span.x as i32),
                    _mm256_mullo_epi32(k, _mm256_set1_epi32(span.dx as i32)),
                ),
                _mm256_add_epi32(
                    _mm256_set1_epi32(span.y as i32),
                    _mm256_mullo_epi32(k, _mm256_set1_epi32(span.dy as i32)),
                ),
            )
        }
    }

    /// Each lane's pixel (`ix`, `iy`) as a byte index into a region of rows `stride`
    /// bytes apart and pixels `ps` bytes apart.
    #[inline(always)]
    unsafe fn byte_index(ix: __m256i, iy: __m256i, stride: usize, ps: usize) -> __m256i {
        unsafe {
            _mm256_add_epi32(
                _mm256_mullo_epi32(iy, _mm256_set1_epi32(stride as i32)),
                _mm256_mullo_epi32(ix, _mm256_set1_epi32(ps as i32)),
            )
        }
    }

    /// Sixteen bytes from `at`, in both halves.
    #[inline(always)]
    unsafe fn sixteen(at: *const u8) -> __m256i {
        unsafe { _mm256_broadcastsi128_si256(_mm_loadu_si128(at as *const __m128i)) }
    }

    /// Four bytes from each of the samples' top-left and bottom-left pixels (and, for
    /// wide pixels, from their right neighbours: `[p00, p01, p10, p11]`), read lane by
    /// lane: the row loop's groups whose points spread further than its row loads.
    /// (Out of line, so that the usual groups do not set up its lanes.)
    ///
    /// # Safety
    /// As [`blend8`]'s points.
    #[cold]
    #[inline(never)]
    #[target_feature(enable = "avx2")]
    unsafe fn lane_neighbours(
        base: *const u8,
        ix: __m256i,
        iy: __m256i,
        stride: usize,
        ps: usize,
    ) -> [__m256i; 4] {
        unsafe {
            let i = byte_index(ix, iy, stride, ps);
            let mut at = [0i32; 8];
            _mm256_storeu_si256(at.as_mut_ptr() as *mut __m256i, i);
            let g00 = load(base, &at, 0);
            let g01 = load(base, &at, stride);
            if ps <= 2 {
                [g00, g01, g00, g01]
            } else {
                [g00, g01, load(base, &at, ps), load(base, &at, stride + ps)]
            }
        }
    }

    /// Four bytes at `base + at[k] + o` in each lane k.
    #[inline(always)]
    unsafe fn load(base: *const u8, at: &[i32; 8], o: usize) -> __m256i {
        let l = |k: usize| unsafe { (base.add(at[k] as usize + o) as *const i32).read_unaligned() };
        unsafe { _mm256_setr_epi32(l(0), l(1), l(2), l(3), l(4), l(5), l(6), l(7)) }
    }

    /// The samples at the eight 16.16 points (`vx`, `vy`) of each of `regions` (of one
    /// layout), written for the first `n` of them to pixels `first..first + n` of the
    /// span in the region's row of `rows`. `ends` holds the first and the last of the
    /// points (x, y, x, y): the points lie on the segment between.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn blend8<const N: usize, const LOOP: u8, const PS: usize>(
        regions: &[Region],
        rows: &mut [&mut [u8]],
        offsets: [usize; N],
        out_stride: usize,
        first: usize,
        n: usize,
        vx: __m256i,
        vy: __m256i,
        ends: [i32; 4],
    ) {
        let Some(layout) = regions.first() else {
            return;
        };
        // (A pixel stride known when compiling takes the layout's branches out.)
        debug_assert!(PS == 0 || PS == layout.pixel_stride);
        let ps = if PS != 0 { PS } else { layout.pixel_stride };
        let stride = layout.stride;
        // A pixel of one or two bytes has its right neighbour in the same four-byte
        // read; wider ones need a second.
        let pair = ps <= 2;
        unsafe {
            let frac = _mm256_set1_epi32((1 << FRAC_BITS) - 1);
            let ix = _mm256_srai_epi32::<16>(vx);
            let iy = _mm256_srai_epi32::<16>(vy);
            let fx = _mm256_and_si256(_mm256_srai_epi32::<{ 16 - FRAC_BITS as i32 }>(vx), frac);
            let fy = _mm256_and_si256(_mm256_srai_epi32::<{ 16 - FRAC_BITS as i32 }>(vy), frac);
            // The horizontal weights as byte pairs (1 − fx, fx) in each lane's low half,
            // the vertical one as fy·2⁸ there (the high multiply's scale).
            let wx = _mm256_or_si256(
                _mm256_sub_epi32(_mm256_set1_epi32(1 << FRAC_BITS), fx),
                _mm256_slli_epi32::<8>(fx),
            );
            let wy = _mm256_slli_epi32::<8>(fy);
            // The group's leftmost and rightmost source columns, and its top and bottom
            // source rows.
            let (lo, hi) = (ends[0].min(ends[2]) >> 16, ends[0].max(ends[2]) >> 16);
            let (top, bottom) = (ends[1].min(ends[3]) >> 16, ends[1].max(ends[3]) >> 16);
            // The points, weights and byte offsets are the same in every region; each
            // region's neighbours are read and blended into its row.
            if PS <= 1 && layout.paired {
                // Rows paired: the sample's pixel, the one below and their right
                // neighbours in one four-byte read, put in the order (top left, top
                // right, bottom left, bottom right), both rows' pairs summed by one
                // multiply-add with the weights twice.
                let i = _mm256_add_epi32(
                    _mm256_mullo_epi32(iy, _mm256_set1_epi32(stride as i32)),
                    _mm256_slli_epi32::<1>(ix),
                );
                let order = _mm256_setr_epi8(
                    0, 2, 1, 3, 4, 6, 5, 7, 8, 10, 9, 11, 12, 14, 13, 15, 0, 2, 1, 3, 4, 6, 5, 7,
                    8, 10, 9, 11, 12, 14, 13, 15,
                );
                let wx2 = _mm256_or_si256(wx, _mm256_slli_epi32::<16>(wx));
                for (region, row) in regions.iter().zip(rows.iter_mut()) {
                    let base = region.data.as_ptr() as *const i32;
                    let quad = _mm256_shuffle_epi8(_mm256_i32gather_epi32::<1>(base, i), order);
                    let sums = pair_sum(quad, wx2);
                    let v = between_rows(sums, _mm256_srli_epi32::<16>(sums), wy);
                    store1(row, first * out_stride, n, out_stride, v);
                }
                return;
            }
            // Four-byte pixels whose samples lie on one or two source rows within
            // sixteen pixels (the usual group, the warp being near the identity) are
            // picked out of row loads, in either loop: cheaper here than the four
            // gathers (a one-byte plane's single gather is not: measured slower).
            let picked = ps == 4 && bottom - top <= 1 && hi - lo <= 14;
            for (region, row) in regions.iter().zip(rows.iter_mut()) {
                let base = region.data.as_ptr();
                if LOOP == GATHER && ps == 4 && !picked {
                    // Each sample's pixel with its right neighbour, eight bytes, gathered
                    // from its row and the row below: four gathers of four, not of eight.
                    let i = byte_index(ix, iy, stride, ps);
                    let (first4, last4) =
                        (_mm256_castsi256_si128(i), _mm256_extracti128_si256::<1>(i));
                    let top = base as *const i64;
                    let bottom = base.add(stride) as *const i64;
                    let pairs = [
                        _mm256_i32gather_epi64::<1>(top, first4),
                        _mm256_i32gather_epi64::<1>(top, last4),
                        _mm256_i32gather_epi64::<1>(bottom, first4),
                        _mm256_i32gather_epi64::<1>(bottom, last4),
                    ];
                    store4(row, first, n, &offsets, pixel_pairs4(pairs, wx, wy));
                    continue;
                }
                let (g00, g01, g10, g11) = if LOOP == GATHER && !picked {
                    // Four bytes from each of the sample's top-left and bottom-left pixels
                    // (and, for wide pixels, from their right neighbours), gathered.
                    let i = byte_index(ix, iy, stride, ps);
                    let g00 = _mm256_i32gather_epi32::<1>(base as *const i32, i);
                    let g01 = _mm256_i32gather_epi32::<1>(base.add(stride) as *const i32, i);
                    if pair {
                        (g00, g01, g00, g01)
                    } else {
                        (
                            g00,
                            g01,
                            _mm256_i32gather_epi32::<1>(base.add(ps) as *const i32, i),
                            _mm256_i32gather_epi32::<1>(base.add(stride + ps) as *const i32, i),
                        )
                    }
                } else if ps == 1 && hi - lo <= 14 && bottom - top <= 1 {
                    // At most two source rows (the usual case, the warp being near the
                    // identity) and sixteen bytes of each: a load from each of the rows
                    // the samples and their lower neighbours lie on, and a byte shuffle,
                    // each lane's two bytes picked by its offset from the leftmost.
                    let at = base.add(top as usize * stride + lo as usize);
                    let rel = _mm256_sub_epi32(ix, _mm256_set1_epi32(lo));
                    // Bytes rel and rel + 1 into the lane's two low bytes, zeros above.
                    let pick = _mm256_add_epi32(
                        _mm256_or_si256(rel, _mm256_slli_epi32::<8>(rel)),
                        _mm256_set1_epi32(0x8080_0100u32 as i32),
                    );
                    let r0 = _mm256_shuffle_epi8(sixteen(at), pick);
                    let r1 = _mm256_shuffle_epi8(sixteen(at.add(stride)), pick);
                    if top == bottom {
                        (r0, r1, r0, r1)
                    } else {
                        // The lanes whose sample lies on the lower row take the rows one
                        // further down.
                        let r2 = _mm256_shuffle_epi8(sixteen(at.add(2 * stride)), pick);
                        let lower = _mm256_cmpgt_epi32(iy, _mm256_set1_epi32(top));
                        let g00 = _mm256_blendv_epi8(r0, r1, lower);
                        let g01 = _mm256_blendv_epi8(r1, r2, lower);
                        (g00, g01, g00, g01)
                    }
                } else if picked {
                    // Four-byte pixels from one or two source row pairs, at most sixteen
                    // of each row: two 32-byte loads a row, each lane's pixel picked by a
                    // permute; on two rows, the lanes whose sample lies on the lower one
                    // take the rows one further down.
                    let at = base.add(top as usize * stride + 4 * lo as usize);
                    let (row0, row1) = (sixteen4(at), sixteen4(at.add(stride)));
                    let rel = _mm256_sub_epi32(ix, _mm256_set1_epi32(lo));
                    let next = _mm256_add_epi32(rel, _mm256_set1_epi32(1));
                    let upper = (
                        pick16(row0, rel),
                        pick16(row1, rel),
                        pick16(row0, next),
                        pick16(row1, next),
                    );
                    if top == bottom {
                        upper
                    } else {
                        let row2 = sixteen4(at.add(2 * stride));
                        let (below, below_next) = (pick16(row2, rel), pick16(row2, next));
                        let lower = _mm256_cmpgt_epi32(iy, _mm256_set1_epi32(top));
                        (
                            _mm256_blendv_epi8(upper.0, upper.1, lower),
                            _mm256_blendv_epi8(upper.1, below, lower),
                            _mm256_blendv_epi8(upper.2, upper.3, lower),
                            _mm256_blendv_epi8(upper.3, below_next, lower),
                        )
                    }
                } else {
                    let [g00, g01, g10, g11] = lane_neighbours(base, ix, iy, stride, ps);
                    (g00, g01, g10, g11)
                };
                let right = if pair { 8 * ps as i32 } else { 0 };
                let g = [g00, g10, g01, g11];
                if ps == 4 {
                    store4(row, first, n, &offsets, pixels4(g, wx, wy));
                    continue;
                }
                for &off in &offsets {
                    let v = if ps == 1 {
                        // The pixel and its right neighbour are the lane's two low bytes
                        // (the only channel is at offset 0).
                        let pairs = _mm256_set1_epi32(0xffff);
                        between_rows(
                            pair_sum(_mm256_and_si256(g00, pairs), wx),
                            pair_sum(_mm256_and_si256(g01, pairs), wx),
                            wy,
                        )
                    } else {
                        channel(g, off, right, wx, wy)
                    };
                    store1(row, first * out_stride + off, n, out_stride, v);
                }
            }
        }
    }

    /// Writes each lane's low byte of `v`, the first `n` lanes, to `row` from byte `o`
    /// on, `out_stride` bytes apart.
    #[inline(always)]
    unsafe fn store1(row: &mut [u8], o: usize, n: usize, out_stride: usize, v: __m256i) {
        unsafe {
            // Each lane's low byte, in order, in the low eight bytes.
            let packed = _mm256_permutevar8x32_epi32(
                _mm256_shuffle_epi8(
                    v,
                    _mm256_setr_epi8(
                        0, 4, 8, 12, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 0, 4, 8, 12,
                        -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
                    ),
                ),
                _mm256_setr_epi32(0, 4, 1, 1, 1, 1, 1, 1),
            );
            let bytes = (_mm256_extract_epi64::<0>(packed) as u64).to_le_bytes();
            if out_stride == 1 && n == 8 {
                row[o..o + 8].copy_from_slice(&bytes);
            } else if out_stride == 1 && n >= 4 {
                // Two four-byte stores that overlap, each of the right bytes.
                row[o..o + 4].copy_from_slice(&bytes[..4]);
                row[o + n - 4..o + n].copy_from_slice(&bytes[n - 4..n]);
            } else {
                for (l, &b) in bytes[..n].iter().enumerate() {
                    row[o + l * out_stride] = b;
                }
            }
        }
    }

    /// The sample of the channel at byte `off` from the four neighbours' bytes
    /// (`[p00, p10, p01, p11]`, the right ones `right` bits further when they share a
    /// four-byte read with the left ones), in each lane's low byte, with the weights
    /// `wx` and `wy` as [`blend8`] makes them.
    #[inline(always)]
    unsafe fn channel(
        g: [__m256i; 4],
        off: usize,
        right: i32,
        wx: __m256i,
        wy: __m256i,
    ) -> __m256i {
        unsafe {
            // Byte `off` of each lane into byte 0, byte `off + right / 8` of the right
            // neighbours' lanes into byte 1, zeros above.
            // (A shuffle index with its high bit set gives a zero.)
            let lanes = _mm256_setr_epi32(0, 4, 8, 12, 0, 4, 8, 12);
            let left = _mm256_or_si256(
                _mm256_set1_epi32(0x8080_8000u32 as i32),
                _mm256_add_epi32(lanes, _mm256_set1_epi32(off as i32)),
            );
            let next = _mm256_or_si256(
                _mm256_set1_epi32(0x8080_0080u32 as i32),
                _mm256_slli_epi32::<8>(_mm256_add_epi32(
                    lanes,
                    _mm256_set1_epi32(off as i32 + right / 8),
                )),
            );
            let top = pair_sum(
                _mm256_or_si256(
                    _mm256_shuffle_epi8(g[0], left),
                    _mm256_shuffle_epi8(g[1], next),
                ),
                wx,
            );
            let bottom = pair_sum(
                _mm256_or_si256(
                    _mm256_shuffle_epi8(g[2], left),
                    _mm256_shuffle_epi8(g[3], next),
                ),
                wx,
            );
            between_rows(top, bottom, wy)
        }
    }

    /// Each 16-bit pair of bytes (p, q) as p·w₀ + q·w₁ − 2¹⁴ for the pair's weights
    /// (w₀ + w₁ = 2⁷): the byte multiply-add takes the samples as signed, so they are
    /// offset by 128 first (at most 2¹⁴ in magnitude: no saturation).
    #[inline(always)]
    unsafe fn pair_sum(pairs: __m256i, weights: __m256i) -> __m256i {
        unsafe {
            _mm256_maddubs_epi16(
                weights,
                _mm256_xor_si256(pairs, _mm256_set1_epi8(0x80u8 as i8)),
            )
        }
    }

    /// From the rows' 16-bit sums (as [`pair_sum`] leaves them) to each sample, in the
    /// low byte of each 16-bit lane: [`super::lerp2`]'s last two steps.
    #[inline(always)]
    unsafe fn between_rows(top: __m256i, bottom: __m256i, wy: __m256i) -> __m256i {
        unsafe {
            let step = _mm256_mulhrs_epi16(_mm256_sub_epi16(bottom, top), wy);
            let bias = _mm256_set1_epi16((1 << 14) + (1 << (FRAC_BITS - 1)));
            _mm256_srli_epi16::<{ FRAC_BITS as i32 }>(_mm256_add_epi16(
                _mm256_add_epi16(top, step),
                bias,
            ))
        }
    }

    /// All four bytes of eight four-byte pixels from their neighbours
    /// (`[p00, p10, p01, p11]`, a pixel a lane), in pixel order.
    #[inline(always)]
    unsafe fn pixels4(g: [__m256i; 4], wx: __m256i, wy: __m256i) -> __m256i {
        unsafe {
            // Interleaved with the right neighbour's bytes: pixels 0, 1 | 4, 5 in the
            // low unpack, 2, 3 | 6, 7 in the high one.
            let (low, high) = (
                _mm256_setr_epi32(0, 0, 1, 1, 4, 4, 5, 5),
                _mm256_setr_epi32(2, 2, 3, 3, 6, 6, 7, 7),
            );
            let (wx_lo, wx_hi) = (pixel_weights(wx, low), pixel_weights(wx, high));
            let (wy_lo, wy_hi) = (pixel_weights(wy, low), pixel_weights(wy, high));
            let top_lo = pair_sum(_mm256_unpacklo_epi8(g[0], g[1]), wx_lo);
            let top_hi = pair_sum(_mm256_unpackhi_epi8(g[0], g[1]), wx_hi);
            let bottom_lo = pair_sum(_mm256_unpacklo_epi8(g[2], g[3]), wx_lo);
            let bottom_hi = pair_sum(_mm256_unpackhi_epi8(g[2], g[3]), wx_hi);
            _mm256_packus_epi16(
                between_rows(top_lo, bottom_lo, wy_lo),
                between_rows(top_hi, bottom_hi, wy_hi),
            )
        }
    }

    /// A weight per lane, as [`blend8`] makes them (16 bits), repeated for the four
    /// channel pairs of a pixel: the lanes' weights in the order `lanes` gives, each
    /// twice.
    #[inline(always)]
    unsafe fn pixel_weights(w: __m256i, lanes: __m256i) -> __m256i {
        unsafe {
            let twice = _mm256_or_si256(w, _mm256_slli_epi32::<16>(w));
            _mm256_permutevar8x32_epi32(twice, lanes)
        }
    }

    /// As [`pixels4`], from each sample's four-byte pixel and its right neighbour read
    /// as one eight-byte element: `[top 0..4, top 4..8, bottom 0..4, bottom 4..8]`,
    /// four pixels a register.
    #[inline(always)]
    unsafe fn pixel_pairs4(pairs: [__m256i; 4], wx: __m256i, wy: __m256i) -> __m256i {
        unsafe {
            // The two pixels' bytes interleaved, (left, right) for each channel, as
            // `pair_sum` takes them.
            let interleave = _mm256_setr_epi8(
                0, 4, 1, 5, 2, 6, 3, 7, 8, 12, 9, 13, 10, 14, 11, 15, 0, 4, 1, 5, 2, 6, 3, 7, 8,
                12, 9, 13, 10, 14, 11, 15,
            );
            // (No closure here: a closure does not inherit the caller's AVX2.)
            let p = [
                _mm256_shuffle_epi8(pairs[0], interleave),
                _mm256_shuffle_epi8(pairs[1], interleave),
                _mm256_shuffle_epi8(pairs[2], interleave),
                _mm256_shuffle_epi8(pairs[3], interleave),
            ];
            // Each pixel's weights for its four channels, pixels 0..4 and 4..8.
            let (first4, last4) = (
                _mm256_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3),
                _mm256_setr_epi32(4, 4, 5, 5, 6, 6, 7, 7),
            );
            let (wx_a, wx_b) = (pixel_weights(wx, first4), pixel_weights(wx, last4));
            let (wy_a, wy_b) = (pixel_weights(wy, first4), pixel_weights(wy, last4));
            let a = between_rows(pair_sum(p[0], wx_a), pair_sum(p[2], wx_a), wy_a);
            let b = between_rows(pair_sum(p[1], wx_b), pair_sum(p[3], wx_b), wy_b);
            // The pack takes 128-bit halves: pixels 0, 1, 4, 5 | 2, 3, 6, 7, put in order.
            _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi16(a, b))
        }
    }

    /// Writes eight four-byte pixels' `value` from pixel `first` of `row` on, the first
    /// `n` of them: the bytes at `offsets` (the channels), the others kept; lanes past
    /// `n` neither read nor written.
    #[inline(always)]
    unsafe fn store4<const N: usize>(
        row: &mut [u8],
        first: usize,
        n: usize,
        offsets: &[usize; N],
        value: __m256i,
    ) {
        unsafe {
            let mut written = 0i32;
            for &off in offsets {
                written |= 0xff << (8 * off);
            }
            let written = _mm256_set1_epi32(written);
            let value = _mm256_and_si256(written, value);
            let dst = row[first * 4..].as_mut_ptr() as *mut i32;
            // The row holds whole pixels through its last (see `warp_triangle`).
            debug_assert!(row.len() >= (first + n) * 4);
            if n == 8 {
                let keep = _mm256_andnot_si256(written, _mm256_loadu_si256(dst as *const _));
                _mm256_storeu_si256(dst as *mut _, _mm256_or_si256(keep, value));
            } else {
                let lanes = _mm256_cmpgt_epi32(
                    _mm256_set1_epi32(n as i32),
                    _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                );
                let keep = _mm256_andnot_si256(written, _mm256_maskload_epi32(dst, lanes));
                _mm256_maskstore_epi32(dst, lanes, _mm256_or_si256(keep, value));
            }
        }
    }

    /// Sixteen four-byte pixels from `at`, in two registers (a function, not a
    /// closure: closures do not inherit the caller's AVX2).
    #[inline(always)]
    unsafe fn sixteen4(at: *const u8) -> (__m256i, __m256i) {
        unsafe {
            (
                _mm256_loadu_si256(at as *const __m256i),
                _mm256_loadu_si256(at.add(32) as *const __m256i),
            )
        }
    }

    /// Lane k gets dword `index[k]` (0..16) of the 16 dwords `(lo, hi)`.
    #[inline(always)]
    unsafe fn pick16((lo, hi): (__m256i, __m256i), index: __m256i) -> __m256i {
        unsafe {
            // The permute reads the index's low three bits.
            _mm256_blendv_epi8(
                _mm256_permutevar8x32_epi32(lo, index),
                _mm256_permutevar8x32_epi32(hi, index),
                _mm256_cmpgt_epi32(index, _mm256_set1_epi32(7)),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A region of `w × h` pixels of `ps` bytes in `data`, with the extra row and column.
    fn region_of(data: &[u8], w: usize, h: usize, ps: usize) -> Region<'_> {
        Region {
            data,
            width: w,
            height: h,
            stride: (w + 1) * ps,
            pixel_stride: ps,
            paired: false,
        }
    }

    /// A span that leaves the region or the row is not given to the vector loop: the
    /// portable loop's slice indexing stops it (a panic, not a read outside).
    #[test]
    fn a_span_outside_the_region_is_not_read_unchecked() {
        let (w, h) = (16usize, 8usize);
        let data = vec![7u8; (w + 1) * (h + 1) + PADDING];
        let region = region_of(&data, w, h, 1);
        let inside = Span {
            x: 0,
            y: 0,
            dx: 1 << 16,
            dy: 0,
            count: 8,
            out_stride: 1,
        };
        assert!(span_inside(&region, 8, &[0], &inside));
        assert!(!span_inside(&region, 7, &[0], &inside), "past the row");
        for span in [
            Span {
                x: -(1 << 16),
                ..inside
            },
            Span {
                dy: 1 << 20,
                ..inside
            },
            Span {
                dx: i64::MAX / 4,
                ..inside
            },
            Span {
                y: (4 * h as i64) << 16,
                ..inside
            },
        ] {
            assert!(!span_inside(&region, 8, &[0], &span));
            let mut row = vec![0u8; 8];
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                blend_span::<1, ROWS>(&region, &mut row, [0], &span)
            }));
            assert!(run.is_err(), "a span outside the region stops");
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                blend_span::<1, GATHER>(&region, &mut row, [0], &span)
            }));
            assert!(run.is_err(), "a span outside the region stops");
        }
    }

    /// The loop the warp takes is a vector one exactly where the machine has AVX2, and
    /// `FACECOMPOSE_GATHER` chooses which.
    #[test]
    fn the_warp_takes_a_vector_loop_where_the_machine_has_one() {
        let chosen = vector_loop();
        let (rows, gather) = time_vector_loops();
        eprintln!("warp loop {chosen} (1 rows, 2 gather): rows {rows:?}, gather {gather:?}");
        if !crate::engine::cpu::avx2() {
            assert_eq!(chosen, PORTABLE);
            return;
        }
        assert!(chosen == ROWS || chosen == GATHER);
        assert!(rows > std::time::Duration::ZERO && gather > std::time::Duration::ZERO);
        match crate::engine::cpu::gather_forced() {
            Some(true) => assert_eq!(chosen, GATHER),
            Some(false) => assert_eq!(chosen, ROWS),
            None => {}
        }
    }

    /// Both vector loops (where the machine has them) write the portable loop's bytes,
    /// for every pixel layout the element uses and spans in every direction.
    #[test]
    fn every_span_writes_the_portable_loops_bytes() {
        eprintln!("bilinear spans: {}", crate::engine::cpu::loops());
        for ps in 1..=4usize {
            let (w, h) = (37usize, 23usize);
            let stride = (w + 1) * ps;
            let mut data: Vec<u8> = (0..stride * (h + 1) + PADDING)
                .map(|i| (i.wrapping_mul(2654435761) >> 7) as u8)
                .collect();
            data[stride * (h + 1)..].fill(0);
            let region = region_of(&data, w, h, ps);
            // The vector loop runs wherever the machine has it.
            assert_eq!(vector_usable(&region), crate::engine::cpu::avx2());
            let m = |v: usize| ((v - 1) << 16) as i64;
            let spans = [
                (0, 0, m(w) / 30, m(h) / 30, 31),
                (m(w), m(h), -(m(w) / 40), -(m(h) / 50), 41),
                (m(w) / 3 + 12345, m(h) - 1, 7919, -3, 17),
                (m(w), 0, -(m(w) / 9), 65536 / 3, 10),
                (5, 7, 0, 0, 8),
                (m(w) / 2, m(h) / 2, 40000, 30000, 3),
                (m(w), m(h), 0, 0, 1),
                (m(w) / 4, m(h) / 4, 30000, 100, 13),
                (m(w) / 8, m(h) / 2, 98304, 0, 12),
                (m(w) * 3 / 4, m(h) / 3, -110000, 5, 9),
                (m(w) / 5, m(h) / 3, 70000, -900, 4),
                // Groups whose points step down (or up) a source row.
                (m(w) / 4, m(h) / 4 + 60000, 50000, 3000, 24),
                (m(w) / 2, m(h) / 2 + 4000, -40000, -2500, 19),
                (m(w) / 3, m(h) / 3 + 30000, 70000, 9000, 8),
                // Groups whose points cross two to five source rows.
                (m(w) / 4, m(h) / 4 + 50000, 60000, 20000, 27),
                (m(w) / 5, m(h) / 5, 50000, 30000, 16),
                (m(w) / 2, m(h) - 1, -30000, -25000, 21),
                (m(w) / 3, m(h) - 2 * 65536 - 1000, 30000, 12000, 11),
                (m(w) / 6, m(h) / 6 + 1000, 65536, 40000, 14),
                (m(w) / 2, m(h) / 2, 20000, 60000, 11),
                // Groups on one source row spread over fifteen pixels (the most a
                // group's row load takes), sixteen and more (gathered).
                (m(w) / 10 + 1000, m(h) / 3, 131072, 0, 8),
                (m(w) / 10 + 33000, m(h) / 3 + 7, 131072, 0, 16),
                (m(w) / 10, m(h) / 2, 163840, 0, 9),
                (216269, m(h) / 2, 140435, 0, 8),
                (m(w) * 9 / 10, m(h) / 2, -163840, 0, 12),
            ];
            for (x, y, dx, dy, count) in spans {
                let span = Span {
                    x,
                    y,
                    dx,
                    dy,
                    count,
                    out_stride: ps,
                };
                // Every channel of the pixel, and for four-byte pixels also three of the
                // four (the x formats): the fourth byte is kept.
                let layouts: Vec<Vec<usize>> = if ps == 4 {
                    vec![(0..4).collect(), vec![1, 2, 3], vec![0, 1, 2]]
                } else {
                    vec![(0..ps).collect()]
                };
                for offsets in layouts {
                    let before: Vec<u8> = (0..count * ps).map(|i| (i * 37 % 256) as u8).collect();
                    let (mut rows, mut gather) = (before.clone(), before.clone());
                    let mut portable = before.clone();
                    match offsets[..] {
                        [a] => {
                            blend_span::<1, ROWS>(&region, &mut rows, [a], &span);
                            blend_span::<1, GATHER>(&region, &mut gather, [a], &span);
                        }
                        [a, b] => {
                            blend_span::<2, ROWS>(&region, &mut rows, [a, b], &span);
                            blend_span::<2, GATHER>(&region, &mut gather, [a, b], &span);
                        }
                        [a, b, c] => {
                            blend_span::<3, ROWS>(&region, &mut rows, [a, b, c], &span);
                            blend_span::<3, GATHER>(&region, &mut gather, [a, b, c], &span);
                        }
                        [a, b, c, d] => {
                            blend_span::<4, ROWS>(&region, &mut rows, [a, b, c, d], &span);
                            blend_span::<4, GATHER>(&region, &mut gather, [a, b, c, d], &span);
                        }
                        _ => unreachable!(),
                    }
                    for k in 0..count {
                        let (cx, cy) = (x + k as i64 * dx, y + k as i64 * dy);
                        assert!((0..=m(w)).contains(&cx) && (0..=m(h)).contains(&cy));
                        for &off in &offsets {
                            blend::<1>(&region, &mut portable, k * ps, [off], cx, cy, ps, stride);
                        }
                    }
                    // One-byte pixels also from the copy with paired rows, every loop.
                    let mut from_pairs = Vec::new();
                    if ps == 1 {
                        let pairs = pair_region(&data, w, h);
                        let paired = Region::paired_of(&pairs, w, h);
                        for (name, k) in [("paired rows", 0), ("paired gather", 1)] {
                            let mut out = before.clone();
                            if k == 0 {
                                blend_span::<1, ROWS>(&paired, &mut out, [0], &span);
                            } else {
                                blend_span::<1, GATHER>(&paired, &mut out, [0], &span);
                            }
                            from_pairs.push((name, out));
                        }
                        let mut out = before.clone();
                        blend_span::<1, PORTABLE>(&paired, &mut out, [0], &span);
                        from_pairs.push(("paired portable", out));
                    }
                    for (name, fast) in [("rows", rows), ("gather", gather)]
                        .into_iter()
                        .chain(from_pairs)
                    {
                        assert_eq!(
                            fast, portable,
                            "{name} loop, pixel stride {ps}, channels {offsets:?}, \
                             span {x} {y} {dx} {dy}"
                        );
                    }
                }
            }
        }
    }
}
