//! Helpers shared by the CLI's end-to-end tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// A fresh (emptied) scratch directory in the cargo target dir.
pub fn tmp(name: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&p);
    p
}

pub fn repo() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// The `dualcot` binary, run from the repository root (configs/ and fixtures/ resolve).
pub fn dualcot() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dualcot"));
    cmd.current_dir(repo());
    cmd
}

/// Records one expert episode per task of the `goal` suite as a LeRobot dataset at `out`.
pub fn record_goal_demos(out: &Path) {
    let status = dualcot()
        .args([
            "sim",
            "record",
            "--suite",
            "goal",
            "--episodes-per-task",
            "1",
            "--out",
        ])
        .arg(out)
        .status()
        .expect("run dualcot sim record");
    assert!(status.success(), "dualcot sim record failed");
}
