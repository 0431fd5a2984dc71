//! The DA3 teacher through the binary: `dualcot teacher-features` reproduces the package's
//! features of an image, and `dualcot train` with `teacher = { kind = "da3", ... }` trains with
//! P and d_t taken from the teacher.

mod common;

use common::{dualcot, repo, tmp};
use models::checkpoint::read_safetensors;

#[test]
fn teacher_features_reproduce_the_package() {
    // the end-to-end golden image, written as a PNG for the command line
    let g = read_safetensors(&repo().join("fixtures/goldens/da3_preprocess.safetensors")).unwrap();
    let bytes: Vec<u8> = g["end_to_end.image"].flatten(0, -1).try_into().unwrap();
    let dir = tmp("da3-teacher-features");
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("frame.png");
    image::RgbImage::from_raw(100, 75, bytes)
        .unwrap()
        .save(&png)
        .unwrap();
    let out = dir.join("f.safetensors");
    let run = dualcot()
        .args(["teacher-features", "--teacher", "da3", "--checkpoint"])
        .arg(repo().join("fixtures/da3_tiny"))
        .arg("--image")
        .arg(&png)
        .arg("--out")
        .arg(&out)
        .args(["--process-res", "56", "--layer", "3"])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let f = read_safetensors(&out).unwrap();
    let want = g["end_to_end.layer3"].get(0).get(0);
    let d = (&f["features"] - &want).abs().max().double_value(&[]);
    assert!(d <= 1e-4, "features max|Δ| {d:e}");
    assert_eq!(Vec::<i64>::try_from(&f["grid"]).unwrap(), vec![3, 4]);
    assert_eq!(f["pixels"].size(), [3, 42, 56]);
}

#[test]
fn train_selects_the_da3_teacher() {
    let dataset = tmp("da3-train-demos");
    common::record_goal_demos(&dataset);
    let out_dir = tmp("da3-train-out");
    let teacher = r#"model.teacher={ kind = "da3", checkpoint = "fixtures/da3_tiny", camera = "observation.images.image", layer = [1, 4], process_res = 56 }"#;
    let run = dualcot()
        .args(["train", "--config", "configs/sim_tiny.toml", "--quiet"])
        .args(["--set", teacher])
        .arg("--set")
        .arg(format!("data.dataset={}", dataset.display()))
        .arg("--set")
        .arg(format!("output.dir={}", out_dir.display()))
        .args(["--set", "optim.steps=3", "--set", "optim.batch_size=2"])
        .args([
            "--set",
            "model.aux_pretrain_steps=2",
            "--set",
            "output.log_every=1",
        ])
        .args(["--set", "model.repeated_diffusion_steps=1"])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("train_config.json")).unwrap())
            .unwrap();
    // 64x64 frames -> 56x56 -> 4x4 patches; two blocks of 2 x 32 channels
    assert_eq!(cfg["policy"]["teacher_patches"], 16);
    assert_eq!(cfg["policy"]["teacher_dim"], 128);
    let metrics = std::fs::read_to_string(out_dir.join("metrics.jsonl")).unwrap();
    let visual: Vec<f64> = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["visual"].as_f64())
        .collect();
    assert_eq!(
        visual.len(),
        3,
        "every step has a visual-CoT loss: {metrics}"
    );
    assert!(visual.iter().all(|v| v.is_finite() && *v > 0.0));
}
