//! Named model shapes: `tiny` (the parity goldens), `demo` (trained from scratch by the demo),
//! `small` (benchmarks), and the real checkpoints' shapes. Each is built as the JSON of a real
//! `config.json` (transformers 4.57 layout) and parsed by the same code as a checkpoint's, so a
//! preset cannot drift from what a checkpoint would say.

use crate::qwen3::TextConfig;
use crate::qwen3_vl::Qwen3VlConfig;
use crate::{ModelError, Result};
use serde_json::{json, Value};
use std::path::Path;

pub const VL_PRESETS: &[&str] = &[
    "tiny",
    "demo",
    "deep",
    "small",
    "qwen3vl-4b-2l",
    "qwen3vl-2b",
    "qwen3vl-4b",
];
pub const LM_PRESETS: &[&str] = &["tiny", "qwen3-0.6b"];

/// A Qwen3-VL config by preset name.
pub fn qwen3_vl(name: &str) -> Result<Qwen3VlConfig> {
    Qwen3VlConfig::from_json(&qwen3_vl_json(name)?, Path::new(name))
}

/// A Qwen3-VL preset as the text of its `config.json` (what a checkpoint of it carries).
pub fn qwen3_vl_json(name: &str) -> Result<String> {
    let config = vl_config(name).ok_or_else(|| unknown(name, VL_PRESETS))?;
    serde_json::to_string_pretty(&config).map_err(|e| ModelError::input(e.to_string()))
}

/// A Qwen3 causal-LM config by preset name.
pub fn qwen3_lm(name: &str) -> Result<TextConfig> {
    let config = match name {
        "tiny" => json!({
            "vocab_size": 512, "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 32, "rope_theta": 1e6,
            "tie_word_embeddings": true, "max_position_embeddings": 4096,
        }),
        "qwen3-0.6b" => json!({
            "vocab_size": 151936, "hidden_size": 1024, "intermediate_size": 3072,
            "num_hidden_layers": 28, "num_attention_heads": 16, "num_key_value_heads": 8, "head_dim": 128,
            "rope_theta": 1e6, "tie_word_embeddings": true, "max_position_embeddings": 40960,
        }),
        other => return Err(unknown(other, LM_PRESETS)),
    };
    TextConfig::qwen3_from_json(&config.to_string(), Path::new(name))
}

/// The text tower of a preset: (vocab, hidden, intermediate, layers, q heads, kv heads,
/// head_dim, mrope_section).
struct Text(i64, i64, i64, i64, i64, i64, i64, [i64; 3]);

/// The vision tower: (depth, hidden, intermediate, heads, patch, position embeddings,
/// DeepStack block indexes).
struct Vision(i64, i64, i64, i64, i64, i64, &'static [i64]);

/// (image, video, vision_start, vision_end) token ids.
type Tokens = (i64, i64, i64, i64);

/// The tiny tokenizer's special ids (`fixtures/qwen3vl_tiny`).
const TINY_TOKENS: Tokens = (505, 506, 503, 504);
/// The real Qwen tokenizer's.
const QWEN_TOKENS: Tokens = (151655, 151656, 151652, 151653);

fn vl_config(name: &str) -> Option<Value> {
    let (text, vision, tokens) = match name {
        "tiny" => (
            Text(512, 64, 128, 3, 4, 2, 32, [6, 5, 5]),
            Vision(3, 32, 64, 2, 16, 64, &[0, 2]),
            TINY_TOKENS,
        ),
        // The tiny checkpoint's vocabulary and special tokens, with room to learn perception
        // from scratch on CPU (the demo trains it from random init); 8-px patches so a 64×64
        // camera frame gives 16 merged tokens instead of 4.
        "demo" => (
            Text(512, 128, 256, 4, 4, 2, 32, [6, 5, 5]),
            Vision(4, 128, 256, 4, 8, 64, &[1, 3]),
            TINY_TOKENS,
        ),
        // The demo's vocabulary and vision tower under a 12-layer, 256-wide text model: deep
        // enough that activations dominate a training step's memory (what checkpointing and
        // the memory plan are measured on).
        "deep" => (
            Text(512, 256, 768, 12, 4, 2, 64, [12, 10, 10]),
            Vision(4, 128, 256, 4, 8, 64, &[1, 3]),
            TINY_TOKENS,
        ),
        // Qwen3-VL-4B's widths (text 2560, vision 1024, its vocabulary) with 2 text layers and
        // 2 vision blocks, and the tiny tokenizer's special ids so the fixtures' tokenizer
        // drives it: every real shape of a 4B training step, at a size that trains on a CPU.
        "qwen3vl-4b-2l" => (
            Text(151936, 2560, 9728, 2, 32, 8, 128, [24, 20, 20]),
            Vision(2, 1024, 4096, 16, 16, 2304, &[0, 1]),
            TINY_TOKENS,
        ),
        "small" => (
            Text(151936, 1024, 3072, 8, 16, 8, 64, [12, 10, 10]),
            Vision(4, 512, 2048, 8, 16, 2304, &[1, 2, 3]),
            QWEN_TOKENS,
        ),
        "qwen3vl-2b" => (
            Text(151936, 2048, 6144, 28, 16, 8, 128, [24, 20, 20]),
            Vision(24, 1024, 4096, 16, 16, 2304, &[5, 11, 17]),
            QWEN_TOKENS,
        ),
        "qwen3vl-4b" => (
            Text(151936, 2560, 9728, 36, 32, 8, 128, [24, 20, 20]),
            Vision(24, 1024, 4096, 16, 16, 2304, &[5, 11, 17]),
            QWEN_TOKENS,
        ),
        _ => return None,
    };
    let Text(vocab, hidden, inter, layers, heads, kv_heads, head_dim, mrope) = text;
    let Vision(depth, v_hidden, v_inter, v_heads, patch, positions, deepstack) = vision;
    Some(json!({
        "text_config": {
            "vocab_size": vocab, "hidden_size": hidden, "intermediate_size": inter,
            "num_hidden_layers": layers, "num_attention_heads": heads,
            "num_key_value_heads": kv_heads, "head_dim": head_dim,
            "rope_theta": 5e6, "rms_norm_eps": 1e-6,
            "rope_scaling": {"rope_type": "default", "mrope_section": mrope, "mrope_interleaved": true},
            "tie_word_embeddings": true, "max_position_embeddings": 262144,
        },
        "vision_config": {
            "depth": depth, "hidden_size": v_hidden, "intermediate_size": v_inter,
            "num_heads": v_heads, "out_hidden_size": hidden, "num_position_embeddings": positions,
            "deepstack_visual_indexes": deepstack, "patch_size": patch,
            "temporal_patch_size": 2, "spatial_merge_size": 2, "hidden_act": "gelu_pytorch_tanh",
        },
        "image_token_id": tokens.0, "video_token_id": tokens.1,
        "vision_start_token_id": tokens.2, "vision_end_token_id": tokens.3,
        "tie_word_embeddings": true,
    }))
}

fn unknown(name: &str, known: &[&str]) -> ModelError {
    ModelError::input(format!(
        "unknown preset `{name}` (known: {})",
        known.join(", ")
    ))
}
