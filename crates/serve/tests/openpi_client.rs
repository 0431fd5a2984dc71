//! Runs the real openpi Python client (`openpi-client==0.1.2` from PyPI) against the server.
//!
//! The venv lives in the cargo target dir (`$CARGO_TARGET_TMPDIR/openpi-client-venv`) and is
//! reused across runs. Prints `SKIP: …` and passes only if python3 or its venv/pip is missing.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{cfg, TestServer};
use serve::{EchoBackend, ServerConfig};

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
fn venv_python() -> Result<PathBuf, String> {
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

/// Runs the script with a time limit; returns (success, combined output).
fn run_script(python: &Path, args: &[String], limit: Duration) -> (bool, String) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python/clients/openpi_smoke.py");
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_openpi_client_smoke() {
    let python = match tokio::task::spawn_blocking(venv_python).await.unwrap() {
        Ok(p) => p,
        Err(why) => {
            println!("SKIP: real openpi client test: {why}");
            return;
        }
    };
    let cfg = ServerConfig {
        api_key: Some("k3y".into()),
        ..cfg()
    };
    let srv = TestServer::start(cfg, Arc::new(EchoBackend::new(10, 7, 8))).await;
    let args = vec![
        "127.0.0.1".to_string(),
        srv.addr.port().to_string(),
        "--api-key".into(),
        "k3y".into(),
        "--steps".into(),
        "3".into(),
    ];
    let (ok, out) =
        tokio::task::spawn_blocking(move || run_script(&python, &args, Duration::from_secs(90)))
            .await
            .unwrap();
    println!("{out}");
    assert!(ok, "openpi_smoke.py failed:\n{out}");
    assert!(out.contains("\"action_chunk_size\": 10"), "metadata: {out}");
    for step in 0..3 {
        // actions[0, 0] = state (0.1 * step) + t (0) + 0.001 * len(prompt) (31).
        let line = format!(
            "STEP {step} shape=(10, 7) dtype=float32 first={:.4} server_timing=infer_ms{}",
            0.1 * step as f64 + 0.031,
            if step == 0 { "" } else { ",prev_total_ms" }
        );
        assert!(out.contains(&line), "missing `{line}` in:\n{out}");
    }
    assert!(
        out.contains("ERROR_REPORTED") && out.contains("observation/state"),
        "{out}"
    );
    assert!(out.contains("SMOKE OK"), "{out}");
    srv.stop().await;
}
