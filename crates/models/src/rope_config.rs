//! RoPE settings as a `config.json` writes them, resolved the way transformers resolves them.
//!
//! transformers 4.x writes `rope_theta` next to a `rope_scaling` dict; transformers 5 writes one
//! `rope_parameters` dict holding `rope_theta` too (and reads the old layout). Resolution follows
//! transformers 5.27 (`RotaryEmbeddingConfigMixin.convert_rope_params_to_dict`):
//! - a non-empty `rope_scaling` replaces `rope_parameters` (it is the legacy spelling of it);
//! - θ is the chosen dict's `rope_theta`, else the top-level `rope_theta`, else the default of
//!   the config class ([`RopeFamily::default_theta`]);
//! - `type` is an old spelling of `rope_type`.
//!
//! Whatever would make us compute something else than transformers is an error naming the key:
//! a RoPE type we do not implement, an M-RoPE split that does not cover `head_dim / 2`, a key
//! inside the dict that we do not know.

use serde::Deserialize;
use serde_json::Value;
use std::collections::BTreeMap;

/// One RoPE dict (`rope_scaling` or `rope_parameters`) as written.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct RopeParams {
    #[serde(default)]
    pub rope_type: Option<String>,
    /// The pre-4.40 spelling of `rope_type` (Qwen2-VL files say `"type": "mrope"`).
    #[serde(default, rename = "type")]
    pub legacy_type: Option<String>,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub mrope_section: Option<Vec<i64>>,
    #[serde(default)]
    pub mrope_interleaved: Option<bool>,
    /// Keys we do not implement (`factor`, `original_max_position_embeddings`, ...).
    #[serde(flatten)]
    pub other: BTreeMap<String, Value>,
}

impl RopeParams {
    fn is_empty(&self) -> bool {
        self.rope_type.is_none()
            && self.legacy_type.is_none()
            && self.rope_theta.is_none()
            && self.mrope_section.is_none()
            && self.mrope_interleaved.is_none()
            && self.other.is_empty()
    }
}

/// The RoPE keys of one config section, as written.
#[derive(Debug, Clone, Default)]
pub struct RopeKeys<'a> {
    pub rope_theta: Option<f64>,
    pub rope_scaling: Option<&'a RopeParams>,
    pub rope_parameters: Option<&'a RopeParams>,
}

/// The config class a text section belongs to: its RoPE defaults and what it implements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RopeFamily {
    /// `Qwen3Config`: 1-D RoPE.
    Qwen3,
    /// `Qwen3VLTextConfig`: interleaved M-RoPE over (t, h, w). `writer_major` is the major
    /// version of the transformers that wrote the file (its `transformers_version`), if known.
    Qwen3VlText { writer_major: Option<u32> },
}

/// θ of `Qwen3VLVisionConfig`'s 2-D ("axial") rotary when the file does not say (4.x
/// hard-codes it, 5.x takes it as `default_theta`).
pub const VISION_DEFAULT_THETA: f64 = 10_000.0;

/// transformers' default `mrope_section` of the Qwen3-VL text rotary (for `head_dim` 128).
pub const QWEN3VL_DEFAULT_MROPE_SECTION: [i64; 3] = [24, 20, 20];

impl RopeFamily {
    /// θ when neither the RoPE dict nor the section says. The two transformers versions differ
    /// for Qwen3-VL text: 4.57 `Qwen3VLTextConfig(rope_theta=5e6)`, 5.x `default_theta = 5e5`;
    /// a file is read with the default of the version that wrote it (4.x when it does not say,
    /// the version the released Qwen3-VL checkpoints were written with).
    pub fn default_theta(self) -> f64 {
        match self {
            RopeFamily::Qwen3 => 10_000.0,
            RopeFamily::Qwen3VlText {
                writer_major: Some(major),
            } if major >= 5 => 500_000.0,
            RopeFamily::Qwen3VlText { .. } => 5_000_000.0,
        }
    }
}

/// Resolved RoPE of a text model.
#[derive(Debug, Clone, PartialEq)]
pub struct TextRope {
    /// The base θ of the inverse frequencies `1 / θ^(2i/d)`.
    pub theta: f64,
    /// The M-RoPE split of the `head_dim / 2` frequencies over (t, h, w); `None` is 1-D RoPE.
    pub mrope_section: Option<[i64; 3]>,
}

/// A RoPE problem: the key (relative to the section) and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct RopeError {
    pub field: String,
    pub message: String,
}

/// The major version in a `transformers_version` string such as `"5.27.1"`.
pub fn writer_major(transformers_version: Option<&str>) -> Option<u32> {
    transformers_version?.split('.').next()?.trim().parse().ok()
}

/// The dict that holds the RoPE settings, and its key name for messages.
fn chosen<'a>(keys: &RopeKeys<'a>) -> (Option<&'a RopeParams>, &'static str) {
    match (keys.rope_scaling, keys.rope_parameters) {
        (Some(s), _) if !s.is_empty() => (Some(s), "rope_scaling"),
        (_, Some(p)) => (Some(p), "rope_parameters"),
        _ => (None, "rope_parameters"),
    }
}

fn rope_type(params: Option<&RopeParams>) -> Option<&str> {
    let p = params?;
    p.rope_type.as_deref().or(p.legacy_type.as_deref())
}

fn theta(
    keys: &RopeKeys,
    params: Option<&RopeParams>,
    default: f64,
    dict: &str,
) -> Result<f64, RopeError> {
    let (value, field) = match params.and_then(|p| p.rope_theta) {
        Some(t) => (t, format!("{dict}.rope_theta")),
        None => match keys.rope_theta {
            Some(t) => (t, "rope_theta".to_owned()),
            None => return Ok(default),
        },
    };
    if !(value.is_finite() && value > 0.0) {
        return Err(RopeError {
            field,
            message: format!("must be a positive number, got {value}"),
        });
    }
    Ok(value)
}

fn no_unknown_keys(params: Option<&RopeParams>, dict: &str) -> Result<(), RopeError> {
    match params.and_then(|p| p.other.keys().next()) {
        None => Ok(()),
        Some(key) => Err(RopeError {
            field: format!("{dict}.{key}"),
            message: "RoPE scaling parameters are not implemented (only plain RoPE / M-RoPE)"
                .into(),
        }),
    }
}

/// The text rotary of a Qwen3 or Qwen3-VL text config with `head_dim`.
pub fn resolve_text(
    keys: &RopeKeys,
    family: RopeFamily,
    head_dim: i64,
) -> Result<TextRope, RopeError> {
    let (params, dict) = chosen(keys);
    no_unknown_keys(params, dict)?;
    let kind = rope_type(params).unwrap_or("default");
    let type_field = format!("{dict}.rope_type");
    let theta = theta(keys, params, family.default_theta(), dict)?;
    match family {
        RopeFamily::Qwen3 => {
            if kind != "default" {
                return Err(RopeError {
                    field: type_field,
                    message: format!("unsupported RoPE type `{kind}` (Qwen3: only `default`)"),
                });
            }
            if let Some(p) = params {
                if p.mrope_section.is_some() || p.mrope_interleaved.is_some() {
                    return Err(RopeError {
                        field: format!("{dict}.mrope_section"),
                        message: "M-RoPE settings in a text-only Qwen3 config (Qwen3ForCausalLM uses 1-D RoPE)".into(),
                    });
                }
            }
            Ok(TextRope {
                theta,
                mrope_section: None,
            })
        }
        RopeFamily::Qwen3VlText { .. } => {
            // "mrope" is Qwen2-VL's name for the same default-frequency M-RoPE.
            if kind != "default" && kind != "mrope" {
                return Err(RopeError {
                    field: type_field,
                    message: format!(
                        "unsupported RoPE type `{kind}` (Qwen3-VL text: only `default`)"
                    ),
                });
            }
            if params.and_then(|p| p.mrope_interleaved) == Some(false) {
                return Err(RopeError {
                    field: format!("{dict}.mrope_interleaved"),
                    message: "false: only interleaved M-RoPE (Qwen3-VL) is implemented".into(),
                });
            }
            let written = params.and_then(|p| p.mrope_section.clone());
            let section = written
                .clone()
                .unwrap_or(QWEN3VL_DEFAULT_MROPE_SECTION.to_vec());
            let half = head_dim / 2;
            if section.len() != 3
                || section.iter().any(|&s| s < 0)
                || section.iter().sum::<i64>() != half
            {
                let what = match written {
                    Some(_) => format!("{section:?}"),
                    None => format!("absent, so transformers' default {section:?},"),
                };
                return Err(RopeError {
                    field: format!("{dict}.mrope_section"),
                    message: format!(
                        "{what} must be 3 non-negative entries summing to head_dim / 2 = {half} (the M-RoPE split of the frequencies over t, h, w)"
                    ),
                });
            }
            Ok(TextRope {
                theta,
                mrope_section: Some([section[0], section[1], section[2]]),
            })
        }
    }
}

/// θ of the Qwen3-VL vision tower's 2-D rotary.
pub fn resolve_vision(keys: &RopeKeys) -> Result<f64, RopeError> {
    let (params, dict) = chosen(keys);
    no_unknown_keys(params, dict)?;
    // transformers 5 turns `default` into the class's `axial`.
    match rope_type(params).unwrap_or("axial") {
        "axial" | "default" => {}
        other => {
            return Err(RopeError {
                field: format!("{dict}.rope_type"),
                message: format!(
                    "unsupported vision RoPE type `{other}` (Qwen3-VL vision: only `axial`)"
                ),
            })
        }
    }
    if let Some(p) = params {
        if p.mrope_section.is_some() || p.mrope_interleaved.is_some() {
            return Err(RopeError {
                field: format!("{dict}.mrope_section"),
                message: "M-RoPE settings in the vision config (its rotary is 2-D)".into(),
            });
        }
    }
    theta(keys, params, VISION_DEFAULT_THETA, dict)
}
