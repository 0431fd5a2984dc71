//! Camera image transforms: PIL-exact resize, openpi's resize-with-pad, LIBERO's 180° rotation,
//! and conversion to tensors for the processor.

use image::{ImageBuffer, Luma, RgbImage};
use models::processor::{pil_resize, Resample};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::{DataError, Result};

fn check_sizes(what: &str, img: &RgbImage, width: u32, height: u32) -> Result<()> {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 || width == 0 || height == 0 {
        return Err(DataError::input(format!(
            "{what}: cannot resize a {w}x{h} image to {width}x{height} (width x height; sizes \
             must be positive)"
        )));
    }
    Ok(())
}

/// Resizes to `width x height` as `PIL.Image.resize((width, height), Image.BILINEAR)`.
pub fn resize(img: &RgbImage, width: u32, height: u32) -> Result<RgbImage> {
    check_sizes("resize", img, width, height)?;
    Ok(pil_resize(img, width, height, Resample::Bilinear)?)
}

/// openpi's `image_tools.resize_with_pad` (the PIL path of `openpi_client`): scales the image by
/// `1 / max(w / width, h / height)` (each side truncated to an integer) with PIL bilinear and
/// pastes it on a black `width x height` canvas at `((width - w') / 2, (height - h') / 2)`
/// (floored). An image already `width x height` is returned as a copy.
pub fn resize_with_pad(img: &RgbImage, width: u32, height: u32) -> Result<RgbImage> {
    check_sizes("resize_with_pad", img, width, height)?;
    let (cur_w, cur_h) = img.dimensions();
    if (cur_w, cur_h) == (width, height) {
        return Ok(img.clone());
    }
    // The same f64 arithmetic as Python's `/` and `int()` on positive floats.
    let ratio = f64::max(cur_w as f64 / width as f64, cur_h as f64 / height as f64);
    let resized_w = ((cur_w as f64 / ratio) as u32).min(width);
    let resized_h = ((cur_h as f64 / ratio) as u32).min(height);
    if resized_w == 0 || resized_h == 0 {
        return Err(DataError::input(format!(
            "resize_with_pad: a {cur_w}x{cur_h} image fitted into {width}x{height} would be \
             {resized_w}x{resized_h} (too thin to keep)"
        )));
    }
    let resized = pil_resize(img, resized_w, resized_h, Resample::Bilinear)?;
    let pad_w = (width - resized_w) / 2;
    let pad_h = (height - resized_h) / 2;
    let mut canvas = RgbImage::new(width, height);
    let row_bytes = resized_w as usize * 3;
    let src = resized.as_raw();
    let dst: &mut [u8] = &mut canvas;
    for y in 0..resized_h as usize {
        let d0 = ((pad_h as usize + y) * width as usize + pad_w as usize) * 3;
        dst[d0..d0 + row_bytes].copy_from_slice(&src[y * row_bytes..(y + 1) * row_bytes]);
    }
    Ok(canvas)
}

/// Rotates by 180° (flips both axes, numpy's `img[::-1, ::-1]`, as LIBERO clients do to the
/// simulator's upside-down frames): pixel `(x, y)` moves to `(w - 1 - x, h - 1 - y)`.
pub fn rotate_180(img: &RgbImage) -> RgbImage {
    let (w, h) = img.dimensions();
    let raw: Vec<u8> = img
        .as_raw()
        .chunks_exact(3)
        .rev()
        .flatten()
        .copied()
        .collect();
    RgbImage::from_raw(w, h, raw).expect("a reversed buffer has the same length")
}

/// The image as an f32 tensor `[3, H, W]` in [0, 1] (value / 255), on the CPU.
pub fn to_chw_tensor(img: &RgbImage) -> Result<Tensor> {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 {
        return Err(DataError::input(format!(
            "to_chw_tensor: empty {w}x{h} image"
        )));
    }
    Ok(Tensor::f_from_slice(img.as_raw())?
        .f_view([h as i64, w as i64, 3])?
        .f_permute([2, 0, 1])?
        .f_to_kind(Kind::Float)?
        .f_div_scalar(255.0)?
        .f_contiguous()?)
}

/// A 16-bit depth image as an f32 tensor `[1, H, W]` in metres (`value * scale_m`, e.g. 0.001 for
/// millimetre depth), on the CPU. Zero (no reading) stays zero.
pub fn depth_to_tensor(depth: &ImageBuffer<Luma<u16>, Vec<u16>>, scale_m: f32) -> Result<Tensor> {
    let (w, h) = depth.dimensions();
    if w == 0 || h == 0 {
        return Err(DataError::input(format!(
            "depth_to_tensor: empty {w}x{h} depth image"
        )));
    }
    if !(scale_m.is_finite() && scale_m > 0.0) {
        return Err(DataError::input(format!(
            "depth_to_tensor: scale {scale_m} m per unit must be positive and finite"
        )));
    }
    let metres: Vec<f32> = depth.as_raw().iter().map(|&v| v as f32 * scale_m).collect();
    Ok(Tensor::f_from_slice(&metres)?.f_view([1, h as i64, w as i64])?)
}

/// A camera's preprocessing, as a dataset config names it. Applied in LIBERO's order: rotation
/// first, then the resize (`resize` is `(width, height)`; with `pad` it is openpi's
/// [`resize_with_pad`], otherwise a plain bilinear [`resize`]). The default does nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageTransform {
    /// Target `(width, height)`; `None` keeps the size.
    pub resize: Option<(u32, u32)>,
    /// Keep the aspect ratio and pad with black (needs `resize`).
    pub pad: bool,
    /// Rotate by 180° first.
    pub rotate_180: bool,
}

impl ImageTransform {
    /// Whether this transform leaves every image unchanged.
    pub fn is_identity(&self) -> bool {
        self.resize.is_none() && !self.rotate_180
    }

    /// Applies the transform. Errors on zero target sizes, on `pad` without `resize`, and on
    /// empty images when a resize is asked.
    pub fn apply(&self, img: &RgbImage) -> Result<RgbImage> {
        if self.pad && self.resize.is_none() {
            return Err(DataError::input(
                "image transform: 'pad' needs 'resize' (the canvas size)",
            ));
        }
        let rotated;
        let img = if self.rotate_180 {
            rotated = rotate_180(img);
            &rotated
        } else {
            img
        };
        match self.resize {
            None => Ok(img.clone()),
            Some((w, h)) if self.pad => resize_with_pad(img, w, h),
            Some((w, h)) => resize(img, w, h),
        }
    }
}
