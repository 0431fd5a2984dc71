//! `dualcot demo --ablation --json` end to end at smoke sizes: every stage runs (record, aux LM
//! pretraining, four trainings, closed-loop evaluation) and the last line is the documented
//! JSON object with a loadable checkpoint for cot = both.

mod common;

use common::{dualcot, tmp};

#[test]
fn demo_ablation_smoke_prints_the_documented_json() {
    let out = tmp("demo-smoke");
    let output = dualcot()
        .args(["demo", "--ablation", "--json", "--out"])
        .arg(&out)
        .args([
            "--episodes-per-task",
            "1",
            "--resolution",
            "64",
            "--steps",
            "2",
            "--eval-episodes",
            "1",
            "--eval-max-steps",
            "6",
            "--set",
            "model.aux_pretrain_steps=2",
            "--set",
            "optim.batch_size=2",
            "--set",
            "optim.warmup_steps=1",
        ])
        .output()
        .expect("run dualcot demo");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "demo failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("| method |"), "no table in:\n{stdout}");
    assert!(
        stdout.contains("95 % interval") && stdout.contains("| random | 0/"),
        "no interval table in:\n{stdout}"
    );
    assert!(
        stdout.contains("DualCoT (both) against random, one-sided Fisher exact p: spatial "),
        "no comparison with random in:\n{stdout}"
    );
    let last = stdout.lines().last().expect("demo printed nothing");
    let json: serde_json::Value = serde_json::from_str(last).expect("last line is JSON");
    let suites = ["spatial", "object", "goal", "long"];
    let check = |v: &serde_json::Value, what: &str| {
        for s in suites {
            let r = v["suites"][s]
                .as_f64()
                .unwrap_or_else(|| panic!("{what}: no rate for suite {s} in {v}"));
            assert!((0.0..=1.0).contains(&r), "{what} {s}: {r}");
        }
        let overall = v["overall"].as_f64().expect("overall");
        assert!((0.0..=1.0).contains(&overall));
    };
    for mode in ["none", "visual", "linguistic", "both"] {
        check(&json["variants"][mode], mode);
    }
    check(&json["expert"], "expert");
    check(&json["random"], "random");
    assert!(json["wall_seconds"].as_f64().unwrap() > 0.0);
    let ckpt = std::path::PathBuf::from(json["checkpoint"].as_str().expect("checkpoint"));
    assert!(
        ckpt.join(train::checkpoint::POLICY_WEIGHTS).is_file(),
        "no policy weights in the checkpoint {}",
        ckpt.display()
    );
    for mode in ["none", "visual", "linguistic", "both"] {
        assert!(out.join(format!("report-{mode}/report.md")).is_file());
    }
}
