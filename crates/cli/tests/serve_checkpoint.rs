//! `dualcot serve` on a freshly trained tiny checkpoint, driven by the real `openpi-client`
//! (own venv, numpy<2): metadata, several requests, (H, 7) float32 chunks, timing fields.

mod common;
#[path = "../../serve/tests/openpi_venv.rs"]
mod openpi_venv;

use std::time::Duration;

#[test]
fn served_checkpoint_answers_the_real_openpi_client() {
    let Some(python) = testkit::require(openpi_venv::venv_python()) else {
        return;
    };
    let out = common::train_tiny_checkpoint("serve-ckpt");

    let (mut server, port) = common::serve(&out);
    let (ok, text) = openpi_venv::run_script(
        &python,
        &[
            "127.0.0.1".into(),
            port.to_string(),
            "--steps".into(),
            "4".into(),
        ],
        Duration::from_secs(120),
    );
    let _ = server.kill();
    let _ = server.wait();
    println!("{text}");
    assert!(ok, "openpi_smoke.py failed:\n{text}");
    assert!(
        text.contains("\"action_chunk_size\": 8"),
        "metadata: {text}"
    );
    for step in 0..4 {
        let prefix = format!("STEP {step} shape=(8, 7) dtype=float32");
        assert!(
            text.lines()
                .any(|l| l.starts_with(&prefix) && l.contains("server_timing=infer_ms")),
            "missing `{prefix}`:\n{text}"
        );
    }
    assert!(text.contains("SMOKE OK"), "{text}");
}
