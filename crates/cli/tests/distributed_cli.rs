//! `dualcot train` as the ranks of a job on PyTorch's c10d (Gloo on CPU): two ranks under the
//! project venv's torchrun (`python -m torch.distributed.run --no-python`) train exactly what
//! one process training the same global batch in the same micro-batches trains — losses,
//! weights, EMA and AdamW moments — with the optimizer whole on every rank (`optim.zero = 0`)
//! and sharded (`optim.zero = 1`); a 2-rank checkpoint resumed by 1 process, and the reverse,
//! continues the single-process loss sequence. Faults: ranks whose configs differ stop before
//! the first step; a rank killed mid-run makes the survivor exit non-zero, naming it, within
//! the configured timeout.

mod common;

use common::{free_port, losses, repo, tmp};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const TOLERANCE: f64 = 1e-5;

/// One recording shared by the tests of this file.
fn dataset() -> &'static Path {
    common::goal_demos_once("dist-demos")
}

/// The training arguments of every run here: a constant learning rate after one warm-up step
/// (so a run of 3 steps resumed to 6 follows the schedule of one of 6), an EMA, checkpoints
/// every 3 steps.
fn train_args(out: &Path, steps: u64, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = ["train", "--config", "configs/sim_tiny.toml", "--quiet"]
        .map(String::from)
        .to_vec();
    let sets = [
        format!("data.dataset={}", dataset().display()),
        format!("output.dir={}", out.display()),
        format!("optim.steps={steps}"),
        "optim.batch_size=4".into(),
        "optim.warmup_steps=1".into(),
        "optim.lr_floor=1.0".into(),
        "optim.ema_decay=0.9".into(),
        "model.aux_pretrain_steps=5".into(),
        "model.repeated_diffusion_steps=1".into(),
        "output.checkpoint_every=3".into(),
        "output.log_every=1".into(),
        "data.workers=0".into(),
    ];
    for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    args
}

fn check(out: Output, what: &str) -> Output {
    assert!(
        out.status.success(),
        "{what} exited {}:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// One process; its batches split in two micro-batches, as two ranks split them.
fn alone(out: &Path, steps: u64, extra: &[&str], resume: bool) {
    let mut args = train_args(out, steps, &[&["optim.data_parallel=2"], extra].concat());
    if resume {
        args.push("--resume".into());
    }
    check(
        common::dualcot().args(&args).output().unwrap(),
        "one process",
    );
}

/// Two ranks under torchrun.
fn under_torchrun(out: &Path, steps: u64, extra: &[&str], resume: bool) {
    let python = std::env::var("PYTHON_SYS_EXECUTABLE")
        .expect("PYTHON_SYS_EXECUTABLE: the venv's python with torch (./x sets it)");
    let port = free_port();
    let mut args = train_args(out, steps, extra);
    if resume {
        args.push("--resume".into());
    }
    let o = Command::new(python)
        .current_dir(repo())
        .args(["-m", "torch.distributed.run", "--nproc-per-node", "2"])
        .arg(format!("--master-port={port}"))
        .arg("--no-python")
        .arg(env!("CARGO_BIN_EXE_dualcot"))
        .args(&args)
        .output()
        .unwrap();
    check(o, "torchrun with 2 ranks");
}

fn checkpoint(out: &Path, step: u64) -> PathBuf {
    out.join(format!("checkpoints/step-{step:08}"))
}

/// max |Δ| over every tensor of `file` in two checkpoints, which must hold the same names.
fn max_diff(a: &Path, b: &Path, file: &str) -> f64 {
    let read = |d: &Path| models::checkpoint::read_safetensors(&d.join(file)).unwrap();
    let (x, y) = (read(a), read(b));
    let mut names: Vec<&String> = x.keys().collect();
    names.sort();
    let mut other: Vec<&String> = y.keys().collect();
    other.sort();
    assert_eq!(names, other, "{file}: the same tensors");
    names
        .iter()
        .map(|n| (&x[*n] - &y[*n]).abs().max().double_value(&[]))
        .fold(0.0, f64::max)
}

fn assert_same_run(reference: &Path, run: &Path, step: u64, what: &str) {
    let (l0, l1) = (losses(reference), losses(run));
    assert_eq!(
        l0.keys().collect::<Vec<_>>(),
        l1.keys().collect::<Vec<_>>(),
        "{what}: steps"
    );
    for (k, a) in &l0 {
        assert!(
            (a - l1[k]).abs() <= TOLERANCE,
            "{what}: step {k} loss {a} vs {}",
            l1[k]
        );
    }
    let (c0, c1) = (checkpoint(reference, step), checkpoint(run, step));
    for file in [
        "policy.safetensors",
        "train_weights.safetensors",
        "optimizer.safetensors",
    ] {
        let d = max_diff(&c0, &c1, file);
        println!("{what}: {file} max |Δ| = {d:.2e}");
        assert!(d <= TOLERANCE, "{what}: {file} differs by {d}");
    }
}

#[test]
fn two_ranks_train_what_one_process_trains() {
    let reference = tmp("dist-one");
    alone(&reference, 3, &[], false);
    for zero in ["0", "1"] {
        let run = tmp(&format!("dist-two-zero{zero}"));
        under_torchrun(&run, 3, &[&format!("optim.zero={zero}")], false);
        assert_same_run(&reference, &run, 3, &format!("2 ranks, zero = {zero}"));
        // rank 0 alone wrote the run's files
        assert_eq!(losses(&run).len(), 3, "one metrics line per step");
    }
}

#[test]
fn a_checkpoint_resumes_with_another_world_size() {
    let reference = tmp("dist-six");
    alone(&reference, 6, &[], false);
    // 2 ranks (ZeRO-1) for 3 steps, then 1 process to 6
    let a = tmp("dist-two-then-one");
    under_torchrun(&a, 3, &["optim.zero=1"], false);
    alone(&a, 6, &[], true);
    assert_same_run(&reference, &a, 6, "2 ranks, then 1 process");
    // 1 process for 3 steps, then 2 ranks (ZeRO-1) to 6
    let b = tmp("dist-one-then-two");
    alone(&b, 3, &[], false);
    under_torchrun(&b, 6, &["optim.zero=1"], true);
    assert_same_run(&reference, &b, 6, "1 process, then 2 ranks");
}

/// Two ranks started by hand (rank 0 hosts the store, as under srun), each with its own extra
/// settings.
fn spawn_ranks(out: &Path, steps: u64, extra: [&[&str]; 2]) -> Vec<std::process::Child> {
    let port = free_port().to_string();
    (0..2)
        .map(|rank| {
            common::dualcot()
                .args(train_args(out, steps, extra[rank]))
                .envs([
                    ("RANK", rank.to_string()),
                    ("WORLD_SIZE", "2".into()),
                    ("LOCAL_RANK", rank.to_string()),
                    ("LOCAL_WORLD_SIZE", "2".into()),
                    ("MASTER_ADDR", "127.0.0.1".into()),
                    ("MASTER_PORT", port.clone()),
                ])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect()
}

#[test]
fn ranks_with_different_configs_stop_before_the_first_step() {
    let out = tmp("dist-mismatch");
    let children = spawn_ranks(&out, 3, [&[], &["optim.lr_head=0.5"]]);
    let outs: Vec<Output> = children
        .into_iter()
        .map(|c| c.wait_with_output().unwrap())
        .collect();
    for (rank, o) in outs.iter().enumerate() {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "rank {rank} exited 0");
        assert!(
            err.contains("the training config of rank(s) 1 differs from rank 0's"),
            "rank {rank}: {err}"
        );
    }
    assert!(
        !out.join("metrics.jsonl").exists(),
        "no step was taken, no metrics written"
    );
}

#[test]
fn a_killed_rank_is_named_by_the_survivor_within_the_timeout() {
    let out = tmp("dist-killed");
    let timeout = ["optim.dist_timeout_s=20"];
    let mut children = spawn_ranks(&out, 100_000, [&timeout, &timeout]);
    wait_for_steps(&out, 2);
    children[1].kill().unwrap();
    let (status, _, err) = exits_within(children.remove(0), Duration::from_secs(40));
    assert!(!status.success(), "rank 0 exited 0");
    assert!(err.contains("rank 0 of 2"), "{err}");
    assert!(err.contains("rank 1 stopped responding"), "{err}");
    let _ = children[0].wait();
}

/// Waits (at most 2 minutes) until rank 0 has logged `n` steps.
fn wait_for_steps(out: &Path, n: usize) {
    let start = Instant::now();
    while losses_if_any(out) < n {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no steps were logged"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The exit of `child`, which must come within `limit`: its status, how long it took, its
/// stderr.
fn exits_within(
    mut child: std::process::Child,
    limit: Duration,
) -> (std::process::ExitStatus, Duration, String) {
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < limit,
            "rank 0 still running {limit:?} after the other rank went"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let took = start.elapsed();
    let err = child.wait_with_output().unwrap().stderr;
    (status, took, String::from_utf8_lossy(&err).into_owned())
}

fn losses_if_any(out: &Path) -> usize {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn bench_train_times_ranks_next_to_one_process() {
    let python =
        std::env::var("PYTHON_SYS_EXECUTABLE").expect("PYTHON_SYS_EXECUTABLE (./x sets it)");
    let out = common::dualcot()
        .args([
            "bench", "train", "--nproc", "1,2", "--steps", "2", "--warmup", "1",
        ])
        .args(["--batch-size", "4", "--rounds", "1", "--json", "--dataset"])
        .arg(dataset())
        .env("DUALCOT_PYTHON", python)
        .output()
        .unwrap();
    let out = check(out, "bench train --nproc 1,2");
    let text = String::from_utf8_lossy(&out.stdout);
    let last: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let rows = last["rows"].as_array().unwrap();
    let layouts: Vec<(u64, u64, u64)> = rows
        .iter()
        .map(|r| {
            (
                r["ranks"].as_u64().unwrap(),
                r["data_parallel"].as_u64().unwrap(),
                r["threads_per_process"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(layouts, [(1, 1, 1), (2, 1, 1), (0, 2, 1), (0, 1, 2)]);
    assert!(rows
        .iter()
        .all(|r| r["samples_per_s"].as_f64().unwrap() > 0.0));
}

/// The pids of `parent`'s child processes (from /proc).
fn children_of(parent: u32) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|e| {
            let pid: u32 = e.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
            // "pid (comm) state ppid ...": the comm may hold spaces, so split after its ')'
            let ppid: u32 = stat
                .rsplit_once(')')?
                .1
                .split_whitespace()
                .nth(1)?
                .parse()
                .ok()?;
            (ppid == parent).then_some(pid)
        })
        .collect()
}

#[test]
fn torchrun_restarts_a_killed_job_from_its_newest_checkpoint() {
    let steps = 300;
    let every = ["output.checkpoint_every=50"];
    let reference = tmp("dist-elastic-reference");
    alone(&reference, steps, &every, false);
    let run = tmp("dist-elastic");
    let python =
        std::env::var("PYTHON_SYS_EXECUTABLE").expect("PYTHON_SYS_EXECUTABLE (./x sets it)");
    let mut args = train_args(&run, steps, &every);
    args.push("--resume".into());
    let torchrun = Command::new(python)
        .current_dir(repo())
        .args([
            "-m",
            "torch.distributed.run",
            "--nproc-per-node",
            "2",
            "--max-restarts",
            "1",
        ])
        .args(["--monitor-interval", "0.2"])
        .arg(format!("--master-port={}", free_port()))
        .arg("--no-python")
        .arg(env!("CARGO_BIN_EXE_dualcot"))
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // once the first checkpoint is written and a few steps after it, kill one rank
    let start = Instant::now();
    while losses_if_any(&run) < 60 {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the job made no progress"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let ranks = children_of(torchrun.id());
    assert_eq!(ranks.len(), 2, "torchrun's two ranks: {ranks:?}");
    let killed = Command::new("kill")
        .args(["-9", &ranks[1].to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let out = torchrun.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the restarted job failed: {err}");
    // the restart continued from a checkpoint: its steps were logged twice, the last values
    // equal the uninterrupted run's
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(
        text.lines().count() > steps as usize,
        "no step was retaken after the restart"
    );
    assert_same_run(
        &reference,
        &run,
        steps,
        "a 2-rank job restarted by torchrun",
    );
}

#[test]
fn a_stopped_rank_times_the_others_out_naming_it() {
    let out = tmp("dist-stopped");
    let timeout = ["optim.dist_timeout_s=5"];
    let mut children = spawn_ranks(&out, 100_000, [&timeout, &timeout]);
    wait_for_steps(&out, 2);
    // a hang, not an exit: the process stays, its sockets stay open
    let pid = children[1].id().to_string();
    assert!(Command::new("kill")
        .args(["-STOP", &pid])
        .status()
        .unwrap()
        .success());
    let (status, waited, err) = exits_within(children.remove(0), Duration::from_secs(30));
    let _ = children[0].kill();
    let _ = children[0].wait();
    assert!(!status.success(), "rank 0 exited 0");
    assert!(err.contains("rank 1 stopped responding"), "{err}");
    println!("rank 0 stopped {waited:?} after rank 1 hung: {err}");
}
