//! Helpers shared by the CLI's end-to-end tests.
#![allow(dead_code)]

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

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

/// Goal-suite demonstrations ([`record_goal_demos`]) recorded once per test binary, into
/// `tmp(name)` at the first call.
pub fn goal_demos_once(name: &str) -> &'static Path {
    static DATA: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DATA.get_or_init(|| {
        let d = tmp(name);
        record_goal_demos(&d);
        d
    })
}

/// `dualcot serve --checkpoint DIR` on a free local port, returned once it accepts connections.
pub fn serve(checkpoint: &Path) -> (Child, u16) {
    serve_with(checkpoint, &[])
}

/// A local TCP port free at the time of the call.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Loss per step from a run's metrics.jsonl; a step logged twice (before a kill and after the
/// resume) keeps its last value.
pub fn losses(out: &Path) -> std::collections::BTreeMap<u64, f64> {
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
        .collect()
}

/// [`serve`] with more arguments.
pub fn serve_with(checkpoint: &Path, args: &[&str]) -> (Child, u16) {
    let port = free_port();
    let server = dualcot()
        .args(["serve", "--checkpoint"])
        .arg(checkpoint)
        .args(["--port", &port.to_string()])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "server did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    (server, port)
}

/// Trains `configs/sim_tiny.toml` for 2 steps on freshly recorded `goal` demonstrations (scratch
/// dirs `<name>-demos`, `<name>-run`) and returns the run directory: a real trained checkpoint
/// for tests that serve or evaluate one.
pub fn train_tiny_checkpoint(name: &str) -> PathBuf {
    train_tiny_checkpoint_with(name, &[])
}

/// [`train_tiny_checkpoint`] with more `--set key=value` overrides.
pub fn train_tiny_checkpoint_with(name: &str, sets: &[&str]) -> PathBuf {
    let demos = tmp(&format!("{name}-demos"));
    let out = tmp(&format!("{name}-run"));
    record_goal_demos(&demos);
    let mut cmd = dualcot();
    cmd.args(["train", "--config", "configs/sim_tiny.toml", "--quiet"])
        .args(["--set", &format!("data.dataset={}", demos.display())])
        .args(["--set", &format!("output.dir={}", out.display())])
        .args(["--set", "optim.steps=2", "--set", "optim.batch_size=2"])
        .args(["--set", "model.aux_pretrain_steps=2"]);
    for set in sets {
        cmd.args(["--set", set]);
    }
    let trained = cmd.output().expect("run dualcot train");
    assert!(
        trained.status.success(),
        "dualcot train failed: {}",
        String::from_utf8_lossy(&trained.stderr)
    );
    out
}
