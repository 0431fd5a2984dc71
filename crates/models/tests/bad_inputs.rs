//! Bad checkpoints and inputs give errors that name the problem, never a panic.

mod common;

use common::fixtures;
use models::pipeline::VlmPipeline;
use models::qwen3::Qwen3Lm;
use models::qwen3_vl::{Qwen3Vl, VlInputs};
use models::ModelError;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// A scratch copy of a fixture checkpoint, to damage.
fn copy_checkpoint(name: &str, tag: &str) -> PathBuf {
    let dst = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("bad-{name}-{tag}"));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for entry in std::fs::read_dir(fixtures().join(name)).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dst.join(entry.file_name())).unwrap();
    }
    dst
}

fn edit_config(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut cfg);
    std::fs::write(&path, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
}

fn load_vl(dir: &Path) -> ModelError {
    Qwen3Vl::from_pretrained(dir, Device::Cpu, Kind::Float).expect_err("load must fail")
}

#[test]
fn missing_directory_and_files() {
    let e = VlmPipeline::load(Path::new("/nonexistent/ckpt"), Device::Cpu, Kind::Float)
        .err()
        .unwrap();
    assert!(e.to_string().contains("/nonexistent/ckpt"), "{e}");
    let dir = copy_checkpoint("qwen3_tiny", "nofile");
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    let e = Qwen3Lm::from_pretrained(&dir, Device::Cpu, Kind::Float)
        .err()
        .unwrap();
    assert!(e.to_string().contains("model.safetensors"), "{e}");
}

#[test]
fn missing_required_config_field_is_named() {
    let dir = copy_checkpoint("qwen3vl_tiny", "nofield");
    edit_config(&dir, |c| {
        c["text_config"]
            .as_object_mut()
            .unwrap()
            .remove("hidden_size");
    });
    let e = load_vl(&dir).to_string();
    assert!(
        e.contains("text_config") && e.contains("hidden_size"),
        "{e}"
    );
}

#[test]
fn inconsistent_config_is_named() {
    let dir = copy_checkpoint("qwen3vl_tiny", "mrope");
    edit_config(&dir, |c| {
        c["text_config"]["rope_scaling"]["mrope_section"] = serde_json::json!([8, 5, 5])
    });
    let e = load_vl(&dir).to_string();
    assert!(e.contains("mrope_section"), "{e}");
}

#[test]
fn shape_mismatch_names_key_and_shapes() {
    let dir = copy_checkpoint("qwen3vl_tiny", "shape");
    edit_config(&dir, |c| {
        c["text_config"]["intermediate_size"] = serde_json::json!(96)
    });
    let e = load_vl(&dir);
    match &e {
        ModelError::ShapeMismatch {
            key,
            expected,
            found,
            ..
        } => {
            assert!(key.contains("mlp"), "{key}");
            assert!(
                expected.contains(&96) && found.contains(&128),
                "{expected:?} vs {found:?}"
            );
        }
        other => panic!("expected a shape mismatch, got {other}"),
    }
}

#[test]
fn missing_tensor_is_named() {
    // a config asking for a 4th layer the weights do not have
    let dir = copy_checkpoint("qwen3vl_tiny", "layers");
    edit_config(&dir, |c| {
        c["text_config"]["num_hidden_layers"] = serde_json::json!(4)
    });
    let e = load_vl(&dir).to_string();
    assert!(e.contains("model.language_model.layers.3."), "{e}");
}

#[test]
fn corrupt_safetensors_is_reported() {
    let dir = copy_checkpoint("qwen3_tiny", "corrupt");
    let file = dir.join("model.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
    let e = Qwen3Lm::from_pretrained(&dir, Device::Cpu, Kind::Float)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("safetensors"),
        "{e}"
    );
    std::fs::write(&file, b"not a safetensors file at all").unwrap();
    let e = Qwen3Lm::from_pretrained(&dir, Device::Cpu, Kind::Float)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("model.safetensors"), "{e}");
}

#[test]
fn invalid_json_is_reported() {
    let dir = copy_checkpoint("qwen3vl_tiny", "json");
    std::fs::write(dir.join("config.json"), "{ \"text_config\": ").unwrap();
    let e = load_vl(&dir).to_string();
    assert!(e.contains("config.json") && e.contains("JSON"), "{e}");
}

#[test]
fn undecodable_image_is_reported() {
    let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("garbage.png");
    std::fs::write(&path, b"\x89PNG\r\n\x1a\nthis is not really a png").unwrap();
    let e = models::processor::load_image(&path)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("garbage.png"), "{e}");
}

#[test]
fn wrong_shapes_and_ids_at_forward_are_errors() {
    let (_vs, m) =
        Qwen3Vl::from_pretrained(&fixtures().join("qwen3vl_tiny"), Device::Cpu, Kind::Float)
            .unwrap();
    let _guard = tch::no_grad_guard();
    // token id outside the vocabulary
    let inp = VlInputs {
        input_ids: Tensor::from_slice(&[1i64, 2, 9999]).unsqueeze(0),
        attention_mask: None,
        pixel_values: None,
        image_grid_thw: vec![],
    };
    let e = m.forward(&inp).unwrap_err().to_string();
    assert!(e.contains("9999"), "{e}");
    // pixel rows that do not match the grid
    let mut ids = vec![501i64, 503];
    ids.extend([505; 4]);
    ids.push(504);
    let inp = VlInputs {
        input_ids: Tensor::from_slice(&ids).unsqueeze(0),
        attention_mask: None,
        pixel_values: Some(Tensor::zeros([10, 1536], (Kind::Float, Device::Cpu))),
        image_grid_thw: vec![[1, 4, 4]],
    };
    let e = m.forward(&inp).unwrap_err().to_string();
    assert!(e.contains("pixel_values"), "{e}");
    // a grid of 16 patches (4 merged tokens) against 5 placeholders
    let mut ids = vec![501i64, 503];
    ids.extend([505; 5]);
    ids.push(504);
    let inp = VlInputs {
        input_ids: Tensor::from_slice(&ids).unsqueeze(0),
        attention_mask: None,
        pixel_values: Some(Tensor::zeros([16, 1536], (Kind::Float, Device::Cpu))),
        image_grid_thw: vec![[1, 4, 4]],
    };
    let e = m.forward(&inp).unwrap_err().to_string();
    assert!(e.contains("image tokens"), "{e}");
}
