//! Two trainings in one process do not perturb each other: run on two threads at once, each
//! ends with the weights and losses it gets alone, bit for bit. The flow-matching noise, times
//! and dropout masks come from generators each micro-batch owns; what still draws from
//! libtorch's process-wide generator (the initial weights, the aux LM's pretraining) does so
//! under one lock.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};
use train::config::TrainConfig;
use train::run::Start;

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

/// A few steps of a tiny policy with the linguistic stream (its aux LM pretrained here first)
/// and DiT dropout on, on the synthetic dataset at `dataset`, into `out`, from `seed`.
fn config(dataset: &Path, out: &Path, seed: u64) -> TrainConfig {
    let text = format!(
        r#"
[model]
vlm = "{vlm}"
aux_lm = "pretrain:tiny"
aux_pretrain_steps = 3
cot = "linguistic"
linguistic_queries = 4
dit = "tiny"
horizon = 4
euler_steps = 2
repeated_diffusion_steps = 2

[data]
dataset = "{dataset}"
cameras = ["observation.images.image", "observation.images.wrist_image"]
state = "observation.state"
action = "action"
cot_column = "cot"
normalization = "min_max"
max_cot_tokens = 24
workers = 1

[optim]
lr_vlm = 3e-4
lr_cot = 1e-3
lr_head = 1e-3
steps = 3
warmup_steps = 1
batch_size = 2
grad_accumulation = 2
max_grad_norm = 1.0
seed = {seed}

[output]
dir = "{out}"
checkpoint_every = 3
keep = 1
log_every = 1
"#,
        vlm = fixtures().join("qwen3vl_tiny").display(),
        dataset = dataset.display(),
        out = out.display(),
    );
    TrainConfig::parse(&text, &[]).unwrap()
}

/// The trained policy's weights and the per-step losses of the run in `out`.
fn train(cfg: &TrainConfig) -> (HashMap<String, Tensor>, Vec<f64>) {
    let summary = train::run::run(cfg, Start::New, Device::Cpu, false).unwrap();
    let ckpt = runtime::checkpoint::resolve(&cfg.output.dir).unwrap();
    assert_eq!(ckpt, summary.checkpoint);
    let weights =
        models::checkpoint::read_safetensors(&ckpt.join(runtime::layout::POLICY_WEIGHTS)).unwrap();
    let losses = train::metrics::MetricsLog::read(&cfg.output.dir.join(train::run::METRICS_FILE))
        .unwrap()
        .iter()
        .map(|r| r["loss"].as_f64().unwrap())
        .collect();
    (weights, losses)
}

fn assert_same(
    name: &str,
    a: &(HashMap<String, Tensor>, Vec<f64>),
    b: &(HashMap<String, Tensor>, Vec<f64>),
) {
    assert_eq!(a.1, b.1, "{name}: the losses differ");
    assert_eq!(a.0.len(), b.0.len(), "{name}: other variables");
    for (k, t) in &a.0 {
        let other = b.0.get(k).unwrap_or_else(|| panic!("{name}: no {k}"));
        assert!(t.equal(other), "{name}: {k} differs");
    }
}

#[test]
fn two_trainings_at_once_get_what_each_gets_alone() {
    let root = scratch("owned-rng");
    let dataset = root.join("ds");
    data::synthetic::write(&dataset, 2, 10, 64, None).unwrap();
    let run = |name: &str, seed| config(&dataset, &root.join(name), seed);

    let a_alone = train(&run("a-alone", 1));
    let b_alone = train(&run("b-alone", 2));
    assert_eq!(a_alone.1.len(), 3);
    // other seeds, other runs: the comparisons below can fail
    assert_ne!(a_alone.1, b_alone.1);

    let (a, b) = (run("a-together", 1), run("b-together", 2));
    let (a_together, b_together) = std::thread::scope(|s| {
        let a = s.spawn(|| train(&a));
        let b = s.spawn(|| train(&b));
        (a.join().unwrap(), b.join().unwrap())
    });
    println!("losses: a {:?}, b {:?}", a_together.1, b_together.1);
    assert_same("run a", &a_alone, &a_together);
    assert_same("run b", &b_alone, &b_together);
}
