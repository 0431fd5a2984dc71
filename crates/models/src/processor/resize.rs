//! The resize step: transformers' `smart_resize` (the target size) and Pillow's 8-bit
//! `Image.resize` (the pixels), bit for bit.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// The aspect ratio above which transformers' `smart_resize` refuses an image.
pub const MAX_ASPECT_RATIO: f64 = 200.0;

/// Pillow resampling filters this processor implements, with their `PIL.Image.Resampling` codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "i64", try_from = "i64")]
pub enum Resample {
    /// `PIL.Image.Resampling.BILINEAR` (2): triangle filter, support 1.
    Bilinear,
    /// `PIL.Image.Resampling.BICUBIC` (3): cubic convolution with a = -0.5, support 2.
    Bicubic,
}

impl Resample {
    /// The filter for a PIL resampling code, if this processor implements it.
    pub fn from_pil_code(code: i64) -> Option<Self> {
        match code {
            2 => Some(Resample::Bilinear),
            3 => Some(Resample::Bicubic),
            _ => None,
        }
    }

    /// The `PIL.Image.Resampling` code.
    pub fn pil_code(self) -> i64 {
        match self {
            Resample::Bilinear => 2,
            Resample::Bicubic => 3,
        }
    }

    /// Half-width of the filter at scale 1 (Pillow's `filter->support`).
    fn support(self) -> f64 {
        match self {
            Resample::Bilinear => 1.0,
            Resample::Bicubic => 2.0,
        }
    }

    /// The filter kernel, written in the same operation order as Pillow's C so the f64
    /// results are bit-identical.
    fn weight(self, x: f64) -> f64 {
        let x = if x < 0.0 { -x } else { x };
        match self {
            Resample::Bilinear => {
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            Resample::Bicubic => {
                const A: f64 = -0.5;
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
        }
    }
}

impl From<Resample> for i64 {
    fn from(r: Resample) -> i64 {
        r.pil_code()
    }
}

impl TryFrom<i64> for Resample {
    type Error = String;
    fn try_from(code: i64) -> std::result::Result<Self, String> {
        Resample::from_pil_code(code).ok_or_else(|| unsupported_resample(code))
    }
}

fn unsupported_resample(code: i64) -> String {
    format!("unsupported resampling filter {code} (supported: 2 = bilinear, 3 = bicubic)")
}

/// transformers' `smart_resize`: the `(height, width)` an image of `height x width` is resized
/// to. Both sides become multiples of `factor` (rounded half-to-even, as Python's `round`); if the
/// area then exceeds `max_pixels` the sides are scaled down (floor), if it is below `min_pixels`
/// they are scaled up (ceil). Errors on an empty image, an aspect ratio above 200, or a result
/// with an empty side.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize)> {
    if height == 0 || width == 0 {
        return Err(ModelError::input(format!(
            "image is empty ({height}x{width}, height x width)"
        )));
    }
    if factor == 0 {
        return Err(ModelError::input("smart_resize: factor must be at least 1"));
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    let ratio = h.max(w) / h.min(w);
    if ratio > MAX_ASPECT_RATIO {
        return Err(ModelError::input(format!(
            "absolute aspect ratio must be smaller than 200, got {ratio} (image {height}x{width}, height x width)"
        )));
    }
    let too_big = || {
        ModelError::input(format!(
            "smart_resize: image {height}x{width} gives a size that does not fit in memory"
        ))
    };
    // `n * factor` for a non-negative integral f64 `n`.
    let times_factor = |n: f64| -> Result<usize> {
        if !(0.0..1e15).contains(&n) {
            return Err(too_big());
        }
        (n as usize).checked_mul(factor).ok_or_else(too_big)
    };
    let mut h_bar = times_factor((h / f).round_ties_even())?;
    let mut w_bar = times_factor((w / f).round_ties_even())?;
    let area = h_bar as u128 * w_bar as u128;
    if area > max_pixels as u128 {
        if max_pixels == 0 {
            return Err(ModelError::input(
                "smart_resize: max_pixels must be at least 1",
            ));
        }
        let beta = ((height as u128 * width as u128) as f64 / max_pixels as f64).sqrt();
        h_bar = factor.max(times_factor((h / beta / f).floor())?);
        w_bar = factor.max(times_factor((w / beta / f).floor())?);
    } else if area < min_pixels as u128 {
        let beta = (min_pixels as f64 / (height as u128 * width as u128) as f64).sqrt();
        h_bar = times_factor((h * beta / f).ceil())?;
        w_bar = times_factor((w * beta / f).ceil())?;
    }
    if h_bar == 0 || w_bar == 0 {
        return Err(ModelError::input(format!(
            "smart_resize: image {height}x{width} resizes to an empty {h_bar}x{w_bar} (factor {factor}, min_pixels {min_pixels})"
        )));
    }
    Ok((h_bar, w_bar))
}

/// Pillow's `PRECISION_BITS` for 8-bit resampling: `32 - 8 - 2`.
const PRECISION_BITS: u32 = 22;

/// One axis of a Pillow resample: for each output index, the first input index and the
/// fixed-point weights of the input window that starts there.
struct AxisKernel {
    /// `(first input index, number of taps)` per output index.
    bounds: Vec<(usize, usize)>,
    /// `ksize` weights per output index (the unused tail is zero).
    weights: Vec<i32>,
    ksize: usize,
}

impl AxisKernel {
    /// Pillow's `precompute_coeffs` (for the box `[0, in_size]`) followed by
    /// `normalize_coeffs_8bpc`.
    fn new(in_size: usize, out_size: usize, filter: Resample) -> Result<Self> {
        // Pillow passes the box edges as C floats; `(double)(in1 - in0)` is computed in float.
        let span = in_size as f32 as f64;
        let scale = span / out_size as f64;
        let filterscale = if scale < 1.0 { 1.0 } else { scale };
        let support = filter.support() * filterscale;
        let ksize = (support.ceil() as usize)
            .checked_mul(2)
            .and_then(|k| k.checked_add(1))
            .filter(|k| k.checked_mul(out_size).is_some())
            .ok_or_else(|| ModelError::input("resize: filter window too large"))?;
        let mut bounds = Vec::with_capacity(out_size);
        let mut weights = zeroed::<i32>(ksize * out_size)?;
        let mut k = vec![0f64; ksize];
        let ss = 1.0 / filterscale;
        let one = (1u32 << PRECISION_BITS) as f64;
        for (xx, row) in weights.chunks_exact_mut(ksize).enumerate() {
            let center = 0.0 + (xx as f64 + 0.5) * scale;
            // C's `(int)` cast truncates toward zero, as Rust's `as` does.
            let xmin = ((center - support + 0.5) as i64).max(0);
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64);
            let taps = (xmax - xmin).clamp(0, ksize as i64) as usize;
            let mut ww = 0.0;
            for (x, kx) in k.iter_mut().enumerate().take(taps) {
                let w = filter.weight(((x as i64 + xmin) as f64 - center + 0.5) * ss);
                *kx = w;
                ww += w;
            }
            for (x, out) in row.iter_mut().enumerate().take(taps) {
                let mut kx = k[x];
                if ww != 0.0 {
                    kx /= ww;
                }
                *out = if kx < 0.0 {
                    (-0.5 + kx * one) as i32
                } else {
                    (0.5 + kx * one) as i32
                };
            }
            bounds.push((xmin as usize, taps));
        }
        Ok(AxisKernel {
            bounds,
            weights,
            ksize,
        })
    }

    fn taps(&self, out_index: usize) -> (usize, &[i32]) {
        let (start, n) = self.bounds[out_index];
        let off = out_index * self.ksize;
        (start, &self.weights[off..off + n])
    }
}

/// A zero-filled buffer, or an error (not an abort) when it cannot be allocated.
fn zeroed<T: Clone + Default>(len: usize) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| {
        ModelError::input(format!(
            "resize: cannot allocate a buffer of {len} elements"
        ))
    })?;
    v.resize(len, T::default());
    Ok(v)
}

/// Pillow's `clip8`: drop the fraction bits and saturate to 0..=255.
#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes an 8-bit RGB image to `width x height` exactly as `PIL.Image.resize((width, height),
/// resample)` does with no box and no `reducing_gap`: Pillow's two-pass fixed-point convolution,
/// horizontal pass first (skipped when the width is unchanged), then vertical (skipped when the
/// height is unchanged); an unchanged size returns a copy.
pub fn pil_resize(img: &RgbImage, width: u32, height: u32, filter: Resample) -> Result<RgbImage> {
    let (in_w, in_h) = img.dimensions();
    if in_w == 0 || in_h == 0 || width == 0 || height == 0 {
        return Err(ModelError::input(format!(
            "resize: cannot resize a {in_w}x{in_h} image to {width}x{height} (width x height)"
        )));
    }
    if (in_w, in_h) == (width, height) {
        return Ok(img.clone());
    }
    let (in_w, in_h, out_w, out_h) = (
        in_w as usize,
        in_h as usize,
        width as usize,
        height as usize,
    );
    let too_big = || {
        ModelError::input(format!(
            "resize: {width}x{height} (width x height) is too large"
        ))
    };
    let kx = AxisKernel::new(in_w, out_w, filter)?;
    let ky = AxisKernel::new(in_h, out_h, filter)?;
    let half = 1i32 << (PRECISION_BITS - 1);
    let src = img.as_raw();

    // Horizontal pass, over only the rows the vertical pass reads (as Pillow does).
    let horizontal = if out_w != in_w {
        let first = ky.bounds[0].0;
        let (last_start, last_n) = ky.bounds[out_h - 1];
        let rows = (last_start + last_n).saturating_sub(first);
        let mut buf = zeroed::<u8>(rows.checked_mul(out_w * 3).ok_or_else(too_big)?)?;
        for (r, out_row) in buf.chunks_exact_mut(out_w * 3).enumerate() {
            let in_row = &src[(first + r) * in_w * 3..(first + r + 1) * in_w * 3];
            for (xx, px) in out_row.chunks_exact_mut(3).enumerate() {
                let (start, w) = kx.taps(xx);
                let mut acc = [half; 3];
                for (i, &wt) in w.iter().enumerate() {
                    let p = &in_row[(start + i) * 3..(start + i) * 3 + 3];
                    for (a, &v) in acc.iter_mut().zip(p) {
                        *a = a.wrapping_add((v as i32).wrapping_mul(wt));
                    }
                }
                for (o, &a) in px.iter_mut().zip(&acc) {
                    *o = clip8(a);
                }
            }
        }
        Some((buf, first))
    } else {
        None
    };
    if out_h == in_h {
        // No vertical pass: the horizontal one (which then ran over every row) is the result.
        let buf = horizontal.map_or_else(|| src.to_vec(), |(buf, _)| buf);
        return RgbImage::from_raw(width, height, buf)
            .ok_or_else(|| ModelError::input("resize: internal buffer size mismatch"));
    }
    let (tmp, tmp_w, row_offset): (&[u8], usize, usize) = match &horizontal {
        Some((buf, first)) => (buf, out_w, *first),
        None => (src, in_w, 0),
    };

    let mut out = zeroed::<u8>(out_w.checked_mul(out_h * 3).ok_or_else(too_big)?)?;
    for (yy, out_row) in out.chunks_exact_mut(out_w * 3).enumerate() {
        let (start, w) = ky.taps(yy);
        let start = start - row_offset;
        for (xx, px) in out_row.chunks_exact_mut(3).enumerate() {
            let mut acc = [half; 3];
            for (i, &wt) in w.iter().enumerate() {
                let base = ((start + i) * tmp_w + xx) * 3;
                for (a, &v) in acc.iter_mut().zip(&tmp[base..base + 3]) {
                    *a = a.wrapping_add((v as i32).wrapping_mul(wt));
                }
            }
            for (o, &a) in px.iter_mut().zip(&acc) {
                *o = clip8(a);
            }
        }
    }
    RgbImage::from_raw(width, height, out)
        .ok_or_else(|| ModelError::input("resize: internal buffer size mismatch"))
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn smart_resize_matches_the_python_formula() {
        // (h, w, factor, min, max) -> expected, each worked through transformers' formula.
        let q3 = (65536, 16777216);
        let q2 = (3136, 1003520);
        let cases = [
            // 64x96 -> 64x96 rounded, 6144 < 65536: beta = sqrt(65536/6144) = 3.266,
            // ceil(64*3.266/32) = 7, ceil(96*3.266/32) = 10.
            ((64, 96, 32, q3), (224, 320)),
            // 75x50: beta = sqrt(65536/3750) = 4.180; ceil(9.80) = 10, ceil(6.53) = 7.
            ((75, 50, 32, q3), (320, 224)),
            // 33x200: beta = sqrt(65536/6600) = 3.151; ceil(3.25) = 4, ceil(19.69) = 20.
            ((33, 200, 32, q3), (128, 640)),
            // 20x20: beta = 12.8; 20*12.8/32 = 8 exactly in f64, ceil keeps 8.
            ((20, 20, 32, q3), (256, 256)),
            // 300x220: round(9.375) = 9 -> 288, round(6.875) = 7 -> 224; 64512 < 65536:
            // beta = sqrt(65536/66000) = 0.9965; ceil(9.34) = 10, ceil(6.85) = 7.
            ((300, 220, 32, q3), (320, 224)),
            ((300, 220, 32, q2), (288, 224)),
            // Python's round is half-to-even: 70/28 = 2.5 -> 2, 42/28 = 1.5 -> 2.
            ((70, 42, 28, q2), (56, 56)),
            // 1008x1988 > max: beta = sqrt(2e6/1003520) = 1.4117; floor(25.30) = 25,
            // floor(50.60) = 50.
            ((1000, 2000, 28, q2), (700, 1400)),
            // 10x2000 (aspect ratio exactly 200 is allowed): round(0.357) = 0, so the area is 0
            // < min: beta = sqrt(3136/20000) = 0.396; ceil(0.14) = 1 -> 28, ceil(28.3) = 29 -> 812.
            ((10, 2000, 28, q2), (28, 812)),
            // Below the ceiling: 4000x3008 (round(93.75) = 94 -> 3008).
            ((4000, 3000, 32, q3), (4000, 3008)),
            // Above it: beta = sqrt(2e7/16777216) = 1.0918; floor(143.1) = 143, floor(114.5) = 114.
            ((5000, 4000, 32, q3), (4576, 3648)),
            ((1, 1, 32, q3), (256, 256)),
        ];
        for ((h, w, f, (min, max)), want) in cases {
            assert_eq!(
                smart_resize(h, w, f, min, max).unwrap(),
                want,
                "{h}x{w} f{f}"
            );
        }
    }

    #[test]
    fn smart_resize_errors() {
        let e = smart_resize(10, 2001, 28, 3136, 1003520)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("aspect ratio must be smaller than 200, got 200.1"),
            "{e}"
        );
        assert!(smart_resize(0, 10, 28, 3136, 1003520).is_err());
        assert!(smart_resize(10, 0, 28, 3136, 1003520).is_err());
        assert!(smart_resize(10, 10, 0, 3136, 1003520).is_err());
        assert!(smart_resize(100, 100, 28, 0, 0).is_err());
        // min_pixels 0 lets a tiny side round to 0, which cannot be resized to.
        assert!(smart_resize(5, 50, 28, 0, 1003520).is_err());
    }

    fn test_image(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = x.wrapping_mul(7919) ^ y.wrapping_mul(104729);
            image::Rgb([
                (v % 251) as u8,
                (x * 255 / w.max(1)) as u8,
                ((x + 3 * y) % 256) as u8,
            ])
        })
    }

    #[test]
    fn resize_to_the_same_size_is_the_identity() {
        let img = test_image(37, 23);
        for f in [Resample::Bicubic, Resample::Bilinear] {
            assert_eq!(pil_resize(&img, 37, 23, f).unwrap(), img);
        }
    }

    #[test]
    fn resize_keeps_a_constant_image_constant() {
        let img = RgbImage::from_pixel(13, 9, image::Rgb([0, 128, 255]));
        for f in [Resample::Bicubic, Resample::Bilinear] {
            for (w, h) in [(5, 4), (40, 31), (13, 30), (2, 9), (1, 1)] {
                let out = pil_resize(&img, w, h, f).unwrap();
                assert_eq!(out.dimensions(), (w, h));
                assert!(out.pixels().all(|p| p.0 == [0, 128, 255]), "{f:?} {w}x{h}");
            }
        }
    }

    #[test]
    fn kernel_weights_sum_to_one_in_fixed_point() {
        let one = 1i64 << PRECISION_BITS;
        for f in [Resample::Bicubic, Resample::Bilinear] {
            for (i, o) in [(10, 3), (3, 10), (100, 7), (7, 7), (1, 5), (5, 1)] {
                let k = AxisKernel::new(i, o, f).unwrap();
                for xx in 0..o {
                    let (start, w) = k.taps(xx);
                    assert!(start + w.len() <= i);
                    let s: i64 = w.iter().map(|&v| v as i64).sum();
                    assert!(
                        (s - one).abs() <= w.len() as i64,
                        "{f:?} {i}->{o} at {xx}: {s}"
                    );
                }
            }
        }
    }

    #[test]
    fn resize_rejects_empty_sizes() {
        let img = test_image(4, 4);
        assert!(pil_resize(&img, 0, 4, Resample::Bicubic).is_err());
        assert!(pil_resize(&RgbImage::new(0, 0), 4, 4, Resample::Bicubic).is_err());
    }
}
