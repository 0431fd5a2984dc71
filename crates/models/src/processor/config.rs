//! `preprocessor_config.json`: what a checkpoint says about its image processor.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;

use super::resize::Resample;
use crate::checkpoint::{parse_json, read_text};
use crate::error::{ModelError, Result};

/// transformers' `Qwen2VLImageProcessor` default for `size["shortest_edge"]` (`56 * 56`).
pub const QWEN2VL_DEFAULT_MIN_PIXELS: usize = 56 * 56;
/// transformers' `Qwen2VLImageProcessor` default for `size["longest_edge"]` (`28 * 28 * 1280`).
pub const QWEN2VL_DEFAULT_MAX_PIXELS: usize = 28 * 28 * 1280;
/// transformers' `OPENAI_CLIP_MEAN`, the class default for `image_mean`.
pub const OPENAI_CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
/// transformers' `OPENAI_CLIP_STD`, the class default for `image_std`.
pub const OPENAI_CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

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

/// `preprocessor_config.json` as written: an absent (or `null`) key is `None` and takes the
/// class default. Keys that are not read here (`image_processor_type`, ...) are ignored.
#[derive(Deserialize)]
struct ConfigFile {
    patch_size: Option<Count>,
    temporal_patch_size: Option<Count>,
    merge_size: Option<Count>,
    min_pixels: Option<Count>,
    max_pixels: Option<Count>,
    size: Option<SizeDict>,
    image_mean: Option<PerChannel>,
    image_std: Option<PerChannel>,
    rescale_factor: Option<f64>,
    do_resize: Option<bool>,
    do_rescale: Option<bool>,
    do_normalize: Option<bool>,
    do_convert_rgb: Option<bool>,
    resample: Option<Resample>,
}

/// `size`: the pixel budget as transformers 4.57 and 5.x write it (`shortest_edge` /
/// `longest_edge`; older files say `min_pixels` / `max_pixels` inside it).
#[derive(Deserialize)]
struct SizeDict {
    shortest_edge: Option<Count>,
    longest_edge: Option<Count>,
    min_pixels: Option<Count>,
    max_pixels: Option<Count>,
}

/// A non-negative integer; an integral float such as `3136.0` is accepted too.
struct Count(usize);

impl<'de> Deserialize<'de> for Count {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Count;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a non-negative integer")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<Count, E> {
                usize::try_from(v)
                    .map(Count)
                    .map_err(|_| E::custom(format!("{v} is too large")))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<Count, E> {
                u64::try_from(v)
                    .map_err(|_| E::invalid_value(serde::de::Unexpected::Signed(v), &self))
                    .and_then(|u| self.visit_u64(u))
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> std::result::Result<Count, E> {
                if v >= 0.0 && v.fract() == 0.0 && v < 9.007_199_254_740_992e15 {
                    Ok(Count(v as usize))
                } else {
                    Err(E::invalid_value(serde::de::Unexpected::Float(v), &self))
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// A per-channel triple, written as one number or a list of 3 (transformers accepts both).
struct PerChannel([f64; 3]);

impl<'de> Deserialize<'de> for PerChannel {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Written {
            One(f64),
            List(Vec<f64>),
        }
        match Written::deserialize(d).map_err(|_| {
            serde::de::Error::custom(
                "expected a number or a list of 3 numbers (one per RGB channel)",
            )
        })? {
            Written::One(v) => Ok(PerChannel([v; 3])),
            Written::List(items) => <[f64; 3]>::try_from(items.as_slice())
                .map(PerChannel)
                .map_err(|_| {
                    serde::de::Error::custom(format!(
                        "expected 3 values (one per RGB channel), got {}",
                        items.len()
                    ))
                }),
        }
    }
}

impl ConfigFile {
    /// The settings, with transformers' `Qwen2VLImageProcessor` class defaults for what is absent.
    fn resolve(self) -> std::result::Result<ImageProcessorConfig, ConfigFieldError> {
        let count = |c: Option<Count>, default: usize| c.map_or(default, |c| c.0);
        // Pixel budget: `size` first, then the top-level keys override it (both versions).
        let (mut min_pixels, mut max_pixels) = (None, None);
        if let Some(size) = self.size {
            min_pixels = size.shortest_edge.or(size.min_pixels).map(|c| c.0);
            max_pixels = size.longest_edge.or(size.max_pixels).map(|c| c.0);
            let missing = (min_pixels.is_none() && self.min_pixels.is_none())
                || (max_pixels.is_none() && self.max_pixels.is_none());
            if missing {
                return Err(field_err(
                    "size",
                    "must contain `shortest_edge` and `longest_edge` (or the top level `min_pixels` / `max_pixels`)",
                ));
            }
        }
        if let Some(c) = self.min_pixels {
            min_pixels = Some(c.0);
        }
        if let Some(c) = self.max_pixels {
            max_pixels = Some(c.0);
        }
        let config = ImageProcessorConfig {
            patch_size: count(self.patch_size, 14),
            temporal_patch_size: count(self.temporal_patch_size, 2),
            merge_size: count(self.merge_size, 2),
            min_pixels: min_pixels.unwrap_or(QWEN2VL_DEFAULT_MIN_PIXELS),
            max_pixels: max_pixels.unwrap_or(QWEN2VL_DEFAULT_MAX_PIXELS),
            image_mean: self.image_mean.map_or(OPENAI_CLIP_MEAN, |m| m.0),
            image_std: self.image_std.map_or(OPENAI_CLIP_STD, |m| m.0),
            rescale_factor: self.rescale_factor.unwrap_or(1.0 / 255.0),
            do_resize: self.do_resize.unwrap_or(true),
            do_rescale: self.do_rescale.unwrap_or(true),
            do_normalize: self.do_normalize.unwrap_or(true),
            do_convert_rgb: self.do_convert_rgb.unwrap_or(true),
            resample: self.resample.unwrap_or(Resample::Bicubic),
        };
        config.validate()?;
        Ok(config)
    }
}

impl ImageProcessorConfig {
    /// Reads a `preprocessor_config.json`; errors name the file and, for a bad value, the key.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::parse(&read_text(path)?, path)
    }

    /// Parses the JSON text of a `preprocessor_config.json` (errors say `<json string>` as path).
    pub fn from_json_str(json: &str) -> Result<Self> {
        Self::parse(json, Path::new("<json string>"))
    }

    fn parse(json: &str, path: &Path) -> Result<Self> {
        let file: ConfigFile = parse_json(json, path)?;
        file.resolve().map_err(|e| ModelError::Config {
            path: path.to_path_buf(),
            field: e.field,
            message: e.message,
        })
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
    type Error = String;
    fn try_from(value: Value) -> std::result::Result<Self, String> {
        let file: ConfigFile = serde_json::from_value(value).map_err(|e| e.to_string())?;
        file.resolve().map_err(|e| e.to_string())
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
}
