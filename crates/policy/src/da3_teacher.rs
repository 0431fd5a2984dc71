//! Depth Anything 3 as the visual CoT's teacher (paper §3.2): a camera frame goes through the
//! package's preprocessing and the frozen DA3 encoder; the dense features of the chosen block(s)
//! are `F ∈ R^{P × d_t}` with `P` the patch grid of the preprocessed frame and `d_t` the feature
//! width (2 × embed_dim for the any-view models) times the number of blocks, concatenated.
//!
//! `P` depends on the frame size, so a teacher is built for one camera resolution and refuses
//! frames of another.

use crate::visual_cot::Teacher;
use crate::{PolicyError, Result};
use image::RgbImage;
use models::da3::{Da3Encoder, Da3Preprocessor, RefViewStrategy};
use std::path::PathBuf;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// How to build a [`Da3Teacher`].
#[derive(Debug, Clone)]
pub struct Da3TeacherConfig {
    /// DA3 checkpoint directory (`config.json` + `model.safetensors`).
    pub checkpoint: PathBuf,
    /// Encoder blocks whose features are concatenated; empty = the model's last output layer.
    pub layers: Vec<usize>,
    /// `(width, height)` of the camera frames the teacher will see.
    pub image_size: (u32, u32),
    pub preprocessor: Da3Preprocessor,
    /// Weights and compute dtype (features are returned as f32).
    pub kind: Kind,
}

impl Da3TeacherConfig {
    pub fn new(checkpoint: impl Into<PathBuf>, image_size: (u32, u32)) -> Self {
        Self {
            checkpoint: checkpoint.into(),
            layers: vec![],
            image_size,
            preprocessor: Da3Preprocessor::default(),
            kind: Kind::Float,
        }
    }
}

pub struct Da3Teacher {
    encoder: Da3Encoder,
    _vs: VarStore,
    preprocessor: Da3Preprocessor,
    layers: Vec<usize>,
    image_size: (u32, u32),
    patches: i64,
    device: Device,
}

impl Da3Teacher {
    /// The version of what this teacher computes from an image with given weights (the
    /// preprocessing, the encoder, the layers read): raised whenever a change to this code
    /// gives other features, so caches of the old ones are rebuilt.
    pub const OUTPUT_VERSION: u64 = 1;

    pub fn load(cfg: &Da3TeacherConfig, device: Device) -> Result<Self> {
        let (vs, encoder) = Da3Encoder::from_pretrained(&cfg.checkpoint, device, cfg.kind)?;
        Self::from_encoder(encoder, vs, cfg, device)
    }

    /// A teacher around an encoder already built (random weights in benchmarks and tests).
    pub fn from_encoder(
        encoder: Da3Encoder,
        vs: VarStore,
        cfg: &Da3TeacherConfig,
        device: Device,
    ) -> Result<Self> {
        let layers = if cfg.layers.is_empty() {
            vec![*encoder.config.out_layers.last().ok_or_else(|| {
                PolicyError::config("teacher layer", "the DA3 model names no output layer")
            })?]
        } else {
            cfg.layers.clone()
        };
        let depth = encoder.config.depth;
        if let Some(l) = layers.iter().find(|&&l| l >= depth) {
            return Err(PolicyError::config(
                "teacher layer",
                format!("block {l} requested, the DA3 encoder has blocks 0..{depth}"),
            ));
        }
        let mut pre = cfg.preprocessor;
        pre.patch_size = encoder.config.patch_size as u32;
        let (w, h) = pre.output_size(cfg.image_size.0, cfg.image_size.1)?;
        let patches = i64::from(w / pre.patch_size) * i64::from(h / pre.patch_size);
        Ok(Self {
            encoder,
            _vs: vs,
            preprocessor: pre,
            layers,
            image_size: cfg.image_size,
            patches,
            device,
        })
    }

    pub fn layers(&self) -> &[usize] {
        &self.layers
    }

    /// `[P, d_t]` f32 features of one 8-bit frame of the configured size.
    pub fn features_rgb(&self, img: &RgbImage) -> Result<Tensor> {
        if img.dimensions() != self.image_size {
            return Err(PolicyError::input(format!(
                "the DA3 teacher was built for {}x{} frames, got {}x{}",
                self.image_size.0,
                self.image_size.1,
                img.width(),
                img.height()
            )));
        }
        let _guard = tch::no_grad_guard();
        let pixels = self.preprocessor.preprocess(img, self.device)?;
        let outs = self.encoder.forward_layers(
            &pixels.f_unsqueeze(0)?.f_unsqueeze(0)?,
            &self.layers,
            RefViewStrategy::default(),
        )?;
        let feats = Tensor::f_cat(&outs, -1)?; // [1, 1, P, d·layers]
        Ok(feats
            .f_squeeze_dim(0)?
            .f_squeeze_dim(0)?
            .f_to_kind(Kind::Float)?)
    }
}

impl Teacher for Da3Teacher {
    fn dims(&self) -> (i64, i64) {
        (
            self.patches,
            self.encoder.feature_dim() * self.layers.len() as i64,
        )
    }

    /// `image`: `[3, H, W]` in [0, 1], as 8-bit frames divided by 255 (rounded back to bytes,
    /// since the package resizes 8-bit images).
    fn features(&self, image: &Tensor) -> Result<Tensor> {
        let (w, h) = self.image_size;
        if image.size() != [3, i64::from(h), i64::from(w)] {
            return Err(PolicyError::input(format!(
                "the DA3 teacher expects [3, {h}, {w}] images, got {:?}",
                image.size()
            )));
        }
        let bytes: Vec<u8> = image
            .f_to_kind(Kind::Float)?
            .f_mul_scalar(255.0)?
            .f_round()?
            .f_clamp(0.0, 255.0)?
            .f_to_kind(Kind::Uint8)?
            .f_permute([1, 2, 0])?
            .f_contiguous()?
            .f_to_device(Device::Cpu)?
            .f_flatten(0, -1)?
            .try_into()?;
        let img = RgbImage::from_raw(w, h, bytes)
            .ok_or_else(|| PolicyError::input("image bytes do not fill the frame"))?;
        self.features_rgb(&img)
    }
}
