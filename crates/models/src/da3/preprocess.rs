//! DA3's `InputProcessor` for one image or a set of views: a boundary resize to `process_res`
//! (longest or shortest side, aspect kept), then each side made a multiple of 14 by a small
//! resize (to the nearest multiple) or a centre crop (down to a multiple), then `/255` and
//! ImageNet normalisation. Downscales use OpenCV's `INTER_AREA`, upscales `INTER_CUBIC`, exactly
//! as the package chooses them (see [`super::resize`]).

use super::resize::{resize_area, resize_cubic};
use crate::{ModelError, Result};
use image::RgbImage;
use tch::{Device, Kind, Tensor};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The package's `process_res_method`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeMethod {
    #[default]
    UpperBoundResize,
    UpperBoundCrop,
    LowerBoundResize,
    LowerBoundCrop,
}

impl ResizeMethod {
    pub const ALL: [ResizeMethod; 4] = [
        Self::UpperBoundResize,
        Self::UpperBoundCrop,
        Self::LowerBoundResize,
        Self::LowerBoundCrop,
    ];

    fn upper(self) -> bool {
        matches!(self, Self::UpperBoundResize | Self::UpperBoundCrop)
    }

    fn crops(self) -> bool {
        matches!(self, Self::UpperBoundCrop | Self::LowerBoundCrop)
    }
}

impl std::str::FromStr for ResizeMethod {
    type Err = ModelError;

    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "upper_bound_resize" => Self::UpperBoundResize,
            "upper_bound_crop" => Self::UpperBoundCrop,
            "lower_bound_resize" => Self::LowerBoundResize,
            "lower_bound_crop" => Self::LowerBoundCrop,
            other => return Err(ModelError::input(format!(
                "unknown resize method `{other}` (upper_bound_resize, upper_bound_crop, lower_bound_resize, lower_bound_crop)"
            ))),
        })
    }
}

/// The input processor's settings; the package's defaults are 504 and `upper_bound_resize`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Da3Preprocessor {
    pub process_res: u32,
    pub method: ResizeMethod,
    pub patch_size: u32,
}

impl Default for Da3Preprocessor {
    fn default() -> Self {
        Self {
            process_res: 504,
            method: ResizeMethod::UpperBoundResize,
            patch_size: 14,
        }
    }
}

/// One planned resize or crop step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    Area(u32, u32),
    Cubic(u32, u32),
    /// left, top, width, height
    Crop(u32, u32, u32, u32),
}

impl Da3Preprocessor {
    /// The `(width, height)` the model sees for an input of `width × height`.
    pub fn output_size(&self, width: u32, height: u32) -> Result<(u32, u32)> {
        let (mut w, mut h) = (width, height);
        for step in self.plan(width, height)? {
            (w, h) = match step {
                Step::Area(a, b) | Step::Cubic(a, b) | Step::Crop(_, _, a, b) => (a, b),
            };
        }
        Ok((w, h))
    }

    /// The resizes and crops for an input of `width × height`, in order.
    fn plan(&self, width: u32, height: u32) -> Result<Vec<Step>> {
        if width == 0 || height == 0 || self.process_res == 0 {
            return Err(ModelError::input(format!(
                "cannot preprocess a {width}x{height} image to {} px",
                self.process_res
            )));
        }
        let mut steps = Vec::new();
        let (mut w, mut h) = (width, height);
        let side = if self.method.upper() {
            w.max(h)
        } else {
            w.min(h)
        };
        if side != self.process_res {
            let scale = self.process_res as f64 / side as f64;
            // Python's round(): half to even
            let nw = ((w as f64 * scale).round_ties_even() as u32).max(1);
            let nh = ((h as f64 * scale).round_ties_even() as u32).max(1);
            steps.push(if scale > 1.0 {
                Step::Cubic(nw, nh)
            } else {
                Step::Area(nw, nh)
            });
            (w, h) = (nw, nh);
        }
        let p = self.patch_size;
        if self.method.crops() {
            let (nw, nh) = (w / p * p, h / p * p);
            if (nw, nh) != (w, h) {
                steps.push(Step::Crop((w - nw) / 2, (h - nh) / 2, nw, nh));
                (w, h) = (nw, nh);
            }
        } else {
            let nearest = |x: u32| {
                let down = x / p * p;
                let up = down + p;
                if up - x <= x - down {
                    up
                } else {
                    down
                }
            };
            let (nw, nh) = (nearest(w).max(1), nearest(h).max(1));
            if (nw, nh) != (w, h) {
                steps.push(if nw > w || nh > h {
                    Step::Cubic(nw, nh)
                } else {
                    Step::Area(nw, nh)
                });
                (w, h) = (nw, nh);
            }
        }
        if w % p != 0 || h % p != 0 || w == 0 || h == 0 {
            return Err(ModelError::input(format!(
                "a {width}x{height} image becomes {w}x{h} at process_res {}, not a multiple of the patch size {p}",
                self.process_res
            )));
        }
        Ok(steps)
    }

    /// The 8-bit image after the resizes and crops (what the package hands to `ToTensor`).
    pub fn resize(&self, img: &RgbImage) -> Result<RgbImage> {
        let mut out = img.clone();
        for step in self.plan(img.width(), img.height())? {
            out = match step {
                Step::Area(w, h) => resize_area(&out, w, h),
                Step::Cubic(w, h) => resize_cubic(&out, w, h),
                Step::Crop(x, y, w, h) => image::imageops::crop_imm(&out, x, y, w, h).to_image(),
            };
        }
        Ok(out)
    }

    /// `[3, H, W]` f32: the resized image, `/255`, ImageNet-normalised, on `device`.
    pub fn preprocess(&self, img: &RgbImage, device: Device) -> Result<Tensor> {
        normalize(&self.resize(img)?, device)
    }

    /// `[S, 3, H, W]` for the views of one sample; views that come out at different sizes are
    /// centre-cropped to the smallest height and width, as the package does.
    pub fn preprocess_views(&self, views: &[RgbImage], device: Device) -> Result<Tensor> {
        if views.is_empty() {
            return Err(ModelError::input("no views to preprocess"));
        }
        let resized = views
            .iter()
            .map(|v| self.resize(v))
            .collect::<Result<Vec<_>>>()?;
        let min_w = resized.iter().map(RgbImage::width).min().unwrap_or(0);
        let min_h = resized.iter().map(RgbImage::height).min().unwrap_or(0);
        let tensors = resized
            .iter()
            .map(|img| {
                // torchvision's CenterCrop: offset round((size - crop) / 2)
                let left = ((img.width() - min_w) as f64 / 2.0).round_ties_even() as u32;
                let top = ((img.height() - min_h) as f64 / 2.0).round_ties_even() as u32;
                let cropped = image::imageops::crop_imm(img, left, top, min_w, min_h).to_image();
                normalize(&cropped, device)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::f_stack(&tensors, 0)?)
    }
}

/// `Normalize(mean, std)(ToTensor()(img))` with the same f32 operations.
pub fn normalize(img: &RgbImage, device: Device) -> Result<Tensor> {
    let (w, h) = img.dimensions();
    let t = Tensor::f_from_slice(img.as_raw())?
        .f_view([h as i64, w as i64, 3])?
        .f_permute([2, 0, 1])?
        .f_to_kind(Kind::Float)?
        .f_div_scalar(255.0)?;
    let mean = Tensor::f_from_slice(&IMAGENET_MEAN)?.f_view([3, 1, 1])?;
    let std = Tensor::f_from_slice(&IMAGENET_STD)?.f_view([3, 1, 1])?;
    Ok(t.f_sub(&mean)?
        .f_div(&std)?
        .f_contiguous()?
        .f_to_device(device)?)
}
