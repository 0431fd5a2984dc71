//! The real openpi client (`openpi-client==0.1.2` from PyPI) in a venv kept in the cargo
//! target dir, and a runner for `python/clients/openpi_smoke.py`. Shared by the serve crate's
//! tests and the CLI's (`#[path]`-included), so both drive servers with the same client.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const PACKAGES: &[&str] = &["openpi-client==0.1.2", "numpy<2", "typing_extensions"];

/// Returns the venv's python, creating the venv if needed. `Err` names the missing prerequisite.
pub fn venv_python() -> Result<PathBuf, String> {
    testkit::Venv {
        dir: Path::new(env!("CARGO_TARGET_TMPDIR")).join("openpi-client-venv"),
        base: "python3".as_ref(),
        borrow: Vec::new(),
        install: PACKAGES.iter().map(|p| p.to_string()).collect(),
        key: String::new(),
    }
    .python()
}

/// Runs `python/clients/openpi_smoke.py` with a time limit; returns (success, combined output).
pub fn run_script(python: &Path, args: &[String], limit: Duration) -> (bool, String) {
    run_repo_script(python, "python/clients/openpi_smoke.py", args, limit)
}

/// Runs a script given by its path from the repository root, with a time limit.
pub fn run_repo_script(
    python: &Path,
    script: &str,
    args: &[String],
    limit: Duration,
) -> (bool, String) {
    // both crates live two levels below the repository root
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(script);
    let mut child = Command::new(python)
        .arg(&script)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn python");
    let t0 = Instant::now();
    loop {
        if let Some(_status) = child.try_wait().unwrap() {
            break;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}
