//! config.json files laid out as the real Qwen3-VL-2B/4B-Instruct and Qwen3-0.6B ones (written by
//! transformers' own config classes, 4.57.6 and 5.27.1, every field present) parse and agree
//! with our presets; the RoPE keys of both layouts resolve as transformers resolves them.

mod common;

use common::{fixtures, layouts};
use models::presets;
use models::qwen3::{Qwen3Lm, TextConfig};
use models::qwen3_vl::Qwen3VlConfig;
use models::ModelError;
use serde_json::{json, Value};
use std::path::Path;

#[test]
fn real_vl_configs_parse_and_match_presets() {
    for (layout, root) in layouts() {
        for name in ["qwen3vl-2b", "qwen3vl-4b"] {
            check_real_vl_config(&root, layout, name);
        }
    }
}

fn check_real_vl_config(root: &Path, layout: &str, name: &str) {
    {
        let path = root.join("configs").join(format!("{name}.json"));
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
        assert_eq!(
            t.mrope_section(),
            Some(&[24, 20, 20][..]),
            "{name} {layout}"
        );
        assert_eq!(t.rope.theta, 5_000_000.0, "{name} {layout}");
        assert_eq!(file.vision_config.rope_theta_resolved, 10_000.0);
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
    for (i, (_, root)) in layouts().into_iter().enumerate() {
        check_real_lm_config(&root, i);
    }
}

fn check_real_lm_config(root: &Path, i: usize) {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("qwen3-0.6b-config-{i}"));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        root.join("configs/qwen3-0.6b.json"),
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
    assert_eq!(file.rope.theta, 1_000_000.0);
}

// ---------------------------------------------------------------------------------------------
// RoPE keys: each case below was run through transformers 5.27.1's config classes, which is
// what the expected values are.

/// The tiny Qwen3-VL config (4.57 layout) with its text section's RoPE keys replaced by `rope`,
/// and `version` as `transformers_version`.
fn vl_with(
    rope: Value,
    vision_rope: Value,
    version: Option<&str>,
) -> Result<Qwen3VlConfig, ModelError> {
    let mut c: Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("qwen3vl_tiny/config.json")).unwrap(),
    )
    .unwrap();
    let text = c["text_config"].as_object_mut().unwrap();
    text.remove("rope_theta");
    text.remove("rope_scaling");
    text.extend(rope.as_object().unwrap().clone());
    c["vision_config"]
        .as_object_mut()
        .unwrap()
        .extend(vision_rope.as_object().unwrap().clone());
    match version {
        Some(v) => c["transformers_version"] = json!(v),
        None => {
            c.as_object_mut().unwrap().remove("transformers_version");
        }
    }
    Qwen3VlConfig::from_json(&c.to_string(), Path::new("config.json"))
}

fn text_rope(rope: Value) -> (f64, Option<Vec<i64>>) {
    let c = vl_with(rope, json!({}), Some("4.57.6")).unwrap();
    (
        c.text_config.rope.theta,
        c.text_config.mrope_section().map(<[i64]>::to_vec),
    )
}

fn config_error(e: Result<Qwen3VlConfig, ModelError>) -> (String, String) {
    match e {
        Err(ModelError::Config { field, message, .. }) => (field, message),
        other => panic!("expected a config error, got {other:?}"),
    }
}

const SECTION: [i64; 3] = [6, 5, 5];

#[test]
fn both_rope_layouts_resolve_alike() {
    // 4.x: rope_theta + rope_scaling
    let legacy = text_rope(
        json!({"rope_theta": 1e6, "rope_scaling": {"rope_type": "default", "mrope_section": SECTION}}),
    );
    // 5.x: everything inside rope_parameters
    let new = text_rope(
        json!({"rope_parameters": {"rope_type": "default", "rope_theta": 1e6, "mrope_section": SECTION}}),
    );
    assert_eq!(legacy, (1e6, Some(SECTION.to_vec())));
    assert_eq!(new, legacy);
    // Qwen2-VL's spelling of the type
    let alias = text_rope(
        json!({"rope_theta": 1e6, "rope_scaling": {"type": "mrope", "mrope_section": SECTION}}),
    );
    assert_eq!(alias, legacy);
}

#[test]
fn rope_precedence_follows_transformers() {
    // a non-empty rope_scaling replaces rope_parameters; θ from it, else top-level, else default
    let both = text_rope(json!({
        "rope_theta": 3e6,
        "rope_parameters": {"rope_type": "default", "rope_theta": 2e6, "mrope_section": SECTION},
        "rope_scaling": {"rope_type": "default", "mrope_section": [4, 6, 6]},
    }));
    assert_eq!(both, (3e6, Some(vec![4, 6, 6])));
    let dict_wins = text_rope(
        json!({"rope_theta": 3e6, "rope_parameters": {"rope_type": "default", "rope_theta": 2e6, "mrope_section": SECTION}}),
    );
    assert_eq!(dict_wins.0, 2e6);
    let top_level = text_rope(
        json!({"rope_theta": 3e6, "rope_parameters": {"rope_type": "default", "mrope_section": SECTION}}),
    );
    assert_eq!(top_level.0, 3e6);
}

#[test]
fn absent_theta_takes_the_class_default_of_the_writing_version() {
    let rope = json!({"rope_parameters": {"mrope_section": SECTION}});
    // Qwen3VLTextConfig: 4.57 rope_theta=5e6; 5.x default_theta=5e5
    let v4 = vl_with(rope.clone(), json!({}), Some("4.57.6")).unwrap();
    let v5 = vl_with(rope.clone(), json!({}), Some("5.27.1")).unwrap();
    let unknown = vl_with(rope, json!({}), None).unwrap();
    assert_eq!(v4.text_config.rope.theta, 5e6);
    assert_eq!(v5.text_config.rope.theta, 5e5);
    assert_eq!(unknown.text_config.rope.theta, 5e6);
    // never Qwen3's 1e4
    assert_ne!(v4.text_config.rope.theta, 1e4);
}

#[test]
fn missing_mrope_section_is_transformers_default_and_named_when_it_does_not_fit() {
    // transformers' default [24, 20, 20] needs head_dim 128; the tiny model has head_dim 32
    let (field, message) = config_error(vl_with(
        json!({"rope_parameters": {"rope_type": "default", "rope_theta": 5e6}}),
        json!({}),
        Some("5.27.1"),
    ));
    println!("missing M-RoPE section: text_config field `{field}`: {message}");
    assert_eq!(field, "text_config.rope_parameters.mrope_section");
    assert!(
        message.contains("[24, 20, 20]") && message.contains("16"),
        "{message}"
    );
    // without any RoPE key at all, the same
    let (field, _) = config_error(vl_with(json!({}), json!({}), Some("5.27.1")));
    assert_eq!(field, "text_config.rope_parameters.mrope_section");
    // a written section that does not cover head_dim / 2
    let (field, message) = config_error(vl_with(
        json!({"rope_parameters": {"rope_type": "default", "mrope_section": [8, 5, 5]}}),
        json!({}),
        None,
    ));
    assert_eq!(field, "text_config.rope_parameters.mrope_section");
    assert!(message.contains("[8, 5, 5]"), "{message}");
}

#[test]
fn unsupported_rope_settings_are_named() {
    let cases = [
        (
            json!({"rope_parameters": {"rope_type": "yarn", "factor": 4.0, "mrope_section": SECTION}}),
            json!({}),
            "text_config.rope_parameters.factor",
        ),
        (
            json!({"rope_parameters": {"rope_type": "linear", "mrope_section": SECTION}}),
            json!({}),
            "text_config.rope_parameters.rope_type",
        ),
        (
            json!({"rope_scaling": {"rope_type": "default", "mrope_section": SECTION, "mrope_interleaved": false}, "rope_theta": 5e6}),
            json!({}),
            "text_config.rope_scaling.mrope_interleaved",
        ),
        (
            json!({"rope_parameters": {"rope_type": "default", "rope_theta": -1.0, "mrope_section": SECTION}}),
            json!({}),
            "text_config.rope_parameters.rope_theta",
        ),
        (
            json!({"rope_theta": 5e6, "rope_scaling": {"mrope_section": SECTION}}),
            json!({"rope_parameters": {"rope_type": "yarn", "rope_theta": 1e4}}),
            "vision_config.rope_parameters.rope_type",
        ),
    ];
    for (text, vision, want) in cases {
        let (field, message) = config_error(vl_with(text.clone(), vision, None));
        assert_eq!(field, want, "{text}: {message}");
    }
}

#[test]
fn vision_theta_is_read_from_either_key() {
    let text = json!({"rope_theta": 5e6, "rope_scaling": {"mrope_section": SECTION}});
    let theta = |vision: Value| {
        vl_with(text.clone(), vision, None)
            .unwrap()
            .vision_config
            .rope_theta_resolved
    };
    assert_eq!(theta(json!({})), 1e4);
    assert_eq!(theta(json!({"rope_theta": 3e4})), 3e4);
    assert_eq!(
        theta(json!({"rope_parameters": {"rope_type": "axial", "rope_theta": 2e4}})),
        2e4
    );
    // 5.x turns `default` into the class's `axial`; the dict's θ wins over the top-level one
    assert_eq!(
        theta(
            json!({"rope_theta": 3e4, "rope_parameters": {"rope_type": "default", "rope_theta": 2e4}})
        ),
        2e4
    );
}

#[test]
fn qwen3_lm_rope_keys() {
    let lm = |extra: Value| {
        let mut c = json!({"vocab_size": 512, "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 32});
        c.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        TextConfig::qwen3_from_json(&c.to_string(), Path::new("config.json"))
    };
    // Qwen3Config: default θ 1e4 in both versions, 1-D RoPE
    assert_eq!(lm(json!({})).unwrap().rope.theta, 1e4);
    assert_eq!(lm(json!({"rope_theta": 1e6})).unwrap().rope.theta, 1e6);
    let new = lm(json!({"rope_parameters": {"rope_type": "default", "rope_theta": 2e6}})).unwrap();
    assert_eq!((new.rope.theta, new.mrope_section()), (2e6, None));
    match lm(json!({"rope_theta": 1e6, "rope_scaling": {"rope_type": "yarn", "factor": 4.0}})) {
        Err(ModelError::Config { field, .. }) => assert_eq!(field, "rope_scaling.factor"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn unknown_preset_names_the_known_ones() {
    let e = presets::qwen3_vl("qwen3vl-9b").unwrap_err().to_string();
    assert!(e.contains("qwen3vl-4b") && e.contains("qwen3vl-9b"), "{e}");
}
