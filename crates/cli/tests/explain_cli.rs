//! `dualcot probe train | eval` and `dualcot explain` end to end on a freshly trained tiny
//! checkpoint and its recorded demonstrations: the probe beats the constant baselines it
//! should, a saved probe scores exactly as it did when trained, explain writes the panel and
//! the page with the decoded text, and bad inputs are clear errors.

mod common;

use common::{dualcot, tmp, train_tiny_checkpoint};
use std::path::{Path, PathBuf};
use std::process::Output;

/// `dualcot` with `cmd` split at whitespace (the scratch paths have none), then `extra`.
fn run(cmd: &str, extra: &[&str]) -> Output {
    dualcot()
        .args(cmd.split_whitespace())
        .args(extra)
        .output()
        .expect("run dualcot")
}

fn ok(cmd: &str, extra: &[&str]) -> String {
    let o = run(cmd, extra);
    assert!(
        o.status.success(),
        "dualcot {cmd} {extra:?} failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn fails(cmd: &str, extra: &[&str]) -> String {
    let o = run(cmd, extra);
    assert!(!o.status.success(), "dualcot {cmd} {extra:?} should fail");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn last_json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn d(p: &Path) -> std::path::Display<'_> {
    p.display()
}

#[test]
fn probe_and_explain_on_a_trained_checkpoint() {
    let ckpt = train_tiny_checkpoint("explain");
    // where train_tiny_checkpoint recorded the demonstrations it trained on
    let demos = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("explain-demos");
    let probe = tmp("explain-probe");
    let (c, ds, p) = (d(&ckpt), d(&demos), d(&probe));

    // a linear probe fits its frames below the per-cell baseline (no frames held back), and
    // on other frames stays far below a global constant
    let out = ok(
        &format!(
            "probe train --checkpoint {c} --dataset {ds} --eval-dataset {ds} --frames 96 \
             --eval-frames 40 --steps 300 --lr 3e-3 --grid 8 --hidden 0 --val-fraction 0 \
             --out {p} --json"
        ),
        &[],
    );
    let report = last_json(&out);
    let (fit, held) = (&report["train"], &report["held_out"]);
    let rmse = |v: &serde_json::Value, k: &str| v[k]["rmse"].as_f64().unwrap();
    assert!(
        rmse(fit, "probe") < 0.9 * rmse(fit, "cell_mean_baseline"),
        "{report}"
    );
    assert!(
        rmse(held, "probe") < 0.5 * rmse(held, "global_mean_baseline"),
        "{report}"
    );
    assert_eq!(held["frames"], 40);
    for f in ["depth_probe.safetensors", "depth_probe.json"] {
        assert!(probe.join(f).is_file(), "{f}");
    }
    // the saved probe, loaded again, scores the same frames exactly as training did
    let eval = ok(
        &format!("probe eval --checkpoint {c} --probe {p} --dataset {ds} --frames 40 --json"),
        &[],
    );
    assert_eq!(&last_json(&eval), held);

    // one frame from files: the panel, the page with the decoded text, the depth scores
    let frame_dir = tmp("explain-frame");
    let f = d(&frame_dir);
    ok(
        &format!("data inspect {ds} --episode 0 --frame 3 --dump-images {f}"),
        &[],
    );
    let image = format!("{f}/observation.images.image.png");
    let wrist = format!("{f}/observation.images.wrist_image.png");
    let depth = format!("{f}/observation.images.depth.png");
    let out_dir = tmp("explain-out");
    let o = d(&out_dir);
    let base = format!("explain --checkpoint {c} --probe {p} --out {o}");
    let task = ["--instruction", "put the bowl on the plate"];
    let json = last_json(&ok(
        &format!("{base} --image {image} --wrist {wrist} --depth {depth} --json"),
        &task,
    ));
    let png = image::open(out_dir.join("explain.png")).unwrap();
    assert!(
        png.width() > 4 * 192 && png.height() > 192,
        "{}x{}",
        png.width(),
        png.height()
    );
    let md = std::fs::read_to_string(out_dir.join("explain.md")).unwrap();
    let decoded = json["decoded_cot"].as_str().unwrap();
    assert!(md.contains(&format!("```text\n{decoded}\n```")), "{md}");
    assert!(md.contains("![explain panel](explain.png)") && md.contains("## Depth probe"));
    assert!(json["depth"]["probe"]["rmse"].as_f64().unwrap().is_finite());
    assert_eq!(
        read_json(&out_dir.join("explain.json"))["decoded_cot"],
        decoded
    );

    // the same frame from the dataset brings the expert CoT and its token scores along
    let ds_out = tmp("explain-ds");
    let json = last_json(&ok(
        &format!(
            "explain --checkpoint {c} --probe {p} --dataset {ds} --episode 0 --frame 3 \
             --out {} --json",
            d(&ds_out)
        ),
        &[],
    ));
    assert!(json["expert_cot"]
        .as_str()
        .unwrap()
        .starts_with("<think>State:"));
    let tokens = &json["cot_tokens"];
    assert_eq!(
        tokens["window_tokens"], 96,
        "the training window of sim_tiny.toml"
    );
    assert!(tokens["window_correct"].as_u64().unwrap() <= 96);

    // held-out scoring writes the summary, one record per frame and the first panels
    let eval_out = tmp("explain-eval");
    ok(
        &format!(
            "explain --checkpoint {c} --probe {p} --eval-dataset {ds} --frames 6 --panels 1 \
             --out {}",
            d(&eval_out)
        ),
        &[],
    );
    let summary = read_json(&eval_out.join("explain_eval.json"));
    assert_eq!(summary["cot"]["frames"], 6);
    for k in [
        "token_accuracy",
        "exact_match",
        "teacher_forced_token_accuracy",
        "first_token_accuracy",
        "after_first_token_accuracy",
    ] {
        let v = summary["cot"][k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{k} = {v}");
    }
    let location = &summary["cot"]["location_numbers"];
    for k in ["same_form", "within_step"] {
        let v = location[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "location {k} = {v}");
    }
    assert!(location["mean_abs_error"].as_f64().unwrap() >= 0.0);
    assert_eq!(summary["per_frame"].as_array().unwrap().len(), 6);
    assert_eq!(summary["depth"]["frames"], 6);
    assert_eq!(summary["panels"].as_array().unwrap().len(), 1);
    let panel = summary["panels"][0]["files"][0].as_str().unwrap();
    assert!(Path::new(panel).is_file());

    // bad inputs: clear errors naming what is wrong
    let e = fails(
        &format!("{base} --image {f}/nope.png --wrist {wrist}"),
        &task,
    );
    assert!(e.contains("nope.png"), "{e}");
    image::RgbImage::new(32, 32)
        .save(frame_dir.join("small.png"))
        .unwrap();
    let e = fails(
        &format!("{base} --image {f}/small.png --wrist {f}/small.png"),
        &task,
    );
    assert!(e.contains("32x32") && e.contains("64x64"), "{e}");
    let e = fails(&format!("{base} --image {image}"), &task);
    assert!(e.contains("--wrist"), "{e}");
    let e = fails(
        &format!("{base} --image {image} --wrist {wrist} --depth {f}/small.png"),
        &task,
    );
    assert!(e.contains("--depth"), "{e}");
    let e = fails(
        &format!(
            "explain --checkpoint {c} --probe {} --dataset {ds} --out {o}",
            d(&tmp("explain-no-probe"))
        ),
        &[],
    );
    assert!(e.contains("dualcot probe train"), "{e}");
}

#[test]
fn a_checkpoint_without_its_aux_lm_is_a_clear_error() {
    let ckpt = tmp("explain-init");
    ok(
        &format!("init --preset tiny --schema sim --out {}", d(&ckpt)),
        &[],
    );
    let frame = tmp("explain-init-frame");
    std::fs::create_dir_all(&frame).unwrap();
    let img = frame.join("a.png");
    image::RgbImage::new(64, 64).save(&img).unwrap();
    let cmd = format!(
        "explain --checkpoint {} --image {i} --wrist {i} --instruction x --out {}",
        d(&ckpt),
        d(&frame),
        i = d(&img)
    );
    let e = fails(&format!("{cmd} --no-probe"), &[]);
    assert!(e.contains("aux LM") && e.contains("--aux-lm"), "{e}");
    // its visual CoT has no probe yet: the error says how to make one
    let e = fails(&cmd, &[]);
    assert!(
        e.contains("no depth probe") && e.contains("--no-probe"),
        "{e}"
    );
}
