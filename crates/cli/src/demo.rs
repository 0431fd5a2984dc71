//! `dualcot demo`: the offline end-to-end run on the embedded benchmark — record expert
//! demonstrations (LeRobot v3.0), pretrain the tiny aux LM on their CoT, train a tiny
//! DualCoT-VLA (simulator-depth teacher, cot = both) from the transformers-made tiny Qwen3-VL
//! checkpoint, evaluate it closed-loop on all four suites, and print its success next to the
//! scripted expert and a random policy.

use crate::sim_policy::CheckpointPolicy;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Where the demo writes its dataset, run and report.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Expert demonstrations per task.
    #[arg(long, default_value_t = 10)]
    pub episodes_per_task: usize,
    /// Training steps.
    #[arg(long, default_value_t = 1500)]
    pub steps: u64,
    /// Evaluation episodes per task.
    #[arg(long, default_value_t = 5)]
    pub eval_episodes: usize,
    /// One JSON object as the last line.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &DemoArgs) -> Result<()> {
    let start = Instant::now();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let demos = args.out.join("demos");
    if !demos.join("meta/info.json").is_file() {
        let _ = std::fs::remove_dir_all(&demos);
        println!(
            "[1/4] recording {} expert demonstrations per task",
            args.episodes_per_task
        );
        crate::sim_record::record(&demos, "all", args.episodes_per_task, 64, 0.05, 0, false)?;
    }
    println!(
        "[2/4] training (aux LM pretraining first), {} steps",
        args.steps
    );
    let train_dir = args.out.join("train");
    let overrides = vec![
        format!("data.dataset={}", demos.display()),
        format!("output.dir={}", train_dir.display()),
        format!("optim.steps={}", args.steps),
        format!("model.vlm={}", root.join("fixtures/qwen3vl_tiny").display()),
    ];
    let cfg = train::config::TrainConfig::load(&root.join("configs/sim_tiny.toml"), &overrides)?;
    let summary = train::run::run(&cfg, true, tch::Device::Cpu, true)?;
    println!(
        "      {} steps, final loss {:.4}",
        summary.steps, summary.final_loss
    );

    println!(
        "[3/4] evaluating closed-loop, {} episodes per task",
        args.eval_episodes
    );
    let eval = sim::EvalConfig {
        episodes_per_task: args.eval_episodes,
        ..sim::EvalConfig::default()
    };
    let mut trained = CheckpointPolicy::load(&train_dir)?;
    let report = sim::evaluate(&mut trained, &eval)?;
    let expert = sim::evaluate(sim::make_policy("expert", 0)?.as_mut(), &eval)?;
    let random = sim::evaluate(sim::make_policy("random", 0)?.as_mut(), &eval)?;
    let report_dir = args.out.join("report");
    sim::write_report(&report, &report_dir)?;

    println!(
        "[4/4] success rate per suite ({} episodes per task)",
        args.eval_episodes
    );
    println!(
        "{:<9} {:>10} {:>10} {:>10}",
        "suite", "DualCoT", "expert", "random"
    );
    for ((t, e), r) in report.suites.iter().zip(&expert.suites).zip(&random.suites) {
        let rate =
            |s: &sim::eval::SuiteResult| 100.0 * s.successes as f64 / s.episodes.max(1) as f64;
        println!(
            "{:<9} {:>9.1}% {:>9.1}% {:>9.1}%",
            t.suite.name(),
            rate(t),
            rate(e),
            rate(r)
        );
    }
    println!(
        "{:<9} {:>9.1}% {:>9.1}% {:>9.1}%",
        "overall",
        100.0 * report.overall,
        100.0 * expert.overall,
        100.0 * random.overall
    );
    let wall = start.elapsed().as_secs_f64();
    println!(
        "report in {}; wall time {:.1} min",
        report_dir.display(),
        wall / 60.0
    );
    if args.json {
        let json = serde_json::json!({
            "variants": {"both": report.summary_json()},
            "expert": expert.summary_json(),
            "random": random.summary_json(),
            "wall_seconds": wall,
            "checkpoint": summary.checkpoint,
        });
        println!("{json}");
    }
    Ok(())
}
