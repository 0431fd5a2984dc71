//! `dualcot sim eval --server ws://...` against `dualcot serve` reproduces the in-process
//! `sim eval --policy DIR` on the same checkpoint and seed exactly: the same success rates and
//! episode lengths, and a bit-identical trace of every query (step, proprio, returned chunk).
//! A server seeded differently gives a different trace, so the comparison can fail. A client's
//! chunks do not depend on what other clients of the same server send, and the batched forward
//! the server runs for concurrent clients keeps samples independent.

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
    // one episode at a time, as a server client runs them
    "--batch",
    "1",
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

/// One openpi request in the tiny checkpoint's layout: two 64×64 cameras of a `shade`
/// pattern, the state, the instruction.
fn request(shade: u8, state: f32, prompt: &str) -> serve::Value {
    use serve::{NdArray, Value};
    let image = |k: u8| {
        let rgb = (0..64 * 64 * 3u32)
            .map(|i| (i as u8).wrapping_mul(shade).wrapping_add(k))
            .collect();
        Value::NdArray(NdArray::from_u8(vec![64, 64, 3], rgb).unwrap())
    };
    Value::map([
        ("observation/image", image(0)),
        ("observation/wrist_image", image(90)),
        (
            "observation/state",
            Value::NdArray(NdArray::from_f32(vec![8], &[state; 8]).unwrap()),
        ),
        ("prompt", Value::Str(prompt.into())),
    ])
}

fn client(served: &Served) -> serve::Client {
    let url = format!("ws://127.0.0.1:{}", served.1);
    serve::Client::connect(&url, None, Duration::from_secs(120)).unwrap()
}

/// The chunk a client gets for `request`.
fn chunk(client: &mut serve::Client, request: &serve::Value) -> Vec<f32> {
    let reply = client.infer(request).unwrap();
    client.actions(&reply).unwrap().actions
}

/// A seeded server samples each connection's noise from a generator of its own: client A's
/// chunks for r1, r2 are the same, bit for bit, whether A is alone or client B's requests come
/// before and between A's, and about the same when B's requests are batched with A's.
#[test]
fn a_clients_chunks_do_not_depend_on_other_clients() {
    let ckpt = checkpoint();
    let r1 = request(3, 0.1, "put the red block in the bowl");
    let r2 = request(7, -0.2, "put the red block in the bowl");
    let (q1, q2) = (
        request(11, 0.5, "open"),
        request(13, 0.3, "open the drawer"),
    );

    let alone = serve(&ckpt, 3);
    let mut a = client(&alone);
    let (a1, a2) = (chunk(&mut a, &r1), chunk(&mut a, &r2));
    drop(a);
    drop(alone);

    let shared = serve(&ckpt, 3);
    let mut b = client(&shared);
    let b1 = chunk(&mut b, &q1);
    let mut a = client(&shared);
    let first = chunk(&mut a, &r1);
    let b2 = chunk(&mut b, &q2);
    // B's third request is A's first: it gets its generator's third draw, not A's first
    let b3 = chunk(&mut b, &r1);
    let second = chunk(&mut a, &r2);
    assert_eq!(first, a1, "A's first chunk moved with B's requests");
    assert_eq!(second, a2, "A's second chunk moved with B's requests");
    assert_ne!(
        b3, a1,
        "the noise does not reach the chunk: the comparison is vacuous"
    );
    assert_ne!(b1, b2);
    drop((a, b));
    drop(shared);

    // A and B at the same time, so their requests may share a batch: the same noise for A,
    // and only the batch's padding can move the last bits
    let together = serve(&ckpt, 3);
    let (mut a, mut b) = (client(&together), client(&together));
    let max_diff = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max)
    };
    for (mine, want, theirs) in [(&r1, &a1, &q1), (&r2, &a2, &q2)] {
        let (got, _) = std::thread::scope(|s| {
            let other = s.spawn(|| chunk(&mut b, theirs));
            (chunk(&mut a, mine), other.join().unwrap())
        });
        let d = max_diff(&got, want);
        println!("A next to B: max |diff| {d:e}");
        assert!(d < 1e-4, "A's chunk moved by {d} next to B's request");
    }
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
/// other images and state), and a batch of one is exactly `act`. Each run draws its rows' noise
/// from a generator of the same seed, row after row; the batch-mate changes the padded length,
/// hence a float tolerance.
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
    let run = |batch: &[ActInput]| policy.act_batch(batch, &mut policy::Rng::new(11)).unwrap();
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

    let single = policy
        .act(
            &fa,
            "put the red block in the bowl",
            Some(&sa),
            &mut policy::Rng::new(11),
        )
        .unwrap();
    let one = run(&[ActInput {
        images: &fa,
        instruction: "put the red block in the bowl",
        state: Some(&sa),
    }]);
    assert_eq!(one[0], single);
}
