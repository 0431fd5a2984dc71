//! Job: transformer families (Qwen3-VL, Qwen3 LM, Depth Anything 3) and their HF checkpoints.
//!
//! Transformer families and their Hugging Face checkpoints, on libtorch through `tch`.
//!
//! - [`da3`]: the Depth Anything 3 encoder (the visual CoT's teacher) and its preprocessing.
//! - [`nn`]: our thin layer over tch (Linear, Embedding, norms, rotary, attention, MLPs) whose
//!   parameter paths read like the HF checkpoint keys.
//! - [`checkpoint`]: `config.json` + (sharded) safetensors loading with errors that name the key.
//! - [`qwen3`]: the Qwen3 decoder stack (shared by Qwen3-VL's text model and the Qwen3 causal LM).
//! - [`qwen3_vl`]: the Qwen3-VL vision tower, multimodal RoPE index and the full model.
//! - [`processor`]: the Qwen2-VL/Qwen3-VL image processor (smart resize, PIL-exact bicubic,
//!   normalization, patch flattening).
//! - [`prompt`]: tokenizer loading and the chat prompt with image placeholders.
//! - [`bench`]: synthetic prompts and timing for forward benchmarks.
//! - [`presets`]: named shapes (`tiny`, `small`, the real 2B/4B/0.6B).
//! - [`pipeline`]: a checkpoint directory loaded end to end (image + prompt -> hidden states).

pub mod bench;
pub mod checkpoint;
pub mod da3;
pub mod error;
pub mod nn;
pub mod pipeline;
pub mod presets;
pub mod processor;
pub mod prompt;
pub mod qwen3;
pub mod qwen3_vl;
pub mod rope_config;

pub use error::{ModelError, Result};
