//! `dualcot demo --json` end to end at smoke sizes: every stage runs (record, aux LM
//! pretraining, training, closed-loop evaluation) and the last line is the documented JSON
//! object with a loadable checkpoint for cot = both; with `--ablation` in this process, and with
//! `--jobs 2` in `train` / `sim eval` child processes.

mod common;

use common::{dualcot, tmp};
use std::path::Path;
use std::process::Command;

/// The smoke sizes: one demonstration and one evaluation episode per task, 2 training steps.
const SMOKE: &[&str] = &[
    "--episodes-per-task",
    "1",
    "--resolution",
    "64",
    "--steps",
    "2",
    "--eval-episodes",
    "1",
    "--eval-max-steps",
    "6",
    "--set",
    "model.aux_pretrain_steps=2",
    "--set",
    "optim.batch_size=2",
    "--set",
    "optim.warmup_steps=1",
];

/// Runs `dualcot demo --json` at smoke sizes with `extra` arguments; returns its stdout after
/// checking the tables it prints.
fn smoke_demo(out: &Path, extra: &[&str]) -> String {
    let mut cmd = dualcot();
    cmd.arg("demo").arg("--out").arg(out);
    smoke_demo_with(cmd, extra)
}

/// [`smoke_demo`] with `cmd` (`dualcot demo` and where it runs) given.
fn smoke_demo_with(mut cmd: Command, extra: &[&str]) -> String {
    let output = cmd
        .arg("--json")
        .args(extra)
        .args(SMOKE)
        .output()
        .expect("run dualcot demo");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "demo failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // the success table and the interval table each have the trained row
    assert_eq!(
        stdout.matches("\n| DualCoT (both) | ").count(),
        2,
        "no success and interval tables in:\n{stdout}"
    );
    assert!(
        stdout.contains("95 % interval") && stdout.contains("| random | 0/"),
        "no interval table in:\n{stdout}"
    );
    assert!(
        stdout.contains("DualCoT (both) against random, one-sided Fisher exact p: spatial "),
        "no comparison with random in:\n{stdout}"
    );
    // one episode per task: 6 of `long`, whose chains have up to three links
    assert!(
        stdout.contains("DualCoT (both) on long: 1st sub-task done in ")
            && stdout.contains(" of 6 episodes, the 2nd in ")
            && stdout.contains(" that got to it"),
        "no sub-task chain for long in:\n{stdout}"
    );
    stdout.into_owned()
}

/// The last line's JSON, each listed variant's and the baselines' rates checked, and the cot =
/// both checkpoint's weights present (a relative checkpoint path is from `cwd`, where the demo
/// ran).
fn check_json(stdout: &str, modes: &[&str], cwd: &Path) {
    let last = stdout.lines().last().expect("demo printed nothing");
    let json: serde_json::Value = serde_json::from_str(last).expect("last line is JSON");
    let suites = ["spatial", "object", "goal", "long"];
    let check = |v: &serde_json::Value, what: &str| {
        for s in suites {
            let r = v["suites"][s]
                .as_f64()
                .unwrap_or_else(|| panic!("{what}: no rate for suite {s} in {v}"));
            assert!((0.0..=1.0).contains(&r), "{what} {s}: {r}");
        }
        let overall = v["overall"].as_f64().expect("overall");
        assert!((0.0..=1.0).contains(&overall));
    };
    for mode in modes {
        check(&json["variants"][mode], mode);
        // --steps 2 caps the 20-minute budget's steps for both, and the others train as many
        assert_eq!(json["variants"][mode]["steps"].as_u64(), Some(2), "{mode}");
    }
    check(&json["expert"], "expert");
    check(&json["random"], "random");
    assert!(json["wall_seconds"].as_f64().unwrap() > 0.0);
    let ckpt = cwd.join(json["checkpoint"].as_str().expect("checkpoint"));
    assert!(
        ckpt.join(runtime::layout::POLICY_WEIGHTS).is_file(),
        "no policy weights in the checkpoint {}",
        ckpt.display()
    );
}

#[test]
fn demo_ablation_smoke_prints_the_documented_json() {
    let out = tmp("demo-smoke");
    let stdout = smoke_demo(&out, &["--ablation"]);
    let modes = ["none", "visual", "linguistic", "both"];
    check_json(&stdout, &modes, &out);
    // under the budget cot = both trains first and the others take its step count
    let stage = |mode: &str| {
        stdout
            .find(&format!("training cot = {mode}, "))
            .unwrap_or_else(|| panic!("no training stage for cot = {mode} in:\n{stdout}"))
    };
    for mode in ["none", "visual", "linguistic"] {
        assert!(stage("both") < stage(mode), "{mode} trained before both");
        assert!(
            stdout.contains(&format!(
                "training cot = {mode}, 2 steps, as many as cot = both"
            )),
            "cot = {mode} did not take both's steps:\n{stdout}"
        );
    }
    for mode in modes {
        assert!(out.join(format!("report-{mode}/report.md")).is_file());
    }
    reevaluation_reproduces_the_demo(&stdout, &out);
}

/// `sim eval --policy <the demo's train-both>` with only the smoke run's non-default demo
/// arguments (one demonstration and one evaluation episode per task, 6 steps) gives the rates
/// the demo printed for cot = both: the rest of the protocol (initial states after the
/// demonstrations, seed, replan, batch, resolution) is `sim eval`'s default.
fn reevaluation_reproduces_the_demo(stdout: &str, out: &Path) {
    let demo: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let eval = common::dualcot()
        .args(["sim", "eval", "--policy"])
        .arg(out.join("train-both"))
        .args([
            "--episodes",
            "1",
            "--seed",
            "1",
            "--max-steps",
            "6",
            "--json",
        ])
        .arg("--out")
        .arg(out.join("reeval"))
        .output()
        .unwrap();
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    let text = String::from_utf8_lossy(&eval.stdout);
    let again: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    for suite in ["spatial", "object", "goal", "long"] {
        let printed = demo["variants"]["both"]["suites"][suite].as_f64().unwrap();
        let rerun = again["suites"][suite]["success_rate"].as_f64().unwrap();
        assert!(
            (printed - rerun).abs() < 1e-6,
            "{suite}: the demo printed {printed}, sim eval gives {rerun}"
        );
    }
    // its report carries the demo's intervals and its test against random
    let report = std::fs::read_to_string(out.join("reeval/report.md")).unwrap();
    assert!(report.contains("95 % interval (Wilson"), "{report}");
    assert!(
        report.contains("against `random`, one-sided Fisher exact p: spatial "),
        "{report}"
    );
}

#[test]
fn demo_over_seeds_and_teachers_pools_them_and_pairs_their_episodes() {
    let out = tmp("demo-smoke-seeds");
    let output = dualcot()
        .arg("demo")
        .arg("--out")
        .arg(&out)
        .args(["--json", "--seeds", "3,4", "--teachers", "depth,pointmap"])
        .args(["--suite", "spatial"])
        .args(SMOKE)
        .output()
        .expect("run dualcot demo");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "demo failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let json: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let names = ["both-depth", "both-pointmap"];
    for (k, seed) in [3u64, 4].iter().enumerate() {
        let run = &json["seeds"][k];
        assert_eq!(run["seed"].as_u64(), Some(*seed));
        let dir = out.join(format!("seed-{seed}"));
        // each seed records its own spatial demonstrations
        let rec: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("demos/meta/recording.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(
            (rec["seed"].as_u64(), rec["suite"].as_str()),
            (Some(*seed), Some("spatial"))
        );
        for name in names {
            let v = &run["variants"][name];
            assert!(
                v["suites"]["spatial"].as_f64().is_some() && v["suites"]["object"].is_null(),
                "{v}"
            );
            assert_eq!(v["steps"].as_u64(), Some(2), "{name}");
            assert!(dir.join(format!("report-{name}/report.json")).is_file());
            // the teacher each variant names, its targets standardised
            let cfg: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join(format!("train-{name}/train_config.json")))
                    .unwrap(),
            )
            .unwrap();
            let teacher = &cfg["train"]["model"]["teacher"];
            assert_eq!(
                teacher["kind"].as_str(),
                name.strip_prefix("both-"),
                "{teacher}"
            );
            assert!(
                dir.join(format!("train-{name}/teacher_stats.json"))
                    .is_file(),
                "{name}"
            );
        }
    }
    // pooled: 6 spatial tasks x 1 episode x 2 seeds, paired pointmap against depth
    let test = &json["pooled"]["tests"][0];
    assert_eq!(
        (test["a"].as_str(), test["b"].as_str()),
        (Some("both-pointmap"), Some("both-depth"))
    );
    let all = &test["all"];
    let total: u64 = ["only_a", "only_b", "both", "neither"]
        .iter()
        .map(|k| all[k].as_u64().unwrap())
        .sum();
    assert_eq!(total, 12, "{all}");
    assert_eq!(
        json["pooled"]["variants"]["both-depth"]["suites"]["spatial"]["episodes"],
        12
    );
    assert!(stdout.contains("=== 2 seeds (3, 4) pooled ==="), "{stdout}");
    // `sim compare` on the run directory prints the demo's pooled tables
    let md = std::fs::read_to_string(out.join("ablation.md")).expect("ablation.md");
    assert!(md.contains("| both-pointmap | both-depth | 3, 4 |"), "{md}");
    let compare = dualcot()
        .args(["sim", "compare"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        compare.status.success(),
        "{}",
        String::from_utf8_lossy(&compare.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&compare.stdout), md);
    // an unknown teacher and a pair naming no variant are errors that say so
    let bad = dualcot()
        .args(["demo", "--teachers", "normals", "--out"])
        .arg(tmp("demo-smoke-bad-teacher"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && e.contains("unknown teacher `normals` (known: depth, pointmap)"),
        "{e}"
    );
    let bad = dualcot()
        .args(["sim", "compare", "--pair", "visual:none"])
        .arg(&out)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success()
            && e.contains("no variant `visual` (have: both-depth, both-pointmap)"),
        "{e}"
    );
}

#[test]
fn demo_in_child_processes_reads_their_reports() {
    // the variant trains and evaluates in `dualcot train` / `sim eval` children, and the
    // intervals come from the report the evaluation child wrote
    let out = tmp("demo-smoke-jobs");
    let stdout = smoke_demo(&out, &["--jobs", "2"]);
    assert!(
        stdout.contains("child processes"),
        "no child processes in:\n{stdout}"
    );
    check_json(&stdout, &["both"], &out);
    assert!(out.join("report-both/report.json").is_file());
}

/// A command that runs `exe` where the checkout's `configs/`, `fixtures/` and `python/` are
/// empty (a private mount namespace, `unshare -rm`, with an empty directory bound over each).
/// `Err` when this machine cannot make one.
fn with_checkout_hidden(exe: &Path, empty: &Path) -> Result<Command, String> {
    let repo = common::repo()
        .canonicalize()
        .map_err(|e| format!("the checkout: {e}"))?;
    std::fs::create_dir_all(empty).map_err(|e| format!("{}: {e}", empty.display()))?;
    let script =
        "set -e; for d in configs fixtures python; do mount --bind \"$1\" \"$2/$d\"; done; \
                  shift 2; exec \"$@\"";
    let unshare = || {
        let mut cmd = Command::new("unshare");
        cmd.args(["-rm", "--propagation", "private", "sh", "-c", script, "sh"])
            .arg(empty)
            .arg(&repo);
        cmd
    };
    // the same namespace once with a command that says whether the directories look empty
    let probe = unshare()
        .args(["sh", "-c", "ls \"$0/fixtures\" | wc -l"])
        .arg(&repo)
        .output()
        .map_err(|e| format!("unshare (util-linux): {e}"))?;
    let listed = String::from_utf8_lossy(&probe.stdout);
    if !probe.status.success() || listed.trim() != "0" {
        return Err(format!(
            "a private mount namespace (`unshare -rm` and `mount --bind`) to hide the checkout: \
             {} {listed}{}",
            probe.status,
            String::from_utf8_lossy(&probe.stderr)
        ));
    }
    let mut cmd = unshare();
    cmd.arg(exe);
    Ok(cmd)
}

#[test]
fn an_installed_binary_runs_the_demo_from_an_empty_directory() {
    // the binary alone, away from the build, started in an empty directory without cargo's
    // environment or a library path, and the checkout's configs and fixtures out of sight:
    // what `cargo install` gives a user
    let root = tmp("demo-installed");
    let bin = root.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let exe = bin.join("dualcot");
    std::fs::copy(env!("CARGO_BIN_EXE_dualcot"), &exe).unwrap();
    let work = root.join("empty");
    std::fs::create_dir_all(&work).unwrap();
    let Some(mut cmd) = testkit::require(with_checkout_hidden(&exe, &root.join("mount"))) else {
        return;
    };
    cmd.current_dir(&work)
        .env_remove("CARGO_MANIFEST_DIR")
        .env_remove("LD_LIBRARY_PATH")
        .arg("demo");
    let stdout = smoke_demo_with(cmd, &[]);
    check_json(&stdout, &["both"], &work);
    // everything it wrote is under its default --out, relative to where it ran
    let written: Vec<_> = std::fs::read_dir(&work)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(written, ["runs"], "{written:?}");
    assert!(work.join("runs/demo/report-both/report.md").is_file());
}
