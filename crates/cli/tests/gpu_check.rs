//! `scripts/gpu-check.sh --device cpu --quick` runs every step of the GPU check on a CPU with
//! small presets and writes its report: the script is ready for the first GPU machine.

use std::path::PathBuf;
use std::process::Command;

#[test]
fn gpu_check_runs_end_to_end_on_the_cpu() {
    let root = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("gpu-check");
    let _ = std::fs::remove_dir_all(&out);
    let status = Command::new("bash")
        .arg(root.join("scripts/gpu-check.sh"))
        .args([
            "--device",
            "cpu",
            "--quick",
            "--bin",
            env!("CARGO_BIN_EXE_dualcot"),
        ])
        .arg("--out")
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "gpu-check.sh failed: {status}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("gpu-check.json")).unwrap())
            .unwrap();
    let parity = report["parity"]["parity"].as_array().unwrap();
    assert_eq!(parity.len(), 2, "f32 and bf16");
    for p in parity {
        // the CPU against itself: the same numbers
        assert_eq!(p["grad_max_rel_diff"].as_f64(), Some(0.0), "{p}");
        assert!(p["parameters_compared"].as_u64().unwrap() > 100, "{p}");
    }
    let train = &report["train"]["settings"][0];
    assert_eq!(train["precision"], "bf16-mixed");
    assert_eq!(train["activation_checkpointing"], "layers");
    assert!(train["ms_per_step"].as_f64().unwrap() > 0.0);
    assert!(report["plan"]["total_bytes"].as_u64().unwrap() > 0);
    assert!(
        report["latency"]["variants"]["parallel_cot"].is_object(),
        "{}",
        report["latency"]
    );
    assert!(!report["serve"]["rows"].as_array().unwrap().is_empty());
    let md = std::fs::read_to_string(out.join("gpu-check.md")).unwrap();
    assert!(
        md.contains("## Training step") && md.contains("| bf16 |"),
        "{md}"
    );
}
