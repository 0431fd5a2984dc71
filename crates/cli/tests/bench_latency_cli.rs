//! `dualcot bench latency` (Table 3) on the tiny preset: the JSON's shape, positive timings
//! whose totals are VLM + head, the timed stages giving exactly the chunk `predict` gives, bf16,
//! a checkpoint, the PyTorch-eager reference when a Python with transformers is at hand, and
//! bad arguments. No timing thresholds.

mod common;

use common::{dualcot, repo, tmp};
use serde_json::Value;
use std::path::PathBuf;

const VARIANTS: [&str; 3] = ["non_cot", "ar_cot", "parallel_cot"];

fn bench(args: &[&str]) -> (String, Value) {
    let out = dualcot()
        // one thread: the tests of this file run side by side
        .args(["bench", "latency", "--json", "--threads", "1"])
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "bench latency {args:?} failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    let last = stdout.lines().last().unwrap_or("");
    let json = serde_json::from_str(last).unwrap_or_else(|e| panic!("last line `{last}`: {e}"));
    (stdout, json)
}

/// Every variant has positive medians, p10 ≤ median ≤ p90, `runs` samples, total = VLM + head
/// (exactly so for the medians of two runs, which are means), and its timed stages reproduce
/// `predict` bit for bit.
fn check_variants(json: &Value, runs: u64) {
    for key in VARIANTS {
        let v = &json["variants"][key];
        let ms = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{key}.{k} in {v}"));
        let (vlm, head, total) = (ms("vlm_ms"), ms("head_ms"), ms("total_ms"));
        for (name, x) in [("vlm", vlm), ("head", head), ("total", total)] {
            assert!(x > 0.0 && x.is_finite(), "{key}: {name} = {x}");
            let t = &v[name];
            assert_eq!(t["runs"], runs, "{key}.{name}");
            assert_eq!(t["median_ms"].as_f64(), Some(x));
            let (p10, p90) = (t["p10_ms"].as_f64().unwrap(), t["p90_ms"].as_f64().unwrap());
            assert!(p10 <= x && x <= p90, "{key}.{name}: {p10} {x} {p90}");
        }
        if runs <= 2 {
            assert!(
                (total - vlm - head).abs() <= 1e-6 * total,
                "{key}: total {total} != vlm {vlm} + head {head}"
            );
        }
        assert_eq!(v["max_abs_diff_vs_predict"].as_f64(), Some(0.0), "{key}");
    }
}

#[test]
fn tiny_random_weights_f32_and_bf16() {
    let (stdout, json) = bench(&[
        "--preset",
        "tiny",
        "--runs",
        "2",
        "--warmup",
        "1",
        "--cot-tokens",
        "5",
    ]);
    check_variants(&json, 2);
    assert_eq!(json["preset"], "tiny");
    assert_eq!(json["device"], "cpu");
    assert_eq!(json["dtype"], "f32");
    assert_eq!(json["weights"], "random");
    assert!(json["reference"].is_null());
    // what the head cross-attends to: the prompt, plus M + N = 20 queries or the L = 5 CoT tokens
    let len = |k: &str| json["variants"][k]["context_len"].as_i64().unwrap();
    assert_eq!(len("parallel_cot"), len("non_cot") + 20);
    assert_eq!(len("ar_cot"), len("non_cot") + 5);
    let total = |k: &str| json["variants"][k]["total_ms"].as_f64().unwrap();
    let ratio = json["ratios"]["ar_over_parallel"].as_f64().unwrap();
    assert!((ratio - total("ar_cot") / total("parallel_cot")).abs() < 1e-9);
    assert!(
        json["params"]["vlm"].as_i64().unwrap() > 0 && json["params"]["head"].as_i64().unwrap() > 0
    );
    // the table in the paper's layout says what was timed
    assert!(stdout.contains("random weights"), "{stdout}");
    assert!(
        stdout.contains("| method | VLM | action head | total |"),
        "{stdout}"
    );
    for label in [
        "| non-CoT |",
        "| AR-CoT (L = 5) |",
        "| parallel CoT (M = 16, N = 4) |",
    ] {
        assert!(stdout.contains(label), "{label} missing:\n{stdout}");
    }

    let (_, json) = bench(&[
        "--preset",
        "tiny",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--cot-tokens",
        "3",
        "--dtype",
        "bf16",
    ]);
    check_variants(&json, 1);
    assert_eq!(json["dtype"], "bf16");
}

#[test]
fn a_checkpoint_is_timed_with_its_weights() {
    let dir = tmp("bench-latency-ckpt");
    let o = dualcot()
        .args(["init", "--preset", "tiny", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (stdout, json) = bench(&[
        "--checkpoint",
        dir.to_str().unwrap(),
        "--runs",
        "2",
        "--warmup",
        "0",
        "--cot-tokens",
        "3",
        "--images",
        "2",
    ]);
    check_variants(&json, 2);
    assert_eq!(json["weights"], dir.display().to_string());
    assert!(json["preset"].is_null());
    assert_eq!(json["images"], 2);
    assert!(stdout.contains("weights of"), "{stdout}");
}

/// A Python with transformers: `DUALCOT_REFERENCE_PYTHON`, else the goldens venv when present.
fn reference_python() -> Option<PathBuf> {
    let python = std::env::var_os("DUALCOT_REFERENCE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv-goldens/bin/python"));
    let ok = std::process::Command::new(&python)
        .args(["-c", "import transformers, torch"])
        .output()
        .is_ok_and(|o| o.status.success());
    ok.then_some(python)
}

/// Needs a Python with transformers, which CI does not install: run it by hand with
/// `cargo test --release -p cli --test bench_latency_cli -- --ignored`.
#[test]
#[ignore = "needs a Python with transformers (DUALCOT_REFERENCE_PYTHON or .venv-goldens)"]
fn pytorch_eager_reference_times_the_same_variants() {
    let python = reference_python()
        .expect("no Python with transformers (DUALCOT_REFERENCE_PYTHON or .venv-goldens)");
    let (stdout, json) = bench(&[
        "--preset",
        "tiny",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--cot-tokens",
        "4",
        "--rounds",
        "2",
        "--reference",
        python.to_str().unwrap(),
    ]);
    // two rounds of one run each on both sides, pooled
    check_variants(&json, 2);
    let reference = &json["reference"];
    assert_eq!(reference["rounds"], 2);
    // same shapes: the Rust side checks the parameter counts and fails otherwise
    assert_eq!(reference["params"], json["params"]);
    for key in VARIANTS {
        let theirs = &reference["variants"][key];
        assert!(
            theirs["total_ms"].as_f64().unwrap() > 0.0,
            "{key}: {theirs}"
        );
        assert_eq!(theirs["total"]["runs"], 2);
        // the same sequence lengths reach the head on both sides
        assert_eq!(
            theirs["context_len"], json["variants"][key]["context_len"],
            "{key}"
        );
    }
    assert!(stdout.contains("PyTorch eager VLM"), "{stdout}");
}

#[test]
fn bad_arguments_are_errors() {
    for (args, words) in [
        (vec!["--preset", "huge"], vec!["preset", "huge"]),
        (
            vec!["--preset", "tiny", "--dit", "xl"],
            vec!["DiT preset", "xl"],
        ),
        (vec!["--runs", "0"], vec!["--runs"]),
        (vec!["--rounds", "0"], vec!["--rounds"]),
        (vec!["--dtype", "f16"], vec!["f32 or bf16"]),
        (
            vec!["--checkpoint", "/nonexistent/ckpt"],
            vec!["/nonexistent/ckpt"],
        ),
        (
            vec!["--preset", "tiny", "--checkpoint", "x"],
            vec!["cannot be used with"],
        ),
    ] {
        let o = dualcot()
            .args(["bench", "latency"])
            .args(&args)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} succeeded");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        for w in words {
            assert!(err.contains(w), "{args:?}: `{err}` does not mention `{w}`");
        }
    }
}
