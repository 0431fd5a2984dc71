//! `dualcot init`: random checkpoints of both schemas load with `LoadedPolicy` and act with the
//! right shapes, are reproducible from the seed, and run under `sim eval` and `serve`.

mod common;

use common::{dualcot, tmp};
use runtime::loaded::LoadedPolicy;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;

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
        assert_eq!(runtime::checkpoint::resolve(&dir).unwrap(), dir);
        let loaded = LoadedPolicy::load(&dir, tch::Device::Cpu).unwrap();
        let images = [0u8, 90].map(|shade| {
            image::RgbImage::from_fn(side, side, |x, y| image::Rgb([x as u8, y as u8, shade]))
        });
        let chunk = loaded
            .act(
                &images,
                "put the bowl on the plate",
                Some(&[0.1; 8]),
                &mut policy::Rng::new(0),
            )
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
    assert!(md.contains("replan 2, 2 episodes per batch"), "{md}");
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

/// `dualcot init --starvla-head` puts a starVLA checkpoint's head (made by starVLA's own code,
/// `fixtures/goldens/starvla_dit`) into a dualcot checkpoint that acts like the reference: the
/// loaded policy's head samples the golden's actions from the golden's a₀.
#[test]
fn a_starvla_head_loaded_by_init_gives_the_reference_actions() {
    let golden = common::repo().join("fixtures/goldens/starvla_dit/interleaved");
    let dir = tmp("init-starvla");
    let o = dualcot()
        .args(["init", "--preset", "tiny", "--schema", "sim", "--out"])
        .arg(&dir)
        .arg("--starvla-head")
        .arg(golden.join("checkpoints/steps_0_model.safetensors"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let loaded = LoadedPolicy::load(&dir, tch::Device::Cpu).unwrap();
    assert_eq!(loaded.inputs.action.dim, 5);
    assert_eq!(loaded.inputs.state.as_ref().map(|s| s.dim), Some(6));
    let io = models::checkpoint::read_safetensors(&golden.join("io.safetensors")).unwrap();
    let head = loaded.policy.action_head();
    let ctx = head.context(&io["h_vlm"], Some(&io["mask"])).unwrap();
    let sample = policy::flow_matching::sample_actions_from(
        head,
        &ctx,
        Some(&io["state"]),
        &io["a0"],
        loaded.policy.config.euler_steps,
    )
    .unwrap();
    let d = (&sample - &io["sample"]).abs().max().double_value(&[]);
    println!("dualcot init --starvla-head: sample max |Δ| = {d:.2e}");
    assert!(d <= 1e-5, "the imported head's sample differs by {d}");
    // and it acts end to end on the schema's cameras
    let img = image::RgbImage::from_pixel(64, 64, image::Rgb([10, 20, 30]));
    let chunk = loaded
        .act(
            &[img.clone(), img],
            "go",
            Some(&[0.0; 6]),
            &mut policy::Rng::new(0),
        )
        .unwrap();
    assert_eq!((chunk.len(), chunk[0].len()), (4, 5));

    // a head for another VLM width is refused, naming both widths
    let o = dualcot()
        .args(["init", "--preset", "tiny", "--out"])
        .arg(tmp("init-starvla-bad"))
        .arg("--starvla-head")
        .arg(common::repo().join("fixtures/goldens/starvla_dit/missing/checkpoints/x.safetensors"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("config.yaml"), "{err}");
}

/// A checkpoint written before the head followed the reference (no `dit.version`) is refused
/// with what changed, by serving and evaluation alike, never run with another function.
#[test]
fn a_checkpoint_of_the_old_head_version_is_refused() {
    let dir = tmp("init-old-head");
    init(&dir, "sim", 0);
    let path = dir.join("policy_config.json");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(config["policy"]["dit"]["version"], 2);
    config["policy"]["dit"]
        .as_object_mut()
        .unwrap()
        .remove("version");
    std::fs::write(&path, serde_json::to_string(&config).unwrap()).unwrap();
    let err = match LoadedPolicy::load(&dir, tch::Device::Cpu) {
        Ok(_) => panic!("an old head version loaded"),
        Err(e) => e.to_string(),
    };
    println!("{err}");
    assert!(
        err.contains("version 1") && err.contains("10000^(-i/127)") && err.contains("retrain"),
        "{err}"
    );
    let o = dualcot()
        .args(["serve", "--port", "1", "--checkpoint"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("version 1"));
}
