//! The Qwen2-VL / Qwen3-VL image processor: what transformers' `Qwen2VLImageProcessor` (the
//! slow, PIL-backed one) does to one image before the vision tower sees it.
//!
//! 1. [`smart_resize`] picks a size whose sides are multiples of `patch_size * merge_size` and
//!    whose area lies in `[min_pixels, max_pixels]`, keeping the aspect ratio.
//! 2. [`pil_resize`] resizes the 8-bit RGB image exactly as `PIL.Image.resize` does (Pillow's
//!    separable fixed-point convolution, bicubic or bilinear, antialiased when shrinking).
//! 3. Each value is rescaled (`x * rescale_factor`, computed in f64 and stored as f32, like
//!    numpy) and normalized (`(x - mean) / std` in f32).
//! 4. The single frame is repeated `temporal_patch_size` times and cut into patches, flattened in
//!    transformers' order: rows are `(block_h, block_w, merge_h, merge_w)`, each row is
//!    `(channel, temporal, patch_y, patch_x)`.
//!
//! [`load_image`] decodes a PNG/JPEG file the way transformers' `load_image` does (EXIF
//! orientation applied, then PIL's `convert("RGB")`, which drops alpha without compositing).

use std::io::BufReader;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageDecoder, RgbImage};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use tch::Tensor;

use crate::error::{ModelError, Result};

/// transformers' `Qwen2VLImageProcessor` default for `size["shortest_edge"]` (`56 * 56`).
pub const QWEN2VL_DEFAULT_MIN_PIXELS: usize = 56 * 56;
/// transformers' `Qwen2VLImageProcessor` default for `size["longest_edge"]` (`28 * 28 * 1280`).
pub const QWEN2VL_DEFAULT_MAX_PIXELS: usize = 28 * 28 * 1280;
/// transformers' `OPENAI_CLIP_MEAN`, the class default for `image_mean`.
pub const OPENAI_CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
/// transformers' `OPENAI_CLIP_STD`, the class default for `image_std`.
pub const OPENAI_CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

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

/// The settings of a checkpoint's `preprocessor_config.json`.
///
/// Parsing ([`ImageProcessorConfig::from_file`], [`ImageProcessorConfig::from_json_str`], serde)
/// fills a missing key with transformers' `Qwen2VLImageProcessor` class default (patch 14, CLIP
/// mean/std, 3136..=1003520 pixels, ...), as `from_pretrained` would. [`Default`] instead gives
/// Qwen3-VL's published settings (patch 16, mean/std 0.5, 65536..=16777216 pixels).
///
/// The pixel budget is read from top-level `min_pixels`/`max_pixels` or from
/// `size: {shortest_edge, longest_edge}`; the top-level keys win when both are present, as in
/// transformers. (transformers 4.57's slow `Qwen2VLImageProcessor.__init__` discards a valid
/// `size` dict and keeps its class defaults; the fast processor, which Qwen3-VL checkpoints
/// name, honors it. We honor it.) Unknown keys are ignored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "serde_json::Value")]
pub struct ImageProcessorConfig {
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    pub min_pixels: usize,
    pub max_pixels: usize,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
    pub rescale_factor: f64,
    pub do_resize: bool,
    pub do_rescale: bool,
    pub do_normalize: bool,
    pub do_convert_rgb: bool,
    pub resample: Resample,
}

impl Default for ImageProcessorConfig {
    /// Qwen3-VL's real `preprocessor_config.json`.
    fn default() -> Self {
        ImageProcessorConfig {
            patch_size: 16,
            temporal_patch_size: 2,
            merge_size: 2,
            min_pixels: 65536,
            max_pixels: 16777216,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
            rescale_factor: 1.0 / 255.0,
            do_resize: true,
            do_rescale: true,
            do_normalize: true,
            do_convert_rgb: true,
            resample: Resample::Bicubic,
        }
    }
}

/// A config problem before it is given a path: the key and what is wrong with it.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigFieldError {
    pub field: String,
    pub message: String,
}

impl std::fmt::Display for ConfigFieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "config field `{}`: {}", self.field, self.message)
    }
}

impl std::error::Error for ConfigFieldError {}

fn field_err(field: &str, message: impl Into<String>) -> ConfigFieldError {
    ConfigFieldError {
        field: field.to_string(),
        message: message.into(),
    }
}

/// `Some(value)` unless the key is missing or JSON `null`.
fn present<'a>(obj: &'a Map<String, Value>, key: &str) -> Option<&'a Value> {
    obj.get(key).filter(|v| !v.is_null())
}

fn read_bool(
    obj: &Map<String, Value>,
    key: &str,
    default: bool,
) -> std::result::Result<bool, ConfigFieldError> {
    match present(obj, key) {
        None => Ok(default),
        Some(Value::Bool(b)) => Ok(*b),
        Some(other) => Err(field_err(
            key,
            format!("expected true or false, got {other}"),
        )),
    }
}

/// A non-negative integer; an integral float such as `3136.0` is accepted too.
fn as_count(field: &str, v: &Value) -> std::result::Result<usize, ConfigFieldError> {
    let bad = || field_err(field, format!("expected a non-negative integer, got {v}"));
    if let Some(u) = v.as_u64() {
        return usize::try_from(u).map_err(|_| bad());
    }
    match v.as_f64() {
        Some(f) if f >= 0.0 && f.fract() == 0.0 && f < 9.007_199_254_740_992e15 => Ok(f as usize),
        _ => Err(bad()),
    }
}

fn read_count(
    obj: &Map<String, Value>,
    key: &str,
    default: usize,
) -> std::result::Result<usize, ConfigFieldError> {
    present(obj, key).map_or(Ok(default), |v| as_count(key, v))
}

fn as_finite(field: &str, v: &Value) -> std::result::Result<f64, ConfigFieldError> {
    match v.as_f64() {
        Some(f) if f.is_finite() => Ok(f),
        _ => Err(field_err(
            field,
            format!("expected a finite number, got {v}"),
        )),
    }
}

/// A per-channel triple, given as one number or a list of 3 (transformers accepts both).
fn read_triple(
    obj: &Map<String, Value>,
    key: &str,
    default: [f64; 3],
) -> std::result::Result<[f64; 3], ConfigFieldError> {
    match present(obj, key) {
        None => Ok(default),
        Some(Value::Array(items)) => {
            if items.len() != 3 {
                return Err(field_err(
                    key,
                    format!(
                        "expected 3 values (one per RGB channel), got {}",
                        items.len()
                    ),
                ));
            }
            let mut out = [0.0; 3];
            for (o, item) in out.iter_mut().zip(items) {
                *o = as_finite(key, item)?;
            }
            Ok(out)
        }
        Some(v) => Ok([as_finite(key, v)?; 3]),
    }
}

impl ImageProcessorConfig {
    /// Reads a `preprocessor_config.json`; errors name the file and, for a bad value, the key.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses the JSON text of a `preprocessor_config.json` (errors say `<json string>` as path).
    pub fn from_json_str(json: &str) -> Result<Self> {
        Self::parse(json, Path::new("<json string>"))
    }

    fn parse(json: &str, path: &Path) -> Result<Self> {
        let value: Value = serde_json::from_str(json).map_err(|source| ModelError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json_value(&value).map_err(|e| ModelError::Config {
            path: path.to_path_buf(),
            field: e.field,
            message: e.message,
        })
    }

    /// Builds and validates a config from parsed JSON.
    pub fn from_json_value(value: &Value) -> std::result::Result<Self, ConfigFieldError> {
        let obj = value.as_object().ok_or_else(|| {
            field_err(
                "(top level)",
                format!("expected a JSON object, got {value}"),
            )
        })?;

        // Pixel budget: `size` first, then the top-level keys override it.
        let top_min = present(obj, "min_pixels");
        let top_max = present(obj, "max_pixels");
        let mut min_pixels = None;
        let mut max_pixels = None;
        match present(obj, "size") {
            None => {}
            Some(Value::Object(size)) => {
                for (slot, keys, overridden) in [
                    (
                        &mut min_pixels,
                        ["shortest_edge", "min_pixels"],
                        top_min.is_some(),
                    ),
                    (
                        &mut max_pixels,
                        ["longest_edge", "max_pixels"],
                        top_max.is_some(),
                    ),
                ] {
                    match keys.iter().find_map(|k| present(size, k).map(|v| (*k, v))) {
                        Some((key, v)) => *slot = Some(as_count(&format!("size.{key}"), v)?),
                        None if !overridden => {
                            return Err(field_err(
                                "size",
                                format!(
                                    "must contain `shortest_edge` and `longest_edge`, got {}",
                                    Value::Object(size.clone())
                                ),
                            ))
                        }
                        None => {}
                    }
                }
            }
            Some(other) => {
                return Err(field_err(
                    "size",
                    format!("expected {{\"shortest_edge\": N, \"longest_edge\": N}}, got {other}"),
                ))
            }
        }
        if let Some(v) = top_min {
            min_pixels = Some(as_count("min_pixels", v)?);
        }
        if let Some(v) = top_max {
            max_pixels = Some(as_count("max_pixels", v)?);
        }

        let resample = match present(obj, "resample") {
            None => Resample::Bicubic,
            Some(v) => {
                let code = v.as_i64().ok_or_else(|| {
                    field_err(
                        "resample",
                        format!("expected a PIL resampling code, got {v}"),
                    )
                })?;
                Resample::from_pil_code(code)
                    .ok_or_else(|| field_err("resample", unsupported_resample(code)))?
            }
        };

        let config = ImageProcessorConfig {
            patch_size: read_count(obj, "patch_size", 14)?,
            temporal_patch_size: read_count(obj, "temporal_patch_size", 2)?,
            merge_size: read_count(obj, "merge_size", 2)?,
            min_pixels: min_pixels.unwrap_or(QWEN2VL_DEFAULT_MIN_PIXELS),
            max_pixels: max_pixels.unwrap_or(QWEN2VL_DEFAULT_MAX_PIXELS),
            image_mean: read_triple(obj, "image_mean", OPENAI_CLIP_MEAN)?,
            image_std: read_triple(obj, "image_std", OPENAI_CLIP_STD)?,
            rescale_factor: match present(obj, "rescale_factor") {
                None => 1.0 / 255.0,
                Some(v) => as_finite("rescale_factor", v)?,
            },
            do_resize: read_bool(obj, "do_resize", true)?,
            do_rescale: read_bool(obj, "do_rescale", true)?,
            do_normalize: read_bool(obj, "do_normalize", true)?,
            do_convert_rgb: read_bool(obj, "do_convert_rgb", true)?,
            resample,
        };
        config.validate()?;
        Ok(config)
    }

    /// Checks what the processing needs: positive sizes, a positive pixel ceiling, finite
    /// non-zero std.
    pub fn validate(&self) -> std::result::Result<(), ConfigFieldError> {
        for (name, v) in [
            ("patch_size", self.patch_size),
            ("temporal_patch_size", self.temporal_patch_size),
            ("merge_size", self.merge_size),
            ("max_pixels", self.max_pixels),
        ] {
            if v == 0 {
                return Err(field_err(name, "must be at least 1"));
            }
        }
        if self.patch_size.checked_mul(self.merge_size).is_none()
            || self
                .patch_size
                .checked_mul(self.patch_size)
                .and_then(|pp| pp.checked_mul(self.temporal_patch_size))
                .and_then(|n| n.checked_mul(3))
                .is_none()
        {
            return Err(field_err("patch_size", "too large"));
        }
        if self.image_mean.iter().any(|m| !m.is_finite()) {
            return Err(field_err("image_mean", "must be finite"));
        }
        if self.image_std.iter().any(|s| !s.is_finite() || *s == 0.0) {
            return Err(field_err("image_std", "must be finite and non-zero"));
        }
        if !self.rescale_factor.is_finite() {
            return Err(field_err("rescale_factor", "must be finite"));
        }
        Ok(())
    }

    /// The side multiple `patch_size * merge_size`.
    pub fn factor(&self) -> usize {
        self.patch_size.saturating_mul(self.merge_size)
    }
}

impl TryFrom<Value> for ImageProcessorConfig {
    type Error = ConfigFieldError;
    fn try_from(value: Value) -> std::result::Result<Self, ConfigFieldError> {
        Self::from_json_value(&value)
    }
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

/// One processed image.
#[derive(Debug)]
pub struct ProcessedImage {
    /// f32 `[grid_t * grid_h * grid_w, 3 * temporal_patch_size * patch_size * patch_size]`, on
    /// the CPU.
    pub pixel_values: Tensor,
    /// `[grid_t, grid_h, grid_w]` in patches (grid_t is 1 for an image).
    pub grid_thw: [i64; 3],
    /// The image after the resize (the input itself when no resize was needed).
    pub resized: RgbImage,
}

/// The image processor for one checkpoint's settings.
#[derive(Debug, Clone)]
pub struct ImageProcessor {
    config: ImageProcessorConfig,
}

impl Default for ImageProcessor {
    /// Qwen3-VL's settings.
    fn default() -> Self {
        ImageProcessor {
            config: ImageProcessorConfig::default(),
        }
    }
}

impl ImageProcessor {
    /// Validates the config (its fields are public, so they may have been edited).
    pub fn new(config: ImageProcessorConfig) -> Result<Self> {
        config.validate().map_err(|e| ModelError::Config {
            path: PathBuf::from("<ImageProcessorConfig>"),
            field: e.field,
            message: e.message,
        })?;
        Ok(ImageProcessor { config })
    }

    /// Reads a checkpoint's `preprocessor_config.json`.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        Ok(ImageProcessor {
            config: ImageProcessorConfig::from_file(path)?,
        })
    }

    pub fn config(&self) -> &ImageProcessorConfig {
        &self.config
    }

    /// The `(height, width)` an image of this size is processed at: [`smart_resize`] with
    /// factor `patch_size * merge_size`, or the size itself when `do_resize` is off (it must then
    /// already be a multiple of the factor).
    pub fn target_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        let c = &self.config;
        let factor = c.factor();
        if c.do_resize {
            return smart_resize(height, width, factor, c.min_pixels, c.max_pixels);
        }
        // (`checked_rem` rather than `is_multiple_of`, which needs Rust 1.87.)
        let divisible = |n: usize| n > 0 && n.checked_rem(factor) == Some(0);
        if !divisible(height) || !divisible(width) {
            return Err(ModelError::input(format!(
                "with do_resize off the image must be non-empty with sides divisible by patch_size * merge_size = {factor}, got {height}x{width} (height x width)"
            )));
        }
        Ok((height, width))
    }

    /// The `[grid_t, grid_h, grid_w]` an image of this size gets.
    pub fn grid_thw(&self, height: usize, width: usize) -> Result<[i64; 3]> {
        let (h, w) = self.target_size(height, width)?;
        let p = self.config.patch_size;
        Ok([1, (h / p) as i64, (w / p) as i64])
    }

    /// The number of LLM tokens an image with this grid becomes after the patch merger:
    /// `t * h * w / merge_size^2`.
    pub fn num_merged_tokens(&self, grid_thw: [i64; 3]) -> i64 {
        let m = self.config.merge_size as i64;
        let n = grid_thw.iter().fold(1i64, |acc, &v| acc.saturating_mul(v));
        n / m.saturating_mul(m).max(1)
    }

    /// Length of one row of `pixel_values`: `3 * temporal_patch_size * patch_size^2`.
    pub fn patch_dim(&self) -> usize {
        let c = &self.config;
        3 * c.temporal_patch_size * c.patch_size * c.patch_size
    }

    /// Processes one RGB image (transformers' `Qwen2VLImageProcessor.preprocess` for one image).
    pub fn preprocess(&self, img: &RgbImage) -> Result<ProcessedImage> {
        let mut data = Vec::new();
        let (grid_thw, resized) = self.append_patches(img, &mut data)?;
        let pixel_values = self.rows_to_tensor(&data)?;
        Ok(ProcessedImage {
            pixel_values,
            grid_thw,
            resized,
        })
    }

    /// Processes several images, each at its own size, and concatenates their patch rows in
    /// order (as transformers does for a list of images). An empty slice gives a
    /// `[0, patch_dim]` tensor.
    pub fn preprocess_many(&self, images: &[RgbImage]) -> Result<(Tensor, Vec<[i64; 3]>)> {
        let mut data = Vec::new();
        let mut grids = Vec::with_capacity(images.len());
        for (i, img) in images.iter().enumerate() {
            let (grid, _) = self.append_patches(img, &mut data).map_err(|e| match e {
                ModelError::Input(m) => ModelError::Input(format!("image {i}: {m}")),
                other => other,
            })?;
            grids.push(grid);
        }
        Ok((self.rows_to_tensor(&data)?, grids))
    }

    fn rows_to_tensor(&self, data: &[f32]) -> Result<Tensor> {
        let dim = self.patch_dim();
        let rows = (data.len() / dim) as i64;
        Ok(Tensor::f_from_slice(data)?.f_view([rows, dim as i64])?)
    }

    /// Resizes, normalizes and flattens one image, appending its rows to `out`.
    fn append_patches(&self, img: &RgbImage, out: &mut Vec<f32>) -> Result<([i64; 3], RgbImage)> {
        let c = &self.config;
        let (in_w, in_h) = img.dimensions();
        let (rh, rw) = self.target_size(in_h as usize, in_w as usize)?;
        let too_big = || ModelError::input(format!("image resizes to {rh}x{rw}, too large"));
        let (rw32, rh32) = (
            u32::try_from(rw).map_err(|_| too_big())?,
            u32::try_from(rh).map_err(|_| too_big())?,
        );
        let resized = if c.do_resize {
            pil_resize(img, rw32, rh32, c.resample)?
        } else {
            img.clone()
        };

        // Every u8 maps to one f32 per channel: build the table once. The arithmetic follows
        // numpy: rescale in f64 then cast to f32; normalize in f32.
        let mut lut = [[0f32; 256]; 3];
        for (ch, table) in lut.iter_mut().enumerate() {
            let mean = c.image_mean[ch] as f32;
            let std = c.image_std[ch] as f32;
            for (x, v) in table.iter_mut().enumerate() {
                let mut f = if c.do_rescale {
                    (x as f64 * c.rescale_factor) as f32
                } else {
                    x as f32
                };
                if c.do_normalize {
                    f = (f - mean) / std;
                }
                *v = f;
            }
        }

        let (p, m, t) = (c.patch_size, c.merge_size, c.temporal_patch_size);
        let (gh, gw) = (rh / p, rw / p);
        let total = rh
            .checked_mul(rw)
            .and_then(|n| n.checked_mul(3 * t))
            .and_then(|n| n.checked_add(out.len()))
            .ok_or_else(too_big)?;
        out.try_reserve(total - out.len()).map_err(|_| too_big())?;
        let raw = resized.as_raw();
        let stride = rw * 3;
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for mh in 0..m {
                    for mw in 0..m {
                        let y0 = (bh * m + mh) * p;
                        let x0 = (bw * m + mw) * p;
                        for (ch, table) in lut.iter().enumerate() {
                            for _ in 0..t {
                                for py in 0..p {
                                    let row = (y0 + py) * stride;
                                    for px in 0..p {
                                        out.push(table[raw[row + (x0 + px) * 3 + ch] as usize]);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok(([1, gh as i64, gw as i64], resized))
    }
}

/// Decodes a PNG or JPEG file as transformers' `load_image` does: EXIF orientation applied,
/// then converted to 8-bit RGB like PIL's `convert("RGB")` (see [`to_rgb_like_pil`]).
pub fn load_image(path: impl AsRef<Path>) -> Result<RgbImage> {
    let path = path.as_ref();
    let io_err = |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    };
    let img_err = |e: image::ImageError| ModelError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = std::fs::File::open(path).map_err(io_err)?;
    let reader = image::ImageReader::new(BufReader::new(file))
        .with_guessed_format()
        .map_err(io_err)?;
    if reader.format().is_none() {
        return Err(ModelError::Image {
            path: path.to_path_buf(),
            message: "not a recognized image format (PNG and JPEG are supported)".into(),
        });
    }
    let mut decoder = reader.into_decoder().map_err(img_err)?;
    // PIL's exif_transpose ignores unreadable EXIF; so do we.
    let orientation = decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img = DynamicImage::from_decoder(decoder).map_err(img_err)?;
    img.apply_orientation(orientation);
    let rgb = to_rgb_like_pil(img);
    if rgb.width() == 0 || rgb.height() == 0 {
        return Err(ModelError::Image {
            path: path.to_path_buf(),
            message: format!("image is empty ({}x{})", rgb.width(), rgb.height()),
        });
    }
    Ok(rgb)
}

/// Converts a decoded image to 8-bit RGB the way PIL's `convert("RGB")` treats the mode Pillow
/// would have opened it in: alpha is dropped (not composited), gray is replicated, 16-bit RGB(A)
/// and gray+alpha keep the high byte (Pillow unpacks them as `*;16B`), and 16-bit gray (Pillow's
/// `I;16`) saturates at 255 as Pillow's `I;16 -> RGB` conversion does.
pub fn to_rgb_like_pil(img: DynamicImage) -> RgbImage {
    let (w, h) = (img.width(), img.height());
    let from_fn =
        |f: &dyn Fn(u32, u32) -> [u8; 3]| RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
    match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        DynamicImage::ImageRgba8(ref im) => from_fn(&|x, y| {
            let p = im.get_pixel(x, y).0;
            [p[0], p[1], p[2]]
        }),
        DynamicImage::ImageLuma8(ref im) => from_fn(&|x, y| [im.get_pixel(x, y).0[0]; 3]),
        DynamicImage::ImageLumaA8(ref im) => from_fn(&|x, y| [im.get_pixel(x, y).0[0]; 3]),
        DynamicImage::ImageLuma16(ref im) => {
            from_fn(&|x, y| [im.get_pixel(x, y).0[0].min(255) as u8; 3])
        }
        DynamicImage::ImageLumaA16(ref im) => {
            from_fn(&|x, y| [(im.get_pixel(x, y).0[0] >> 8) as u8; 3])
        }
        DynamicImage::ImageRgb16(ref im) => from_fn(&|x, y| {
            let p = im.get_pixel(x, y).0;
            [(p[0] >> 8) as u8, (p[1] >> 8) as u8, (p[2] >> 8) as u8]
        }),
        DynamicImage::ImageRgba16(ref im) => from_fn(&|x, y| {
            let p = im.get_pixel(x, y).0;
            [(p[0] >> 8) as u8, (p[1] >> 8) as u8, (p[2] >> 8) as u8]
        }),
        other => other.to_rgb8(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const QWEN3VL_JSON: &str = r#"{
        "size": {"longest_edge": 16777216, "shortest_edge": 65536},
        "patch_size": 16,
        "temporal_patch_size": 2,
        "merge_size": 2,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
        "processor_class": "Qwen3VLProcessor",
        "image_processor_type": "Qwen2VLImageProcessorFast"
    }"#;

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

    #[test]
    fn patches_follow_the_transformers_order() {
        // No resize/rescale/normalize: values are the raw bytes, so each can be traced back.
        let config = ImageProcessorConfig {
            patch_size: 2,
            temporal_patch_size: 2,
            merge_size: 2,
            do_resize: false,
            do_rescale: false,
            do_normalize: false,
            ..ImageProcessorConfig::default()
        };
        let proc = ImageProcessor::new(config).unwrap();
        let (w, h) = (8u32, 4u32);
        let img = RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x + 10 * y) as u8, 100 + x as u8, 200 + y as u8])
        });
        let out = proc.preprocess(&img).unwrap();
        assert_eq!(out.grid_thw, [1, 2, 4]);
        assert_eq!(out.pixel_values.size(), vec![8, 3 * 2 * 2 * 2]);
        let flat = Vec::<f32>::try_from(out.pixel_values.f_view([-1]).unwrap()).unwrap();
        let (p, m, t) = (2usize, 2usize, 2usize);
        let (gh, gw) = (2usize, 4usize);
        let mut row = 0;
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for mh in 0..m {
                    for mw in 0..m {
                        for c in 0..3 {
                            for ti in 0..t {
                                for py in 0..p {
                                    for px in 0..p {
                                        let x = (bw * m + mw) * p + px;
                                        let y = (bh * m + mh) * p + py;
                                        let col = ((c * t + ti) * p + py) * p + px;
                                        let want = img.get_pixel(x as u32, y as u32).0[c] as f32;
                                        assert_eq!(
                                            flat[row * 24 + col],
                                            want,
                                            "row {row} col {col}"
                                        );
                                    }
                                }
                            }
                        }
                        row += 1;
                    }
                }
            }
        }
        assert_eq!(proc.num_merged_tokens(out.grid_thw), 2);
    }

    #[test]
    fn normalization_follows_numpy_f32() {
        let proc = ImageProcessor::default();
        let img = RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 8) as u8, 255])
        });
        let out = proc.preprocess(&img).unwrap();
        // 32x32 is upscaled to 256x256 (min_pixels 65536).
        assert_eq!(out.grid_thw, [1, 16, 16]);
        assert_eq!(out.resized.dimensions(), (256, 256));
        let flat = Vec::<f32>::try_from(out.pixel_values.f_view([-1]).unwrap()).unwrap();
        let x = out.resized.get_pixel(0, 0).0[0];
        let want = ((x as f64 * (1.0 / 255.0)) as f32 - 0.5f32) / 0.5f32;
        assert_eq!(flat[0], want);
        // Blue is 255 everywhere -> (1 - 0.5) / 0.5 = 1; it is the third channel block.
        assert_eq!(flat[2 * 2 * 16 * 16], 1.0);
    }

    #[test]
    fn parses_the_qwen3vl_config() {
        let c = ImageProcessorConfig::from_json_str(QWEN3VL_JSON).unwrap();
        assert_eq!(c, ImageProcessorConfig::default());
    }

    #[test]
    fn parses_top_level_pixel_budget_and_class_defaults() {
        let c = ImageProcessorConfig::from_json_str(
            r#"{"min_pixels": 3136, "max_pixels": 12845056, "size": {"shortest_edge": 1, "longest_edge": 2},
                "image_mean": 0.25, "resample": 2, "do_resize": null, "something_else": [1]}"#,
        )
        .unwrap();
        assert_eq!((c.min_pixels, c.max_pixels), (3136, 12845056));
        assert_eq!(c.image_mean, [0.25; 3]);
        assert_eq!(c.image_std, OPENAI_CLIP_STD);
        assert_eq!(c.patch_size, 14);
        assert_eq!(c.resample, Resample::Bilinear);
        assert!(c.do_resize);
        let empty = ImageProcessorConfig::from_json_str("{}").unwrap();
        assert_eq!(
            (empty.min_pixels, empty.max_pixels),
            (QWEN2VL_DEFAULT_MIN_PIXELS, QWEN2VL_DEFAULT_MAX_PIXELS)
        );
        assert_eq!(empty.rescale_factor, 1.0 / 255.0);
    }

    #[test]
    fn config_errors_name_the_field() {
        let field_of = |json: &str| match ImageProcessorConfig::from_json_str(json) {
            Err(ModelError::Config { field, .. }) => field,
            other => panic!("{json}: expected a config error, got {other:?}"),
        };
        assert_eq!(field_of(r#"{"resample": 1}"#), "resample");
        assert_eq!(field_of(r#"{"resample": "bicubic"}"#), "resample");
        assert_eq!(field_of(r#"{"size": {"shortest_edge": 10}}"#), "size");
        assert_eq!(field_of(r#"{"size": 224}"#), "size");
        assert_eq!(
            field_of(r#"{"size": {"shortest_edge": -1, "longest_edge": 5}}"#),
            "size.shortest_edge"
        );
        assert_eq!(field_of(r#"{"patch_size": 0}"#), "patch_size");
        assert_eq!(field_of(r#"{"merge_size": 1.5}"#), "merge_size");
        assert_eq!(field_of(r#"{"image_std": [0.5, 0.0, 0.5]}"#), "image_std");
        assert_eq!(field_of(r#"{"image_mean": [0.5, 0.5]}"#), "image_mean");
        assert_eq!(field_of(r#"{"do_normalize": "yes"}"#), "do_normalize");
        assert_eq!(field_of("[1, 2]"), "(top level)");
        assert!(matches!(
            ImageProcessorConfig::from_json_str("{"),
            Err(ModelError::Json { .. })
        ));
        // With a top-level override a partial `size` is fine.
        assert!(ImageProcessorConfig::from_json_str(
            r#"{"size": {"longest_edge": 10}, "min_pixels": 4}"#
        )
        .is_ok());
    }

    #[test]
    fn serde_round_trip() {
        let c = ImageProcessorConfig {
            resample: Resample::Bilinear,
            min_pixels: 1234,
            ..ImageProcessorConfig::default()
        };
        let json = serde_json::to_string(&c).unwrap();
        let back: ImageProcessorConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c);
        assert_eq!(ImageProcessorConfig::from_json_str(&json).unwrap(), c);
        assert!(serde_json::from_str::<ImageProcessorConfig>(r#"{"resample": 0}"#).is_err());
    }

    #[test]
    fn preprocess_rejects_bad_images() {
        let proc = ImageProcessor::default();
        assert!(matches!(
            proc.preprocess(&RgbImage::new(0, 0)),
            Err(ModelError::Input(_))
        ));
        let e = proc
            .preprocess(&RgbImage::new(1, 300))
            .unwrap_err()
            .to_string();
        assert!(e.contains("aspect ratio"), "{e}");
        let no_resize = ImageProcessor::new(ImageProcessorConfig {
            do_resize: false,
            ..ImageProcessorConfig::default()
        })
        .unwrap();
        assert!(no_resize.preprocess(&RgbImage::new(40, 32)).is_err());
        assert!(ImageProcessor::new(ImageProcessorConfig {
            merge_size: 0,
            ..ImageProcessorConfig::default()
        })
        .is_err());
    }
}
