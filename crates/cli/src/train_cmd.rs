//! `dualcot train --config run.toml [--set key=value ...] [--resume | --overwrite]`.

use anyhow::Result;
use models::pipeline::parse_device;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Run configuration (TOML); presets in configs/.
    #[arg(long)]
    config: PathBuf,
    /// Override a config value, e.g. --set optim.steps=100 --set data.dataset=/data/libero.
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Continue the run in the output directory from its newest checkpoint (a directory
    /// without a run starts one); the config may change only the keys a resume allows.
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Remove the files of the run already in the output directory (its checkpoints, metrics,
    /// plots, aux LM, config and normalisation; nothing else) and start a new run.
    #[arg(long)]
    overwrite: bool,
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
    /// With --plan: plan one of N ranks (one GPU each), each taking optim.batch_size / N.
    #[arg(long, requires = "plan", default_value_t = 1)]
    world_size: usize,
    /// With --plan: optim.zero for the plan (0: whole optimizer per rank, 1: sharded).
    #[arg(long, requires = "plan")]
    zero: Option<u8>,
}

fn plan(args: &TrainArgs, cfg: &train::config::TrainConfig) -> Result<()> {
    let mut cfg = cfg.clone();
    if let Some(z) = args.zero {
        cfg.optim.zero = z;
    }
    let cfg = &cfg;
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
    let input = train::memory_plan::resolve(cfg, frames, memory, args.world_size)?;
    let plan = train::memory_plan::plan(&input);
    println!(
        "memory plan of {} ({}, activation checkpointing {}, micro-batch {}, per device of {} \
         rank(s), ZeRO-{})",
        args.config.display(),
        cfg.optim.precision.name(),
        if input.checkpointing {
            "layers"
        } else {
            "none"
        },
        input.micro_batch,
        input.world_size,
        u8::from(input.zero)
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
    let mut device = parse_device(&args.device)?;
    // under torchrun/srun each rank trains on its own GPU: LOCAL_RANK's
    if let (true, Some(l)) = (device.is_cuda(), dist::Launch::from_env()?) {
        device = tch::Device::Cuda(l.local_rank);
    }
    let timeout = std::time::Duration::from_secs_f64(cfg.optim.dist_timeout_s);
    let dist = Arc::new(dist::Dist::from_env(device, timeout)?);
    if !dist.is_main() {
        // rank 0 speaks for the job; the others write to stderr, and only on error
        silence_stdout()?;
    }
    let start = match (args.resume, args.overwrite) {
        (true, _) => train::run::Start::Resume,
        (_, true) => train::run::Start::Overwrite,
        _ => train::run::Start::New,
    };
    let summary = train::run::run_on(&cfg, start, device, !args.quiet, dist)?;
    println!(
        "trained {} steps in {:.1} s, final loss {:.4}; checkpoint {}",
        summary.steps,
        summary.wall_seconds,
        summary.final_loss,
        summary.checkpoint.display()
    );
    Ok(())
}

/// Points this process's stdout at /dev/null.
fn silence_stdout() -> Result<()> {
    use std::os::fd::AsRawFd;
    let null = std::fs::OpenOptions::new().write(true).open("/dev/null")?;
    // SAFETY: dup2 onto fd 1 with a descriptor `null` keeps open for the call
    if unsafe { libc::dup2(null.as_raw_fd(), 1) } < 0 {
        return Err(std::io::Error::last_os_error().into());
    }
    Ok(())
}
