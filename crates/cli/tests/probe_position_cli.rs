//! `dualcot probe position` end to end on freshly trained tiny checkpoints: the frames come from
//! the expert's episodes in the simulator, every checkpoint is probed on the same ones (the
//! same checkpoint under two labels scores identically), a checkpoint without a visual CoT has
//! image-token scores only, and bad arguments are named.

mod common;

use common::{dualcot, tmp, train_tiny_checkpoint, train_tiny_checkpoint_with};

fn last_json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.lines().last().expect("output")).expect("last line is JSON")
}

#[test]
fn probes_h_vis_and_image_tokens_on_shared_held_out_frames() {
    let both = train_tiny_checkpoint("probe-position-both");
    let none = train_tiny_checkpoint_with("probe-position-none", &["model.cot=none"]);
    let md = tmp("probe-position.md");
    let out = dualcot()
        .args([
            "probe",
            "position",
            "--suite",
            "goal",
            "--train-states",
            "5",
        ])
        .args(["--eval-states", "2", "--every", "20", "--json", "--out"])
        .arg(&md)
        .arg("--checkpoint")
        .arg(format!("a={}", both.display()))
        .arg("--checkpoint")
        .arg(format!("b={}", both.display()))
        .arg("--checkpoint")
        .arg(&none)
        .output()
        .expect("run dualcot probe position");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = last_json(&stdout);
    let rows = json["checkpoints"].as_array().expect("checkpoints");
    assert_eq!(rows.len(), 3);
    let (a, b, n) = (&rows[0], &rows[1], &rows[2]);
    assert_eq!(
        (a["label"].as_str(), a["cot"].as_str()),
        (Some("a"), Some("both"))
    );
    // the unlabelled checkpoint is named by its directory
    assert_eq!(n["label"].as_str(), Some("probe-position-none-run"));
    for key in ["h_vis_cm", "image_tokens_cm", "query_similarity"] {
        assert_eq!(a[key], b[key], "{key}: one checkpoint, one set of frames");
    }
    let h_vis = a["h_vis_cm"].as_f64().expect("H_vis error");
    assert!(h_vis.is_finite() && h_vis > 0.0, "{h_vis}");
    let sim = a["query_similarity"].as_f64().unwrap();
    assert!((-1.0..=1.0).contains(&sim), "{sim}");
    assert!(n["h_vis_cm"].is_null() && n["query_similarity"].is_null());
    assert!(n["image_tokens_cm"].as_f64().unwrap().is_finite());
    // knowing the task narrows where its object is: the task-mean baseline beats the overall mean
    let (task, overall) = (
        json["task_mean_cm"].as_f64().unwrap(),
        json["overall_mean_cm"].as_f64().unwrap(),
    );
    assert!(task < overall, "task mean {task} cm, overall {overall} cm");
    // 7 goal tasks x 5 fitting / 2 held-out episodes, a frame every 20 steps from step 0
    let (fit, held) = (
        json["fit_frames"].as_u64().unwrap(),
        json["eval_frames"].as_u64().unwrap(),
    );
    assert!(fit >= 50 && held >= 20 && fit > held, "{fit} / {held}");
    let table = std::fs::read_to_string(&md).expect("markdown table");
    assert!(
        table.contains("| probe-position-none-run | none | – |"),
        "{table}"
    );
    assert!(
        table.contains("| the task's mean position (no image) |"),
        "{table}"
    );
}

#[test]
fn bad_arguments_are_named() {
    let fails = |args: &[&str], want: &str| {
        let out = dualcot()
            .args(["probe", "position"])
            .args(args)
            .output()
            .expect("run dualcot probe position");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(want), "{stderr}");
    };
    fails(
        &["--checkpoint", "x", "--train-states", "3"],
        "--train-states must be at least 5",
    );
    fails(
        &[
            "--checkpoint",
            "x",
            "--train-states",
            "40",
            "--eval-states",
            "20",
        ],
        "exceeds the 50 initial states",
    );
    fails(
        &[
            "--checkpoint",
            "missing=/nonexistent/run",
            "--train-states",
            "5",
            "--eval-states",
            "1",
            "--every",
            "50",
        ],
        "checkpoint `missing` at /nonexistent/run",
    );
}
