//! Loading the encoder from an official DA3 checkpoint directory (`config.json` +
//! `model.safetensors`, as `DepthAnything3.from_pretrained` reads them). The encoder's tensors
//! sit under `model.backbone.pretrained.` there; the head, camera encoder/decoder and any other
//! tensors are left unused.

use super::config::Da3Config;
use super::encoder::Da3Encoder;
use crate::checkpoint::Weights;
use crate::{ModelError, Result};
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Kind};

/// Where the encoder can sit in a checkpoint, most common first: the HF `DepthAnything3` layout,
/// then the nested model's any-view branch, then raw training layouts the package converts
/// (`module.` -> `model.`, `.net.` -> `.backbone.`), then a bare encoder.
pub const KEY_PREFIXES: &[&str] = &[
    "model.backbone.pretrained.",
    "model.da3.backbone.pretrained.",
    "backbone.pretrained.",
    "model.net.pretrained.",
    "module.net.pretrained.",
    "net.pretrained.",
    "pretrained.",
    "",
];

/// The prefix under which `weights` hold the encoder (found by its position embedding).
pub fn encoder_prefix(weights: &Weights) -> Result<&'static str> {
    KEY_PREFIXES
        .iter()
        .copied()
        .find(|p| weights.contains(&format!("{p}pos_embed")))
        .ok_or_else(|| ModelError::MissingTensor {
            key: format!("{}pos_embed", KEY_PREFIXES[0]),
            expected: vec![],
            dir: weights.dir().to_owned(),
        })
}

impl Da3Encoder {
    /// Builds the encoder of `dir/config.json` and copies its weights from the safetensors of
    /// `dir`, in `kind` on `device`. Errors name a missing tensor by its checkpoint key.
    pub fn from_pretrained(dir: &Path, device: Device, kind: Kind) -> Result<(VarStore, Self)> {
        let cfg = Da3Config::from_checkpoint_dir(dir)?;
        let weights = Weights::open(dir)?;
        let prefix = encoder_prefix(&weights)?;
        let mut vs = VarStore::new(device);
        vs.set_kind(kind);
        let model = {
            let _zeros = crate::nn::skip_init();
            Self::new(vs.root(), &cfg)?
        };
        let aliases = |name: &str| -> Vec<String> {
            // the package renames `camera_token_extra` to `camera_token` (dropping the old one)
            let mut keys = Vec::new();
            if name == "camera_token" {
                keys.push(format!("{prefix}camera_token_extra"));
            }
            keys.push(format!("{prefix}{name}"));
            keys
        };
        weights.load_into(&vs, "", aliases).map_err(|e| match e {
            ModelError::MissingTensor { key, expected, dir } => ModelError::MissingTensor {
                key: format!("{prefix}{key}"),
                expected,
                dir,
            },
            other => other,
        })?;
        Ok((vs, model))
    }
}
