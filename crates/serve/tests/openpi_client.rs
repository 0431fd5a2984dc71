//! Runs the real openpi Python client (`openpi-client==0.1.2` from PyPI) against the server.
//!
//! The venv lives in the cargo target dir (`$CARGO_TARGET_TMPDIR/openpi-client-venv`) and is
//! reused across runs. Only if python3 or its venv/pip is missing it prints `SKIP: …` and passes,
//! or fails under `DUALCOT_REQUIRE_ALL` (`testkit`).

mod common;
#[path = "openpi_venv.rs"]
mod openpi_venv;

use std::sync::Arc;
use std::time::Duration;

use common::{cfg, TestServer};
use openpi_venv::{run_script, venv_python};
use serve::{EchoBackend, ServerConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_openpi_client_smoke() {
    let Some(python) = testkit::require(tokio::task::spawn_blocking(venv_python).await.unwrap())
    else {
        return;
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
