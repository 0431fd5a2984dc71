//! The memory plan's arithmetic on the paper's recipes (configs/paper_*.toml, planned from the
//! presets of the real model shapes, no weights needed): parameter counts of Qwen3-VL-4B, bytes
//! per parameter by precision, and how batch and checkpointing move the activations.

use std::path::{Path, PathBuf};
use train::config::TrainConfig;
use train::memory_plan::{plan, resolve, FrameSource, MemoryPlan};

/// A DA3-Large config.json, written once for all the tests (in parallel threads, each
/// rewriting it could be read half-written by another).
fn da3_large_config() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("da3-large-config");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("config.json"), r#"{"model_name": "da3-large"}"#).unwrap();
        dir
    })
    .clone()
}

fn paper_plan(name: &str, sets: &[&str]) -> MemoryPlan {
    paper_plan_on(name, sets, 1)
}

fn paper_plan_on(name: &str, sets: &[&str], world: usize) -> MemoryPlan {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../configs/{name}.toml"));
    let mut all = vec![
        "model.vlm_preset=qwen3vl-4b".to_string(),
        "model.aux_lm=pretrain:qwen3-0.6b".into(),
        format!("model.teacher.checkpoint={}", da3_large_config().display()),
    ];
    all.extend(sets.iter().map(|s| s.to_string()));
    let cfg = TrainConfig::load(&path, &all).unwrap();
    let frames = FrameSource {
        assumed: (224, 224),
    };
    plan(&resolve(&cfg, frames, Some(80 << 30), world).unwrap())
}

#[test]
fn zero_1_shards_the_masters_and_moments_over_the_ranks() {
    // GR1's global 256 over 8 ranks: 32 per device, one micro-batch each
    let sets = ["optim.batch_size=256", "optim.grad_accumulation=1"];
    let z0 = paper_plan_on("paper_gr1", &[&sets[..], &["optim.zero=0"]].concat(), 8);
    let z1 = paper_plan_on("paper_gr1", &[&sets[..], &["optim.zero=1"]].concat(), 8);
    let n = trained(&z1);
    assert_eq!(z0.by_part["optimizer_moments"], 8 * n);
    assert_eq!(z1.by_part["optimizer_moments"], (8 * n).div_ceil(8));
    assert_eq!(z1.by_part["master_weights"], (4 * n).div_ceil(8));
    assert_eq!(
        z1.by_part["gradients"], z0.by_part["gradients"],
        "ZeRO-1 keeps every gradient"
    );
    assert_eq!(z1.by_part["communication_buckets"], 25 << 20);
    assert_eq!(z1.by_part["activations"], z0.by_part["activations"]);
    let saved = z0.total_bytes - z1.total_bytes;
    assert_eq!(saved, 12 * n - (4 * n).div_ceil(8) - (8 * n).div_ceil(8));
    // a batch that does not split over the ranks is named
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/paper_gr1.toml");
    let cfg = TrainConfig::load(&path, &["optim.batch_size=12".to_string()]).unwrap();
    let frames = FrameSource {
        assumed: (224, 224),
    };
    let e = resolve(&cfg, frames, None, 8).unwrap_err().to_string();
    assert!(
        e.contains("optim.batch_size = 12 does not split over 8 rank(s)"),
        "{e}"
    );
}

fn trained(p: &MemoryPlan) -> u64 {
    p.modules
        .iter()
        .filter(|m| m.trained)
        .map(|m| m.params as u64)
        .sum()
}

#[test]
fn the_4b_policy_has_the_papers_parameter_count_and_bytes_per_parameter() {
    let p = paper_plan("paper_libero", &[]);
    let vlm: i64 = p.modules.iter().take(3).map(|m| m.params).sum();
    // Qwen3-VL-4B-Instruct: 4.44 B parameters
    assert!((4.40e9..4.48e9).contains(&(vlm as f64)), "VLM {vlm}");
    let n = trained(&p);
    assert_eq!(p.by_part["master_weights"], 4 * n);
    assert_eq!(p.by_part["optimizer_moments"], 8 * n);
    assert_eq!(p.by_part["gradients"], 2 * n);
    assert_eq!(
        p.by_part["gradient_sums"],
        4 * n,
        "8 micro-batches: f32 sums"
    );
    let f32 = paper_plan("paper_libero", &["optim.precision=f32"]);
    assert_eq!(f32.by_part["master_weights"], 0);
    assert_eq!(f32.by_part["gradients"], 4 * n);
    assert_eq!(f32.by_part["weights"], 2 * p.by_part["weights"]);
    // f32 AdamW alone: 16 B per trained parameter, over 70 GB before any activation
    let adam = f32.by_part["weights"] + f32.by_part["gradients"] + f32.by_part["optimizer_moments"];
    assert!(adam > 70_000_000_000, "{adam}");
}

#[test]
fn accumulation_sums_do_not_fit_an_h100_and_batch_and_checkpointing_move_activations() {
    let p = paper_plan("paper_libero", &[]);
    assert!(
        p.total_bytes > 80 << 30 && p.max_batch == Some(0),
        "{}",
        p.total_bytes
    );
    let one = paper_plan("paper_libero", &["optim.grad_accumulation=1"]);
    assert!(one.total_bytes < 80 << 30 && one.max_batch.unwrap() >= 6);
    let act = |p: &MemoryPlan| p.by_part["activations"];
    let double = paper_plan("paper_libero", &["optim.batch_size=12"]);
    assert_eq!(act(&double), 2 * act(&p));
    let plain = paper_plan("paper_libero", &["model.activation_checkpointing=none"]);
    assert!(act(&plain) > 3 * act(&p), "{} vs {}", act(&plain), act(&p));
}

#[test]
fn gr1_plans_one_camera_and_the_longer_window() {
    let libero = paper_plan("paper_libero", &[]);
    let gr1 = paper_plan("paper_gr1", &[]);
    let per = |p: &MemoryPlan, k: &str| p.activations_per_sample[k];
    assert!(
        per(&gr1, "vision tower") * 2 == per(&libero, "vision tower"),
        "one camera, not two"
    );
    assert!(per(&gr1, "DiT action head") != per(&libero, "DiT action head"));
}
