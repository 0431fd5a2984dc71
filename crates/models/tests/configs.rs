//! config.json files laid out as the real Qwen3-VL-2B/4B-Instruct and Qwen3-0.6B ones (written by
//! transformers' own config classes, every field present) parse, and agree with our presets.

mod common;

use common::fixtures;
use models::presets;
use models::qwen3::Qwen3Lm;
use models::qwen3_vl::Qwen3VlConfig;

#[test]
fn real_vl_configs_parse_and_match_presets() {
    for name in ["qwen3vl-2b", "qwen3vl-4b"] {
        let path = fixtures().join("configs").join(format!("{name}.json"));
        let file = Qwen3VlConfig::from_file(&path).unwrap();
        let preset = presets::qwen3_vl(name).unwrap();
        let (t, p) = (&file.text_config, &preset.text_config);
        assert_eq!(
            (
                t.hidden_size,
                t.num_hidden_layers,
                t.intermediate_size,
                t.num_attention_heads,
                t.kv_heads(),
                t.head_dim()
            ),
            (
                p.hidden_size,
                p.num_hidden_layers,
                p.intermediate_size,
                p.num_attention_heads,
                p.kv_heads(),
                p.head_dim()
            ),
            "{name} text shape"
        );
        assert_eq!(t.mrope_section(), Some(&[24, 20, 20][..]), "{name}");
        assert_eq!(t.rope_theta, 5_000_000.0);
        assert!(file.tied_embeddings());
        let (v, q) = (&file.vision_config, &preset.vision_config);
        assert_eq!(
            (
                v.depth,
                v.hidden_size,
                v.num_heads,
                v.patch_size,
                v.out_hidden_size,
                v.deepstack_visual_indexes.clone()
            ),
            (
                q.depth,
                q.hidden_size,
                q.num_heads,
                q.patch_size,
                q.out_hidden_size,
                q.deepstack_visual_indexes.clone()
            ),
            "{name} vision shape"
        );
        assert_eq!(
            (file.image_token_id, file.vision_start_token_id),
            (151655, 151652)
        );
    }
}

#[test]
fn real_lm_config_parses_and_matches_preset() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("qwen3-0.6b-config");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        fixtures().join("configs/qwen3-0.6b.json"),
        dir.join("config.json"),
    )
    .unwrap();
    let file = Qwen3Lm::read_config(&dir).unwrap();
    let preset = presets::qwen3_lm("qwen3-0.6b").unwrap();
    assert_eq!(
        (
            file.hidden_size,
            file.num_hidden_layers,
            file.head_dim(),
            file.kv_heads(),
            file.tie_word_embeddings
        ),
        (
            preset.hidden_size,
            preset.num_hidden_layers,
            preset.head_dim(),
            preset.kv_heads(),
            preset.tie_word_embeddings
        )
    );
    assert!(file.mrope_section().is_none());
}

#[test]
fn unknown_preset_names_the_known_ones() {
    let e = presets::qwen3_vl("qwen3vl-9b").unwrap_err().to_string();
    assert!(e.contains("qwen3vl-4b") && e.contains("qwen3vl-9b"), "{e}");
}
