//! The DA3 encoder's shape and switches, the named presets of `depth-anything-3==0.1.1`
//! (`configs/da3-*.yaml` + `DinoV2`), and the checkpoint's `config.json`.
//!
//! An official checkpoint's `config.json` is what `PyTorchModelHubMixin` saved for
//! `DepthAnything3(model_name=...)`: `{"model_name": "da3-large"}`. The preset of that name gives
//! the encoder. A config may instead (or also) carry an explicit `encoder` object in the layout of
//! [`Da3Config`] (the tiny test checkpoints do); it wins over the name.

use crate::checkpoint::read_json;
use crate::{ModelError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The feed-forward block of each transformer block.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ffn {
    /// `fc2(gelu(fc1(x)))`, exact-erf GELU (S/B/L).
    Mlp,
    /// `w3(silu(x1) * x2)` with `[x1, x2] = w12(x)` (the giant model's `swiglufused`).
    Swiglu,
}

/// One encoder: a DINOv2 ViT with DA3's additions. Block indices count from 0; `-1` switches a
/// feature off, as in the package.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Da3Config {
    /// `vits` / `vitb` / `vitl` / `vitg` for the official shapes.
    pub name: String,
    pub embed_dim: i64,
    pub depth: usize,
    pub num_heads: i64,
    /// Hidden width of the MLP is `int(embed_dim * mlp_ratio)`.
    #[serde(default = "four")]
    pub mlp_ratio: f64,
    #[serde(default = "mlp")]
    pub ffn: Ffn,
    #[serde(default = "fourteen")]
    pub patch_size: i64,
    /// The learned position embedding covers `(img_size / patch_size)²` patches (518 -> 37²).
    #[serde(default = "five_eighteen")]
    pub img_size: i64,
    /// The blocks whose features the depth head reads (and the default teacher layers).
    pub out_layers: Vec<usize>,
    /// From this block on, odd blocks attend across views (global), even blocks within a view;
    /// the camera token replaces the class token here.
    pub alt_start: i64,
    /// Blocks from here on LayerNorm q and k per head.
    pub qknorm_start: i64,
    /// Blocks from here on apply 2-D rotary embeddings to q and k.
    pub rope_start: i64,
    #[serde(default = "hundred")]
    pub rope_freq: f64,
    /// Output features are `[local, norm(x)]` (2 × width) rather than `norm(x)`.
    pub cat_token: bool,
}

fn four() -> f64 {
    4.0
}
fn mlp() -> Ffn {
    Ffn::Mlp
}
fn fourteen() -> i64 {
    14
}
fn five_eighteen() -> i64 {
    518
}
fn hundred() -> f64 {
    100.0
}

/// Model names of the package's `configs/` whose encoder we can build, and the safetensors key
/// prefix of that encoder in the official checkpoint.
pub const PRESETS: &[&str] = &[
    "da3-small",
    "da3-base",
    "da3-large",
    "da3-giant",
    "da3mono-large",
    "da3metric-large",
    "da3nested-giant-large",
];

impl Da3Config {
    /// The encoder of a package model name (see [`PRESETS`]).
    pub fn preset(model_name: &str) -> Result<Self> {
        let vit = |name: &str, dim, depth, heads, layers: [usize; 4], start: i64, cat| Da3Config {
            name: name.to_owned(),
            embed_dim: dim,
            depth,
            num_heads: heads,
            mlp_ratio: 4.0,
            ffn: if name == "vitg" {
                Ffn::Swiglu
            } else {
                Ffn::Mlp
            },
            patch_size: 14,
            img_size: 518,
            out_layers: layers.to_vec(),
            alt_start: start,
            qknorm_start: start,
            rope_start: start,
            rope_freq: 100.0,
            cat_token: cat,
        };
        Ok(match model_name {
            "da3-small" => vit("vits", 384, 12, 6, [5, 7, 9, 11], 4, true),
            "da3-base" => vit("vitb", 768, 12, 12, [5, 7, 9, 11], 4, true),
            "da3-large" => vit("vitl", 1024, 24, 16, [11, 15, 19, 23], 8, true),
            "da3-giant" | "da3nested-giant-large" => {
                vit("vitg", 1536, 40, 24, [19, 27, 33, 39], 13, true)
            }
            "da3mono-large" | "da3metric-large" => {
                vit("vitl", 1024, 24, 16, [4, 11, 17, 23], -1, false)
            }
            other => {
                return Err(ModelError::input(format!(
                    "unknown DA3 model `{other}`; known: {}",
                    PRESETS.join(", ")
                )))
            }
        })
    }

    /// Reads a checkpoint directory's `config.json` (see the module docs).
    pub fn from_checkpoint_dir(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let file: CheckpointConfig = read_json(&path)?;
        let cfg = match (file.encoder, file.model_name) {
            (Some(enc), _) => enc,
            (None, Some(name)) => Self::preset(&name).map_err(|e| ModelError::Config {
                path: path.clone(),
                field: "model_name".into(),
                message: e.to_string(),
            })?,
            (None, None) => {
                return Err(ModelError::Config {
                    path,
                    field: "model_name".into(),
                    message: "missing: a DA3 config.json names its model (e.g. \"da3-base\")"
                        .into(),
                })
            }
        };
        cfg.validate().map_err(|message| ModelError::Config {
            path: dir.join("config.json"),
            field: "encoder".into(),
            message,
        })?;
        Ok(cfg)
    }

    /// Head width.
    pub fn head_dim(&self) -> i64 {
        self.embed_dim / self.num_heads
    }

    /// Hidden width of the feed-forward block, as the package computes it.
    pub fn ffn_hidden(&self) -> i64 {
        let hidden = (self.embed_dim as f64 * self.mlp_ratio) as i64;
        match self.ffn {
            Ffn::Mlp => hidden,
            // SwiGLUFFNFused: (int(hidden * 2 / 3) + 7) // 8 * 8
            Ffn::Swiglu => ((hidden as f64 * 2.0 / 3.0) as i64 + 7) / 8 * 8,
        }
    }

    /// Side of the square position-embedding grid.
    pub fn pos_grid(&self) -> i64 {
        self.img_size / self.patch_size
    }

    /// Width of one layer's output features: 2 × embed_dim with `cat_token`.
    pub fn feature_dim(&self) -> i64 {
        if self.cat_token {
            2 * self.embed_dim
        } else {
            self.embed_dim
        }
    }

    pub fn alternating(&self) -> bool {
        self.alt_start >= 0
    }

    /// Whether block `i` attends across views.
    pub fn is_global(&self, i: usize) -> bool {
        self.alternating() && i as i64 >= self.alt_start && i % 2 == 1
    }

    pub fn qk_norm(&self, i: usize) -> bool {
        self.qknorm_start >= 0 && i as i64 >= self.qknorm_start
    }

    pub fn rope(&self, i: usize) -> bool {
        self.rope_start >= 0 && self.rope_freq > 0.0 && i as i64 >= self.rope_start
    }

    /// Checks the shape fields; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.embed_dim <= 0 || self.num_heads <= 0 || self.embed_dim % self.num_heads != 0 {
            return Err(format!(
                "embed_dim {} must be a positive multiple of num_heads {}",
                self.embed_dim, self.num_heads
            ));
        }
        if self.rope_start >= 0 && self.head_dim() % 4 != 0 {
            return Err(format!(
                "2-D rotary needs head_dim divisible by 4, got {}",
                self.head_dim()
            ));
        }
        if self.depth == 0 {
            return Err("depth must be positive".into());
        }
        if self.patch_size <= 0 || self.img_size < self.patch_size {
            return Err(format!(
                "patch_size {} and img_size {} do not give a position grid",
                self.patch_size, self.img_size
            ));
        }
        if let Some(&l) = self.out_layers.iter().find(|&&l| l >= self.depth) {
            return Err(format!(
                "out_layers has block {l}, the encoder has {}",
                self.depth
            ));
        }
        if self.alt_start == 0 {
            // the package keeps the last per-view output for the concatenation; block 0 would
            // have none before the camera token replaces the class token
            return Err("alt_start must be -1 or at least 1".into());
        }
        if self.mlp_ratio <= 0.0 {
            return Err("mlp_ratio must be positive".into());
        }
        Ok(())
    }
}

/// `config.json` of a DA3 checkpoint directory.
#[derive(Deserialize)]
struct CheckpointConfig {
    #[serde(default)]
    model_name: Option<String>,
    #[serde(default)]
    encoder: Option<Da3Config>,
}
