//! `dualcot serve` on a freshly trained tiny checkpoint, driven by the real `openpi-client`
//! (own venv, numpy<2): metadata, several requests, (H, 7) float32 chunks, timing fields.

mod common;
#[path = "../../serve/tests/openpi_venv.rs"]
mod openpi_venv;

use common::{dualcot, tmp};
use std::time::Duration;

#[test]
fn served_checkpoint_answers_the_real_openpi_client() {
    let python = match openpi_venv::venv_python() {
        Ok(p) => p,
        Err(why) => {
            println!("SKIP: {why}");
            return;
        }
    };
    let demos = tmp("serve-ckpt-demos");
    let out = tmp("serve-ckpt-run");
    common::record_goal_demos(&demos);
    let trained = dualcot()
        .args(["train", "--config", "configs/sim_tiny.toml", "--quiet"])
        .args(["--set", &format!("data.dataset={}", demos.display())])
        .args(["--set", &format!("output.dir={}", out.display())])
        .args([
            "--set",
            "optim.steps=2",
            "--set",
            "optim.batch_size=2",
            "--set",
            "model.aux_pretrain_steps=2",
        ])
        .output()
        .unwrap();
    assert!(
        trained.status.success(),
        "{}",
        String::from_utf8_lossy(&trained.stderr)
    );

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
