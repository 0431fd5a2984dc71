//! `dualcot train` as a process: a run killed with SIGKILL and resumed repeats the losses of an
//! uninterrupted run after the last checkpoint, and leaves no corrupt checkpoint behind. The run
//! keeps an EMA of its weights, so a resume that continued from the averaged weights
//! (`policy.safetensors`) instead of the raw ones (`train_weights.safetensors`) would show, and
//! draws frames by task repeats, so the resumed epochs are those of the weighted pool, and
//! splits each batch over two data-parallel replicas. A resume on a dataset whose stats changed
//! keeps the scaling the weights were trained with.

mod common;

use common::{losses, repo, tmp};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Five of the `goal` suite's seven tasks, left out by `data.task_repeats`: the two left make an
/// epoch of ~120 samples, so the 40 steps of 4 cross epoch boundaries of the weighted pool.
const LEFT_OUT: [&str; 5] = [
    "put the red block in the bowl",
    "put the red block on the plate",
    "stack the red block on the blue block",
    "put the bowl on the plate",
    "put the green block in the bowl",
];

fn train_cmd(dataset: &Path, out: &Path, resume: bool) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dualcot"));
    cmd.current_dir(repo())
        .args(["train", "--config", "configs/sim_tiny.toml", "--quiet"]);
    for set in [
        format!("data.dataset={}", dataset.display()),
        format!("output.dir={}", out.display()),
        "optim.steps=40".into(),
        "optim.batch_size=4".into(),
        "optim.warmup_steps=2".into(),
        "model.aux_pretrain_steps=20".into(),
        "model.repeated_diffusion_steps=1".into(),
        "output.checkpoint_every=4".into(),
        "output.log_every=1".into(),
        "output.keep=2".into(),
        "optim.ema_decay=0.9".into(),
        // two copies of the policy on two threads: a resume re-makes them from the restored
        // weights (the in-process resume test in crates/train covers one copy)
        "optim.data_parallel=2".into(),
    ]
    .into_iter()
    .chain(LEFT_OUT.iter().map(|t| format!("data.task_repeats.{t}=0")))
    {
        cmd.args(["--set", &set]);
    }
    if resume {
        cmd.arg("--resume");
    }
    cmd
}

#[test]
fn killed_and_resumed_run_matches_the_uninterrupted_one() {
    let dataset = tmp("train-cli-demos");
    common::record_goal_demos(&dataset);

    let straight = tmp("train-cli-straight");
    let out = train_cmd(&dataset, &straight, false).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reference = losses(&straight);
    assert_eq!(reference.len(), 40);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let epoch: usize = stdout
        .lines()
        .find_map(|l| l.strip_prefix("task repeats: 5 task(s) reweighted, an epoch draws "))
        .and_then(|rest| rest.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("no task repeats line in:\n{stdout}"));
    assert!(epoch < 40 * 4, "an epoch of {epoch} samples is not crossed");

    let killed = tmp("train-cli-killed");
    let mut child = train_cmd(&dataset, &killed, false)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    while !killed
        .join("checkpoints/step-00000004/trainer_state.json")
        .is_file()
    {
        assert!(Instant::now() < deadline, "no checkpoint appeared");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    let _ = child.wait();
    let logged_before_kill = losses(&killed).len();

    let out = train_cmd(&dataset, &killed, true).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let resumed_at: u64 = stdout
        .lines()
        .find_map(|l| l.split(" at step ").nth(1))
        .and_then(|s| s.trim().parse().ok())
        .expect("resume message");
    println!("killed after {logged_before_kill} logged steps, resumed at step {resumed_at}");
    assert!(
        !stdout.contains("resume: keeping"),
        "the same dataset's stats read as another scaling:\n{stdout}"
    );
    let after = losses(&killed);
    assert_eq!(after.len(), 40, "every step logged after the resume");
    assert!(
        resumed_at < 40 && logged_before_kill < 40,
        "the kill must interrupt the run"
    );
    for step in resumed_at..40 {
        assert_eq!(
            after[&step], reference[&step],
            "step {step}: resumed loss differs from the uninterrupted run"
        );
    }
    // every checkpoint left is complete; no temporary directory survives
    for entry in std::fs::read_dir(killed.join("checkpoints")).unwrap() {
        let path = entry.unwrap().path();
        assert!(
            !path.to_string_lossy().ends_with(".tmp"),
            "leftover {}",
            path.display()
        );
        for f in [
            "policy.safetensors",
            "train_weights.safetensors",
            "optimizer.safetensors",
            "normalization.json",
            "trainer_state.json",
        ] {
            assert!(path.join(f).is_file(), "{} lacks {f}", path.display());
        }
    }

    // resumed on a dataset whose stats give another scaling (the same frames): the trained
    // weights keep theirs, so the two more steps equal those resumed on the dataset itself
    let shifted = tmp("train-cli-shifted-stats");
    copy_dir(&dataset, &shifted);
    shift_action_stats(&shifted.join("meta/stats.json"), 0.5);
    let trained_scaling = std::fs::read_to_string(straight.join("normalization.json")).unwrap();
    let same = tmp("train-cli-straight-copy");
    copy_dir(&straight, &same);
    let mut stdouts = Vec::new();
    for (data, out_dir) in [(&shifted, &straight), (&dataset, &same)] {
        let mut more = train_cmd(data, out_dir, true);
        more.args(["--set", "optim.steps=42"]);
        let out = more.output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        stdouts.push(String::from_utf8_lossy(&out.stdout).into_owned());
    }
    assert!(
        stdouts[0].contains("resume: keeping") && stdouts[0].contains("normalisation of action"),
        "no note that the checkpoint's scaling is kept:\n{}",
        stdouts[0]
    );
    // `same` began as a copy of `straight`: every logged loss, the two new steps included
    let kept = losses(&straight);
    assert_eq!(kept.len(), 42);
    assert_eq!(
        kept,
        losses(&same),
        "the resume on new stats trained on another scaling"
    );
    assert_eq!(
        std::fs::read_to_string(straight.join("normalization.json")).unwrap(),
        trained_scaling,
        "the run's normalization.json changed on resume"
    );
    assert_eq!(
        std::fs::read_to_string(straight.join("checkpoints/step-00000042/normalization.json"))
            .unwrap(),
        trained_scaling,
        "the resumed checkpoint carries another scaling than its weights were trained on"
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// Adds `by` to the action's location statistics in a LeRobot `meta/stats.json` (any
/// normalisation mode then maps actions differently).
fn shift_action_stats(path: &Path, by: f64) {
    let mut stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    for key in ["min", "max", "mean", "q01", "q99"] {
        if let Some(values) = stats["action"][key].as_array_mut() {
            for v in values {
                *v = serde_json::json!(v.as_f64().unwrap() + by);
            }
        }
    }
    std::fs::write(path, serde_json::to_string(&stats).unwrap()).unwrap();
}

#[test]
fn bad_config_keys_and_overrides_are_named() {
    let out = Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .current_dir(repo())
        .args([
            "train",
            "--config",
            "configs/sim_tiny.toml",
            "--set",
            "optim.learning_rate=1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("learning_rate"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .current_dir(repo())
        .args(["train", "--config", "configs/does-not-exist.toml"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("does-not-exist.toml"));
    let out = Command::new(env!("CARGO_BIN_EXE_dualcot"))
        .current_dir(repo())
        .args(["train", "--config", "configs/sim_tiny.toml"])
        .args(["--set", "optim.ema_decay=1.5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("optim.ema_decay must be in (0, 1), got 1.5"),
        "{err}"
    );
}

#[test]
fn a_minutes_budget_plans_the_total_so_the_decay_ends_at_the_floor_and_a_resume_keeps_it() {
    let dataset = tmp("train-cli-budget-demos");
    common::record_goal_demos(&dataset);
    let out_dir = tmp("train-cli-budget");
    let budget = |resume: bool| {
        let mut cmd = train_cmd(&dataset, &out_dir, resume);
        // far more steps than 15 s allow: the budget, not optim.steps, ends the run
        for set in [
            "optim.minutes=0.25",
            "optim.steps=100000",
            "output.checkpoint_every=50",
        ] {
            cmd.args(["--set", set]);
        }
        let out = cmd.output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        stdout
    };
    let stdout = budget(false);
    let first_plan: u64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("optim.minutes = 0.25: "))
        .and_then(|rest| rest.split(", so ").nth(1)?.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("no budget line in:\n{stdout}"));
    assert!(
        first_plan < 100_000,
        "the first plan took all {first_plan} steps"
    );
    let records: Vec<serde_json::Value> = std::fs::read_to_string(out_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // later plans may move the total; the run ends at the last one
    let total = records.len() as u64;
    assert!((30..100_000).contains(&total), "{total} steps");
    let last = records.last().unwrap();
    assert_eq!(
        last["step"].as_u64(),
        Some(total - 1),
        "one record per step"
    );
    assert_eq!(last["total_steps"].as_u64(), Some(total));
    assert_eq!(
        records[0]["total_steps"].as_u64(),
        Some(100_000),
        "before the first plan"
    );
    // the last step's learning rate is the schedule's with the fixed total: the cosine ended
    let schedule = train::schedule::Schedule {
        warmup_steps: 2,
        total_steps: total,
        floor: 0.1,
    };
    let factor = last["lr_factor"].as_f64().unwrap();
    assert!(
        (factor - schedule.factor(total - 1)).abs() < 1e-12,
        "last lr factor {factor}, schedule {}",
        schedule.factor(total - 1)
    );
    let ckpt = train::checkpoint::Checkpointer::new(&out_dir, 2);
    let newest = ckpt.list().unwrap().pop().unwrap();
    assert_eq!(newest.0, total);
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(newest.1.join(runtime::layout::TRAINER_STATE)).unwrap(),
    )
    .unwrap();
    assert_eq!(state["extra"]["budget_total_steps"].as_u64(), Some(total));

    // resumed with a fresh 15 s: the saved total holds, so there is nothing left to train
    let stdout = budget(true);
    assert!(
        stdout.contains(&format!("at step {total}")) && !stdout.contains("optim.minutes = "),
        "{stdout}"
    );
    let after = std::fs::read_to_string(out_dir.join("metrics.jsonl")).unwrap();
    assert_eq!(
        after.lines().count() as u64,
        total,
        "the resume trained more"
    );
    assert_eq!(ckpt.list().unwrap().pop().unwrap().0, total);
}
