//! Named model shapes: `tiny` (the parity goldens), `demo` (trained from scratch by the demo),
//! `small` (benchmarks), and the
//! real checkpoints' shapes. Written as the JSON of a real `config.json` and parsed by the same
//! code, so a preset cannot drift from what a checkpoint would say.

use crate::checkpoint::parse_json;
use crate::qwen3::TextConfig;
use crate::qwen3_vl::Qwen3VlConfig;
use crate::{ModelError, Result};
use std::path::Path;

pub const VL_PRESETS: &[&str] = &["tiny", "demo", "small", "qwen3vl-2b", "qwen3vl-4b"];
pub const LM_PRESETS: &[&str] = &["tiny", "qwen3-0.6b"];

/// A Qwen3-VL config by preset name.
pub fn qwen3_vl(name: &str) -> Result<Qwen3VlConfig> {
    let json = qwen3_vl_json(name)?;
    let path = Path::new(name);
    let cfg: Qwen3VlConfig = parse_json(&json, path)?;
    cfg.validate(path)?;
    Ok(cfg)
}

/// A Qwen3-VL preset as the text of its `config.json` (what a checkpoint of it carries).
pub fn qwen3_vl_json(name: &str) -> Result<String> {
    Ok(match name {
        "tiny" => vl_json(
            r#""vocab_size": 512, "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 3,
               "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 32, "mrope": [6, 5, 5]"#,
            r#""depth": 3, "hidden_size": 32, "intermediate_size": 64, "num_heads": 2,
               "out_hidden_size": 64, "num_position_embeddings": 64, "deepstack_visual_indexes": [0, 2]"#,
            (505, 506, 503, 504),
        ),
        // The tiny checkpoint's vocabulary and special tokens, with room to learn perception
        // from scratch on CPU (the demo trains it from random init); 8-px patches so a 64×64
        // camera frame gives 16 merged tokens instead of 4.
        "demo" => vl_json(
            r#""vocab_size": 512, "hidden_size": 128, "intermediate_size": 256, "num_hidden_layers": 4,
               "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 32, "mrope": [6, 5, 5]"#,
            r#""depth": 4, "hidden_size": 128, "intermediate_size": 256, "num_heads": 4, "patch_size": 8,
               "out_hidden_size": 128, "num_position_embeddings": 64, "deepstack_visual_indexes": [1, 3]"#,
            (505, 506, 503, 504),
        ),
        "small" => vl_json(
            r#""vocab_size": 151936, "hidden_size": 1024, "intermediate_size": 3072, "num_hidden_layers": 8,
               "num_attention_heads": 16, "num_key_value_heads": 8, "head_dim": 64, "mrope": [12, 10, 10]"#,
            r#""depth": 4, "hidden_size": 512, "intermediate_size": 2048, "num_heads": 8,
               "out_hidden_size": 1024, "num_position_embeddings": 2304, "deepstack_visual_indexes": [1, 2, 3]"#,
            QWEN_TOKENS,
        ),
        "qwen3vl-2b" => vl_json(
            r#""vocab_size": 151936, "hidden_size": 2048, "intermediate_size": 6144, "num_hidden_layers": 28,
               "num_attention_heads": 16, "num_key_value_heads": 8, "head_dim": 128, "mrope": [24, 20, 20]"#,
            r#""depth": 24, "hidden_size": 1024, "intermediate_size": 4096, "num_heads": 16,
               "out_hidden_size": 2048, "num_position_embeddings": 2304, "deepstack_visual_indexes": [5, 11, 17]"#,
            QWEN_TOKENS,
        ),
        "qwen3vl-4b" => vl_json(
            r#""vocab_size": 151936, "hidden_size": 2560, "intermediate_size": 9728, "num_hidden_layers": 36,
               "num_attention_heads": 32, "num_key_value_heads": 8, "head_dim": 128, "mrope": [24, 20, 20]"#,
            r#""depth": 24, "hidden_size": 1024, "intermediate_size": 4096, "num_heads": 16,
               "out_hidden_size": 2560, "num_position_embeddings": 2304, "deepstack_visual_indexes": [5, 11, 17]"#,
            QWEN_TOKENS,
        ),
        other => return Err(unknown(other, VL_PRESETS)),
    })
}

/// A Qwen3 causal-LM config by preset name.
pub fn qwen3_lm(name: &str) -> Result<TextConfig> {
    let json = match name {
        "tiny" => {
            r#"{"vocab_size": 512, "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 32, "rope_theta": 1000000.0,
            "tie_word_embeddings": true, "max_position_embeddings": 4096}"#
        }
        "qwen3-0.6b" => {
            r#"{"vocab_size": 151936, "hidden_size": 1024, "intermediate_size": 3072,
            "num_hidden_layers": 28, "num_attention_heads": 16, "num_key_value_heads": 8, "head_dim": 128,
            "rope_theta": 1000000.0, "tie_word_embeddings": true, "max_position_embeddings": 40960}"#
        }
        other => return Err(unknown(other, LM_PRESETS)),
    };
    let path = Path::new(name);
    let cfg: TextConfig = parse_json(json, path)?;
    cfg.validate(path, "")?;
    Ok(cfg)
}

/// (image, video, vision_start, vision_end) token ids of the real Qwen tokenizer.
const QWEN_TOKENS: (i64, i64, i64, i64) = (151655, 151656, 151652, 151653);

fn vl_json(text: &str, vision: &str, tokens: (i64, i64, i64, i64)) -> String {
    let (text, mrope) = text
        .split_once(r#", "mrope": "#)
        .unwrap_or((text, "[24, 20, 20]"));
    let patch = if vision.contains("patch_size") {
        ""
    } else {
        r#""patch_size": 16, "#
    };
    format!(
        r#"{{"text_config": {{{text}, "rope_theta": 5000000.0, "rms_norm_eps": 1e-6,
              "rope_scaling": {{"rope_type": "default", "mrope_section": {mrope}, "mrope_interleaved": true}},
              "tie_word_embeddings": true, "max_position_embeddings": 262144}},
           "vision_config": {{{vision}, {patch}"temporal_patch_size": 2, "spatial_merge_size": 2,
              "hidden_act": "gelu_pytorch_tanh"}},
           "image_token_id": {}, "video_token_id": {}, "vision_start_token_id": {}, "vision_end_token_id": {},
           "tie_word_embeddings": true}}"#,
        tokens.0, tokens.1, tokens.2, tokens.3
    )
}

fn unknown(name: &str, known: &[&str]) -> ModelError {
    ModelError::input(format!(
        "unknown preset `{name}` (known: {})",
        known.join(", ")
    ))
}
