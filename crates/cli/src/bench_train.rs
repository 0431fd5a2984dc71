//! `dualcot bench train`: training throughput (ms/step, samples/s) of a preset config on a
//! recorded dataset, with the teacher-feature cache off and on and, with `--data-parallel
//! 1,2`, one copy of the policy against two on as many threads, alternating in the same run.
//! Each step's time is what `dualcot train` logs as `step_ms` (loading + batching + the step);
//! `batch_ms` is the batching part on the training thread, where the live teacher runs.
//! `--nproc 1,2` times process layouts instead ([`crate::bench_train_ranks`]).

use anyhow::{bail, Context, Result};
use models::bench::Timings;
use std::path::{Path, PathBuf};
use train::config::TrainConfig;

#[derive(clap::Args)]
pub struct TrainBenchArgs {
    /// Training config (TOML); its model is what gets timed.
    #[arg(long, default_value = "configs/sim_tiny.toml")]
    config: PathBuf,
    /// A LeRobot dataset; default: one expert episode per task of the `goal` suite, recorded
    /// with `dualcot sim record` into a temporary directory.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Timed steps per run (after the warm-up).
    #[arg(long, default_value_t = 20)]
    steps: u64,
    #[arg(long, default_value_t = 3)]
    warmup: u64,
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    /// Runs per mode (off, on, then on, off, ...). Two by default, so each setting goes first
    /// once: with one round the second run often times slower whichever setting it is.
    #[arg(long, default_value_t = 2)]
    rounds: usize,
    /// CPU threads for libtorch. One by default: on a shared machine, a libtorch thread that
    /// gets descheduled stalls the others at every barrier and the step times scatter by 10x.
    /// Runs with `optim.data_parallel` > 1 use one thread per copy instead.
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// `optim.data_parallel` values to time against each other (e.g. `1,2`); the first is the
    /// baseline of the printed ratios. Default: the config's.
    #[arg(long, value_delimiter = ',')]
    data_parallel: Vec<usize>,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// More config overrides, as `dualcot train --set`.
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
    /// Precisions to time against each other (`f32,bf16-mixed`), each setting in a child
    /// process with its peak memory; with `--activation-checkpointing` / `--vlm-preset` the
    /// grid of all combinations.
    #[arg(long, value_delimiter = ',')]
    precision: Vec<String>,
    /// Activation checkpointing settings of the grid (`none,layers`).
    #[arg(long, value_delimiter = ',')]
    activation_checkpointing: Vec<String>,
    /// VLM presets of the grid (`demo,deep`; `models::presets`), in place of the config's VLM.
    #[arg(long, value_delimiter = ',')]
    vlm_preset: Vec<String>,
    /// Camera resolution of the dataset recorded when `--dataset` is not given.
    #[arg(long, default_value_t = 64)]
    res: u32,
    /// Rank counts to time `dualcot train` with under torchrun (Gloo, one libtorch thread per
    /// rank), e.g. `1,2`, next to one process with `optim.data_parallel` = the largest and one
    /// with that many libtorch threads.
    #[arg(long, value_delimiter = ',')]
    nproc: Vec<usize>,
    /// Internal: run one setting of the grid and report it as JSON.
    #[arg(long, hide = true)]
    child_setting: bool,
}

/// The overrides every timed run gets: its dataset, output directory, step counts, batch,
/// logging of every step, one checkpoint at the end, a short aux-LM pretraining.
fn run_sets(args: &TrainBenchArgs, dataset: &Path, out: &Path) -> Vec<String> {
    vec![
        format!("data.dataset={}", dataset.display()),
        format!("output.dir={}", out.display()),
        format!("optim.steps={}", args.warmup + args.steps),
        format!("optim.batch_size={}", args.batch_size),
        "output.log_every=1".into(),
        format!("output.checkpoint_every={}", args.warmup + args.steps),
        "model.aux_pretrain_steps=10".into(),
    ]
}

pub fn run(args: &TrainBenchArgs) -> Result<()> {
    let start_bytes = train::memory::rss().map_or(0, |(now, _)| now);
    if args.steps == 0 || args.rounds == 0 {
        bail!("--steps and --rounds must be positive");
    }
    let device = models::pipeline::parse_device(&args.device)?;
    tch::set_num_threads(args.threads);
    let scratch = std::env::temp_dir().join(format!("dualcot-bench-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    if args.child_setting {
        let dataset = args
            .dataset
            .as_ref()
            .context("a child setting runs on --dataset")?;
        let mut sets = run_sets(args, dataset, &scratch.join("run"));
        sets.extend(args.overrides.iter().cloned());
        let cfg = TrainConfig::load(&args.config, &sets)?;
        let report = crate::bench_train_settings::child(&cfg, device, args.warmup, start_bytes)?;
        let _ = std::fs::remove_dir_all(&scratch);
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    let dataset = match &args.dataset {
        Some(d) => d.clone(),
        None => {
            let d = scratch.join("demos");
            crate::sim_record::run(&crate::sim_record::RecordArgs::new(&d, "goal", 1, args.res))
                .context("recording the benchmark's dataset")?;
            d
        }
    };
    if !args.nproc.is_empty() {
        let mut sets = run_sets(args, &dataset, &scratch);
        sets.retain(|s| !s.starts_with("output.dir="));
        sets.extend(args.overrides.iter().cloned());
        let bench = crate::bench_train_ranks::RanksBench {
            config: args.config.clone(),
            batch_size: args.batch_size,
            steps: args.steps,
            warmup: args.warmup,
            rounds: args.rounds,
            json: args.json,
            device: args.device.clone(),
            sets,
        };
        let r = crate::bench_train_ranks::run(&bench, &args.nproc, &dataset, &scratch);
        let _ = std::fs::remove_dir_all(&scratch);
        return r;
    }
    if !(args.precision.is_empty()
        && args.activation_checkpointing.is_empty()
        && args.vlm_preset.is_empty())
    {
        return run_grid(args, &dataset, &scratch);
    }
    let frames = data::dataset::LeRobotDataset::open(&dataset)?.len();
    let copies = if args.data_parallel.is_empty() {
        vec![
            TrainConfig::load(&args.config, &args.overrides)?
                .optim
                .data_parallel,
        ]
    } else {
        args.data_parallel.clone()
    };
    // [copies][cache off, on][step_ms, batch_ms]
    let mut times: Vec<[[Vec<f64>; 2]; 2]> = vec![Default::default(); copies.len()];
    let mut cache_build: Option<train::teacher_cache::CacheStatus> = None;
    for round in 0..args.rounds {
        // alternate which setting goes first, so warm-up effects do not favour one
        let mut runs: Vec<(usize, usize)> =
            (0..copies.len()).flat_map(|c| [(c, 0), (c, 1)]).collect();
        if round % 2 == 1 {
            runs.reverse();
        }
        for (c, mode) in runs {
            let cached = mode == 1;
            let out = scratch.join(format!(
                "run-{round}-{}-{}",
                copies[c],
                if cached { "on" } else { "off" }
            ));
            let mut sets = run_sets(args, &dataset, &out);
            sets.push(format!("data.teacher_cache={cached}"));
            sets.push(format!(
                "data.teacher_cache_dir={}",
                scratch.join("cache").display()
            ));
            sets.extend(args.overrides.iter().cloned());
            sets.push(format!("optim.data_parallel={}", copies[c]));
            let cfg = TrainConfig::load(&args.config, &sets)?;
            if cached && cfg.model.teacher.is_none() {
                bail!(
                    "{}: the config has no teacher to cache",
                    args.config.display()
                );
            }
            let summary = train::run::run(&cfg, train::run::Start::New, device, false)?;
            if let Some(c) = summary.teacher_cache.filter(|c| c.built.is_some()) {
                cache_build = Some(c);
            }
            let records = train::metrics::MetricsLog::read(&out.join(train::run::METRICS_FILE))?;
            for (k, field) in ["step_ms", "batch_ms"].into_iter().enumerate() {
                times[c][mode][k].extend(crate::bench_train_settings::per_step(
                    &records,
                    field,
                    args.warmup,
                ));
            }
        }
    }
    // [copies][cache off, on] -> (step, batching)
    let timings: Vec<[(Timings, Timings); 2]> = times
        .into_iter()
        .map(|m| m.map(|[step, batch]| (Timings::from_samples(step), Timings::from_samples(batch))))
        .collect();
    let samples_per_s = |t: &Timings| args.batch_size as f64 * 1e3 / t.median_ms;
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "training throughput: {}, batch {}, {} timed steps after {} warm-up per run, {} round(s); \
         dataset {} ({frames} frames); {device:?}, {} libtorch threads (1 per copy when \
         optim.data_parallel > 1), {cores} cores",
        args.config.display(),
        args.batch_size,
        args.steps,
        args.warmup,
        args.rounds,
        dataset.display(),
        args.threads
    );
    println!(
        "| data parallel | teacher cache | median ms/step | p10 | p90 | samples/s | batching ms/step | steps |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (c, modes) in timings.iter().enumerate() {
        for (label, (t, b)) in ["off", "on"].iter().zip(modes) {
            println!(
                "| {} | {label} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {} |",
                copies[c],
                t.median_ms,
                t.p10_ms,
                t.p90_ms,
                samples_per_s(t),
                b.median_ms,
                t.runs
            );
        }
    }
    let ratio = |a: &Timings, b: &Timings| samples_per_s(a) / samples_per_s(b);
    for (c, [(off, off_batch), (on, on_batch)]) in timings.iter().enumerate() {
        println!(
            "data parallel {}: cache on / off: {:.3}x samples/s; saved per step (medians): {:.1} ms \
             of the step, {:.2} ms of the batching (images, tokens, teacher features on the \
             training thread)",
            copies[c],
            ratio(on, off),
            off.median_ms - on.median_ms,
            off_batch.median_ms - on_batch.median_ms
        );
    }
    for c in 1..copies.len() {
        println!(
            "data parallel {} / {}: {:.3}x samples/s with the cache off, {:.3}x with it on",
            copies[c],
            copies[0],
            ratio(&timings[c][0].0, &timings[0][0].0),
            ratio(&timings[c][1].0, &timings[0][1].0)
        );
    }
    if let Some(c) = &cache_build {
        let bytes = std::fs::metadata(&c.path).map_or(0, |m| m.len());
        println!(
            "the cache was built once: {} frames in {:.2} s, {:.1} MB",
            c.frames,
            c.seconds,
            bytes as f64 / 1e6
        );
    }
    if args.json {
        let [(off, off_batch), (on, on_batch)] = &timings[0];
        let rows: Vec<serde_json::Value> = timings
            .iter()
            .enumerate()
            .flat_map(|(c, modes)| {
                ["off", "on"]
                    .iter()
                    .zip(modes)
                    .map(|(label, (t, b))| {
                        serde_json::json!({
                            "data_parallel": copies[c],
                            "teacher_cache": label,
                            "step": t,
                            "batching": b,
                            "samples_per_s": samples_per_s(t),
                        })
                    })
                    .collect::<Vec<_>>()
            })
            .collect();
        let summary = serde_json::json!({
            "config": args.config,
            "batch_size": args.batch_size,
            "frames": frames,
            "device": format!("{device:?}"),
            "threads": args.threads,
            "cores": cores,
            "data_parallel": copies[0],
            "cache_off": off,
            "cache_on": on,
            "batching_off": off_batch,
            "batching_on": on_batch,
            "samples_per_s_off": samples_per_s(off),
            "samples_per_s_on": samples_per_s(on),
            "ratio_on_over_off": ratio(on, off),
            "rows": rows,
            "cache_build_seconds": cache_build.as_ref().map(|c| c.seconds),
        });
        println!("{summary}");
    }
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(())
}

/// The precision × checkpointing × preset grid, one child process per setting.
fn run_grid(args: &TrainBenchArgs, dataset: &Path, scratch: &Path) -> Result<()> {
    use crate::bench_train_settings::{grid, report, run_child};
    let settings = grid(
        &args.vlm_preset,
        &args.precision,
        &args.activation_checkpointing,
    );
    let mut base = vec![
        "--config".to_string(),
        args.config.display().to_string(),
        "--dataset".into(),
        dataset.display().to_string(),
        "--steps".into(),
        args.steps.to_string(),
        "--warmup".into(),
        args.warmup.to_string(),
        "--batch-size".into(),
        args.batch_size.to_string(),
        "--threads".into(),
        args.threads.to_string(),
        "--device".into(),
        args.device.clone(),
        "--set".into(),
        format!("data.teacher_cache_dir={}", scratch.join("cache").display()),
    ];
    for s in &args.overrides {
        base.push("--set".into());
        base.push(s.clone());
    }
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "training step by setting: {}, batch {}, {} timed steps after {} warm-up, dataset {}, \
         {} libtorch threads, {cores} cores; each setting in its own process",
        args.config.display(),
        args.batch_size,
        args.steps,
        args.warmup,
        dataset.display(),
        args.threads
    );
    let mut rows = Vec::new();
    for s in settings {
        eprintln!(
            "  {} / {} / {} ...",
            s.preset.as_deref().unwrap_or("config"),
            s.precision,
            s.activation_checkpointing
        );
        let r = run_child(&base, &s)?;
        rows.push((s, r));
    }
    let json = report(&rows, &args.config);
    let _ = std::fs::remove_dir_all(scratch);
    if args.json {
        println!("{}", serde_json::json!({ "settings": json }));
    }
    Ok(())
}
