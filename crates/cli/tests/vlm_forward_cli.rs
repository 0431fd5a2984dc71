//! `dualcot vlm-forward` as a user runs it, against the transformers golden.

use models::checkpoint::read_safetensors;
use std::path::PathBuf;
use std::process::Command;
use tch::Kind;

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

fn dualcot(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .args(args)
        .output()
        .expect("run dualcot")
}

#[test]
fn vlm_forward_reproduces_transformers() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("vlm_forward_exact.safetensors");
    let model = fixtures().join("qwen3vl_tiny");
    let image = fixtures().join("images/forward_64x96.png");
    let run = dualcot(&[
        "vlm-forward",
        "--model",
        model.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--prompt",
        "pick up the red block and place it in the bowl",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let ours = read_safetensors(&out).unwrap();
    let golden =
        read_safetensors(&fixtures().join("goldens/vlm_forward_exact.safetensors")).unwrap();
    for key in ["input_ids", "image_grid_thw"] {
        assert_eq!(ours[key].kind(), Kind::Int64, "{key} dtype");
        assert!(ours[key].equal(&golden[key]), "{key} differs");
    }
    let d_pix = (&ours["pixel_values"] - &golden["pixel_values"])
        .abs()
        .max()
        .double_value(&[]);
    let d_h = (&ours["last_hidden_state"] - &golden["last_hidden_state"])
        .abs()
        .max()
        .double_value(&[]);
    println!("vlm-forward: pixel_values max|Δ| {d_pix:.2e}, last_hidden_state max|Δ| {d_h:.2e}");
    assert_eq!(d_pix, 0.0);
    assert!(d_h <= 1e-4, "last_hidden_state max|Δ| {d_h:e}");
}

#[test]
fn vlm_forward_reports_a_missing_image() {
    let model = fixtures().join("qwen3vl_tiny");
    let run = dualcot(&[
        "vlm-forward",
        "--model",
        model.to_str().unwrap(),
        "--image",
        "/nonexistent/picture.png",
        "--prompt",
        "x",
        "--out",
        "/tmp/never-written.safetensors",
    ]);
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("/nonexistent/picture.png"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}
