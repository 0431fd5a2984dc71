//! The embedded benchmark through the CLI: expert/random evaluation JSON, and recorded
//! demonstrations read back as a LeRobot dataset.

use std::path::PathBuf;
use std::process::Command;

fn dualcot(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .args(args)
        .output()
        .expect("run dualcot");
    assert!(
        out.status.success(),
        "dualcot {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `dualcot sim record --suite SUITE --episodes-per-task 1 [EXTRA...] --out DIR`.
fn record_one_per_task(suite: &str, extra: &[&str], dir: &str) {
    let mut args = vec![
        "sim",
        "record",
        "--suite",
        suite,
        "--episodes-per-task",
        "1",
    ];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--out", dir]);
    dualcot(&args);
}

fn last_json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.lines().last().unwrap_or("")).expect("last line is JSON")
}

#[test]
fn sim_eval_json_scores_expert_and_random() {
    let expert = last_json(&dualcot(&[
        "sim",
        "eval",
        "--policy",
        "expert",
        "--suite",
        "spatial,long",
        "--episodes",
        "2",
        "--json",
    ]));
    assert_eq!(expert["overall"].as_f64(), Some(1.0), "{expert}");
    assert_eq!(expert["suites"]["long"]["episodes"].as_u64(), Some(12));
    let random = last_json(&dualcot(&[
        "sim",
        "eval",
        "--policy",
        "random",
        "--suite",
        "spatial",
        "--episodes",
        "2",
        "--json",
    ]));
    assert!(random["overall"].as_f64().unwrap() < 0.2, "{random}");
}

#[test]
fn recorded_demonstrations_read_back_as_a_lerobot_dataset() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-record");
    let _ = std::fs::remove_dir_all(&out);
    let dir = out.to_str().unwrap();
    record_one_per_task("object", &[], dir);
    let dump = out.join("frame");
    let info = last_json(&dualcot(&[
        "data",
        "inspect",
        dir,
        "--episode",
        "2",
        "--frame",
        "5",
        "--dump-images",
        dump.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(
        info["total_episodes"].as_u64(),
        Some(7),
        "one episode per object task"
    );
    for key in [
        "observation.images.image",
        "observation.images.wrist_image",
        "observation.images.depth",
    ] {
        assert_eq!(
            info["frame"]["images"][key],
            serde_json::json!([64, 64, 3]),
            "{key}"
        );
        assert!(dump.join(format!("{key}.png")).is_file());
    }
    assert_eq!(info["frame"]["state"].as_array().unwrap().len(), 8);
    assert_eq!(info["frame"]["action"].as_array().unwrap().len(), 7);
    let cot = info["frame"]["cot"].as_str().unwrap();
    assert!(
        cot.starts_with("<think>State:") && cot.contains("Location:") && cot.contains("Action:"),
        "{cot}"
    );
    assert!(!info["frame"]["task"].as_str().unwrap().is_empty());
}

/// Every file of the dataset under `dir`, by path relative to it, with its bytes.
fn files_of(dir: &std::path::Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(dir).unwrap().to_path_buf();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

/// Episodes are rendered on several threads and written in order: any thread count gives the
/// same files, byte for byte.
#[test]
fn recording_threads_do_not_change_a_byte() {
    let base = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-record-threads");
    let _ = std::fs::remove_dir_all(&base);
    let mut datasets = Vec::new();
    for threads in ["1", "3"] {
        let dir = base.join(threads);
        let args = ["--episodes-per-task", "2", "--threads", threads];
        let mut all = vec!["sim", "record", "--suite", "goal"];
        all.extend_from_slice(&args);
        all.extend_from_slice(&["--out", dir.to_str().unwrap()]);
        dualcot(&all);
        datasets.push(files_of(&dir));
    }
    assert!(datasets[0].len() >= 4, "{:?}", datasets[0].keys());
    assert_eq!(
        datasets[0].keys().collect::<Vec<_>>(),
        datasets[1].keys().collect::<Vec<_>>()
    );
    for (path, bytes) in &datasets[0] {
        assert!(bytes == &datasets[1][path], "{} differs", path.display());
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// The expert's CoT on frame 0 of episode 0 of the dataset in `dir`.
fn first_frame_cot(dir: &str) -> String {
    let info = last_json(&dualcot(&[
        "data",
        "inspect",
        dir,
        "--episode",
        "0",
        "--frame",
        "0",
        "--json",
    ]));
    info["frame"]["cot"].as_str().unwrap().to_owned()
}

#[test]
fn first_init_records_from_later_initial_states_and_names_one_out_of_range() {
    let base = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-record-first-init");
    let first_cot = |first: &str| {
        let out = base.join(first);
        let _ = std::fs::remove_dir_all(&out);
        let dir = out.to_str().unwrap();
        record_one_per_task("spatial", &["--first-init", first], dir);
        first_frame_cot(dir)
    };
    // the CoT states the objects' positions, which jitter between initial states
    assert_ne!(first_cot("0"), first_cot("49"));
    let out = Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .args([
            "sim",
            "record",
            "--suite",
            "spatial",
            "--episodes-per-task",
            "2",
        ])
        .args(["--first-init", "49", "--out"])
        .arg(base.join("past-the-end"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("50"), "{stderr}");
}

#[test]
fn random_layouts_move_only_the_named_suites_objects() {
    let base = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-record-random-layouts");
    let record = |name: &str, suite: &str, extra: &[&str]| {
        let out = base.join(name);
        let _ = std::fs::remove_dir_all(&out);
        let dir = out.to_str().unwrap().to_owned();
        record_one_per_task(suite, extra, &dir);
        dir
    };
    let fixed = record("fixed", "goal", &[]);
    let random = record("random", "goal", &["--random-layouts", "goal"]);
    // the CoT states the objects' positions
    assert_ne!(first_frame_cot(&fixed), first_frame_cot(&random));
    let info: serde_json::Value = serde_json::from_slice(
        &std::fs::read(PathBuf::from(&random).join("meta/recording.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(info["random_layouts"], "goal");
    // naming another suite leaves this one's episodes as they were
    let other = record("other", "goal", &["--random-layouts", "long"]);
    assert_eq!(first_frame_cot(&fixed), first_frame_cot(&other));
    let out = Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .args([
            "sim",
            "record",
            "--suite",
            "goal",
            "--random-layouts",
            "kitchen",
        ])
        .arg("--out")
        .arg(base.join("bad"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("--random-layouts") && stderr.contains("kitchen"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn prefix_stays_add_an_episode_after_each_prefixed_long_episode() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-record-prefix-stays");
    let _ = std::fs::remove_dir_all(&out);
    let dir = out.to_str().unwrap();
    record_one_per_task("long", &["--prefix-stays", "4"], dir);
    let info = last_json(&dualcot(&["data", "inspect", dir, "--json"]));
    // six long episodes, five of them followed by a stay under their first clause
    assert_eq!(info["total_episodes"], 11, "{info}");
    let tasks: Vec<&str> = info["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    assert_eq!(tasks.len(), 11, "{tasks:?}");
    assert!(tasks.contains(&"put the bowl on the plate"), "{tasks:?}");
    let stay = last_json(&dualcot(&[
        "data",
        "inspect",
        dir,
        "--episode",
        "1",
        "--frame",
        "3",
        "--json",
    ]));
    let cot = stay["frame"]["cot"].as_str().unwrap();
    assert!(cot.contains("all 1 sub-task(s) done"), "{cot}");
    let recording: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/recording.json")).unwrap()).unwrap();
    assert_eq!(recording["prefix_stays"], 4);
    let _ = std::fs::remove_dir_all(&out);
}
