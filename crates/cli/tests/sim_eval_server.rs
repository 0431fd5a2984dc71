//! `dualcot sim eval --server ws://...` against `dualcot serve` reproduces the in-process
//! `sim eval --policy DIR` on the same checkpoint and seed exactly: the same success rates and
//! episode lengths, and a bit-identical trace of every query (step, proprio, returned chunk).
//! A server seeded differently gives a different trace, so the comparison can fail. And the
//! batched forward the server runs for concurrent clients keeps samples independent.

mod common;

use common::{dualcot, tmp};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const EVAL: &[&str] = &[
    "sim",
    "eval",
    "--suite",
    "goal",
    "--episodes",
    "2",
    "--max-steps",
    "24",
    "--json",
];

/// One tiny trained checkpoint shared by the tests of this file.
fn checkpoint() -> PathBuf {
    static CKPT: OnceLock<PathBuf> = OnceLock::new();
    CKPT.get_or_init(train_checkpoint).clone()
}

fn train_checkpoint() -> PathBuf {
    common::train_tiny_checkpoint("eval-server")
}

struct Served(Child, u16);

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(checkpoint: &Path, seed: u64) -> Served {
    let port = common::free_port();
    let child = dualcot()
        .args(["serve", "--checkpoint"])
        .arg(checkpoint)
        .args(["--port", &port.to_string(), "--seed", &seed.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let served = Served(child, port);
    let deadline = Instant::now() + Duration::from_secs(60);
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "server did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    served
}

/// Runs one evaluation; returns (last stdout line = summary JSON, trace text, report.json).
fn eval(policy_args: &[String], name: &str) -> (String, String, serde_json::Value) {
    let trace = tmp(&format!("eval-server-{name}.jsonl"));
    let out = tmp(&format!("eval-server-{name}"));
    let run = dualcot()
        .args(EVAL)
        .args(policy_args)
        .args(["--seed", "5", "--trace"])
        .arg(&trace)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout).to_string();
    assert!(
        run.status.success(),
        "{name}: {stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let summary = stdout.lines().last().unwrap_or("").to_owned();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    (summary, std::fs::read_to_string(&trace).unwrap(), report)
}

#[test]
fn served_evaluation_matches_in_process_exactly() {
    let ckpt = checkpoint();
    let (sum_local, trace_local, report_local) = eval(
        &["--policy".into(), ckpt.display().to_string()],
        "in-process",
    );

    let served = serve(&ckpt, 5);
    let url = format!("ws://127.0.0.1:{}", served.1);
    let (sum_remote, trace_remote, report_remote) = eval(&["--server".into(), url], "served");
    drop(served);

    // 7 goal tasks x 2 episodes, each with at least one query
    let resets = trace_local
        .lines()
        .filter(|l| {
            let line: serde_json::Value = serde_json::from_str(l).unwrap();
            line.get("reset").is_some()
        })
        .count();
    let queries = trace_local
        .lines()
        .filter(|l| l.contains("\"actions\""))
        .count();
    assert_eq!(resets, 14, "{trace_local}");
    assert!(queries >= 14, "{queries} queries");
    assert!(sum_local.starts_with("{\"overall\""), "{sum_local}");
    assert_eq!(sum_remote, sum_local);
    assert_eq!(report_remote["episodes"], report_local["episodes"]);
    if trace_remote != trace_local {
        let (i, (a, b)) = trace_local
            .lines()
            .zip(trace_remote.lines())
            .enumerate()
            .find(|(_, (a, b))| a != b)
            .unwrap_or((0, ("(length differs)", "")));
        panic!("traces differ first at line {i}:\nin-process {a}\nserved     {b}");
    }

    // a differently seeded server samples other noise: the comparison above can fail
    let other = serve(&ckpt, 6);
    let url = format!("ws://127.0.0.1:{}", other.1);
    let (_, trace_other, _) = eval(&["--server".into(), url], "served-seed6");
    assert_ne!(trace_other, trace_local);
}

#[test]
fn no_server_is_a_clear_error() {
    let port = common::free_port();
    let run = dualcot()
        .args(EVAL)
        .args(["--server", &format!("ws://127.0.0.1:{port}")])
        .output()
        .unwrap();
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("connecting to the policy server ws://127.0.0.1:")
            && err.contains("cannot connect"),
        "{err}"
    );
    let both = dualcot()
        .args(EVAL)
        .args(["--server", "ws://127.0.0.1:1", "--policy", "expert"])
        .output()
        .unwrap();
    assert!(!both.status.success());
    assert!(
        String::from_utf8_lossy(&both.stderr).contains("cannot be used with"),
        "{}",
        String::from_utf8_lossy(&both.stderr)
    );
}

/// A sample's chunk in a batch does not depend on its batch-mates (padding to a longer prompt,
/// other images and state), and a batch of one is exactly `act`. Noise is drawn per batch, so
/// each comparison reseeds; the batch-mate changes the padded length, hence a float tolerance.
#[test]
fn batched_inference_keeps_samples_independent() {
    use runtime::loaded::{ActInput, LoadedPolicy};
    let dir = runtime::checkpoint::resolve(&checkpoint()).unwrap();
    let policy = LoadedPolicy::load(&dir, tch::Device::Cpu).unwrap();
    let frames = |seed: u8| -> Vec<image::RgbImage> {
        (0..2u8)
            .map(|v| {
                image::RgbImage::from_fn(64, 64, |x, y| {
                    image::Rgb([(x as u8) ^ seed, (y as u8).wrapping_add(v * 40), seed])
                })
            })
            .collect()
    };
    let (fa, fb, fc) = (frames(1), frames(90), frames(200));
    let (sa, sb, sc) = ([0.1f32; 8], [-0.3f32; 8], [0.7f32; 8]);
    let a = ActInput {
        images: &fa,
        instruction: "put the red block in the bowl",
        state: Some(&sa),
    };
    let b = ActInput {
        images: &fb,
        instruction: "stack the blue block on the green block, then put the bowl in the box",
        state: Some(&sb),
    };
    let c = ActInput {
        images: &fc,
        instruction: "open",
        state: Some(&sc),
    };
    let run = |batch: &[ActInput]| {
        tch::manual_seed(11);
        policy.act_batch(batch).unwrap()
    };
    let with_b = run(&[a, b]);
    let with_c = run(&[
        ActInput {
            images: &fa,
            instruction: "put the red block in the bowl",
            state: Some(&sa),
        },
        c,
    ]);
    assert_eq!(with_b.len(), 2);
    assert_eq!((with_b[0].len(), with_b[0][0].len()), (8, 7));
    let max_diff = with_b[0]
        .iter()
        .flatten()
        .zip(with_c[0].iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    println!("sample 0, batch-mate b vs c: max |diff| {max_diff:e}");
    assert!(
        max_diff < 1e-4,
        "sample 0 changed with its batch-mate by {max_diff}"
    );
    // the batch-mates themselves differ, so the comparison above is not vacuous
    assert_ne!(with_b[1], with_c[1]);

    tch::manual_seed(11);
    let single = policy
        .act(&fa, "put the red block in the bowl", Some(&sa))
        .unwrap();
    let one = run(&[ActInput {
        images: &fa,
        instruction: "put the red block in the bowl",
        state: Some(&sa),
    }]);
    assert_eq!(one[0], single);
}
