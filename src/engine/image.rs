//! Image views: a plane slice with width, height, stride and interleaved channels, the
//! only image type the engine reads. Owned images and a 2× box pyramid for training.

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum ImageError {
    #[error(
        "image buffer of {len} bytes is too small for {width}x{height}, stride {stride}, {channels} channel(s)"
    )]
    TooSmall {
        len: usize,
        width: usize,
        height: usize,
        stride: usize,
        channels: usize,
    },
    #[error("image of {width}x{height} with {channels} channel(s) is empty or malformed")]
    Malformed {
        width: usize,
        height: usize,
        channels: usize,
    },
}

/// `width()`, `height()` and `channels()` (bytes per pixel) of an image type whose
/// fields of those names are private.
macro_rules! size_accessors {
    () => {
        #[inline]
        pub fn width(&self) -> usize {
            self.width
        }

        #[inline]
        pub fn height(&self) -> usize {
            self.height
        }

        #[inline]
        pub fn channels(&self) -> usize {
            self.channels
        }
    };
}

/// A borrowed 8-bit image: `channels` interleaved samples per pixel, rows `stride`
/// bytes apart. Its size cannot be changed after [`ImageView::new`] checked it against
/// the bytes:
///
/// ```compile_fail
/// let pixels = [0u8; 4];
/// let mut view = facecompose::engine::image::ImageView::new(&pixels, 2, 2, 2, 1).unwrap();
/// view.width = 4000;
/// ```
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    // Private: `new` checks that `data` holds every pixel, and the samplers (the AVX2
    // ones read without bounds checks) rely on it.
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
    channels: usize,
}

impl<'a> ImageView<'a> {
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
        channels: usize,
    ) -> Result<Self, ImageError> {
        if width == 0 || height == 0 || channels == 0 || stride < width * channels {
            return Err(ImageError::Malformed {
                width,
                height,
                channels,
            });
        }
        let need = stride * (height - 1) + width * channels;
        if data.len() < need {
            return Err(ImageError::TooSmall {
                len: data.len(),
                width,
                height,
                stride,
                channels,
            });
        }
        Ok(ImageView {
            data,
            width,
            height,
            stride,
            channels,
        })
    }

    /// The bytes the view reads (at least `stride · (height − 1) + width · channels`).
    #[inline]
    pub fn bytes(&self) -> &'a [u8] {
        self.data
    }

    size_accessors!();

    /// Bytes from a row to the next.
    #[inline]
    pub fn stride(&self) -> usize {
        self.stride
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize, c: usize) -> u8 {
        self.data[y * self.stride + x * self.channels + c]
    }

    /// Bilinear sample of channel 0 at (x, y), clamped to the border (non-finite
    /// coordinates read pixel (0, 0)): the fitter's inner loop.
    #[inline]
    pub fn sample1(&self, x: f32, y: f32) -> f32 {
        let maxx = (self.width - 1) as f32;
        let maxy = (self.height - 1) as f32;
        // `max` then `min` maps NaN to 0.
        let x = x.max(0.0).min(maxx);
        let y = y.max(0.0).min(maxy);
        let x0 = x as usize;
        let y0 = y as usize;
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let dx = if x0 + 1 < self.width {
            self.channels
        } else {
            0
        };
        let dy = if y0 + 1 < self.height { self.stride } else { 0 };
        let i = y0 * self.stride + x0 * self.channels;
        let p00 = self.data[i] as f32;
        let p10 = self.data[i + dx] as f32;
        let p01 = self.data[i + dy] as f32;
        let p11 = self.data[i + dy + dx] as f32;
        let top = p00 + (p10 - p00) * fx;
        let bottom = p01 + (p11 - p01) * fx;
        top + (bottom - top) * fy
    }

    /// Bilinear sample of every channel at (x, y), pixel centers at integer
    /// coordinates, clamped to the border. Writes `channels` values to `out`.
    #[inline]
    pub fn sample(&self, x: f32, y: f32, out: &mut [f32]) {
        let maxx = (self.width - 1) as f32;
        let maxy = (self.height - 1) as f32;
        let x = if x.is_finite() {
            x.clamp(0.0, maxx)
        } else {
            0.0
        };
        let y = if y.is_finite() {
            y.clamp(0.0, maxy)
        } else {
            0.0
        };
        let x0 = x.floor() as usize;
        let y0 = y.floor() as usize;
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let r0 = y0 * self.stride;
        let r1 = y1 * self.stride;
        let ch = self.channels;
        for (c, o) in out.iter_mut().enumerate().take(ch) {
            let p00 = self.data[r0 + x0 * ch + c] as f32;
            let p10 = self.data[r0 + x1 * ch + c] as f32;
            let p01 = self.data[r1 + x0 * ch + c] as f32;
            let p11 = self.data[r1 + x1 * ch + c] as f32;
            let top = p00 + (p10 - p00) * fx;
            let bottom = p01 + (p11 - p01) * fx;
            *o = top + (bottom - top) * fy;
        }
    }
}

/// An owned, tightly packed 8-bit image.
#[derive(Clone, Debug, PartialEq)]
pub struct OwnedImage {
    // Private: `data` holds exactly `width · height · channels` bytes, which `view` relies
    // on.
    data: Vec<u8>,
    width: usize,
    height: usize,
    channels: usize,
}

impl OwnedImage {
    pub fn new(width: usize, height: usize, channels: usize) -> OwnedImage {
        OwnedImage {
            data: vec![0; width * height * channels],
            width,
            height,
            channels,
        }
    }

    /// An image of tightly packed rows: `data` must hold `width · height · channels` bytes.
    pub fn from_raw(
        data: Vec<u8>,
        width: usize,
        height: usize,
        channels: usize,
    ) -> Result<OwnedImage, ImageError> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(ImageError::Malformed {
                width,
                height,
                channels,
            });
        }
        if data.len() != width * height * channels {
            return Err(ImageError::TooSmall {
                len: data.len(),
                width,
                height,
                stride: width * channels,
                channels,
            });
        }
        Ok(OwnedImage {
            data,
            width,
            height,
            channels,
        })
    }

    size_accessors!();

    /// A one-channel image as RGB, each grey level in all three channels (other images
    /// as they are).
    pub fn grey_to_rgb(&self) -> OwnedImage {
        if self.channels != 1 {
            return self.clone();
        }
        OwnedImage {
            data: self.data.iter().flat_map(|&v| [v, v, v]).collect(),
            width: self.width,
            height: self.height,
            channels: 3,
        }
    }

    /// The pixels, row after row.
    #[inline]
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// The pixels to write (the size stays).
    #[inline]
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    pub fn view(&self) -> ImageView<'_> {
        ImageView {
            data: &self.data,
            width: self.width,
            height: self.height,
            stride: self.width * self.channels,
            channels: self.channels,
        }
    }

    /// From an RGB8 image of the `image` crate.
    pub fn from_rgb(img: &image::RgbImage) -> OwnedImage {
        OwnedImage {
            data: img.as_raw().clone(),
            width: img.width() as usize,
            height: img.height() as usize,
            channels: 3,
        }
    }

    pub fn to_rgb(&self) -> Option<image::RgbImage> {
        let data = match self.channels {
            3 => self.data.clone(),
            1 => self.data.iter().flat_map(|&v| [v, v, v]).collect(),
            _ => return None,
        };
        image::RgbImage::from_raw(self.width as u32, self.height as u32, data)
    }

    /// Luma (BT.601) of an RGB image; a copy of a grey one.
    pub fn to_gray(&self) -> OwnedImage {
        if self.channels == 1 {
            return self.clone();
        }
        let data = self
            .data
            .chunks_exact(self.channels)
            .map(|p| {
                let y = 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
                y.round().clamp(0.0, 255.0) as u8
            })
            .collect();
        OwnedImage {
            data,
            width: self.width,
            height: self.height,
            channels: 1,
        }
    }

    /// The image flipped left to right (pixel `x` goes to `width − 1 − x`).
    pub fn mirrored(&self) -> OwnedImage {
        let c = self.channels;
        let mut data = Vec::with_capacity(self.data.len());
        for row in self.data.chunks_exact((self.width * c).max(1)) {
            for px in row.chunks_exact(c.max(1)).rev() {
                data.extend_from_slice(px);
            }
        }
        OwnedImage {
            data,
            width: self.width,
            height: self.height,
            channels: c,
        }
    }

    /// Half size by 2×2 box averaging (odd trailing rows and columns are dropped).
    pub fn half(&self) -> OwnedImage {
        let mut out = OwnedImage::new(0, 0, self.channels);
        half_into(&self.view(), &mut out);
        out
    }
}

/// `src` at half size by 2×2 box averaging, into `out` (reusing its buffer: no
/// allocation once it has held an image of this size).
pub fn half_into(src: &ImageView, out: &mut OwnedImage) {
    half_region_into(src, out, (0, 0, src.width, src.height), false);
}

/// One row of a one-channel 2× reduction: `dst[x]` the rounded mean of `a[2x..2x + 2]`
/// and `b[2x..2x + 2]`; where the machine has AVX2, the same loop compiled for it.
#[inline]
fn half_row(dst: &mut [u8], a: &[u8], b: &[u8]) {
    #[cfg(target_arch = "x86_64")]
    if crate::engine::cpu::avx2() {
        // SAFETY: AVX2 is present (`cpu::avx2` asks the CPU).
        return unsafe { half_row_avx2(dst, a, b) };
    }
    half_row_lanes(dst, a, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn half_row_avx2(dst: &mut [u8], a: &[u8], b: &[u8]) {
    half_row_lanes(dst, a, b);
}

#[inline(always)]
fn half_row_lanes(dst: &mut [u8], a: &[u8], b: &[u8]) {
    for ((d, a), b) in dst.iter_mut().zip(a.chunks_exact(2)).zip(b.chunks_exact(2)) {
        *d = ((a[0] as u16 + a[1] as u16 + b[0] as u16 + b[1] as u16 + 2) / 4) as u8;
    }
}

/// As [`half_into`], but only the output pixels over `(x0, y0, x1, y1)` of `src` are
/// written (the rest of `out` keeps what it had): a tracked face needs only its
/// surroundings. `parallel`: the lower half of a large region's rows on the helper
/// thread (`super::parallel`), the same bytes.
pub fn half_region_into(
    src: &ImageView,
    out: &mut OwnedImage,
    (x0, y0, x1, y1): (usize, usize, usize, usize),
    parallel: bool,
) {
    let w = (src.width / 2).max(1);
    let h = (src.height / 2).max(1);
    let ch = src.channels;
    out.width = w;
    out.height = h;
    out.channels = ch;
    out.data.resize(w * h * ch, 0);
    let (ox0, ox1) = ((x0 / 2).min(w), x1.div_ceil(2).min(w));
    let (oy0, oy1) = ((y0 / 2).min(h), y1.div_ceil(2).min(h));
    if ox0 >= ox1 || oy0 >= oy1 {
        return;
    }
    // Output rows `first..last` into `rows`, whose row 0 is output row `first`.
    let reduce = |rows: &mut [u8], first: usize, last: usize| {
        for y in first..last {
            let at = (y - first) * w;
            reduce_row(
                src,
                &mut rows[(at + ox0) * ch..(at + ox1) * ch],
                y,
                (ox0, ox1),
            );
        }
    };
    let pixels = (ox1 - ox0) * (oy1 - oy0);
    let rows = &mut out.data[oy0 * w * ch..];
    super::parallel::rows(parallel, rows, w * ch, (oy0, oy1), pixels, reduce);
}

/// Output row `y` of a 2× reduction of `src`, pixels `ox0..ox1`, into `dst`.
fn reduce_row(src: &ImageView, dst: &mut [u8], y: usize, (ox0, ox1): (usize, usize)) {
    let ch = src.channels;
    let (r0, r1) = (2 * y, (2 * y + 1).min(src.height - 1));
    let r0 = &src.data[r0 * src.stride..r0 * src.stride + src.width * ch];
    let r1 = &src.data[r1 * src.stride..r1 * src.stride + src.width * ch];
    if ch == 1 && src.width >= 2 * ox1 {
        half_row(dst, &r0[2 * ox0..2 * ox1], &r1[2 * ox0..2 * ox1]);
        return;
    }
    for x in ox0..ox1 {
        let (c0, c1) = (2 * x, (2 * x + 1).min(src.width - 1));
        for c in 0..ch {
            let s = r0[c0 * ch + c] as u32
                + r0[c1 * ch + c] as u32
                + r1[c0 * ch + c] as u32
                + r1[c1 * ch + c] as u32;
            dst[(x - ox0) * ch + c] = ((s + 2) / 4) as u8;
        }
    }
}

/// Octaves of an image, each half the size of the one before, for sampling a texture
/// without aliasing when the face is larger than the reference frame.
pub struct Pyramid {
    pub octaves: Vec<OwnedImage>,
}

impl Pyramid {
    pub fn new(image: OwnedImage, max_octaves: usize) -> Pyramid {
        let mut octaves = vec![image];
        while octaves.len() < max_octaves.max(1) {
            let last = octaves.last().expect("at least one octave");
            if last.width < 16 || last.height < 16 {
                break;
            }
            let next = last.half();
            octaves.push(next);
        }
        Pyramid { octaves }
    }

    /// The octave to sample when the image shape is `ratio` times larger than the
    /// frame shape, and the factor that maps image coordinates into it.
    pub fn octave_for(&self, ratio: f32) -> (ImageView<'_>, f32) {
        let o = octave_for_ratio(ratio, self.octaves.len());
        (self.octaves[o].view(), 1.0 / (1u32 << o) as f32)
    }
}

/// Which of `octaves` octaves (each half the size of the one before) to sample when the
/// face in the image is `ratio` times the size of the reference frame's shape: the
/// largest one where the face is still at least as large as the frame.
pub fn octave_for_ratio(ratio: f32, octaves: usize) -> usize {
    if ratio > 1.0 {
        (ratio.log2().floor() as usize).min(octaves.saturating_sub(1))
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_rejects_short_buffers() {
        let data = [0u8; 10];
        assert!(ImageView::new(&data, 4, 3, 4, 1).is_err());
        assert!(ImageView::new(&data, 0, 3, 4, 1).is_err());
        assert!(ImageView::new(&data, 2, 2, 4, 1).is_ok());
    }

    #[test]
    fn bilinear_interpolates_and_clamps() {
        let data = [0u8, 100, 200, 255];
        let v = ImageView::new(&data, 2, 2, 2, 1).unwrap();
        let mut o = [0.0];
        v.sample(0.5, 0.0, &mut o);
        assert!((o[0] - 50.0).abs() < 1e-4);
        v.sample(-5.0, 9.0, &mut o);
        assert_eq!(o[0], 200.0);
        v.sample(f32::NAN, 0.0, &mut o);
        assert_eq!(o[0], 0.0);
        // The single-channel sampler agrees.
        for (x, y) in [(0.5, 0.0), (-5.0, 9.0), (0.25, 0.75), (1.0, 1.0)] {
            v.sample(x, y, &mut o);
            assert!((v.sample1(x, y) - o[0]).abs() < 1e-4, "({x}, {y})");
        }
        assert_eq!(v.sample1(f32::NAN, f32::NAN), 0.0);
    }
}

/// A mutable 8-bit image view, as [`ImageView`].
#[derive(Debug)]
pub struct ImageViewMut<'a> {
    data: &'a mut [u8],
    width: usize,
    height: usize,
    stride: usize,
    channels: usize,
}

impl<'a> ImageViewMut<'a> {
    pub fn new(
        data: &'a mut [u8],
        width: usize,
        height: usize,
        stride: usize,
        channels: usize,
    ) -> Result<Self, ImageError> {
        ImageView::new(data, width, height, stride, channels)?;
        Ok(ImageViewMut {
            data,
            width,
            height,
            stride,
            channels,
        })
    }

    size_accessors!();

    #[inline]
    pub fn pixel_mut(&mut self, x: usize, y: usize) -> &mut [u8] {
        let o = y * self.stride + x * self.channels;
        &mut self.data[o..o + self.channels]
    }
}

impl OwnedImage {
    pub fn view_mut(&mut self) -> ImageViewMut<'_> {
        ImageViewMut {
            stride: self.width * self.channels,
            data: &mut self.data,
            width: self.width,
            height: self.height,
            channels: self.channels,
        }
    }
}
