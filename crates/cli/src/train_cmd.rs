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
}

pub fn run(args: &TrainArgs) -> Result<()> {
    let cfg = train::config::TrainConfig::load(&args.config, &args.overrides)?;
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
