//! `config.json` of a Qwen3-VL checkpoint (`Qwen3VLConfig`): text and vision sub-configs and the
//! special token ids.

use crate::checkpoint::{parse_json, read_text};
use crate::nn::Activation;
use crate::qwen3::TextConfig;
use crate::rope_config::{self, RopeFamily, RopeKeys, RopeParams};
use crate::{ModelError, Result};
use serde::Deserialize;
use std::path::Path;

#[derive(Debug, Clone, Deserialize)]
pub struct VisionConfig {
    pub depth: i64,
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_heads: i64,
    #[serde(default = "three")]
    pub in_channels: i64,
    pub patch_size: i64,
    #[serde(default = "two")]
    pub spatial_merge_size: i64,
    #[serde(default = "two")]
    pub temporal_patch_size: i64,
    pub out_hidden_size: i64,
    pub num_position_embeddings: i64,
    #[serde(default)]
    pub deepstack_visual_indexes: Vec<i64>,
    #[serde(default = "gelu_tanh")]
    pub hidden_act: String,
    /// RoPE keys as written (4.x files have none; 5.x `rope_parameters: {rope_type: axial, ..}`).
    #[serde(default)]
    rope_theta: Option<f64>,
    #[serde(default)]
    rope_parameters: Option<RopeParams>,
    #[serde(default)]
    rope_scaling: Option<RopeParams>,
    /// θ of the 2-D rotary, resolved by [`Qwen3VlConfig::from_json`].
    #[serde(skip, default = "unresolved_theta")]
    pub rope_theta_resolved: f64,
}

fn unresolved_theta() -> f64 {
    f64::NAN
}

fn three() -> i64 {
    3
}
fn two() -> i64 {
    2
}
fn gelu_tanh() -> String {
    "gelu_pytorch_tanh".into()
}
fn image_token() -> i64 {
    151655
}
fn video_token() -> i64 {
    151656
}
fn vision_start() -> i64 {
    151652
}
fn vision_end() -> i64 {
    151653
}

impl VisionConfig {
    pub fn head_dim(&self) -> i64 {
        self.hidden_size / self.num_heads.max(1)
    }

    /// Width of one flattened patch: `C · T · P · P`.
    pub fn patch_dim(&self) -> i64 {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// Side of the square learned position-embedding grid.
    pub fn grid_per_side(&self) -> i64 {
        (self.num_position_embeddings as f64).sqrt().round() as i64
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Qwen3VlConfig {
    pub text_config: TextConfig,
    pub vision_config: VisionConfig,
    #[serde(default = "image_token")]
    pub image_token_id: i64,
    #[serde(default = "video_token")]
    pub video_token_id: i64,
    #[serde(default = "vision_start")]
    pub vision_start_token_id: i64,
    #[serde(default = "vision_end")]
    pub vision_end_token_id: i64,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
    /// Which transformers wrote the file: decides the RoPE default where the file has none.
    #[serde(default)]
    pub transformers_version: Option<String>,
}

impl Qwen3VlConfig {
    pub fn from_file(path: &Path) -> Result<Self> {
        Self::from_json(&read_text(path)?, path)
    }

    /// Parses a `config.json` text (4.x or 5.x layout; `path` names it in messages), resolves
    /// the RoPE settings of both towers and checks the whole.
    pub fn from_json(text: &str, path: &Path) -> Result<Self> {
        let mut cfg: Self = parse_json(text, path)?;
        let writer_major = rope_config::writer_major(cfg.transformers_version.as_deref());
        cfg.text_config.resolve(
            RopeFamily::Qwen3VlText { writer_major },
            path,
            "text_config.",
        )?;
        let v = &mut cfg.vision_config;
        let keys = RopeKeys {
            rope_theta: v.rope_theta,
            rope_scaling: v.rope_scaling.as_ref(),
            rope_parameters: v.rope_parameters.as_ref(),
        };
        v.rope_theta_resolved =
            rope_config::resolve_vision(&keys).map_err(|e| ModelError::Config {
                path: path.to_owned(),
                field: format!("vision_config.{}", e.field),
                message: e.message,
            })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Whether the LM head shares the token embedding (text_config's flag decides, as in
    /// transformers; the top-level flag is the fallback).
    pub fn tied_embeddings(&self) -> bool {
        self.text_config
            .tie_word_embeddings
            .or(self.tie_word_embeddings)
            .unwrap_or(false)
    }

    /// Checks the vision section and how the towers fit together (the text section is
    /// checked when it is resolved).
    fn validate(&self, path: &Path) -> Result<()> {
        let v = &self.vision_config;
        let err = |field: &str, message: String| ModelError::Config {
            path: path.to_owned(),
            field: format!("vision_config.{field}"),
            message,
        };
        if v.num_heads <= 0 || v.hidden_size % v.num_heads != 0 {
            return Err(err(
                "num_heads",
                format!(
                    "{} does not divide hidden_size {}",
                    v.num_heads, v.hidden_size
                ),
            ));
        }
        if v.head_dim() % 4 != 0 {
            return Err(err(
                "hidden_size",
                "head_dim must be a multiple of 4 (2-D rotary)".into(),
            ));
        }
        let side = v.grid_per_side();
        if side * side != v.num_position_embeddings {
            return Err(err(
                "num_position_embeddings",
                format!("{} is not a square number", v.num_position_embeddings),
            ));
        }
        if let Some(&bad) = v
            .deepstack_visual_indexes
            .iter()
            .find(|&&i| i < 0 || i >= v.depth)
        {
            return Err(err(
                "deepstack_visual_indexes",
                format!("index {bad} outside the {} vision blocks", v.depth),
            ));
        }
        if v.deepstack_visual_indexes.len() as i64 > self.text_config.num_hidden_layers {
            return Err(err(
                "deepstack_visual_indexes",
                "more DeepStack levels than text layers".into(),
            ));
        }
        if v.out_hidden_size != self.text_config.hidden_size {
            return Err(err(
                "out_hidden_size",
                format!(
                    "{} differs from text_config.hidden_size {}",
                    v.out_hidden_size, self.text_config.hidden_size
                ),
            ));
        }
        if Activation::from_hf(&v.hidden_act).is_none() {
            return Err(err(
                "hidden_act",
                format!("unsupported activation `{}`", v.hidden_act),
            ));
        }
        Ok(())
    }
}
