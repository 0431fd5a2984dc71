//! `dualcot train --config run.toml [--set key=value ...] [--resume]`.

use anyhow::Result;
use models::pipeline::parse_device;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Run configuration (TOML); presets in configs/.
    #[arg(long)]
    config: PathBuf,
    /// Override a config value, e.g. --set optim.steps=100 --set data.dataset=/data/libero.
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Continue from the newest checkpoint in the output directory.
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// No progress bar (logs and CI).
    #[arg(long)]
    quiet: bool,
    /// Print the run's memory plan instead of training: parameters by module, bytes of
    /// weights, master weights, gradients, optimizer moments and activations, the largest
    /// micro-batch that fits `--memory`.
    #[arg(long)]
    plan: bool,
    /// The device memory the plan fits into, e.g. 80GiB (an H100).
    #[arg(long, requires = "plan")]
    memory: Option<String>,
    /// Camera frames the plan assumes when the dataset is not there, HEIGHTxWIDTH.
    #[arg(long, requires = "plan", default_value = "224x224")]
    frame: String,
    /// With --plan: end with one JSON object {"total_bytes", "by_part", "max_batch", ...}.
    #[arg(long, requires = "plan")]
    json: bool,
}

fn plan(args: &TrainArgs, cfg: &train::config::TrainConfig) -> Result<()> {
    let memory = args
        .memory
        .as_deref()
        .map(train::memory::parse_bytes)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--memory: {e}"))?;
    let (h, w) = args
        .frame
        .split_once('x')
        .and_then(|(h, w)| Some((h.trim().parse().ok()?, w.trim().parse().ok()?)))
        .ok_or_else(|| anyhow::anyhow!("--frame `{}` is not HEIGHTxWIDTH", args.frame))?;
    let frames = train::memory_plan::FrameSource { assumed: (h, w) };
    let input = train::memory_plan::resolve(cfg, frames, memory)?;
    let plan = train::memory_plan::plan(&input);
    println!(
        "memory plan of {} ({}, activation checkpointing {}, micro-batch {})",
        args.config.display(),
        cfg.optim.precision.name(),
        if input.checkpointing {
            "layers"
        } else {
            "none"
        },
        input.micro_batch
    );
    print!("{}", train::memory_plan::render(&plan, &input.notes));
    if let Some(c) = input.teacher_cache_bytes {
        println!(
            "teacher cache: {} memory-mapped from disk (host page cache, not device memory)",
            train::memory::gib(c)
        );
    }
    if args.json {
        println!("{}", serde_json::to_string(&plan)?);
    }
    Ok(())
}

pub fn run(args: &TrainArgs) -> Result<()> {
    let cfg = train::config::TrainConfig::load(&args.config, &args.overrides)?;
    if args.plan {
        return plan(args, &cfg);
    }
    let device = parse_device(&args.device)?;
    let summary = train::run::run(&cfg, args.resume, device, !args.quiet)?;
    println!(
        "trained {} steps in {:.1} s, final loss {:.4}; checkpoint {}",
        summary.steps,
        summary.wall_seconds,
        summary.final_loss,
        summary.checkpoint.display()
    );
    Ok(())
}
