//! Depth Anything 3's encoder (PyPI `depth-anything-3==0.1.1`), the frozen teacher of the visual
//! CoT: a DINOv2 ViT (patch 14) with camera tokens, alternating per-view / cross-view attention,
//! QK-norm and 2-D rotary from a configured block on, and concatenated per-view + normalised
//! features; plus the package's image preprocessing.
//!
//! - [`config`]: shapes and switches, the package's presets, the checkpoint's `config.json`.
//! - [`encoder`]: the forward pass, returning the dense features of chosen blocks.
//! - [`block`], [`rope`]: one transformer block, the 2-D rotary embedding.
//! - [`views`]: reference-view selection for three or more views.
//! - [`load`]: the official checkpoint layout (`model.backbone.pretrained.*`).
//! - [`preprocess`], [`resize`]: resize to a multiple of 14 (OpenCV area / cubic) and ImageNet
//!   normalisation.

pub mod block;
pub mod config;
pub mod encoder;
pub mod load;
pub mod preprocess;
pub mod resize;
pub mod rope;
pub mod views;

pub use config::{Da3Config, Ffn};
pub use encoder::Da3Encoder;
pub use preprocess::{Da3Preprocessor, ResizeMethod};
pub use views::RefViewStrategy;
