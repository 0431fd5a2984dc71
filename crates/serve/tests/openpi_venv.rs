//! The real openpi client (`openpi-client==0.1.2` from PyPI) in a venv kept in the cargo
//! target dir, and a runner for `python/clients/openpi_smoke.py`. Shared by the serve crate's
//! tests and the CLI's (`#[path]`-included), so both drive servers with the same client.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const PACKAGES: &[&str] = &["openpi-client==0.1.2", "numpy<2", "typing_extensions"];

fn run(cmd: &mut Command) -> Result<String, String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    if out.status.success() {
        Ok(text)
    } else {
        Err(format!("{cmd:?} failed ({}):\n{text}", out.status))
    }
}

/// Returns the venv's python, creating the venv if needed. `Err` = skip reason.
pub fn venv_python() -> Result<PathBuf, String> {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("openpi-client-venv");
    let python = dir.join("bin").join("python");
    let marker = dir.join(".installed");
    let want = PACKAGES.join(" ");
    if std::fs::read_to_string(&marker).ok().as_deref() == Some(want.as_str()) && python.exists() {
        return Ok(python);
    }
    if run(Command::new("python3").arg("--version")).is_err() {
        return Err("python3 is not available".into());
    }
    let _ = std::fs::remove_dir_all(&dir);
    run(Command::new("python3").args(["-m", "venv"]).arg(&dir))
        .map_err(|e| format!("python3 -m venv is not available: {e}"))?;
    if run(Command::new(&python).args(["-m", "pip", "--version"])).is_err() {
        return Err("pip is not available in the venv".into());
    }
    // pip failing here (with pip present) is a real failure, not a skip.
    let out = run(Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(PACKAGES));
    if let Err(e) = out {
        panic!("pip install {want} failed:\n{e}");
    }
    std::fs::write(&marker, &want).unwrap();
    Ok(python)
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
