//! `model.teacher = { kind = "pointmap" }` end to end: `sim record` stores the depth cameras'
//! intrinsics, a short training on them standardises the targets and saves the stats with the
//! run and its checkpoints, a resume keeps the checkpoint's stats, and a dataset without the
//! intrinsics is an error naming them.

mod common;

use common::{dualcot, tmp};
use std::path::Path;
use std::process::Output;

const POINTMAP: &str =
    "model.teacher={ kind = \"pointmap\", camera = \"observation.images.depth\", patch = 16 }";

fn train(dataset: &Path, out: &Path, steps: u64, resume: bool, extra: &[&str]) -> Output {
    let mut cmd = dualcot();
    cmd.args(["train", "--config", "configs/sim_tiny.toml", "--quiet"]);
    for set in [
        format!("data.dataset={}", dataset.display()),
        format!("output.dir={}", out.display()),
        format!("optim.steps={steps}"),
        "optim.batch_size=2".into(),
        // the visual stream alone: no aux LM to pretrain
        "model.cot=visual".into(),
        "output.checkpoint_every=2".into(),
        POINTMAP.into(),
    ]
    .into_iter()
    .chain(extra.iter().map(|s| s.to_string()))
    {
        cmd.args(["--set", &set]);
    }
    if resume {
        cmd.arg("--resume");
    }
    cmd.output().expect("run dualcot train")
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn a_pointmap_run_standardises_its_targets_and_keeps_the_stats_on_resume() {
    let demos = tmp("pointmap-demos");
    let out = tmp("pointmap-run");
    common::record_goal_demos(&demos);

    // the recording holds the depth cameras' intrinsics
    let info = json(&demos.join("meta/info.json"));
    let intrinsics = &info["features"]["observation.images.depth"]["info"]["depth.intrinsics"];
    let focal = intrinsics["focal_px"].as_f64().unwrap();
    let want = 32.0 / (26.0f64).to_radians().tan(); // 64 px, 52° vertical field of view
    assert!((focal - want).abs() < 1e-4, "{intrinsics}");
    assert_eq!(intrinsics["cx"], 32.0);
    let wrist = &info["features"]["observation.images.wrist_depth"]["info"]["depth.intrinsics"];
    assert_eq!(wrist["fov_y_deg"], 75.0, "{wrist}");

    let first = train(&demos, &out, 2, false, &[]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let stats_file = out.join("teacher_stats.json");
    let stats = json(&stats_file);
    let frames = info["total_frames"].as_u64().unwrap();
    assert_eq!(stats["frames"].as_u64(), Some(frames), "over every frame");
    assert_eq!(stats["patches"], 16);
    assert_eq!(stats["mean"].as_array().unwrap().len(), 6 * 16 * 16);
    // z is forward: the mean depth channels are positive, their spread real
    let z0 = 2 * 256;
    assert!(
        stats["mean"][z0].as_f64().unwrap() > 0.1,
        "{}",
        stats["mean"][z0]
    );
    assert!(stats["std"][z0].as_f64().unwrap() > 0.01);
    let checkpoint = out.join("checkpoints/step-00000002");
    assert_eq!(
        std::fs::read(checkpoint.join("teacher_stats.json")).unwrap(),
        std::fs::read(&stats_file).unwrap(),
        "the checkpoint carries the run's stats"
    );

    // without the teacher cache the live teacher gives the same stats
    let live_out = tmp("pointmap-run-live");
    let live = train(&demos, &live_out, 1, false, &["data.teacher_cache=false"]);
    assert!(
        live.status.success(),
        "{}",
        String::from_utf8_lossy(&live.stderr)
    );
    assert_eq!(
        std::fs::read(live_out.join("teacher_stats.json")).unwrap(),
        std::fs::read(&stats_file).unwrap(),
        "the stats differ with the cache off"
    );

    // a resume reads the checkpoint's stats, whatever the dataset now gives
    let mut kept = stats.clone();
    kept["mean"][0] = serde_json::json!(123.5);
    let kept_bytes = serde_json::to_vec_pretty(&kept).unwrap();
    std::fs::write(checkpoint.join("teacher_stats.json"), &kept_bytes).unwrap();
    let resumed = train(&demos, &out, 3, true, &[]);
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    assert_eq!(std::fs::read(&stats_file).unwrap(), kept_bytes);
    assert_eq!(
        std::fs::read(out.join("checkpoints/step-00000003/teacher_stats.json")).unwrap(),
        kept_bytes
    );

    // a dataset recorded without the intrinsics
    let mut stripped = info.clone();
    stripped["features"]["observation.images.depth"]["info"]
        .as_object_mut()
        .unwrap()
        .remove("depth.intrinsics");
    std::fs::write(
        demos.join("meta/info.json"),
        serde_json::to_vec_pretty(&stripped).unwrap(),
    )
    .unwrap();
    let refused = train(&demos, &tmp("pointmap-run-no-intrinsics"), 2, false, &[]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("depth.intrinsics") && stderr.contains("observation.images.depth"),
        "{stderr}"
    );
    for dir in [demos, out, live_out] {
        let _ = std::fs::remove_dir_all(dir);
    }
}
