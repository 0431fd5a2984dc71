//! `dualcot demo`: the offline end-to-end run on the embedded benchmark — record expert
//! demonstrations (LeRobot v3.0), pretrain the tiny aux LM on their CoT, train a small
//! DualCoT-VLA (simulator-depth teacher, cot = both), evaluate it closed-loop on all four
//! suites, and print its success next to the scripted expert and a random policy. With
//! `--ablation` the other three CoT modes are trained with the same seed and budget and the
//! paper's Table 4 layout is printed.

use crate::sim_policy::CheckpointPolicy;
use anyhow::{Context, Result};
use policy::CotMode;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Where the demo writes its dataset, runs and reports.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Expert demonstrations per task.
    #[arg(long, default_value_t = 20)]
    pub episodes_per_task: usize,
    /// Camera image side in pixels (recording, training and evaluation).
    #[arg(long, default_value_t = 128)]
    pub resolution: u32,
    /// Training steps per variant.
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    /// Evaluation episodes per task.
    #[arg(long, default_value_t = 5)]
    pub eval_episodes: usize,
    /// Actions executed from each predicted chunk before the policy is queried again.
    #[arg(long, default_value_t = 4)]
    pub replan: usize,
    /// Overrides every suite's episode step budget (short smoke runs).
    #[arg(long)]
    pub eval_max_steps: Option<usize>,
    /// Seed of training (initialisation, batches, noise) and of the evaluation episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also train cot = none, visual and linguistic with the same seed and budget and print
    /// the paper's Table 4 layout.
    #[arg(long)]
    pub ablation: bool,
    /// Extra training config overrides (`key=value`, as `dualcot train --set`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// One JSON object as the last line.
    #[arg(long)]
    pub json: bool,
}

/// Table 4's rows: the CoT variants, in the paper's order.
const ABLATION: [CotMode; 4] = [
    CotMode::None,
    CotMode::Visual,
    CotMode::Linguistic,
    CotMode::Both,
];

fn mode_name(mode: CotMode) -> &'static str {
    match mode {
        CotMode::None => "none",
        CotMode::Visual => "visual",
        CotMode::Linguistic => "linguistic",
        CotMode::Both => "both",
    }
}

fn row_label(mode: CotMode) -> &'static str {
    match mode {
        CotMode::None => "w/o CoT",
        CotMode::Visual => "+ visual CoT",
        CotMode::Linguistic => "+ linguistic CoT",
        CotMode::Both => "DualCoT (both)",
    }
}

/// `{"suites": {"<suite>": rate}, "overall": rate}`.
fn rates_json(report: &sim::EvalReport) -> serde_json::Value {
    let suites: serde_json::Map<String, serde_json::Value> = report
        .suites
        .iter()
        .map(|s| (s.suite.name().to_string(), s.success_rate.into()))
        .collect();
    serde_json::json!({"suites": suites, "overall": report.overall})
}

/// A recorded dataset is reused only when it was recorded at the requested resolution.
fn dataset_matches(demos: &Path, resolution: u32) -> bool {
    let Ok(ds) = data::dataset::LeRobotDataset::open(demos) else {
        return false;
    };
    ds.info
        .feature(&ds.root, "observation.images.image")
        .is_ok_and(|f| f.shape.first() == Some(&i64::from(resolution)))
}

pub fn run(args: &DemoArgs) -> Result<()> {
    let start = Instant::now();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let variants: Vec<CotMode> = if args.ablation {
        ABLATION.to_vec()
    } else {
        vec![CotMode::Both]
    };
    let stages = 2 + 2 * variants.len();
    let mut stage = 0;
    let mut next = |what: String| {
        stage += 1;
        println!(
            "[{stage}/{stages}] {what} ({:.1} min so far)",
            start.elapsed().as_secs_f64() / 60.0
        );
    };

    let demos = args.out.join("demos");
    if dataset_matches(&demos, args.resolution) {
        next(format!("reusing the demonstrations in {}", demos.display()));
    } else {
        let _ = std::fs::remove_dir_all(&demos);
        next(format!(
            "recording {} expert demonstrations per task at {}×{} px",
            args.episodes_per_task, args.resolution, args.resolution
        ));
        crate::sim_record::record(
            &demos,
            "all",
            args.episodes_per_task,
            args.resolution,
            0.05,
            args.seed,
            false,
        )?;
    }

    let eval = sim::EvalConfig {
        episodes_per_task: args.eval_episodes,
        seed: args.seed,
        replan: args.replan,
        renderer: sim::Renderer {
            width: args.resolution,
            height: args.resolution,
        },
        max_steps: args.eval_max_steps,
        ..sim::EvalConfig::default()
    };
    let mut results = Vec::new();
    let mut both_checkpoint = None;
    for &mode in &variants {
        let name = mode_name(mode);
        next(format!(
            "training cot = {name}, {} steps (aux LM pretraining first when the linguistic stream is on)",
            args.steps
        ));
        let train_dir = args.out.join(format!("train-{name}"));
        let mut overrides = vec![
            format!("data.dataset={}", demos.display()),
            format!("output.dir={}", train_dir.display()),
            format!("optim.steps={}", args.steps),
            format!("optim.seed={}", args.seed),
            format!("model.cot={name}"),
            format!("model.vlm={}", root.join("fixtures/qwen3vl_tiny").display()),
        ];
        overrides.extend(args.overrides.iter().cloned());
        let cfg =
            train::config::TrainConfig::load(&root.join("configs/sim_demo.toml"), &overrides)?;
        let summary = train::run::run(&cfg, false, tch::Device::Cpu, !args.json)?;
        println!(
            "      {} steps in {:.1} min, final loss {:.4}",
            summary.steps,
            summary.wall_seconds / 60.0,
            summary.final_loss
        );
        next(format!(
            "evaluating cot = {name} closed-loop, {} episodes per task",
            args.eval_episodes
        ));
        let mut trained = CheckpointPolicy::load(&train_dir)?;
        let report = sim::evaluate(&mut trained, &eval)?;
        sim::write_report(&report, &args.out.join(format!("report-{name}")))?;
        if mode == CotMode::Both {
            both_checkpoint = Some(summary.checkpoint.clone());
        }
        results.push((mode, report));
    }
    let expert = sim::evaluate(sim::make_policy("expert", args.seed)?.as_mut(), &eval)?;
    let random = sim::evaluate(sim::make_policy("random", args.seed)?.as_mut(), &eval)?;
    let wall = start.elapsed().as_secs_f64();

    println!(
        "\nSuccess rate (%) on the embedded benchmark, {} episodes per task, seed {}:\n",
        args.eval_episodes, args.seed
    );
    print!("{}", table(&results, &expert, &random));
    println!(
        "\nreports in {}/report-*; wall time {:.1} min",
        args.out.display(),
        wall / 60.0
    );
    if args.json {
        let variants: serde_json::Map<String, serde_json::Value> = results
            .iter()
            .map(|(m, r)| (mode_name(*m).to_string(), rates_json(r)))
            .collect();
        let json = serde_json::json!({
            "variants": variants,
            "expert": rates_json(&expert),
            "random": rates_json(&random),
            "wall_seconds": wall,
            "checkpoint": both_checkpoint,
        });
        println!("{json}");
    }
    Ok(())
}

/// The paper's Table 4 layout: one row per policy, one column per suite, then the average.
fn table(
    results: &[(CotMode, sim::EvalReport)],
    expert: &sim::EvalReport,
    random: &sim::EvalReport,
) -> String {
    let mut s = String::from("| method |");
    for suite in &expert.suites {
        s += &format!(" {} |", suite.suite.name());
    }
    s += " avg |\n|---|";
    s += &"---:|".repeat(expert.suites.len() + 1);
    s += "\n";
    let mut row = |label: &str, r: &sim::EvalReport| {
        s += &format!("| {label} |");
        for suite in &r.suites {
            s += &format!(" {:.1} |", 100.0 * suite.success_rate);
        }
        s += &format!(" {:.1} |\n", 100.0 * r.overall);
    };
    row("scripted expert", expert);
    row("random", random);
    for (mode, r) in results {
        row(row_label(*mode), r);
    }
    s
}
