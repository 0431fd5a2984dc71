//! `dualcot sim ...`: the embedded tabletop benchmark (render scenes, evaluate policies,
//! time the renderer). Parsing and printing only; the work is done by the `sim` crate.

use anyhow::{Context, Result};
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum SimCommand {
    /// Write PNGs (agent + wrist camera, RGB + depth) of a task's first initial states.
    Render {
        /// spatial, object, goal or long.
        #[arg(long, default_value = "spatial")]
        suite: String,
        /// Task index within the suite (see `dualcot sim tasks`).
        #[arg(long, default_value_t = 0)]
        task: usize,
        /// How many initial states (from 0).
        #[arg(long, default_value_t = 3)]
        count: usize,
        /// Image side in pixels.
        #[arg(long, default_value_t = 64)]
        res: u32,
        #[arg(long, default_value = "runs/sim_render")]
        out: PathBuf,
    },
    /// Closed-loop evaluation of a built-in policy over the suites.
    Eval {
        /// expert, random, noop, or a checkpoint / training output directory (default expert).
        #[arg(long, conflicts_with = "server")]
        policy: Option<String>,
        /// Drive a served policy instead (`dualcot serve`, or any openpi-protocol server),
        /// e.g. ws://127.0.0.1:8000. A `dualcot serve --seed S` reproduces `--policy DIR --seed
        /// S --batch 1` exactly: each connection samples from its own generator of S.
        #[arg(long)]
        server: Option<String>,
        /// Sent to the server as `Authorization: Api-Key <key>`.
        #[arg(long, requires = "server")]
        api_key: Option<String>,
        /// Seconds to wait for the server's reply to one query.
        #[arg(long, default_value_t = 120.0, requires = "server")]
        server_timeout: f64,
        /// A suite, a comma-separated list, or "all".
        #[arg(long, default_value = "all")]
        suite: String,
        /// Episodes per task (1..=50). The defaults of this and of --seed, --replan, --batch and
        /// --res are the demo's evaluation protocol: `sim eval --policy <the demo's
        /// train-both>` re-runs the demo's evaluation.
        #[arg(long, default_value_t = sim::eval::protocol::EPISODES_PER_TASK)]
        episodes: usize,
        /// Initial-state offset (episode e of a task starts from state (seed + e) mod 50; the
        /// demo's demonstrations take 0..20); also seeds a checkpoint policy's sampling noise.
        #[arg(long, default_value_t = sim::eval::protocol::SEED)]
        seed: u64,
        /// Actions executed from each chunk before the policy is queried again.
        #[arg(long, default_value_t = sim::eval::protocol::REPLAN)]
        replan: usize,
        /// Temporal ensembling: execute the mean of every chunk's prediction for a step,
        /// weighted exp(-DECAY * age in steps), instead of the newest chunk alone (at 1 with
        /// `--replan 2` the newest chunk carries 87 %; 0 is the plain mean). Off when omitted.
        #[arg(long, value_name = "DECAY")]
        ensemble: Option<f32>,
        /// Consecutive episodes of a suite run in lockstep, their observations batched into
        /// one forward pass (checkpoint policies; the others run one at a time). Sampling
        /// noise comes from one generator seeded by --seed, one row per observation in batch
        /// order, so only 1 reproduces a `--server` run exactly.
        #[arg(long, default_value_t = sim::eval::protocol::BATCH)]
        batch: usize,
        /// Image side in pixels for policies that look at images.
        #[arg(long, default_value_t = sim::eval::protocol::RESOLUTION)]
        res: u32,
        /// `random`: also evaluate the random policy on the same episodes and test the policy
        /// against it in the report (one-sided Fisher exact, per suite), as the demo does;
        /// `none`: do not.
        #[arg(long, default_value = "random")]
        baseline: String,
        /// Step budget of every episode (default: each suite's own).
        #[arg(long)]
        max_steps: Option<usize>,
        /// Write one JSON line per episode start and per query (step, state, chunk, and the
        /// noise-free expert's CoT for the state reached) here. Episodes then run one at a
        /// time whatever --batch says (a trace follows one episode between resets).
        #[arg(long)]
        trace: Option<PathBuf>,
        /// With --trace: also write the camera frames of every query here as PNGs
        /// (e<episode>_s<step>_agent.png / _wrist.png), for `dualcot explain --image --wrist`.
        #[arg(long, requires = "trace")]
        trace_frames: Option<PathBuf>,
        /// Write report.md, report.json, summary.json, success.png and rollouts.png here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print one JSON summary object as the last line of output.
        #[arg(long)]
        json: bool,
        /// Where a checkpoint policy runs: cpu, cuda, cuda:N.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// A checkpoint policy's weights and compute dtype: f32 or bf16.
        #[arg(long, default_value = "f32")]
        dtype: String,
    },
    /// Record expert demonstrations as a LeRobot v3.0 dataset.
    Record(crate::sim_record::RecordArgs),
    /// List the suites and their tasks.
    Tasks,
    /// Compare the variants evaluated under a run directory (`<DIR>/seed-<s>/report-<variant>/
    /// report.json`, as `demo --ablation --seeds` writes it): success per seed and pooled over
    /// seeds with 95 % Wilson intervals, and one-sided exact McNemar tests on the episodes two
    /// variants both played, pooled over their seeds.
    Compare {
        dir: PathBuf,
        /// A comparison `A:B` (is A above B?); repeatable. Default: each visual-stream variant
        /// against `none`, each two-stream variant against `linguistic`, and each teacher
        /// against the first, per stream.
        #[arg(long = "pair", value_name = "A:B")]
        pairs: Vec<String>,
        /// Also write the tables to this markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Rendered steps per second (one core, both cameras, RGB + depth).
    Bench {
        #[arg(long, default_value_t = 64)]
        res: u32,
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[arg(long, default_value_t = 5)]
        runs: usize,
    },
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Render {
            suite,
            task,
            count,
            res,
            out,
        } => {
            let suite = sim::Suite::parse(&suite)?;
            let renderer = sim::Renderer::new(res, res)?;
            let t = suite.task(task)?;
            println!("{} task {}: {}", suite, task, t.instruction);
            let files = sim::report::write_initial_states(suite, task, count, &renderer, &out)
                .with_context(|| format!("rendering into {}", out.display()))?;
            for f in &files {
                println!("wrote {}", f.display());
            }
            Ok(())
        }
        SimCommand::Eval {
            policy,
            server,
            api_key,
            server_timeout,
            suite,
            episodes,
            seed,
            replan,
            ensemble,
            batch,
            res,
            baseline,
            max_steps,
            trace,
            trace_frames,
            out,
            json,
            device,
            dtype,
        } => {
            let report_policy_is_random = server.is_none() && policy.as_deref() == Some("random");
            let mut p: Box<dyn sim::Policy> = match (server, policy) {
                (Some(url), _) => {
                    let timeout = std::time::Duration::try_from_secs_f64(server_timeout)
                        .ok()
                        .filter(|t| !t.is_zero())
                        .with_context(|| {
                            format!("--server-timeout must be a positive number of seconds, got {server_timeout}")
                        })?;
                    Box::new(crate::sim_remote::ServerPolicy::connect(
                        &url,
                        api_key.as_deref(),
                        timeout,
                    )?)
                }
                (None, Some(dir)) if std::path::Path::new(&dir).is_dir() => {
                    // the generator `serve --seed` gives a connection: the same noise in both
                    let p = crate::sim_policy::CheckpointPolicy::load(
                        std::path::Path::new(&dir),
                        models::pipeline::parse_device(&device)?,
                        models::pipeline::parse_dtype(&dtype)?,
                        seed,
                    )?;
                    Box::new(p)
                }
                (None, name) => sim::make_policy(name.as_deref().unwrap_or("expert"), seed)?,
            };
            if let Some(path) = &trace {
                if batch > 1 {
                    eprintln!("--trace runs episodes one at a time; --batch {batch} is not used");
                }
                p = Box::new(crate::sim_trace::TracingPolicy::new(
                    p,
                    path,
                    trace_frames.as_deref(),
                )?);
            }
            if max_steps == Some(0) {
                anyhow::bail!("--max-steps must be at least 1");
            }
            let cfg = sim::EvalConfig {
                suites: sim::Suite::parse_list(&suite)?,
                episodes_per_task: episodes,
                seed,
                replan,
                ensemble,
                batch,
                renderer: sim::Renderer::new(res, res)?,
                max_steps,
                ..sim::EvalConfig::default()
            };
            let baseline = match baseline.as_str() {
                "none" => None,
                // the random policy against itself says nothing
                "random" if report_policy_is_random => None,
                "random" => Some(sim::evaluate(
                    sim::make_policy("random", seed)?.as_mut(),
                    &cfg,
                )?),
                other => anyhow::bail!("--baseline {other}: random or none"),
            };
            let report = sim::evaluate(p.as_mut(), &cfg)?;
            print!("{}", report.table());
            print!("\ngripper closings:\n{}", report.grasp_table());
            print!("\nagreement with the expert:\n{}", report.agreement_table());
            if let Some(dir) = out {
                let files = sim::write_report_against(&report, baseline.as_ref(), &dir)
                    .with_context(|| format!("writing the report into {}", dir.display()))?;
                for f in &files {
                    println!("wrote {}", f.display());
                }
            }
            if json {
                println!("{}", report.summary_json());
            }
            Ok(())
        }
        SimCommand::Record(args) => crate::sim_record::run(&args),
        SimCommand::Tasks => {
            for s in sim::Suite::ALL {
                println!(
                    "{} ({} initial states per task, max {} steps)",
                    s,
                    sim::INIT_STATES,
                    s.max_steps()
                );
                for t in s.tasks() {
                    println!("  {:>2}  {}", t.index, t.instruction);
                }
            }
            Ok(())
        }
        SimCommand::Compare { dir, pairs, out } => {
            let ablation = sim::Ablation::load(&dir)?;
            let pairs = if pairs.is_empty() {
                ablation.default_pairs()
            } else {
                pairs
                    .iter()
                    .map(|p| {
                        p.split_once(':')
                            .map(|(a, b)| (a.to_string(), b.to_string()))
                            .with_context(|| format!("--pair {p:?}: expected A:B"))
                    })
                    .collect::<Result<_>>()?
            };
            let md = ablation.markdown(&pairs)?;
            print!("{md}");
            if let Some(out) = out {
                std::fs::write(&out, &md).with_context(|| format!("writing {}", out.display()))?;
                println!("\nwrote {}", out.display());
            }
            Ok(())
        }
        SimCommand::Bench { res, steps, runs } => {
            let r =
                sim::bench::rendered_steps_per_second(sim::Renderer::new(res, res)?, steps, runs)?;
            println!(
                "{}x{}, 2 cameras, RGB + depth, 1 thread: median {:.0} steps/s over {} runs of {} steps",
                r.width,
                r.height,
                r.median_steps_per_s,
                r.runs.len(),
                r.steps_per_run
            );
            Ok(())
        }
    }
}
