//! The text-model config shared by Qwen3 (`Qwen3Config`) and Qwen3-VL (`text_config`), parsed
//! from the real `config.json`. Unknown keys are ignored; required ones are reported by name.

use crate::nn::Activation;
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
    #[serde(default = "default_theta")]
    pub rope_theta: f64,
    #[serde(default)]
    pub rope_scaling: Option<RopeScaling>,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: i64,
}

/// `rope_scaling` as Qwen3-VL writes it: `{rope_type: "default", mrope_section: [24, 20, 20],
/// mrope_interleaved: true}` (Qwen2-VL style files say `type: "mrope"`).
#[derive(Debug, Clone, Deserialize)]
pub struct RopeScaling {
    #[serde(default, alias = "type")]
    pub rope_type: Option<String>,
    #[serde(default)]
    pub mrope_section: Option<Vec<i64>>,
    #[serde(default)]
    pub mrope_interleaved: Option<bool>,
}

fn default_act() -> String {
    "silu".into()
}
fn default_eps() -> f64 {
    1e-6
}
fn default_theta() -> f64 {
    10000.0
}
fn default_max_pos() -> i64 {
    32768
}

impl TextConfig {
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
        self.rope_scaling.as_ref()?.mrope_section.as_deref()
    }

    /// Checks what serde cannot: divisibility, supported RoPE type and activation. `prefix`
    /// names the config section in messages (`text_config.`).
    pub fn validate(&self, path: &Path, prefix: &str) -> Result<()> {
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
        if let Some(scaling) = &self.rope_scaling {
            match scaling.rope_type.as_deref() {
                None | Some("default") | Some("mrope") => {}
                Some(other) => {
                    return Err(err(
                        "rope_scaling.rope_type",
                        format!("unsupported RoPE type `{other}` (only default/mrope)"),
                    ))
                }
            }
            if let Some(section) = &scaling.mrope_section {
                let sum: i64 = section.iter().sum();
                if section.len() != 3 || sum != self.head_dim() / 2 {
                    return Err(err(
                        "rope_scaling.mrope_section",
                        format!(
                            "{section:?} must have 3 entries summing to head_dim/2 = {}",
                            self.head_dim() / 2
                        ),
                    ));
                }
                if scaling.mrope_interleaved == Some(false) {
                    return Err(err(
                        "rope_scaling.mrope_interleaved",
                        "only interleaved M-RoPE (Qwen3-VL) is supported".into(),
                    ));
                }
            }
        }
        Ok(())
    }
}
