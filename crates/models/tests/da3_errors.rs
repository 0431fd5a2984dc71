//! Bad DA3 checkpoints and inputs give errors that name the problem, never a panic.

mod common;

use common::fixtures;
use models::checkpoint::{read_safetensors, save_safetensors};
use models::da3::{Da3Encoder, Da3Preprocessor, RefViewStrategy};
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

/// A scratch copy of the tiny checkpoint with `edit` applied to its tensors and config.
fn damaged(
    tag: &str,
    edit_tensors: impl FnOnce(&mut Vec<(String, Tensor)>),
    edit_config: impl FnOnce(&mut serde_json::Value),
) -> PathBuf {
    let dst = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("da3-bad-{tag}"));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    let src = fixtures().join("da3_tiny");
    let mut tensors: Vec<(String, Tensor)> = read_safetensors(&src.join("model.safetensors"))
        .unwrap()
        .into_iter()
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    edit_tensors(&mut tensors);
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
    save_safetensors(&dst.join("model.safetensors"), &refs, None).unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    edit_config(&mut cfg);
    std::fs::write(dst.join("config.json"), cfg.to_string()).unwrap();
    dst
}

fn load_err(dir: &std::path::Path) -> String {
    match Da3Encoder::from_pretrained(dir, Device::Cpu, Kind::Float) {
        Ok(_) => panic!("loading {} must fail", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_tensor_is_named_by_its_checkpoint_key() {
    let key = "model.backbone.pretrained.blocks.2.attn.q_norm.weight";
    let dir = damaged("missing", |t| t.retain(|(k, _)| k != key), |_| {});
    let e = load_err(&dir);
    assert!(e.contains(key), "{e}");
}

#[test]
fn checkpoint_without_the_encoder_says_where_it_looked() {
    let dir = damaged(
        "noencoder",
        |t| t.retain(|(k, _)| k.starts_with("model.head")),
        |_| {},
    );
    let e = load_err(&dir);
    assert!(e.contains("model.backbone.pretrained.pos_embed"), "{e}");
}

#[test]
fn config_that_disagrees_with_the_weights_names_the_tensor() {
    let dir = damaged("shape", |_| {}, |c| c["encoder"]["embed_dim"] = 64.into());
    let e = load_err(&dir);
    assert!(e.contains("shape") && e.contains("pretrained."), "{e}");
}

#[test]
fn invalid_config_field_is_named() {
    let dir = damaged("heads", |_| {}, |c| c["encoder"]["num_heads"] = 5.into());
    let e = load_err(&dir);
    assert!(e.contains("num_heads") && e.contains("config.json"), "{e}");
    let dir = damaged("noname", |_| {}, |c| *c = serde_json::json!({}));
    let e = load_err(&dir);
    assert!(e.contains("model_name"), "{e}");
}

#[test]
fn missing_directory_names_the_path() {
    let e = load_err(std::path::Path::new("/nonexistent/da3"));
    assert!(e.contains("/nonexistent/da3"), "{e}");
}

#[test]
fn bad_images_and_layers_are_errors() {
    let (_vs, m) =
        Da3Encoder::from_pretrained(&fixtures().join("da3_tiny"), Device::Cpu, Kind::Float)
            .unwrap();
    let s = RefViewStrategy::default();
    let e = m
        .forward_layers(
            &Tensor::zeros([1, 1, 3, 30, 28], (Kind::Float, Device::Cpu)),
            &[1],
            s,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("30x28") && e.contains("14"), "{e}");
    let e = m
        .forward_layers(
            &Tensor::zeros([1, 3, 28, 28], (Kind::Float, Device::Cpu)),
            &[1],
            s,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("[B, S, 3, H, W]"), "{e}");
    let e = m
        .forward_layers(
            &Tensor::zeros([1, 1, 3, 28, 28], (Kind::Float, Device::Cpu)),
            &[9],
            s,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("layer 9"), "{e}");
}

#[test]
fn image_too_small_for_the_patch_grid_is_an_error() {
    let pre = Da3Preprocessor {
        process_res: 5,
        ..Default::default()
    };
    let e = pre.output_size(10, 8).unwrap_err().to_string();
    assert!(e.contains("10x8") && e.contains("patch size"), "{e}");
    let e = Da3Preprocessor::default()
        .output_size(0, 8)
        .unwrap_err()
        .to_string();
    assert!(e.contains("0x8"), "{e}");
}
