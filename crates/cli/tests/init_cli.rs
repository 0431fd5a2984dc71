//! `dualcot init`: random checkpoints of both schemas load with `LoadedPolicy` and act with the
//! right shapes, are reproducible from the seed, and run under `sim eval` and `serve`.

mod common;

use common::{dualcot, tmp};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;
use train::inference::LoadedPolicy;

fn init(out: &Path, schema: &str, seed: u64) {
    let o = dualcot()
        .args(["init", "--preset", "tiny", "--schema", schema, "--seed"])
        .arg(seed.to_string())
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn init_checkpoints_load_and_act_for_both_schemas() {
    for (schema, side, horizon) in [("libero", 224, 7), ("sim", 64, 8)] {
        let dir = tmp(&format!("init-{schema}"));
        init(&dir, schema, 0);
        for f in [
            "policy.safetensors",
            "policy_config.json",
            "optimizer.safetensors",
            "trainer_state.json",
            "normalization.json",
            "vlm_config.json",
            "tokenizer.json",
            "preprocessor_config.json",
        ] {
            assert!(dir.join(f).is_file(), "{schema}: {f}");
        }
        // the same directory a training output resolves to
        assert_eq!(train::checkpoint::resolve(&dir).unwrap(), dir);
        let loaded = LoadedPolicy::load(&dir, tch::Device::Cpu).unwrap();
        let images = [0u8, 90].map(|shade| {
            image::RgbImage::from_fn(side, side, |x, y| image::Rgb([x as u8, y as u8, shade]))
        });
        let chunk = loaded
            .act(&images, "put the bowl on the plate", Some(&[0.1; 8]))
            .unwrap();
        assert_eq!(chunk.len(), horizon, "{schema}: chunk length");
        assert!(chunk.iter().all(|a| a.len() == 7), "{schema}: 7-D actions");
        assert!(chunk.iter().flatten().all(|v| v.is_finite()));
        let cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("policy_config.json")).unwrap())
                .unwrap();
        assert_eq!(cfg["init"]["image_size"], serde_json::json!([side, side]));
        assert_eq!(cfg["policy"]["state_dim"], 8);
    }
}

#[test]
fn the_seed_decides_the_weights_and_bad_arguments_are_named() {
    let weights = |seed: u64, name: &str| {
        let dir = tmp(name);
        init(&dir, "sim", seed);
        std::fs::read(dir.join("policy.safetensors")).unwrap()
    };
    let a = weights(4, "init-seed-a");
    assert_eq!(a, weights(4, "init-seed-b"), "same seed, same checkpoint");
    assert_ne!(a, weights(5, "init-seed-c"), "another seed, other weights");

    let run = |args: &[&str]| {
        let o = dualcot().arg("init").args(args).output().unwrap();
        assert!(!o.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let out = tmp("init-bad");
    let out_s = out.to_str().unwrap();
    assert!(run(&["--out", out_s, "--schema", "robocasa"]).contains("robocasa"));
    assert!(run(&["--out", out_s, "--preset", "huge"]).contains("huge"));
    init(&out, "libero", 0);
    assert!(run(&["--out", out_s]).contains("not empty"));
}

#[test]
fn an_init_checkpoint_runs_under_sim_eval_and_serve() {
    let dir = tmp("init-eval");
    init(&dir, "sim", 1);
    let o = dualcot()
        .args([
            "sim",
            "eval",
            "--suite",
            "goal",
            "--episodes",
            "1",
            "--policy",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("goal") && text.contains("overall"), "{text}");
    // two episodes per task in lockstep, one batched forward pass per query
    let report = tmp("init-eval-batched");
    let o = dualcot()
        .args(["sim", "eval", "--suite", "goal", "--episodes", "2"])
        .args(["--batch", "2", "--max-steps", "12", "--policy"])
        .arg(&dir)
        .arg("--out")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("replan 8, 2 episodes per batch"), "{md}");
    assert!(md.contains("| **goal** | all | (max 12 steps) |"), "{md}");

    let (mut server, port) = common::serve(&dir);
    let mut stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    stream
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .unwrap();
    let mut reply = [0u8; 64];
    let n = stream.read(&mut reply).unwrap_or(0);
    let _ = server.kill();
    let _ = server.wait();
    let reply = String::from_utf8_lossy(&reply[..n]);
    assert!(reply.contains("200"), "healthz answered `{reply}`");
}
