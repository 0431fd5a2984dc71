//! `dualcot train` into a directory that already holds a run: refused without a flag, before
//! anything is written; `--overwrite` removes that run's files (and nothing else) for a clean
//! run; `--resume` refuses a config change a resume cannot make, naming the key, and continues
//! when only `optim.steps` grew. Under torchrun, rank 0 clears the directory while rank 1 waits.

mod common;

use common::{dualcot, repo, tmp};
use std::path::Path;
use std::process::{Command, Output};

/// One recording shared by the tests of this file.
fn dataset() -> &'static Path {
    common::goal_demos_once("run-dir-demos")
}

/// The arguments of a tiny run of `steps` steps into `out`, a checkpoint every 2 steps.
fn train_args(out: &Path, steps: u64, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = ["train", "--config", "configs/sim_tiny.toml", "--quiet"]
        .map(String::from)
        .to_vec();
    let sets = [
        format!("data.dataset={}", dataset().display()),
        format!("output.dir={}", out.display()),
        format!("optim.steps={steps}"),
        "optim.batch_size=2".into(),
        "model.aux_pretrain_steps=2".into(),
        "model.repeated_diffusion_steps=1".into(),
        "output.checkpoint_every=2".into(),
        "output.log_every=1".into(),
        "data.workers=0".into(),
    ];
    for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    args
}

fn train(out: &Path, steps: u64, sets: &[&str], flags: &[&str]) -> Output {
    dualcot()
        .args(train_args(out, steps, sets))
        .args(flags)
        .output()
        .unwrap()
}

fn ok(o: Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn failed(o: Output, what: &str) -> String {
    assert!(
        !o.status.success(),
        "{what} succeeded:\n{}",
        String::from_utf8_lossy(&o.stdout)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The `step` of every record of the run's metrics.jsonl, in order.
fn logged_steps(out: &Path) -> Vec<u64> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect()
}

/// The names in `out/checkpoints`, sorted.
fn checkpoints(out: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn a_run_directory_is_refused_overwritten_or_resumed_but_never_mixed() {
    let out = tmp("run-dir");
    // a user's file in the directory before any run: a new run trains beside it
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "my notes").unwrap();
    ok(train(&out, 4, &[], &[]), "the first run");
    assert_eq!(logged_steps(&out), (0..4).collect::<Vec<_>>());
    let metrics = std::fs::read(out.join("metrics.jsonl")).unwrap();
    let state = std::fs::read(out.join("checkpoints/step-00000004/trainer_state.json")).unwrap();
    let first_checkpoints = checkpoints(&out);
    let unchanged = |what: &str| {
        assert_eq!(
            std::fs::read(out.join("metrics.jsonl")).unwrap(),
            metrics,
            "{what}: metrics.jsonl changed"
        );
        assert_eq!(checkpoints(&out), first_checkpoints, "{what}: checkpoints");
        assert_eq!(
            std::fs::read(out.join("checkpoints/step-00000004/trainer_state.json")).unwrap(),
            state,
            "{what}: the checkpoint changed"
        );
    };

    // a second run without a flag: refused, naming the directory and both ways on
    let err = failed(train(&out, 4, &[], &[]), "a second run without a flag");
    assert!(
        err.contains(&out.display().to_string())
            && err.contains("--resume")
            && err.contains("--overwrite"),
        "{err}"
    );
    unchanged("the refused run");

    // a resume that changes what a step does: refused by name, nothing written
    let err = failed(
        train(&out, 4, &["optim.lr_head=0.5"], &["--resume"]),
        "a resume with another optim.lr_head",
    );
    assert!(err.contains("optim.lr_head = 0.001 → 0.5"), "{err}");
    assert!(
        !err.contains("optim.steps = "),
        "an unchanged key named: {err}"
    );
    unchanged("the refused resume");

    // a resume that only trains longer continues the run, and says what changed
    let stdout = ok(
        train(&out, 6, &[], &["--resume"]),
        "a resume with optim.steps raised",
    );
    assert!(stdout.contains("resume: optim.steps = 4 → 6"), "{stdout}");
    assert!(stdout.contains("at step 4"), "{stdout}");
    assert_eq!(logged_steps(&out), (0..6).collect::<Vec<_>>());
    assert!(out.join("checkpoints/step-00000006").is_dir());

    // --resume and --overwrite together make no sense
    let err = failed(
        train(&out, 4, &[], &["--resume", "--overwrite"]),
        "--resume with --overwrite",
    );
    assert!(err.contains("--overwrite"), "{err}");

    // --overwrite: a clean run of 4 steps, the user's file untouched
    let stdout = ok(train(&out, 4, &[], &["--overwrite"]), "--overwrite");
    assert!(
        stdout.contains("over the earlier one: removed its"),
        "{stdout}"
    );
    assert_eq!(
        logged_steps(&out),
        (0..4).collect::<Vec<_>>(),
        "the earlier run's records survived"
    );
    assert_eq!(
        checkpoints(&out),
        first_checkpoints,
        "the earlier run's step-6 survived"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "my notes"
    );
}

#[test]
fn a_resume_into_an_empty_directory_starts_and_one_without_a_checkpoint_is_refused() {
    let out = tmp("run-dir-fresh-resume");
    ok(train(&out, 2, &[], &["--resume"]), "--resume with no run");
    assert_eq!(logged_steps(&out), [0, 1]);
    // the files of a run that never reached a checkpoint cannot be continued
    std::fs::remove_dir_all(out.join("checkpoints")).unwrap();
    let err = failed(
        train(&out, 2, &[], &["--resume"]),
        "--resume without checkpoint",
    );
    assert!(
        err.contains("no finished checkpoint") && err.contains("--overwrite"),
        "{err}"
    );
}

#[test]
fn under_torchrun_rank_0_clears_the_directory_while_rank_1_waits() {
    let python = std::env::var("PYTHON_SYS_EXECUTABLE")
        .expect("PYTHON_SYS_EXECUTABLE: the venv's python with torch (./x sets it)");
    let out = tmp("run-dir-ranks");
    ok(train(&out, 4, &[], &[]), "the first run");
    let torchrun = |flags: &[&str]| {
        Command::new(&python)
            .current_dir(repo())
            .args(["-m", "torch.distributed.run", "--nproc-per-node", "2"])
            .arg(format!("--master-port={}", common::free_port()))
            .arg("--no-python")
            .arg(env!("CARGO_BIN_EXE_dualcot"))
            .args(train_args(&out, 2, &["optim.batch_size=4"]))
            .args(flags)
            .output()
            .unwrap()
    };
    let err = failed(torchrun(&[]), "2 ranks into a run's directory");
    assert!(err.contains("--overwrite"), "{err}");
    assert_eq!(logged_steps(&out), (0..4).collect::<Vec<_>>());
    ok(torchrun(&["--overwrite"]), "2 ranks with --overwrite");
    assert_eq!(logged_steps(&out), [0, 1]);
    assert_eq!(checkpoints(&out), ["step-00000002"]);
}
