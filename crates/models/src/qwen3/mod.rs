//! The Qwen3 decoder stack: token embedding, decoder layers (q/k RMSNorm per head, GQA, SwiGLU),
//! rotary embedding (1-D, or Qwen3-VL's interleaved multimodal RoPE), final norm. Qwen3-VL's
//! text model and the Qwen3 causal LM are both this stack under different key prefixes.

mod cache;
mod config;
mod lm;
mod text;

pub use cache::KvCache;
pub use config::TextConfig;
pub use lm::Qwen3Lm;
pub(crate) use text::LmHead;
pub use text::{Deepstack, TextModel, TextRotary};
