//! A frame region warped onto itself between two shapes of one mesh, in place: the
//! composition's warp (paper Sec. III-C). Each plane's region is copied once (the
//! source; [`Resampling::Sharp`], filtered into coefficients by [`super::prefilter`],
//! of each row only the columns that the moving triangles' samples read: a face's
//! moving part is an oval, three quarters of its box), and every triangle that moves is
//! drawn in row spans of fixed-point bilinear samples ([`super::bilinear`]). On one
//! thread this goes a band of rows at a time: the rows a band may read copied, then the
//! band drawn, while both are in the cache (a sample lies no further above or below its
//! pixel than a moving corner does). With `parallel`, every row is copied first, and the
//! lower half of the rows is copied and drawn by the helper thread
//! ([`crate::engine::parallel`]). The same bytes either way.

use glam::Vec2;

use super::bilinear::{
    GATHER, PADDING, PORTABLE, ROWS, Region, Span, blend, blend_span_with, gathers_fast, pair_rows,
    vector_loop, vector_usable,
};
use super::prefilter::{BLOCK, Needed, Rows, SHIFT};
use super::{Plane, Resampling};
use crate::engine::mesh::signed_area2;
use crate::engine::parallel;

/// A triangle whose corners all move less than this (px) is left untouched.
pub const STILL: f32 = 1.0 / 32.0;

/// The buffers of a region warp, kept between frames so that a warp allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct RegionWarp {
    /// The two shapes in the coordinates of the region of the plane being warped.
    plane_source: Vec<Vec2>,
    plane_target: Vec<Vec2>,
    /// The triangles that move.
    moving: Vec<[u32; 3]>,
    /// The region copies a warp reads, one per plane warped together.
    scratch: [Vec<u8>; 2],
    /// The copies' filter rows, one per plane and half of the rows.
    filters: [[Rows; 2]; 2],
    /// Filtered: the columns each copy row's samples read, and the blocks of each
    /// region row that the filter computes (see [`needed_blocks`]).
    read: Vec<[u32; 2]>,
    coefficients: Vec<[u32; 2]>,
    along_x: Vec<[u32; 2]>,
}

/// How a region warp goes: on one thread or two (the same bytes), and how it samples.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WarpOptions {
    pub parallel: bool,
    pub resampling: Resampling,
}

/// Bytes of a region copy's rows that one step of a warp on one thread copies and then
/// draws, so that the rows it reads and writes are still in the core's cache.
const BAND_BYTES: usize = 96 << 10;

impl RegionWarp {
    /// Warps `planes` (one or two, of one geometry, each valid) in place from `source`
    /// to `target` (frame pixels, corners of `triangles`): every pixel inside a
    /// triangle that moves takes the sample (`resampling`) at its point in the source
    /// triangle. `moving(frame width, frame height)` is the frame box (exclusive ends)
    /// that those triangles read and write.
    pub fn warp(
        &mut self,
        triangles: &[[u32; 3]],
        source: &[Vec2],
        target: &[Vec2],
        moving: impl Fn(usize, usize) -> (usize, usize, usize, usize),
        planes: &mut [&mut Plane],
        WarpOptions {
            parallel,
            resampling,
        }: WarpOptions,
    ) {
        let Some(plane) = planes.first() else {
            return;
        };
        if planes.len() > 2 || planes.iter().any(|p| !p.is_valid()) || source.is_empty() {
            return;
        }
        let (sx, sy) = (plane.log2_sub.0, plane.log2_sub.1);
        let fw = plane.width << sx;
        let fh = plane.height << sy;
        let (x0, y0, x1, y1) = moving(fw, fh);
        let (px0, py0) = (x0 >> sx, y0 >> sy);
        let px1 = (x1.div_ceil(1 << sx)).min(plane.width);
        let py1 = (y1.div_ceil(1 << sy)).min(plane.height);
        if px1 <= px0 || py1 <= py0 {
            return;
        }
        let (bw, bh) = (px1 - px0, py1 - py0);
        let ps = plane.pixel_stride;
        let origin = Vec2::new(px0 as f32, py0 as f32);
        let RegionWarp {
            plane_source,
            plane_target,
            moving,
            scratch,
            filters,
            read,
            coefficients,
            along_x,
        } = self;
        plane_source.clear();
        plane_source.extend(source.iter().map(|&p| plane.to_plane(p) - origin));
        plane_target.clear();
        plane_target.extend(target.iter().map(|&p| plane.to_plane(p) - origin));
        // The triangles that move, and how far above or below its pixel a sample of
        // theirs lies at most (region rows): the source point minus the pixel is affine
        // on a triangle, so no further than at a corner.
        moving.clear();
        let mut reach = 0.0f32;
        for tri in triangles {
            let (Some(s), Some(d)) = (corners(plane_source, tri), corners(plane_target, tri))
            else {
                continue;
            };
            if (0..3).all(|k| (s[k] - d[k]).abs().max_element() < STILL) {
                continue;
            }
            moving.push(*tri);
            for k in 0..3 {
                let dy = (s[k].y - d[k].y).abs();
                // (A corner that is not finite: every row may be read.)
                reach = if dy.is_finite() {
                    reach.max(dy)
                } else {
                    f32::INFINITY
                };
            }
        }
        if moving.is_empty() {
            return;
        }
        // Sharp: the copies hold coefficients, sampled at the shift (see `prefilter`).
        let filtered = resampling == Resampling::Sharp && plane.log2_sub == (0, 0);
        if filtered {
            plane_source
                .iter_mut()
                .for_each(|p| *p += Vec2::splat(SHIFT));
        }
        let channels = plane.channels;
        // The sources: a copy of each plane's region, with its last column and row
        // repeated once (the bilinear neighbours of the edge pixels; filtered, the
        // coefficients of the next column and of the last row again), and the sampler's
        // padding. Where the gather loop reads one-byte pixels, each row of the copy
        // holds the row below too, interleaved (`paired`: one read a sample; the other
        // loops read such a copy one sample at a time).
        let layout = CopyLayout::new((px0, py0), (bw, bh), (ps, channels), filtered);
        let (row, rows) = (layout.row, layout.rows);
        let n = planes.len();
        if filtered {
            read_columns(moving, plane_source, (bw, bh, rows), read);
            needed_blocks(&layout, read, plane.height - py0, coefficients, along_x);
        }
        let needed = filtered.then_some(Needed {
            first: py0,
            coefficients,
            along_x,
        });
        let needed = needed.as_ref();
        if filtered {
            // Both halves' filters grown now, not on the first frame whose face is large
            // enough to split.
            let halves = if parallel { 2 } else { 1 };
            for rows in filters[..halves].iter_mut().flat_map(|f| &mut f[..n]) {
                rows.reserve((bw + 1) * ps);
            }
        }
        for scratch in &mut scratch[..n] {
            // (Of the same length as on the last frame, no byte is written here; grown,
            // with room for the face to come nearer.)
            let len = rows * row + PADDING;
            if scratch.capacity() < len {
                scratch.reserve_exact(len + len / 2 - scratch.len());
            }
            scratch.resize(len, 0);
            scratch[rows * row..].fill(0);
        }
        let (stride, offsets) = (plane.stride, plane.offsets);
        let out = |rows| PlaneRows {
            stride,
            pixel_stride: ps,
            x0: px0,
            rows,
            channels,
            offsets,
        };
        // The region's rows in two halves, the lower one from region row `split` on,
        // copied and then warped by the helper thread (the copy's extra last row goes
        // with the lower half).
        let split = parallel::split_row(parallel, (0, bh), bw * bh);
        if split < bh {
            // Every row copied before either half writes one.
            let mut upper: [&mut [u8]; 2] = [&mut [], &mut []];
            let mut lower: [&mut [u8]; 2] = [&mut [], &mut []];
            for ((u, l), scratch) in upper.iter_mut().zip(&mut lower).zip(&mut scratch[..n]) {
                (*u, *l) = scratch[..rows * row].split_at_mut(split * row);
            }
            let shared = &*planes;
            let [upper_filters, lower_filters] = filters;
            parallel::join(
                true,
                || layout.copy(shared, &mut upper[..n], 0, upper_filters, (needed, read)),
                || {
                    layout.copy(
                        shared,
                        &mut lower[..n],
                        split,
                        lower_filters,
                        (needed, read),
                    )
                },
            );
            let mut upper: [&mut [u8]; 2] = [&mut [], &mut []];
            let mut lower: [&mut [u8]; 2] = [&mut [], &mut []];
            for ((u, l), plane) in upper.iter_mut().zip(&mut lower).zip(planes.iter_mut()) {
                let at = ((py0 + split) * stride).min(plane.data.len());
                (*u, *l) = plane.data[py0 * stride..].split_at_mut(at - py0 * stride);
            }
            let job = Job::new(moving, plane_source, plane_target);
            job.with_regions(&layout, &scratch[..n], |job| {
                parallel::join(
                    true,
                    || warp_rows(job, &out((0, split)), &mut upper[..n]),
                    || warp_rows(job, &out((split, bh)), &mut lower[..n]),
                )
            });
            return;
        }
        // On one thread, a band of rows at a time: the rows its samples may read (and
        // the rows the copy reads from the frame) copied first, then the band drawn.
        let reach = if reach.is_finite() {
            reach.ceil() as usize + 1
        } else {
            rows
        };
        let band = (BAND_BYTES / row).max(16);
        let mut copied = 0;
        let mut first = 0;
        while first < bh {
            let last = (first + band).min(bh);
            let need = (last + reach + 2).min(rows);
            if need > copied {
                let mut dst: [&mut [u8]; 2] = [&mut [], &mut []];
                for (d, scratch) in dst.iter_mut().zip(&mut scratch[..n]) {
                    *d = &mut scratch[copied * row..need * row];
                }
                let columns = (needed, &read[..]);
                layout.copy(planes, &mut dst[..n], copied, &mut filters[0], columns);
                copied = need;
            }
            let mut outs: [&mut [u8]; 2] = [&mut [], &mut []];
            for (o, plane) in outs.iter_mut().zip(planes.iter_mut()) {
                let at = ((py0 + first) * stride).min(plane.data.len());
                *o = &mut plane.data[at..];
            }
            let job = Job::new(moving, plane_source, plane_target);
            job.with_regions(&layout, &scratch[..n], |job| {
                warp_rows(job, &out((first, last)), &mut outs[..n])
            });
            first = last;
        }
    }
}

/// Triangle `tri`'s corners in `points`, if they are all there.
fn corners(points: &[Vec2], tri: &[u32; 3]) -> Option<[Vec2; 3]> {
    let [a, b, c] = tri.map(|i| points.get(i as usize).copied());
    Some([a?, b?, c?])
}

/// Into `read`, the columns (first and last) of each of a copy's `rows` rows that the
/// samples of the triangles `moving` read (their corners `source`, in region pixels, the
/// region `width` pixels wide and `height` tall): each triangle's source box, with the
/// bilinear neighbours to the right and below, clamped as the samples are (a row with
/// none: first past last). A corner that is not finite: every column of every row.
fn read_columns(
    moving: &[[u32; 3]],
    source: &[Vec2],
    (width, height, rows): (usize, usize, usize),
    read: &mut Vec<[u32; 2]>,
) {
    sized(read, rows, [u32::MAX, 0]);
    if width == 0 || height == 0 || rows == 0 {
        return;
    }
    // A span's fixed-point steps put its last samples a little past its triangle.
    const MARGIN: f32 = 1.0 / 16.0;
    // A sample's pixel (clamped to the region) and its neighbour, from `v`'s floor.
    let at = |v: f32, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
    for tri in moving {
        let Some(s) = corners(source, tri) else {
            continue;
        };
        let lo = s[0].min(s[1]).min(s[2]) - MARGIN;
        let hi = s[0].max(s[1]).max(s[2]) + MARGIN;
        if !(lo.is_finite() && hi.is_finite()) {
            read.fill([0, width as u32]);
            return;
        }
        let (x0, x1) = (at(lo.x, width), at(hi.x, width) + 1);
        let (y0, y1) = (at(lo.y, height), (at(hi.y, height) + 1).min(rows - 1));
        for r in &mut read[y0.min(rows - 1)..=y1] {
            r[0] = r[0].min(x0 as u32);
            r[1] = r[1].max(x1 as u32);
        }
    }
}

/// `v` set to `len` copies of `value`, grown with room for a face that comes nearer (no
/// allocation from frame to frame).
fn sized<T: Clone>(v: &mut Vec<T>, len: usize, value: T) {
    v.clear();
    if v.capacity() < len {
        v.reserve_exact(len + len / 2);
    }
    v.resize(len, value);
}

/// From the columns each copy row reads (`read`, [`read_columns`]), the blocks of each
/// region row that the filter computes: `coefficients`, of the plane rows a copy row
/// holds (two when paired; the copy's rows past the region's repeat its last);
/// `along_x`, of the four plane rows from each of those down (the plane's last row,
/// `height` rows from the region's first, repeated below it). A row that nothing reads:
/// no block (first past last).
fn needed_blocks(
    layout: &CopyLayout,
    read: &[[u32; 2]],
    height: usize,
    coefficients: &mut Vec<[u32; 2]>,
    along_x: &mut Vec<[u32; 2]>,
) {
    let bh = layout.y1 - layout.y0;
    let ps = layout.pixel_stride;
    let none = [u32::MAX, 0];
    let widen = |b: &mut [u32; 2], by: [u32; 2]| *b = [b[0].min(by[0]), b[1].max(by[1])];
    sized(coefficients, bh, none);
    sized(along_x, (bh + 3).min(height), none);
    if bh == 0 || height == 0 {
        return;
    }
    let row = |k: usize| k.min(bh - 1);
    for (k, &[lo, hi]) in read.iter().enumerate() {
        if lo > hi {
            continue;
        }
        let (lo, hi) = (lo as usize * ps, (hi as usize + 1) * ps);
        let blocks = [(lo / BLOCK) as u32, hi.div_ceil(BLOCK) as u32];
        widen(&mut coefficients[row(k)], blocks);
        if layout.paired {
            widen(&mut coefficients[row(k + 1)], blocks);
        }
    }
    // (Widening by a row that nothing reads, `none`, changes nothing.)
    for (f, &b) in coefficients.iter().enumerate() {
        for t in 0..4 {
            widen(&mut along_x[(f + t).min(height - 1)], b);
        }
    }
}

/// How a warp copies a plane's region (see [`RegionWarp::warp`]): `rows` rows of `row`
/// bytes, copy row `k` the region's row `k` of `width` pixels of `pixel_stride` bytes
/// from frame column `x0` and row `y0` (clamped to row `y1 − 1`) and one pixel more
/// (its last pixel repeated; `filtered`, their coefficients, see [`super::prefilter`]);
/// `paired`, interleaved with the region's row `k + 1`. The region has rows `y0..y1`.
struct CopyLayout {
    paired: bool,
    filtered: bool,
    row: usize,
    rows: usize,
    x0: usize,
    y0: usize,
    y1: usize,
    width: usize,
    pixel_stride: usize,
}

impl CopyLayout {
    /// The copy of the `width × height` region from frame column `x0` and row `y0` of a
    /// plane of `ps`-byte pixels, `channels` of their bytes warped: paired where the
    /// gather loop reads one-byte pixels.
    fn new(
        (x0, y0): (usize, usize),
        (width, height): (usize, usize),
        (ps, channels): (usize, usize),
        filtered: bool,
    ) -> CopyLayout {
        let paired = ps == 1 && channels == 1 && gathers_fast();
        CopyLayout {
            paired,
            filtered,
            row: if paired {
                2 * (width + 1)
            } else {
                (width + 1) * ps
            },
            rows: if paired { height } else { height + 1 },
            x0,
            y0,
            y1: y0 + height,
            width,
            pixel_stride: ps,
        }
    }

    /// The region a warp samples in `data`, a copy laid out so.
    fn region<'a>(&self, data: &'a [u8]) -> Region<'a> {
        Region {
            data,
            width: self.width,
            height: self.y1 - self.y0,
            stride: self.row,
            pixel_stride: self.pixel_stride,
            paired: self.paired,
        }
    }

    /// Copy rows `first..` into `dst` (one per plane, each holding whole rows from row
    /// `first` on), `filtered` through `filters` (one per plane); with `needed`, of each
    /// row only the blocks it names, a paired row only the columns `read` names (see
    /// [`read_columns`]). Reads the planes' rows from `y0 + first` down (and columns from
    /// `x0` right; filtered, three more of each than it writes).
    fn copy(
        &self,
        planes: &[&mut Plane],
        dst: &mut [&mut [u8]],
        first: usize,
        filters: &mut [Rows],
        (needed, read): (Option<&Needed>, &[[u32; 2]]),
    ) {
        let (bw, ps) = (self.width, self.pixel_stride);
        let pixels = bw + 1;
        // The frame row of copy row `k`.
        let row_of = |k: usize| (self.y0 + first + k).min(self.y1 - 1);
        for ((plane, dst), rows) in planes.iter().zip(dst.iter_mut()).zip(filters.iter_mut()) {
            if !self.filtered {
                let at = |k: usize| {
                    let s = row_of(k) * plane.stride + self.x0 * ps;
                    &plane.data[s..s + bw * ps]
                };
                for (k, d) in dst.chunks_exact_mut(self.row).enumerate() {
                    if self.paired {
                        pair_rows(at(k), at(k + 1), d);
                        continue;
                    }
                    let (pixels, last) = d.split_at_mut(bw * ps);
                    let source = at(k);
                    pixels.copy_from_slice(source);
                    last.copy_from_slice(&source[(bw - 1) * ps..]);
                }
                continue;
            }
            rows.start(plane, pixels);
            for (k, d) in dst.chunks_exact_mut(self.row).enumerate() {
                if self.paired {
                    // The columns this row's samples read, of both its plane rows.
                    let [lo, hi] = needed
                        .and(read.get(first + k))
                        .map_or([0, bw], |c| c.map(|v| v as usize));
                    if lo > hi {
                        continue;
                    }
                    let rows_k = (row_of(k), row_of(k + 1));
                    let (upper, lower) = rows.pair(plane, self.x0, rows_k, needed);
                    pair_rows(&upper[lo..=hi], &lower[lo..=hi], &mut d[2 * lo..2 * hi + 2]);
                } else {
                    rows.filtered(plane, self.x0, row_of(k), needed, &mut d[..pixels * ps]);
                }
            }
        }
    }
}

/// Draws the rows `out` names of every moving triangle of `job` into `outs` (one per
/// plane, each starting at the plane's row of region row `out.rows.0`).
fn warp_rows(job: &Job, out: &PlaneRows, outs: &mut [&mut [u8]]) {
    let o = out.offsets;
    match out.channels {
        1 => warp_plane::<1>(job, out, outs, [o[0]]),
        2 => warp_plane::<2>(job, out, outs, [o[0], o[1]]),
        3 => warp_plane::<3>(job, out, outs, [o[0], o[1], o[2]]),
        _ => warp_plane::<4>(job, out, outs, o),
    }
}

/// One geometry's warp: the render mesh's triangles that move, with their corners in
/// region coordinates, and the region copies it reads (one per plane, laid out alike).
struct Job<'a> {
    triangles: &'a [[u32; 3]],
    source: &'a [Vec2],
    target: &'a [Vec2],
    regions: &'a [Region<'a>],
}

impl<'a> Job<'a> {
    /// The job of drawing `triangles` between the two shapes, with no region yet.
    fn new(triangles: &'a [[u32; 3]], source: &'a [Vec2], target: &'a [Vec2]) -> Job<'a> {
        Job {
            triangles,
            source,
            target,
            regions: &[],
        }
    }

    /// `f` of this job reading the region copies `copies` (one per plane) laid out as
    /// `layout`.
    fn with_regions<R>(
        &self,
        layout: &CopyLayout,
        copies: &[Vec<u8>],
        f: impl FnOnce(&Job) -> R,
    ) -> R {
        let regions: [Region; 2] =
            std::array::from_fn(|k| layout.region(copies.get(k).map_or(&[][..], |c| &c[..])));
        f(&Job {
            regions: &regions[..copies.len().min(2)],
            ..*self
        })
    }
}

/// Every triangle that moves: compiled for AVX2 with the vector spans where the machine
/// and the region allow, else portable.
fn warp_plane<const N: usize>(
    job: &Job,
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
) {
    #[cfg(target_arch = "x86_64")]
    if job.regions.iter().all(vector_usable) {
        // SAFETY: AVX2 is present and the regions suit the vector loop.
        // (The gather loop made for the usual pixel strides: one byte, a plane of
        // luma or chroma; four, RGBx and its kin.)
        unsafe {
            match (vector_loop(), out.pixel_stride) {
                (GATHER, 1) => warp_plane_avx2::<N, GATHER, 1>(job, out, outs, offsets),
                (GATHER, 4) => warp_plane_avx2::<N, GATHER, 4>(job, out, outs, offsets),
                (GATHER, _) => warp_plane_avx2::<N, GATHER, 0>(job, out, outs, offsets),
                _ => warp_plane_avx2::<N, ROWS, 0>(job, out, outs, offsets),
            }
        };
        return;
    }
    // SAFETY: the portable loop has no precondition.
    unsafe { warp_triangles::<N, PORTABLE, 0>(job, out, outs, offsets) };
}

/// # Safety
/// As [`blend_span_with`] for a vector `LOOP`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn warp_plane_avx2<const N: usize, const LOOP: u8, const PS: usize>(
    job: &Job,
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
) {
    // SAFETY: compiled for AVX2; the caller checked the regions.
    unsafe { warp_triangles::<N, LOOP, PS>(job, out, outs, offsets) };
}

/// # Safety
/// As [`blend_span_with`] for `LOOP`.
#[inline(always)]
unsafe fn warp_triangles<const N: usize, const LOOP: u8, const PS: usize>(
    job: &Job,
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
) {
    let (top, bottom) = (out.rows.0 as f32, out.rows.1 as f32 - 1.0);
    for tri in job.triangles {
        let s = tri.map(|i| job.source[i as usize]);
        let d = tri.map(|i| job.target[i as usize]);
        // A triangle wholly above or below the rows has none of them (as
        // `warp_triangle` would find).
        if d.iter().all(|p| p.y < top) || d.iter().all(|p| p.y > bottom) {
            continue;
        }
        // SAFETY: passed on.
        unsafe { warp_triangle::<N, LOOP, PS>(job.regions, out, outs, offsets, s, d) };
    }
}

/// The rows of the region a warp writes, `rows.0..rows.1`, and where region pixel
/// (x, y) of them is in the planes' bytes it is given (which start at row `rows.0`).
struct PlaneRows {
    stride: usize,
    pixel_stride: usize,
    x0: usize,
    rows: (usize, usize),
    /// The plane's channels and their byte offsets in a pixel.
    channels: usize,
    offsets: [usize; 4],
}

/// Writes every pixel whose center lies in the destination triangle `d` (region
/// coordinates) with the bilinear sample of `region` at the corresponding point of the
/// source triangle `s`: row spans, the source point stepped incrementally along a row
/// (the map is affine on a triangle), fixed-point weights.
///
/// # Safety
/// As [`blend_span_with`] for `LOOP`.
#[inline(always)]
unsafe fn warp_triangle<const N: usize, const LOOP: u8, const PS: usize>(
    regions: &[Region],
    out: &PlaneRows,
    outs: &mut [&mut [u8]],
    offsets: [usize; N],
    s: [Vec2; 3],
    d: [Vec2; 3],
) {
    let Some(region) = regions.first() else {
        return;
    };
    let area = signed_area2(d[0], d[1], d[2]);
    if area.abs() < 1e-6 || !area.is_finite() {
        return;
    }
    // The affine map destination → source: src = s0 + M · (p − d0), with M = S · D⁻¹
    // for the edge matrices D = [d1 − d0, d2 − d0], S = [s1 − s0, s2 − s0].
    let (e1, e2) = (d[1] - d[0], d[2] - d[0]);
    let (f1, f2) = (s[1] - s[0], s[2] - s[0]);
    let inv = 1.0 / area;
    // D⁻¹ = [e2.y −e2.x; −e1.y e1.x] / det
    let col_x = (f1 * e2.y - f2 * e1.y) * inv; // ∂src/∂x
    let col_y = (f2 * e1.x - f1 * e2.x) * inv; // ∂src/∂y
    let maxx = (region.width - 1) as f32;
    let maxy = (region.height - 1) as f32;
    // Rounding: one instruction where compiled for AVX2 (SSE4.1), else without libm.
    let vector = LOOP != PORTABLE;
    let ceil = |v: f32| if vector { v.ceil() } else { ceil(v) };
    let floor = |v: f32| if vector { v.floor() } else { floor(v) };
    // The corners from top to bottom; the long edge v0 → v2 bounds every row on one
    // side, v0 → v1 and then v1 → v2 on the other. Each edge's x(y) is taken from its
    // upper end, so that neighbouring triangles agree on their shared edge.
    let mut v = d;
    v.sort_unstable_by(|a, b| a.y.total_cmp(&b.y));
    let [v0, v1, v2] = v;
    // (The corners are finite: the area check above returned otherwise.)
    let lo_y = ceil(v0.y).max(out.rows.0 as f32);
    let hi_y = floor(v2.y).min(maxy).min(out.rows.1 as f32 - 1.0);
    if lo_y > hi_y {
        return;
    }
    let slope = |a: Vec2, b: Vec2| (b.x - a.x) / (b.y - a.y);
    let (s02, s01, s12) = (slope(v0, v2), slope(v0, v1), slope(v1, v2));
    const EPS: f32 = 1e-4;
    let fix = |v: f32| (v * 65536.0) as i64;
    let (dsx, dsy) = (fix(col_x.x), fix(col_x.y));
    let (mx, my) = (fix(maxx), fix(maxy));
    let (ps, stride) = (region.pixel_stride, region.stride);
    // A horizontal lower edge ends at its upper corner: its x is v1.x on its row.
    let s12 = if v2.y > v1.y { s12 } else { 0.0 };
    let (first, last) = (lo_y as usize, hi_y as usize);
    // Rows are set up eight at a time with no branch (the compiler vectorizes the
    // batch), then drawn one by one.
    const BATCH: usize = 8;
    let mut bounds = [[0i32; BATCH]; 2];
    let mut start_point = [[0i32; BATCH]; 2];
    for batch in (first..=last).step_by(BATCH) {
        for k in 0..BATCH {
            let yf = (batch + k) as f32;
            // The span of this row inside the triangle: the long edge and the short
            // one at this height.
            let long = v0.x + (yf - v0.y) * s02;
            let upper = v0.x + (yf - v0.y) * s01;
            let lower = v1.x + (yf - v1.y) * s12;
            let short = if yf < v1.y { upper } else { lower };
            // (Neither bound is NaN: `max` and `min` drop a NaN operand; both lie in
            // 0..=maxx where the row is not empty.)
            let xl = ceil(long.min(short) - EPS).max(0.0);
            let xr = floor(long.max(short) + EPS).min(maxx);
            let p = s[0] + col_x * (xl - d[0].x) + col_y * (yf - d[0].y);
            bounds[0][k] = xl as i32;
            bounds[1][k] = if xl > xr { -1 } else { xr as i32 };
            // The source point in 16.16 fixed point, stepped along the row (one 2^15
            // pixels away saturates; its row then takes the clamped path).
            start_point[0][k] = (p.x * 65536.0) as i32;
            start_point[1][k] = (p.y * 65536.0) as i32;
        }
        for k in 0..BATCH.min(last + 1 - batch) {
            let y = batch + k;
            let (xa, xb) = (bounds[0][k], bounds[1][k]);
            if xb < xa {
                continue;
            }
            let (xa, xb) = (xa as usize, xb as usize);
            let (sx, sy) = (start_point[0][k] as i64, start_point[1][k] as i64);
            let base = (y - out.rows.0) * out.stride + out.x0 * out.pixel_stride;
            // This row's destination pixels, whole (the plane holds every byte of each).
            let (start, end) = (
                base + xa * out.pixel_stride,
                base + (xb + 1) * out.pixel_stride,
            );
            let n = (xb - xa) as i64;
            // Where the whole span reads inside the region (the usual case), no clamping.
            let inside = |v: i64, m: i64| (0..=m).contains(&v);
            let (ex, ey) = (sx + n * dsx, sy + n * dsy);
            let ops = out.pixel_stride;
            if inside(sx, mx) && inside(ex, mx) && inside(sy, my) && inside(ey, my) {
                let span = Span {
                    x: sx,
                    y: sy,
                    dx: dsx,
                    dy: dsy,
                    count: xb - xa + 1,
                    out_stride: ops,
                };
                // Each plane's row (one or two planes, the regions of one layout).
                let mut rows: [&mut [u8]; 2] = [&mut [], &mut []];
                for (row, data) in rows.iter_mut().zip(outs.iter_mut()) {
                    *row = &mut data[start..end];
                }
                let rows = &mut rows[..regions.len().min(2)];
                // SAFETY: passed on; both ends, so every point, lie inside the regions.
                unsafe { blend_span_with::<N, LOOP, PS>(regions, rows, offsets, &span) };
            } else {
                for (region, data) in regions.iter().zip(outs.iter_mut()) {
                    let row = &mut data[start..end];
                    let (mut sx, mut sy) = (sx, sy);
                    for k in 0..=xb - xa {
                        let (cx, cy) = (sx.clamp(0, mx), sy.clamp(0, my));
                        sx += dsx;
                        sy += dsy;
                        blend::<N>(region, row, k * ops, offsets, cx, cy, ps, stride);
                    }
                }
            }
        }
    }
}

/// `v.ceil()` for the finite values the warp's bounds take (NaN stays NaN), without a
/// call into libm where the target has no rounding instruction.
#[inline]
fn ceil(v: f32) -> f32 {
    if v.is_nan() || v.abs() >= 8_388_608.0 {
        return v;
    }
    let t = v as i32 as f32;
    if t < v { t + 1.0 } else { t }
}

/// `v.floor()` as [`ceil`].
#[inline]
fn floor(v: f32) -> f32 {
    if v.is_nan() || v.abs() >= 8_388_608.0 {
        return v;
    }
    let t = v as i32 as f32;
    if t > v { t - 1.0 } else { t }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w × h` grid of points (`n × n` cells, two triangles a cell) and its triangles.
    fn grid(w: f32, h: f32, n: u32) -> (Vec<Vec2>, Vec<[u32; 3]>) {
        let at = |i: u32, j: u32| j * (n + 1) + i;
        let points = (0..=n)
            .flat_map(|j| {
                (0..=n).map(move |i| Vec2::new(w * i as f32 / n as f32, h * j as f32 / n as f32))
            })
            .collect();
        let triangles = (0..n)
            .flat_map(|j| {
                (0..n).flat_map(move |i| {
                    [
                        [at(i, j), at(i + 1, j), at(i, j + 1)],
                        [at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)],
                    ]
                })
            })
            .collect();
        (points, triangles)
    }

    /// A `w × h` plane of `ps`-byte pixels, rows packed, its first `channels` bytes a
    /// pixel warped.
    fn packed(data: &mut [u8], (w, h): (usize, usize), ps: usize, channels: usize) -> Plane<'_> {
        Plane {
            data,
            width: w,
            height: h,
            stride: w * ps,
            pixel_stride: ps,
            offsets: [0, 1, 2, 3],
            channels,
            log2_sub: (0, 0),
        }
    }

    /// `f` of the job that draws `triangles` between `source` and `target` (frame
    /// pixels) from the copy of the whole of a `w × h` plane (`frame`) of `ps`-byte
    /// pixels, its first `channels` bytes a pixel warped, laid out as a warp lays it,
    /// every row `filtered` or not, and of the rows a warp of the whole plane writes.
    fn with_whole_copy<R>(
        frame: &[u8],
        (w, h): (usize, usize),
        (ps, channels): (usize, usize),
        filtered: bool,
        (triangles, source, target): (&[[u32; 3]], &[Vec2], &[Vec2]),
        f: impl FnOnce(&Job, &PlaneRows) -> R,
    ) -> R {
        let mut plane_data = frame.to_vec();
        let plane = packed(&mut plane_data, (w, h), ps, channels);
        let layout = CopyLayout::new((0, 0), (w, h), (ps, channels), filtered);
        let mut copy = vec![0u8; layout.rows * layout.row + PADDING];
        layout.copy(
            &[&mut { plane }],
            &mut [&mut copy[..layout.rows * layout.row]],
            0,
            &mut [Rows::default()],
            (None, &[]),
        );
        let regions = [layout.region(&copy)];
        let job = Job {
            triangles,
            source,
            target,
            regions: &regions,
        };
        let out = PlaneRows {
            stride: w * ps,
            pixel_stride: ps,
            x0: 0,
            rows: (0, h),
            channels,
            offsets: [0, 1, 2, 3],
        };
        f(&job, &out)
    }

    /// A fresh region warp of the whole of `plane` (one plane) from `source` to
    /// `target`, its corners of `triangles`; returned for the buffers it kept.
    fn warp_whole(
        (triangles, source, target): (&[[u32; 3]], &[Vec2], &[Vec2]),
        plane: &mut Plane,
        (parallel, resampling): (bool, Resampling),
    ) -> RegionWarp {
        let mut warp = RegionWarp::default();
        let options = WarpOptions {
            parallel,
            resampling,
        };
        warp.warp(
            triangles,
            source,
            target,
            |w, h| (0, 0, w, h),
            &mut [plane],
            options,
        );
        warp
    }

    /// The portable loop's warp of `job` into `data`.
    fn portable_rows(job: &Job, out: &PlaneRows, data: &mut [u8]) {
        let o = out.offsets;
        // SAFETY: the portable loop has no precondition.
        unsafe {
            match out.channels {
                1 => warp_triangles::<1, PORTABLE, 0>(job, out, &mut [&mut data[..]], [0]),
                2 => warp_triangles::<2, PORTABLE, 0>(job, out, &mut [&mut data[..]], [o[0], o[1]]),
                3 => warp_triangles::<3, PORTABLE, 0>(
                    job,
                    out,
                    &mut [&mut data[..]],
                    [o[0], o[1], o[2]],
                ),
                _ => warp_triangles::<4, PORTABLE, 0>(job, out, &mut [&mut data[..]], o),
            }
        }
    }

    /// The points of an `n × n`-cell [`grid`], each inner point (column `i`, row `j`)
    /// moved by `by(i, j)`; the border stays.
    fn inner_moved(points: &[Vec2], n: usize, by: impl Fn(usize, usize) -> Vec2) -> Vec<Vec2> {
        let inner = |i: usize| (1..n).contains(&i);
        points
            .iter()
            .enumerate()
            .map(|(k, &p)| {
                let (i, j) = (k % (n + 1), k / (n + 1));
                if inner(i) && inner(j) {
                    p + by(i, j)
                } else {
                    p
                }
            })
            .collect()
    }

    /// The loop a warp takes for its pixel stride (the vector loop made for one-byte
    /// and four-byte pixels where the machine has it) writes the portable loop's
    /// bytes.
    #[test]
    fn the_warps_loop_for_its_pixel_stride_writes_the_portable_bytes() {
        let (w, h) = (200usize, 160usize);
        let (source, triangles) = grid(w as f32 - 1.0, h as f32 - 1.0, 4);
        let target = inner_moved(&source, 4, |i, j| {
            Vec2::new(3.3 * i as f32 - 5.0, 2.7 * j as f32 - 4.1)
        });
        let layouts = [(1usize, 1usize), (4, 3), (4, 4), (3, 3), (2, 2)];
        for ((ps, channels), filtered) in layouts.into_iter().flat_map(|l| [(l, false), (l, true)])
        {
            let frame: Vec<u8> = (0..w * h * ps).map(|i| (i * 37 % 253) as u8).collect();
            let shapes = (&triangles[..], &source[..], &target[..]);
            let (mut chosen, mut portable) = (frame.clone(), frame.clone());
            with_whole_copy(
                &frame,
                (w, h),
                (ps, channels),
                filtered,
                shapes,
                |job, out| {
                    warp_rows(job, out, &mut [&mut chosen[..]]);
                    portable_rows(job, out, &mut portable);
                },
            );
            assert_ne!(portable, frame, "{ps}-byte pixels: the warp moves pixels");
            assert!(
                chosen == portable,
                "{ps}-byte pixels, {channels} channels: the chosen loop differs from the portable one"
            );
        }
    }

    /// A sharp warp filters of each copy row only the columns its samples read (a face's
    /// moving triangles fill an oval, not their box): where a few inner points of a grid
    /// move, on one-byte and four-byte planes, on one thread and two, it writes the
    /// bytes that a copy filtered over whole rows gives.
    #[test]
    fn a_sharp_warp_filters_only_what_its_samples_read() {
        let (w, h) = (230usize, 170usize);
        let n = 6;
        let (source, triangles) = grid(w as f32 - 1.0, h as f32 - 1.0, n);
        let target = inner_moved(&source, n as usize, |i, j| match (i, j) {
            (2, 2) => Vec2::new(3.4, -2.2),
            (4, 3) => Vec2::new(-2.7, 1.6),
            _ => Vec2::ZERO,
        });
        for ((ps, channels), parallel) in [(1usize, 1usize), (4, 3), (3, 3)]
            .into_iter()
            .flat_map(|l| [(l, false), (l, true)])
        {
            let frame: Vec<u8> = (0..w * h * ps).map(|i| (i * 41 % 251) as u8).collect();
            let mut got = frame.clone();
            let warp = warp_whole(
                (&triangles, &source, &target),
                &mut packed(&mut got, (w, h), ps, channels),
                (parallel, Resampling::Sharp),
            );
            let what = format!("{ps}-byte pixels, parallel {parallel}");
            // Most rows are read only in part.
            let partial = warp
                .read
                .iter()
                .filter(|&&[lo, hi]| lo > 0 || hi < w as u32);
            assert!(partial.count() > h / 2, "{what}: the reads fill the rows");
            // The same warp from a copy filtered over whole rows.
            let moving: Vec<[u32; 3]> = triangles
                .iter()
                .copied()
                .filter(|t| t.iter().any(|&k| source[k as usize] != target[k as usize]))
                .collect();
            let shifted: Vec<Vec2> = source.iter().map(|&p| p + Vec2::splat(SHIFT)).collect();
            let mut want = frame.clone();
            let shapes = (&moving[..], &shifted[..], &target[..]);
            with_whole_copy(&frame, (w, h), (ps, channels), true, shapes, |job, out| {
                warp_rows(job, out, &mut [&mut want[..]])
            });
            assert_ne!(want, frame, "{what}: the warp moves pixels");
            assert!(got == want, "{what}: differs from whole rows filtered");
        }
    }

    /// On one thread the warp copies and draws a band of rows at a time; with the
    /// helper it copies every row first. Where samples lie far above and below their
    /// pixels (further than a band is tall), both write the same bytes, on one-byte and
    /// on four-byte planes: no row is read after it was written.
    #[test]
    fn a_warp_band_by_band_reads_no_row_it_wrote() {
        let (w, h) = (420usize, 400usize);
        let (source, triangles) = grid(w as f32 - 1.0, h as f32 - 1.0, 4);
        // Inner points moved far up and down, and sideways.
        let target = inner_moved(&source, 4, |i, j| {
            let dy = if j % 2 == 0 { 150.0 } else { -130.0 };
            Vec2::new(9.0 * i as f32 - 18.0, dy)
        });
        let resamplings = [Resampling::Sharp, Resampling::Bilinear];
        for ((ps, channels), resampling) in [(1usize, 1usize), (4, 3)]
            .into_iter()
            .flat_map(|l| resamplings.map(|r| (l, r)))
        {
            let frame: Vec<u8> = (0..w * h * ps).map(|i| (i * 31 % 251) as u8).collect();
            let mut outputs = Vec::new();
            for parallel in [false, true] {
                let mut data = frame.clone();
                let mut plane = packed(&mut data, (w, h), ps, channels);
                let shapes = (&triangles[..], &source[..], &target[..]);
                warp_whole(shapes, &mut plane, (parallel, resampling));
                outputs.push(data);
            }
            let what = format!("{ps}-byte pixels, {resampling:?}");
            assert_ne!(outputs[0], frame, "{what}: the warp moves pixels");
            assert!(
                outputs[0] == outputs[1],
                "{what}: band by band differs from all rows first"
            );
        }
    }

    /// A warp that moves a textured picture by fractions of a pixel keeps its fine
    /// detail when sharp (the Laplacian's energy over the moved part against the
    /// picture's), where bilinear samples lose much of it; a whole-pixel move is exact
    /// both ways.
    #[test]
    fn a_sharp_warp_keeps_the_detail_that_a_bilinear_one_loses() {
        let (w, h) = (160usize, 160usize);
        let n = 8;
        let (source, triangles) = grid(w as f32 - 1.0, h as f32 - 1.0, n as u32);
        let texture: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let v = 128.0
                    + 30.0 * (0.9 * x + 0.3 * y).sin()
                    + 20.0 * (2.1 * x - 1.3 * y).sin()
                    + 15.0 * (0.5 * x + 2.4 * y).sin();
                v.round().clamp(0.0, 255.0) as u8
            })
            .collect();
        let laplacian_energy = |p: &[u8]| {
            let at = |x: usize, y: usize| p[y * w + x] as f64;
            let mut e = 0.0;
            for y in 40..120 {
                for x in 40..120 {
                    let l =
                        4.0 * at(x, y) - at(x - 1, y) - at(x + 1, y) - at(x, y - 1) - at(x, y + 1);
                    e += l * l;
                }
            }
            e
        };
        let warped = |by: &dyn Fn(usize, usize) -> Vec2, resampling| {
            let target = inner_moved(&source, n, by);
            let mut data = texture.clone();
            let mut plane = Plane::grey(&mut data, w, h);
            let shapes = (&triangles[..], &source[..], &target[..]);
            warp_whole(shapes, &mut plane, (false, resampling));
            data
        };
        // Fractions of a pixel that change over the picture, as a face's do.
        let fractions = |i: usize, j: usize| Vec2::new(0.13 * i as f32, 0.11 * j as f32 + 0.05);
        let input = laplacian_energy(&texture);
        let kept = |r| laplacian_energy(&warped(&fractions, r)) / input;
        let (sharp, bilinear) = (kept(Resampling::Sharp), kept(Resampling::Bilinear));
        // (Measured: 0.82 and 0.23; its highest frequencies, near the pixels', are
        // where bilinear samples lose the most.)
        assert!(sharp > 0.7, "sharp keeps {sharp:.3} of the detail");
        assert!(bilinear < 0.4, "bilinear keeps {bilinear:.3}");
        // Two whole pixels right, one down: the picture moved, inside; to the byte with
        // bilinear samples, and sharp within what the four taps leave (where the
        // coefficients of a contrast near the whole range of a byte overshoot it, they
        // are clamped, and a pixel moves further from its value).
        for (r, most, mean) in [(Resampling::Sharp, 1, 0.2), (Resampling::Bilinear, 0, 0.0)] {
            let moved = warped(&|_, _| Vec2::new(2.0, 1.0), r);
            let (mut worst, mut sum) = (0, 0.0);
            for y in 30..130 {
                for x in 30..130 {
                    let (got, want) =
                        (moved[y * w + x] as i32, texture[(y - 1) * w + x - 2] as i32);
                    worst = worst.max((got - want).abs());
                    sum += (got - want).abs() as f64;
                }
            }
            assert!(
                worst <= most && sum / 1e4 <= mean,
                "{r:?}: {worst} grey levels off, {:.2} on average",
                sum / 1e4
            );
        }
    }
}
