//! `dualcot sim record` writes its dataset beside the target and moves it there when complete:
//! a recording killed with SIGKILL halfway leaves no dataset at a new target and the previous
//! dataset, whole, at an existing one; a dataset is replaced only with `--overwrite`; the next
//! recording removes the killed one's partial directory and says so.

mod common;

use common::dualcot;
use data::dataset::LeRobotDataset;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

/// `sim record` of `suite`, `episodes` per task, into `out`, one thread (a steady pace to kill
/// it at), with more arguments.
fn record(suite: &str, episodes: usize, out: &Path, extra: &[&str]) -> std::process::Command {
    let mut cmd = dualcot();
    cmd.args(["sim", "record", "--suite", suite, "--threads", "1"])
        .args(["--episodes-per-task", &episodes.to_string()])
        .args(extra)
        .arg("--out")
        .arg(out);
    cmd
}

/// The partial directories (`.<name>.partial-*`) beside `target`.
fn partials(target: &Path) -> Vec<PathBuf> {
    let prefix = format!(
        ".{}.partial-",
        target.file_name().unwrap().to_string_lossy()
    );
    let mut found: Vec<PathBuf> = std::fs::read_dir(target.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(&prefix)
        })
        .collect();
    found.sort();
    found
}

/// Starts a recording of 4 episodes per task of every suite into `target` (its first data file
/// is written after 50 episodes, the last after 104) and kills it with SIGKILL once the first
/// data file is in its partial directory; returns that directory.
fn kill_halfway(target: &Path, extra: &[&str]) -> PathBuf {
    let mut child = record("all", 4, target, extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let partial = target.parent().unwrap().join(format!(
        ".{}.partial-{}",
        target.file_name().unwrap().to_string_lossy(),
        child.id()
    ));
    let first_file = partial.join("data/chunk-000/file-000.parquet");
    let deadline = Instant::now() + Duration::from_secs(600);
    while !first_file.is_file() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the recording ended ({status}) before it was killed");
        }
        assert!(Instant::now() < deadline, "no data file appeared");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert!(!status.success(), "the recording finished before the kill");
    assert!(
        partial.is_dir(),
        "a killed recording leaves its partial directory"
    );
    partial
}

#[test]
fn a_killed_recording_leaves_the_previous_dataset_or_none() {
    let parent = common::tmp("sim-record-atomic");
    std::fs::create_dir_all(&parent).unwrap();

    // a new target: killed halfway, there is no dataset at all
    let fresh = parent.join("fresh");
    let partial = kill_halfway(&fresh, &[]);
    assert!(
        !fresh.exists(),
        "a killed recording left {}",
        fresh.display()
    );
    assert!(LeRobotDataset::open(&fresh).is_err());
    assert!(
        LeRobotDataset::open(&partial).is_err(),
        "the partial recording opens as a dataset"
    );

    // an existing dataset: kept, byte for byte, when its replacement is killed
    let target = parent.join("demos");
    let out = record("goal", 1, &target, &[]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = std::fs::read(target.join("meta/info.json")).unwrap();
    let recording = std::fs::read(target.join("meta/recording.json")).unwrap();
    let out = record("goal", 1, &target, &["--seed", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--overwrite"),
        "a recording over a dataset without --overwrite: {err}"
    );
    let killed = kill_halfway(&target, &["--overwrite"]);
    assert_eq!(std::fs::read(target.join("meta/info.json")).unwrap(), info);
    assert_eq!(
        std::fs::read(target.join("meta/recording.json")).unwrap(),
        recording
    );
    assert_eq!(
        LeRobotDataset::open(&target).unwrap().info.total_episodes,
        7
    );
    assert_eq!(partials(&target), std::slice::from_ref(&killed));

    // the next recording removes the killed one's directory, says so, and replaces the dataset
    let out = record("goal", 1, &target, &["--seed", "1", "--overwrite"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains(&format!("removed {}", killed.display()))
            && stdout.contains("no longer runs"),
        "{stdout}"
    );
    assert_eq!(partials(&target), Vec::<PathBuf>::new());
    let replaced: serde_json::Value =
        serde_json::from_slice(&std::fs::read(target.join("meta/recording.json")).unwrap())
            .unwrap();
    assert_eq!(replaced["seed"], 1, "the new recording is in place");
    assert_eq!(
        LeRobotDataset::open(&target).unwrap().info.total_episodes,
        7
    );
}
