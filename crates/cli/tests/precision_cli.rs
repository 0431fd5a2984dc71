//! The mixed-precision and memory commands as processes: `train --plan --json` ends with the
//! plan object, `bench train` over precisions × checkpointing ends with `{"settings": [...]}`,
//! a bf16-mixed run with checkpointing trains, says so in its checkpoint, serves in bf16, and
//! refuses CPU data parallelism with the fix named.

mod common;

use common::{dualcot, record_goal_demos, repo, tmp};

fn last_json(stdout: &[u8]) -> serde_json::Value {
    let text = String::from_utf8_lossy(stdout);
    let line = text
        .lines()
        .rfind(|l| l.starts_with('{'))
        .unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: `{line}` in\n{text}"))
}

#[test]
fn plan_json_names_its_parts_and_the_batch_that_fits() {
    let out = dualcot()
        .current_dir(repo())
        .args([
            "train",
            "--config",
            "configs/sim_tiny.toml",
            "--plan",
            "--json",
        ])
        .args(["--memory", "2GiB", "--set", "optim.precision=bf16-mixed"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plan = last_json(&out.stdout);
    let parts = plan["by_part"].as_object().unwrap();
    for part in [
        "weights",
        "master_weights",
        "gradients",
        "optimizer_moments",
        "activations",
    ] {
        assert!(parts[part].as_u64().unwrap() > 0, "{part}: {plan}");
    }
    let sum: u64 = parts.values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(plan["total_bytes"].as_u64(), Some(sum));
    assert!(plan["max_batch"].as_u64().unwrap() > 16, "{plan}");
    let bad = dualcot()
        .current_dir(repo())
        .args([
            "train",
            "--config",
            "configs/sim_tiny.toml",
            "--plan",
            "--memory",
            "80 parsecs",
        ])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&bad.stderr).contains("parsecs"));
}

#[test]
fn bench_train_times_each_setting_in_its_own_process() {
    let out = dualcot()
        .current_dir(repo())
        .args(["bench", "train", "--precision", "f32,bf16-mixed"])
        .args([
            "--activation-checkpointing",
            "layers",
            "--vlm-preset",
            "demo",
        ])
        .args([
            "--steps",
            "2",
            "--warmup",
            "1",
            "--batch-size",
            "2",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let settings = last_json(&out.stdout)["settings"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(settings.len(), 2);
    for (s, precision) in settings.iter().zip(["f32", "bf16-mixed"]) {
        assert_eq!(s["precision"], precision);
        assert_eq!(s["activation_checkpointing"], "layers");
        assert_eq!(s["preset"], "demo");
        for key in ["ms_per_step", "samples_per_s"] {
            assert!(s[key].as_f64().unwrap() > 0.0, "{key}: {s}");
        }
        assert!(s["peak_bytes"].as_u64().unwrap() > s["start_bytes"].as_u64().unwrap());
    }
}

#[test]
fn a_bf16_mixed_checkpointed_run_trains_records_its_precision_and_serves_in_bf16() {
    let demos = tmp("precision-demos");
    record_goal_demos(&demos);
    let out = tmp("precision-run");
    let train = |extra: &[&str]| {
        let mut cmd = dualcot();
        cmd.current_dir(repo())
            .args(["train", "--config", "configs/sim_tiny.toml", "--quiet"]);
        for set in [
            format!("data.dataset={}", demos.display()),
            format!("output.dir={}", out.display()),
            "optim.steps=6".into(),
            "optim.batch_size=4".into(),
            "model.aux_pretrain_steps=5".into(),
            "optim.precision=bf16-mixed".into(),
            "model.activation_checkpointing=layers".into(),
        ] {
            cmd.args(["--set", &set]);
        }
        for e in extra {
            cmd.args(["--set", e]);
        }
        cmd.output().unwrap()
    };
    let ok = train(&[]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let ckpt = out.join("checkpoints/step-00000006");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("trainer_state.json")).unwrap())
            .unwrap();
    assert_eq!(state["extra"]["precision"], "bf16-mixed");
    // the f32 masters are what the checkpoint holds
    let weights = models::checkpoint::read_safetensors(&ckpt.join("policy.safetensors")).unwrap();
    assert!(weights.values().all(|t| t.kind() == tch::Kind::Float));
    let bf16 = runtime::loaded::LoadedPolicy::load_as(&ckpt, tch::Device::Cpu, tch::Kind::BFloat16)
        .unwrap();
    let image = image::RgbImage::new(64, 64);
    let chunk = bf16
        .act(
            &[image.clone(), image],
            "open the drawer",
            Some(&[0.0; 8]),
            &mut policy::Rng::new(0),
        )
        .unwrap();
    assert_eq!(chunk.len(), 8);
    assert!(chunk.iter().flatten().all(|a| a.is_finite()));
    let refused = train(&["optim.data_parallel=2"]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("optim.data_parallel = 1"),
        "{err}"
    );
}
