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

mod config;
mod image_file;
mod resize;

pub use config::{
    ConfigFieldError, ImageProcessorConfig, OPENAI_CLIP_MEAN, OPENAI_CLIP_STD,
    QWEN2VL_DEFAULT_MAX_PIXELS, QWEN2VL_DEFAULT_MIN_PIXELS,
};
pub use image_file::{load_image, to_rgb_like_pil};
pub use resize::{pil_resize, smart_resize, Resample, MAX_ASPECT_RATIO};

use std::path::{Path, PathBuf};

use image::RgbImage;
use tch::Tensor;

use crate::error::{ModelError, Result};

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

#[cfg(test)]
mod tests {
    use super::*;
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
