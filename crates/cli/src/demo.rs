//! `dualcot demo`: the offline end-to-end run on the embedded benchmark — record expert
//! demonstrations (LeRobot v3.0), pretrain the tiny aux LM on their CoT, train a small
//! DualCoT-VLA (simulator-depth teacher, cot = both), evaluate it closed-loop on all four
//! suites, and print its success next to the scripted expert and a random policy. With
//! `--ablation` the other three CoT modes are trained with the same seed and as many steps as
//! `both` took within the budget, and the paper's Table 4 layout is printed.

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
    /// Expert demonstrations per task (initial states 0..N; the evaluation starts after them).
    #[arg(long, default_value_t = sim::eval::protocol::DEMONSTRATIONS_PER_TASK)]
    pub episodes_per_task: usize,
    /// Camera image side in pixels (recording, training and evaluation).
    #[arg(long, default_value_t = sim::eval::protocol::RESOLUTION)]
    pub resolution: u32,
    /// Training steps per variant: the most `cot = both` takes within `--minutes`, exactly this
    /// many with `--minutes 0`.
    #[arg(long, default_value_t = 4400)]
    pub steps: u64,
    /// Wall-clock budget of the whole run in minutes: training takes as many steps as fit in
    /// what is left after recording, less a reserve for the evaluation (`optim.minutes`; 2-core
    /// machines here differ in speed by 1.5x). 0 = no budget. Under `--ablation` it budgets
    /// `cot = both`, trained first, and the other variants train as many steps as it did.
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// Evaluation episodes per task.
    #[arg(long, default_value_t = sim::eval::protocol::EPISODES_PER_TASK)]
    pub eval_episodes: usize,
    /// Actions executed from each predicted chunk (8) before the policy is queried again.
    /// Every 2 actions the policy corrects its own misses twice as often as at 4
    /// (docs/experiments/evaluation.md), at twice the queries.
    #[arg(long, default_value_t = sim::eval::protocol::REPLAN)]
    pub replan: usize,
    /// Temporal ensembling of the overlapping chunks at evaluation (`sim eval --ensemble`):
    /// each executed action is the mean of every chunk's prediction for that step, weighted
    /// exp(-DECAY * age in steps). Off when omitted: at 1 it moved eight checkpoints by
    /// +1.7 ± 1.2 points, within the evaluation's noise (docs/training.md, "The demo: what it measures today").
    #[arg(long, value_name = "DECAY")]
    pub ensemble: Option<f32>,
    /// Overrides every suite's episode step budget (short smoke runs).
    #[arg(long)]
    pub eval_max_steps: Option<usize>,
    /// Recording: noise on the executed translation (`sim record --noise`; its default when
    /// omitted).
    #[arg(long)]
    pub noise: Option<f32>,
    /// Recording: noise on the executed yaw (`sim record --yaw-noise`; its default when omitted).
    #[arg(long)]
    pub yaw_noise: Option<f32>,
    /// Recording: per-step drift probability (`sim record --drift`; its default when omitted).
    #[arg(long)]
    pub drift: Option<f32>,
    /// Recording: frames of each prefix stay (`sim record --prefix-stays`): after every `long`
    /// episode whose instruction begins with its first sub-task's own instruction (a `goal`
    /// instruction, word for word, in four of the six), the same state instructed with that
    /// clause alone and the expert staying. At 16 `long` gained in two of three seeds and not
    /// in the third, and the average fell by 4.2 points on the mean, so the default is none
    /// (docs/experiments/recording.md, 2026-12-18 (5ac6917)).
    #[arg(long, default_value_t = 0)]
    pub prefix_stays: usize,
    /// Seed of training (initialisation, batches, noise) and of the evaluation episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Several seeds, one whole run each (recording, training, evaluation) in `<out>/seed-<s>`;
    /// then every variant's success pooled over the seeds with intervals, and exact paired
    /// tests on the episodes the variants shared (`sim compare`), also in `<out>/ablation.md`.
    /// `--minutes` then budgets each seed's run.
    #[arg(long, value_delimiter = ',', conflicts_with = "seed")]
    pub seeds: Vec<u64>,
    /// Visual-CoT teachers (`depth`, `pointmap`; a comma list): `visual` and `both` train once
    /// per teacher, named `<cot>-<teacher>`, each with targets standardised per channel so
    /// λ_vis weighs them alike. Default: the run config's teacher (`depth`, unstandardised),
    /// variants named by their CoT alone.
    #[arg(long, value_delimiter = ',')]
    pub teachers: Vec<String>,
    /// Suites recorded and evaluated (a comma list, or all).
    #[arg(long, default_value = "all")]
    pub suite: String,
    /// Where training and evaluation run: cpu, cuda, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Also train cot = none, visual and linguistic with the same seed and as many steps as
    /// `cot = both` (equal steps, not equal minutes: `none` steps ~30 % faster), and print the
    /// paper's Table 4 layout.
    #[arg(long)]
    pub ablation: bool,
    /// Variants trained and evaluated side by side, each in its own `dualcot` child process on
    /// one thread with one copy of the policy (`optim.data_parallel = 1`, so not the demo's own
    /// recipe); 1 trains them one after another in this process, as the demo trains `both`.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Extra training config overrides (`key=value`, as `dualcot train --set`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// One JSON object as the last line.
    #[arg(long)]
    pub json: bool,
}

/// Evaluation episodes run in lockstep, one batched forward pass per query: a whole suite at
/// the default 5 episodes per task (30–35 episodes); `sim eval`'s default too.
const EVAL_BATCH: usize = sim::eval::protocol::BATCH;

/// Minutes the budget keeps for what follows training: evaluating the policy, the expert and a
/// random policy took 1.6 min on the slowest machine timed (docs/experiments/timing.md).
const EVAL_RESERVE_MINUTES: f64 = 2.0;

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

/// One trained variant: a CoT mode and, for a visual stream under `--teachers`, its teacher.
#[derive(Clone, Debug, PartialEq)]
struct Variant {
    mode: CotMode,
    teacher: Option<String>,
}

impl Variant {
    /// `none`, `both`, or `both-pointmap` under `--teachers`: its train-/report- directories.
    fn name(&self) -> String {
        match &self.teacher {
            Some(t) => format!("{}-{t}", mode_name(self.mode)),
            None => mode_name(self.mode).to_string(),
        }
    }

    /// Table 4's row label.
    fn label(&self) -> String {
        let base = match self.mode {
            CotMode::None => "w/o CoT",
            CotMode::Visual => "+ visual CoT",
            CotMode::Linguistic => "+ linguistic CoT",
            CotMode::Both => "DualCoT (both)",
        };
        match &self.teacher {
            Some(t) => format!("{base}, {t} teacher"),
            None => base.to_string(),
        }
    }
}

/// The variants a demo trains: `both` alone, or Table 4's four with `--ablation`; with
/// `--teachers` the visual-stream ones once per teacher.
fn variants_of(ablation: bool, teachers: &[String]) -> Result<Vec<Variant>> {
    for t in teachers {
        teacher_override(t)?;
    }
    let modes: Vec<CotMode> = if ablation {
        ABLATION.to_vec()
    } else {
        vec![CotMode::Both]
    };
    let mut out = Vec::new();
    for mode in modes {
        let visual = matches!(mode, CotMode::Visual | CotMode::Both);
        if visual && !teachers.is_empty() {
            out.extend(teachers.iter().map(|t| Variant {
                mode,
                teacher: Some(t.clone()),
            }));
        } else {
            out.push(Variant {
                mode,
                teacher: None,
            });
        }
    }
    Ok(out)
}

/// `model.teacher` for a `--teachers` name: the simulator's agent-view depth in 8-px patches,
/// as raw depth or as the pointmap, both standardised.
fn teacher_override(name: &str) -> Result<String> {
    let camera = "camera = \"observation.images.depth\", patch = 8";
    match name {
        "depth" => Ok(format!(
            "model.teacher={{ kind = \"depth\", {camera}, standardize = true }}"
        )),
        "pointmap" => Ok(format!("model.teacher={{ kind = \"pointmap\", {camera} }}")),
        other => anyhow::bail!("--teachers: unknown teacher `{other}` (known: depth, pointmap)"),
    }
}

/// Success rate per suite and overall (the mean over suites), from an in-process evaluation
/// or from the report a `sim eval` child wrote.
struct Rates {
    suites: Vec<SuiteRate>,
    overall: f64,
    /// Per suite whose tasks have several sub-tasks (`long`), how far the episodes got.
    chains: Vec<(String, sim::ChainCounts)>,
}

/// One suite's success rate, and the episodes solved and run that it comes from.
struct SuiteRate {
    name: String,
    rate: f64,
    solved: usize,
    episodes: usize,
}

impl Rates {
    fn of(report: &sim::EvalReport) -> Self {
        Rates {
            suites: report
                .suites
                .iter()
                .map(|s| SuiteRate {
                    name: s.suite.name().to_string(),
                    rate: f64::from(s.success_rate),
                    solved: s.successes,
                    episodes: s.episodes,
                })
                .collect(),
            overall: f64::from(report.overall),
            chains: report
                .subtask_chains()
                .into_iter()
                .filter(|(_, task, _)| task.is_none())
                .map(|(suite, _, counts)| (suite.name().to_string(), counts))
                .collect(),
        }
    }

    /// `{"suites": {"<suite>": rate}, "overall": rate}`.
    fn json(&self) -> serde_json::Value {
        let suites: serde_json::Map<String, serde_json::Value> = self
            .suites
            .iter()
            .map(|s| (s.name.clone(), s.rate.into()))
            .collect();
        serde_json::json!({"suites": suites, "overall": self.overall})
    }
}

/// Why the recorded dataset in `demos` cannot be reused (`None`: it can): this simulator must
/// have recorded it with the same options, and it must still open as a dataset.
fn why_not_reused(demos: &Path, record: &crate::sim_record::RecordArgs) -> Option<String> {
    if !demos.join("meta/info.json").is_file() {
        return Some("none recorded yet".into());
    }
    record.why_not_recorded_in(demos).or_else(|| {
        data::dataset::LeRobotDataset::open(demos)
            .err()
            .map(|e| format!("it does not open: {e}"))
    })
}

pub fn run(args: &DemoArgs) -> Result<()> {
    let start = Instant::now();
    let device = models::pipeline::parse_device(&args.device)?;
    if !(args.minutes.is_finite() && args.minutes >= 0.0) {
        anyhow::bail!(
            "--minutes must be a number of minutes >= 0, got {}",
            args.minutes
        );
    }
    let variants = variants_of(args.ablation, &args.teachers)?;
    let suites = sim::Suite::parse_list(&args.suite)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    // the run config and VLM files travel inside the binary: the demo runs from any directory
    let assets = crate::assets::write_demo_assets(&args.out)?;
    if args.seeds.is_empty() {
        let run = run_seed(
            args, &assets, &variants, &suites, device, args.seed, &args.out,
        )?;
        run.print(args, start.elapsed().as_secs_f64());
        if args.json {
            println!("{}", run.json(start.elapsed().as_secs_f64()));
        }
        return Ok(());
    }
    let mut runs = Vec::new();
    for (k, &seed) in args.seeds.iter().enumerate() {
        println!("\n=== seed {seed} ({} of {}) ===", k + 1, args.seeds.len());
        let out = args.out.join(format!("seed-{seed}"));
        let run = run_seed(args, &assets, &variants, &suites, device, seed, &out)?;
        run.print(args, run.wall_seconds);
        runs.push(run);
    }
    let ablation = sim::Ablation::new(
        runs.iter()
            .flat_map(|r| {
                r.results
                    .iter()
                    .map(move |v| (v.variant.name(), r.seed, v.report.clone()))
            })
            .collect(),
    )?;
    let pairs = ablation.default_pairs();
    let md = ablation.markdown(&pairs)?;
    let wall = start.elapsed().as_secs_f64();
    println!(
        "\n=== {} seeds ({}) pooled ===\n\n{md}\nper-seed reports in {}/seed-*/report-*; wall time {:.1} min",
        args.seeds.len(),
        args.seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        args.out.display(),
        wall / 60.0
    );
    let path = args.out.join("ablation.md");
    std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
    if args.json {
        let seeds: Vec<serde_json::Value> = runs.iter().map(|r| r.json(r.wall_seconds)).collect();
        let json = serde_json::json!({
            "seeds": seeds,
            "pooled": ablation.json(&pairs)?,
            "wall_seconds": wall,
        });
        println!("{json}");
    }
    Ok(())
}

/// One trained and evaluated variant of a seed's run.
struct VariantResult {
    variant: Variant,
    rates: Rates,
    report: sim::EvalReport,
    steps: Option<u64>,
}

/// One seed's run: every variant, the expert and the random policy on the same episodes.
struct SeedRun {
    seed: u64,
    out: PathBuf,
    eval_seed: u64,
    results: Vec<VariantResult>,
    expert: Rates,
    random: Rates,
    /// The cot = both checkpoint (the first teacher's under `--teachers`).
    checkpoint: Option<PathBuf>,
    wall_seconds: f64,
}

/// Records (or reuses) the demonstrations of `seed` in `out/demos`, trains and evaluates every
/// variant there, and evaluates the expert and a random policy on the same episodes.
fn run_seed(
    args: &DemoArgs,
    assets: &crate::assets::DemoAssets,
    variants: &[Variant],
    suites: &[sim::Suite],
    device: tch::Device,
    seed: u64,
    out: &Path,
) -> Result<SeedRun> {
    let start = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let per_variant = if args.jobs <= 1 {
        2 * variants.len()
    } else {
        1
    };
    let stages = 2 + per_variant;
    let mut stage = 0;
    let mut next = |what: String| {
        stage += 1;
        println!(
            "[{stage}/{stages}] {what} ({:.1} min so far)",
            start.elapsed().as_secs_f64() / 60.0
        );
    };

    let demos = out.join("demos");
    let defaults = crate::sim_record::RecordArgs::new(
        &demos,
        &args.suite,
        args.episodes_per_task,
        args.resolution,
    );
    let record = crate::sim_record::RecordArgs {
        seed,
        noise: args.noise.unwrap_or(defaults.noise),
        yaw_noise: args.yaw_noise.unwrap_or(defaults.yaw_noise),
        drift: args.drift.unwrap_or(defaults.drift),
        prefix_stays: args.prefix_stays,
        overwrite: true,
        ..defaults
    };
    let stale = why_not_reused(&demos, &record);
    if stale.is_none() {
        next(format!("reusing the demonstrations in {}", demos.display()));
    } else {
        // another recording is replaced once the new one is complete; anything else in the
        // demo's own directory (no meta/info.json: not a dataset) goes first
        if !demos.join("meta/info.json").is_file() {
            let _ = std::fs::remove_dir_all(&demos);
        }
        next(format!(
            "recording {} expert demonstrations per task at {}×{} px ({})",
            args.episodes_per_task,
            args.resolution,
            args.resolution,
            stale.unwrap_or_default()
        ));
        crate::sim_record::run(&record)?;
    }

    // Episode e of the evaluation starts from initial state (seed + e) mod 50; the
    // demonstrations used 0..episodes_per_task, so evaluate on the states after them.
    let eval_seed = seed + args.episodes_per_task as u64;
    if args.episodes_per_task + args.eval_episodes > sim::INIT_STATES {
        println!(
            "      note: {} demonstrations + {} evaluation episodes per task exceed the {} initial \
             states; some evaluation episodes start where a demonstration did",
            args.episodes_per_task,
            args.eval_episodes,
            sim::INIT_STATES
        );
    }
    let eval = sim::EvalConfig {
        suites: suites.to_vec(),
        episodes_per_task: args.eval_episodes,
        seed: eval_seed,
        replan: args.replan,
        ensemble: args.ensemble,
        batch: EVAL_BATCH,
        renderer: sim::Renderer {
            width: args.resolution,
            height: args.resolution,
        },
        max_steps: args.eval_max_steps,
        ..sim::EvalConfig::default()
    };
    let budgeted = args.minutes > 0.0;
    // minutes left for training (`optim.minutes`) when it starts
    let training_minutes = || -> Result<Option<f64>> {
        if !budgeted {
            return Ok(None);
        }
        let left = args.minutes - start.elapsed().as_secs_f64() / 60.0 - EVAL_RESERVE_MINUTES;
        if left < 1.0 {
            anyhow::bail!(
                "the {}-minute budget (--minutes) leaves {left:.1} min for training after recording \
                 and the {EVAL_RESERVE_MINUTES}-minute evaluation reserve; give more minutes, or \
                 --minutes 0 to train exactly --steps",
                args.minutes
            );
        }
        Ok(Some(left))
    };
    // a variant's training's config overrides; each trains anew into train-<variant>, whose
    // earlier run (checkpoints, metrics, aux LM) it removes first (`Start::Overwrite`)
    let fresh_training = |v: &Variant, minutes: Option<f64>, steps: u64| -> Result<Vec<String>> {
        let mut o = vec![
            format!("data.dataset={}", demos.display()),
            format!(
                "output.dir={}",
                out.join(format!("train-{}", v.name())).display()
            ),
            format!("optim.steps={steps}"),
            format!("optim.seed={seed}"),
            format!("model.cot={}", mode_name(v.mode)),
            format!("model.vlm={}", assets.vlm.display()),
        ];
        if let Some(t) = &v.teacher {
            o.push(teacher_override(t)?);
        }
        if let Some(m) = minutes {
            o.push(format!("optim.minutes={m:.3}"));
        }
        if args.jobs > 1 {
            // each child process has one core's share: no replicas on threads of its own
            o.push("optim.data_parallel=1".into());
        }
        o.extend(args.overrides.iter().cloned());
        Ok(o)
    };
    let config_path = assets.config.clone();
    // the first `both` trains first: with a budget it takes what fits and every other variant
    // then trains as many steps as it did; without one every variant trains exactly --steps.
    let lead = variants.iter().find(|v| v.mode == CotMode::Both).cloned();
    let mut order = variants.to_vec();
    // stable: the lead first, the others in their order
    order.sort_by_key(|v| Some(v) != lead.as_ref());
    let trained_dir = |v: &Variant| out.join(format!("train-{}", v.name()));
    let mut results: Vec<(Variant, sim::EvalReport)> = Vec::new();
    if args.jobs <= 1 {
        let mut steps = args.steps;
        for v in &order {
            let name = v.name();
            let minutes = if Some(v) == lead.as_ref() {
                training_minutes()?
            } else {
                None
            };
            next(format!(
                "training cot = {name}, {} (aux LM pretraining first when the linguistic stream is on)",
                match minutes {
                    Some(m) => format!("as many steps as fit in {m:.1} min, at most {}", args.steps),
                    None if budgeted => format!("{steps} steps, as many as cot = both"),
                    None => format!("{steps} steps"),
                }
            ));
            let cfg = train::config::TrainConfig::load(
                &config_path,
                &fresh_training(v, minutes, steps)?,
            )?;
            let summary = train::run::run(&cfg, train::run::Start::Overwrite, device, !args.json)?;
            if Some(v) == lead.as_ref() {
                steps = summary.steps;
            }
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
            let kind = cfg.optim.precision.compute_kind();
            // sampling from the evaluation's seed, as `sim eval --policy` does
            let mut trained = CheckpointPolicy::load(&cfg.output.dir, device, kind, eval.seed)?;
            let report = sim::evaluate(&mut trained, &eval)?;
            sim::write_report(&report, &out.join(format!("report-{name}")))?;
            results.push((v.clone(), report));
        }
    } else {
        next(format!(
            "training and evaluating {} variants, {} at a time in child processes, {}",
            variants.len(),
            args.jobs,
            if budgeted {
                format!(
                    "cot = both first within the budget (at most {} steps), then the others as \
                     many steps",
                    args.steps
                )
            } else {
                format!("{} steps each", args.steps)
            }
        ));
        let exe = std::env::current_exe().context("locating the dualcot binary")?;
        let children = Children {
            exe: &exe,
            config: &config_path,
            args,
            out,
            eval_seed: eval.seed,
        };
        let mut first = Vec::new();
        let mut steps = args.steps;
        if let (true, Some(lead)) = (budgeted, &lead) {
            // a failure here stops the run before the others train
            let o = fresh_training(lead, training_minutes()?, steps)?;
            let r = children.variant(&o, lead)?;
            steps = trained_steps(&trained_dir(lead)).unwrap_or(steps);
            first.push((lead.clone(), Ok(r)));
            order.remove(0);
        }
        let queue = std::sync::Mutex::new(order);
        let done = std::sync::Mutex::new(first);
        std::thread::scope(|scope| {
            for _ in 0..args.jobs.min(variants.len()) {
                scope.spawn(|| loop {
                    let Some(v) = queue.lock().map(|mut q| q.pop()).ok().flatten() else {
                        return;
                    };
                    let r = fresh_training(&v, None, steps).and_then(|o| children.variant(&o, &v));
                    if let Ok(mut d) = done.lock() {
                        d.push((v, r));
                    }
                });
            }
        });
        for (v, r) in done.into_inner().unwrap_or_default() {
            results.push((v, r?));
        }
    }
    results.sort_by_key(|(v, _)| variants.iter().position(|x| x == v));
    let checkpoint = lead
        .as_ref()
        .map(|v| runtime::checkpoint::resolve(&trained_dir(v)))
        .transpose()?;
    next("evaluating the scripted expert and a random policy".into());
    let expert = sim::evaluate(sim::make_policy("expert", eval.seed)?.as_mut(), &eval)?;
    let random = sim::evaluate(sim::make_policy("random", eval.seed)?.as_mut(), &eval)?;
    Ok(SeedRun {
        seed,
        out: out.to_path_buf(),
        eval_seed,
        results: results
            .into_iter()
            .map(|(variant, report)| VariantResult {
                steps: trained_steps(&trained_dir(&variant)),
                rates: Rates::of(&report),
                variant,
                report,
            })
            .collect(),
        expert: Rates::of(&expert),
        random: Rates::of(&random),
        checkpoint,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

impl SeedRun {
    /// The seed's tables: success per suite (Table 4's layout), the intervals, each variant
    /// against random, and where `long`'s chains of sub-tasks break.
    fn print(&self, args: &DemoArgs, wall_seconds: f64) {
        println!(
            "\nSuccess rate (%) on the embedded benchmark, {} episodes per task from initial states \
             {}.. (mod {}), a new chunk every {} actions{}, seed {}:\n",
            args.eval_episodes,
            self.eval_seed % sim::INIT_STATES as u64,
            sim::INIT_STATES,
            args.replan,
            args.ensemble
                .map_or_else(String::new, |d| format!(" (temporal ensemble, decay {d})")),
            self.seed
        );
        let labels: Vec<String> = self.results.iter().map(|r| r.variant.label()).collect();
        let mut rows = vec![("scripted expert", &self.expert), ("random", &self.random)];
        rows.extend(
            labels
                .iter()
                .zip(&self.results)
                .map(|(l, r)| (l.as_str(), &r.rates)),
        );
        print!("{}", table(&rows));
        println!("\nEpisodes solved, and the success rate's 95 % interval (Wilson, %):\n");
        print!("{}", interval_table(&rows));
        // a blank line ends the markdown table
        println!();
        for (label, r) in labels.iter().zip(&self.results) {
            println!("{}", versus_random(label, &r.rates, &self.random));
        }
        for (label, r) in labels.iter().zip(&self.results) {
            for (suite, counts) in &r.rates.chains {
                println!("{}", chain_line(label, suite, counts));
            }
        }
        println!(
            "\nreports in {}/report-*; wall time {:.1} min",
            self.out.display(),
            wall_seconds / 60.0
        );
    }

    fn json(&self, wall_seconds: f64) -> serde_json::Value {
        let variants: serde_json::Map<String, serde_json::Value> = self
            .results
            .iter()
            .map(|r| {
                let mut v = r.rates.json();
                v["steps"] = r.steps.into();
                (r.variant.name(), v)
            })
            .collect();
        serde_json::json!({
            "seed": self.seed,
            "variants": variants,
            "expert": self.expert.json(),
            "random": self.random.json(),
            "wall_seconds": wall_seconds,
            "checkpoint": self.checkpoint,
        })
    }
}

/// The step of a training output directory's newest checkpoint (what the budget let it train).
fn trained_steps(dir: &Path) -> Option<u64> {
    let list = train::checkpoint::Checkpointer::new(dir, 1).list().ok()?;
    list.last().map(|(step, _)| *step)
}

/// The paper's Table 4 layout: one row per policy, one column per suite, then the average.
fn table(rows: &[(&str, &Rates)]) -> String {
    let mut s = header(rows, true);
    for (label, r) in rows {
        s += &format!("| {label} |");
        for suite in &r.suites {
            s += &format!(" {:.1} |", 100.0 * suite.rate);
        }
        s += &format!(" {:.1} |\n", 100.0 * r.overall);
    }
    s
}

/// Episodes solved of those run, and the rate's 95 % interval, per suite: how far apart two
/// rows really are on 30–35 episodes.
fn interval_table(rows: &[(&str, &Rates)]) -> String {
    let mut s = header(rows, false);
    for (label, r) in rows {
        s += &format!("| {label} |");
        for suite in &r.suites {
            s += &format!(" {} |", sim::interval_cell(suite.solved, suite.episodes));
        }
        s += "\n";
    }
    s
}

/// A markdown header with the first row's suites as columns (and an average column).
fn header(rows: &[(&str, &Rates)], with_avg: bool) -> String {
    let suites = rows
        .first()
        .map(|(_, r)| r.suites.as_slice())
        .unwrap_or(&[]);
    let mut s = String::from("| method |");
    for suite in suites {
        s += &format!(" {} |", suite.name);
    }
    if with_avg {
        s += " avg |";
    }
    s += "\n|---|";
    s += &"---:|".repeat(suites.len() + with_avg as usize);
    s + "\n"
}

/// Whether a trained variant is above random on each suite: the one-sided Fisher exact test's
/// p per suite, and the suites where it is below 0.05.
fn versus_random(label: &str, r: &Rates, random: &Rates) -> String {
    let counts = |r: &Rates| -> Vec<(String, usize, usize)> {
        r.suites
            .iter()
            .map(|s| (s.name.clone(), s.solved, s.episodes))
            .collect()
    };
    sim::versus_baseline(label, &counts(r), "random", &counts(random))
}

/// Where a suite's chains of sub-tasks break, in one line (the report has it per task).
fn chain_line(label: &str, suite: &str, c: &sim::ChainCounts) -> String {
    let links: Vec<String> = c
        .links
        .iter()
        .enumerate()
        .map(|(k, &(n, of))| {
            let ordinal = sim::chain::ordinal(k + 1);
            if k == 0 {
                format!("{ordinal} sub-task done in {n} of {of} episodes")
            } else {
                format!("the {ordinal} in {n} of the {of} that got to it")
            }
        })
        .collect();
    format!("{label} on {suite}: {}", links.join(", "))
}

/// What a variant trained and evaluated in child processes needs: the binary, the run config,
/// the demo's arguments, the seed's directory and its evaluation seed.
struct Children<'a> {
    exe: &'a Path,
    config: &'a Path,
    args: &'a DemoArgs,
    out: &'a Path,
    eval_seed: u64,
}

impl Children<'_> {
    /// One variant as `dualcot train` then `dualcot sim eval` child processes on one thread
    /// each; their output is kept in the seed's directory.
    fn variant(&self, overrides: &[String], v: &Variant) -> Result<sim::EvalReport> {
        let (args, out) = (self.args, self.out);
        let name = v.name();
        let run = |what: &str, cmd: &mut std::process::Command| -> Result<String> {
            let output = cmd
                .env("OMP_NUM_THREADS", "1")
                .output()
                .with_context(|| format!("starting {what} for cot = {name}"))?;
            let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
            let log = out.join(format!("{what}-{name}.log"));
            let _ = std::fs::write(
                &log,
                format!("{stdout}\n{}", String::from_utf8_lossy(&output.stderr)),
            );
            anyhow::ensure!(
                output.status.success(),
                "{what} for cot = {name} failed; its output is in {}",
                log.display()
            );
            Ok(stdout)
        };
        let mut train = std::process::Command::new(self.exe);
        // a new run: an earlier demo's in the same directory is removed first
        train
            .args(["train", "--quiet", "--overwrite", "--config"])
            .arg(self.config);
        for o in overrides {
            train.args(["--set", o]);
        }
        let stdout = run("train", &mut train)?;
        println!(
            "      cot = {name}: {}",
            stdout.lines().last().unwrap_or("trained")
        );
        let mut eval = std::process::Command::new(self.exe);
        eval.args(["sim", "eval", "--policy"])
            .arg(out.join(format!("train-{name}")))
            .args(["--suite", &args.suite])
            .args(["--episodes", &args.eval_episodes.to_string()])
            .args(["--seed", &self.eval_seed.to_string()])
            .args(["--replan", &args.replan.to_string()])
            .args(["--batch", &EVAL_BATCH.to_string()])
            .args(["--res", &args.resolution.to_string()])
            .arg("--out")
            .arg(out.join(format!("report-{name}")));
        if let Some(decay) = args.ensemble {
            eval.args(["--ensemble", &decay.to_string()]);
        }
        if let Some(m) = args.eval_max_steps {
            eval.args(["--max-steps", &m.to_string()]);
        }
        run("eval", &mut eval)?;
        // the full report, not the printed summary: it has the episodes the tests pair up
        let path = out.join(format!("report-{name}/report.json"));
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!("cot = {name}: reading the evaluation's {}", path.display())
        })?;
        let report: sim::EvalReport = serde_json::from_str(&text).with_context(|| {
            format!(
                "cot = {name}: {} is not an evaluation report",
                path.display()
            )
        })?;
        println!(
            "      cot = {name}: {:.1} % overall",
            100.0 * report.overall
        );
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rates(solved: &[(&str, usize, usize)]) -> Rates {
        let suites: Vec<SuiteRate> = solved
            .iter()
            .map(|&(name, k, n)| SuiteRate {
                name: name.into(),
                rate: k as f64 / n as f64,
                solved: k,
                episodes: n,
            })
            .collect();
        let overall = suites.iter().map(|s| s.rate).sum::<f64>() / suites.len() as f64;
        Rates {
            suites,
            overall,
            chains: vec![],
        }
    }

    #[test]
    fn teachers_multiply_the_visual_stream_variants() {
        let names = |ablation: bool, teachers: &[&str]| -> Vec<String> {
            let teachers: Vec<String> = teachers.iter().map(|t| t.to_string()).collect();
            variants_of(ablation, &teachers)
                .unwrap()
                .iter()
                .map(Variant::name)
                .collect()
        };
        assert_eq!(names(true, &[]), ["none", "visual", "linguistic", "both"]);
        assert_eq!(
            names(true, &["depth", "pointmap"]),
            [
                "none",
                "visual-depth",
                "visual-pointmap",
                "linguistic",
                "both-depth",
                "both-pointmap"
            ]
        );
        assert_eq!(names(false, &["pointmap"]), ["both-pointmap"]);
        assert_eq!(names(false, &[]), ["both"]);
        let both = Variant {
            mode: CotMode::Both,
            teacher: Some("pointmap".into()),
        };
        assert_eq!(both.label(), "DualCoT (both), pointmap teacher");
        assert!(teacher_override("depth")
            .unwrap()
            .contains("standardize = true"));
    }

    #[test]
    fn the_chain_line_follows_each_link_from_the_one_before() {
        let c = sim::ChainCounts {
            episodes: 30,
            links: vec![(13, 30), (2, 13), (0, 1)],
        };
        assert_eq!(
            chain_line("DualCoT (both)", "long", &c),
            "DualCoT (both) on long: 1st sub-task done in 13 of 30 episodes, the 2nd in 2 of the \
             13 that got to it, the 3rd in 0 of the 1 that got to it"
        );
    }

    #[test]
    fn a_few_solved_episodes_are_not_clearly_above_random() {
        let random = rates(&[("spatial", 0, 30), ("long", 0, 30)]);
        // 19 of 30 is far above 0 of 30; 3 of 30 is not (p 0.12), 12 of 120 against 0 of 120 is
        let trained = rates(&[("spatial", 19, 30), ("long", 3, 30)]);
        assert_eq!(
            versus_random("both", &trained, &random),
            "both against random, one-sided Fisher exact p: spatial < 0.001, long 0.119; above it \
             at p < 0.05 on spatial, not on long"
        );
        let more = rates(&[("spatial", 19, 30), ("long", 12, 120)]);
        let random120 = rates(&[("spatial", 0, 30), ("long", 0, 120)]);
        assert!(versus_random("both", &more, &random120).ends_with("at p < 0.05 on every suite"));
        let few = rates(&[("spatial", 1, 30), ("long", 0, 30)]);
        assert!(versus_random("both", &few, &random).ends_with("on none (spatial, long)"));
    }

    #[test]
    fn the_interval_table_prints_counts_and_bounds() {
        let random = rates(&[("spatial", 0, 30), ("long", 0, 30)]);
        let trained = rates(&[("spatial", 19, 30), ("long", 3, 30)]);
        let t = interval_table(&[("random", &random), ("DualCoT (both)", &trained)]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines[0], "| method | spatial | long |");
        assert_eq!(lines[1], "|---|---:|---:|");
        assert_eq!(lines[2], "| random | 0/30 (0.0–11.4) | 0/30 (0.0–11.4) |");
        assert_eq!(
            lines[3],
            "| DualCoT (both) | 19/30 (45.5–78.1) | 3/30 (3.5–25.6) |"
        );
        assert!(table(&[("random", &random)]).starts_with("| method | spatial | long | avg |"));
    }
}
