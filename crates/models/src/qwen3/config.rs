//! The text-model config shared by Qwen3 (`Qwen3Config`) and Qwen3-VL (`text_config`), parsed
//! from the real `config.json` in the transformers 4.x or 5.x layout. Keys that do not change
//! the function (`dtype`, `use_cache`, ...) are ignored; required ones are reported by name.

use crate::checkpoint::parse_json;
use crate::nn::Activation;
use crate::rope_config::{self, RopeFamily, RopeKeys, RopeParams, TextRope};
use crate::{ModelError, Result};
use serde::Deserialize;
use std::path::Path;

#[derive(Debug, Clone, Deserialize)]
pub struct TextConfig {
    pub vocab_size: i64,
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    #[serde(default)]
    pub num_key_value_heads: Option<i64>,
    #[serde(default)]
    pub head_dim: Option<i64>,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    /// RoPE keys as written: 4.x `rope_theta` + `rope_scaling`, 5.x `rope_parameters`.
    #[serde(default)]
    rope_theta: Option<f64>,
    #[serde(default)]
    rope_scaling: Option<RopeParams>,
    #[serde(default)]
    rope_parameters: Option<RopeParams>,
    /// Top level of a Qwen3 `config.json` (a Qwen3-VL file has it next to `text_config`).
    #[serde(default)]
    transformers_version: Option<String>,
    /// The rotary the keys above resolve to ([`TextConfig::resolve`]).
    #[serde(skip, default = "unresolved")]
    pub rope: TextRope,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: i64,
}

fn default_act() -> String {
    "silu".into()
}
fn default_eps() -> f64 {
    1e-6
}
/// Before [`TextConfig::resolve`]: a θ the rotary refuses.
fn unresolved() -> TextRope {
    TextRope {
        theta: f64::NAN,
        mrope_section: None,
    }
}
fn default_max_pos() -> i64 {
    32768
}

impl TextConfig {
    /// A Qwen3 causal LM's `config.json` text (`path` names it in messages), resolved and checked.
    pub fn qwen3_from_json(text: &str, path: &Path) -> Result<Self> {
        let mut cfg: TextConfig = parse_json(text, path)?;
        cfg.resolve(RopeFamily::Qwen3, path, "")?;
        Ok(cfg)
    }

    /// Resolves the RoPE keys for the config class `family` (see [`crate::rope_config`]) and
    /// checks the rest ([`TextConfig::validate`]). `prefix` names the section in messages.
    pub fn resolve(&mut self, family: RopeFamily, path: &Path, prefix: &str) -> Result<()> {
        self.validate(path, prefix)?;
        let keys = RopeKeys {
            rope_theta: self.rope_theta,
            rope_scaling: self.rope_scaling.as_ref(),
            rope_parameters: self.rope_parameters.as_ref(),
        };
        self.rope = rope_config::resolve_text(&keys, family, self.head_dim()).map_err(|e| {
            ModelError::Config {
                path: path.to_owned(),
                field: format!("{prefix}{}", e.field),
                message: e.message,
            }
        })?;
        Ok(())
    }

    /// The `transformers_version` this section was written by, if it says.
    pub fn transformers_version(&self) -> Option<&str> {
        self.transformers_version.as_deref()
    }

    pub fn kv_heads(&self) -> i64 {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> i64 {
        self.head_dim
            .unwrap_or(self.hidden_size / self.num_attention_heads.max(1))
    }

    pub fn activation(&self) -> Option<Activation> {
        Activation::from_hf(&self.hidden_act)
    }

    /// The multimodal RoPE split of the `head_dim / 2` frequencies over (t, h, w), if any.
    pub fn mrope_section(&self) -> Option<&[i64]> {
        self.rope.mrope_section.as_ref().map(|s| &s[..])
    }

    /// Checks what serde cannot: divisibility and activation. `prefix` names the config
    /// section in messages (`text_config.`).
    fn validate(&self, path: &Path, prefix: &str) -> Result<()> {
        let err = |field: &str, message: String| ModelError::Config {
            path: path.to_owned(),
            field: format!("{prefix}{field}"),
            message,
        };
        for (field, value) in [
            ("vocab_size", self.vocab_size),
            ("hidden_size", self.hidden_size),
            ("intermediate_size", self.intermediate_size),
            ("num_hidden_layers", self.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads),
            ("num_key_value_heads", self.kv_heads()),
            ("head_dim", self.head_dim()),
        ] {
            if value <= 0 {
                return Err(err(field, format!("must be positive, got {value}")));
            }
        }
        if self.num_attention_heads % self.kv_heads() != 0 {
            return Err(err(
                "num_key_value_heads",
                format!(
                    "{} does not divide num_attention_heads {}",
                    self.kv_heads(),
                    self.num_attention_heads
                ),
            ));
        }
        if self.head_dim() % 2 != 0 {
            return Err(err("head_dim", "must be even for rotary embedding".into()));
        }
        if self.activation().is_none() {
            return Err(err(
                "hidden_act",
                format!("unsupported activation `{}`", self.hidden_act),
            ));
        }
        Ok(())
    }
}
