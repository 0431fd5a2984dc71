//! `dualcot probe train | eval`: the depth probe on a checkpoint's frozen H_vis (inspect::probe);
//! `probe position` is in `probe_position`.

use anyhow::{bail, Context, Result};
use data::dataset::LeRobotDataset;
use inspect::explain::Explainer;
use inspect::frames::{evenly_spaced, read_frames, Frame};
use inspect::probe::{train_probe, DepthProbe, ProbeConfig, ProbeScores, ProbeTrainConfig};
use models::pipeline::parse_device;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Subcommand)]
pub enum ProbeCommand {
    /// Train a depth probe on the frozen H_vis of a checkpoint against a dataset's teacher depth.
    Train(TrainArgs),
    /// Score a trained probe and the constant-depth baselines on a dataset.
    Eval(EvalArgs),
    /// Read the 3-D position of the object an instruction names from checkpoints' frozen
    /// H_vis and image tokens with a linear probe, on the simulator's expert episodes.
    Position(crate::probe_position::PositionArgs),
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Checkpoint directory (or a training output directory: its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// LeRobot dataset with the checkpoint's cameras and a depth camera.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Held-out dataset the probe is scored on after training.
    #[arg(long)]
    pub eval_dataset: Option<PathBuf>,
    /// Training frames, spread evenly over --dataset.
    #[arg(long, default_value_t = 4096)]
    pub frames: usize,
    /// Held-out frames, spread evenly over --eval-dataset.
    #[arg(long, default_value_t = 1024)]
    pub eval_frames: usize,
    /// Output directory for depth_probe.safetensors / depth_probe.json [default:
    /// <checkpoint>/depth_probe].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Output grid: `N` (N x N) or `RxC`.
    #[arg(long, default_value = "16")]
    pub grid: String,
    /// Hidden width of the probe (one GELU layer); 0 = linear.
    #[arg(long, default_value_t = 256)]
    pub hidden: i64,
    #[arg(long, default_value_t = 1500)]
    pub steps: u64,
    #[arg(long, default_value_t = 256)]
    pub batch_size: i64,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.05)]
    pub weight_decay: f64,
    /// Share of the training frames (the last ones) held back to pick the best step.
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Dataset camera with the teacher depth [default: the checkpoint's depth-teacher camera,
    /// else observation.images.depth].
    #[arg(long)]
    pub depth_camera: Option<String>,
    /// Depths at or beyond this many metres are misses (the simulator renders misses at 10 m).
    #[arg(long, default_value_t = 10.0)]
    pub max_depth: f32,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Print the report as one JSON object last.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Probe directory [default: <checkpoint>/depth_probe].
    #[arg(long)]
    pub probe: Option<PathBuf>,
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long, default_value_t = 1024)]
    pub frames: usize,
    /// Dataset camera with the teacher depth [default: the one the probe was trained on].
    #[arg(long)]
    pub depth_camera: Option<String>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: ProbeCommand) -> Result<()> {
    match cmd {
        ProbeCommand::Train(args) => train(&args),
        ProbeCommand::Eval(args) => eval(&args),
        ProbeCommand::Position(args) => crate::probe_position::run(&args),
    }
}

/// `N` or `RxC`.
pub fn parse_grid(s: &str) -> Result<[i64; 2]> {
    let parts: Vec<&str> = s.split(['x', 'X']).collect();
    let nums = parts
        .iter()
        .map(|p| p.trim().parse::<i64>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .ok()
        .filter(|v| v.iter().all(|&n| n > 0));
    match nums.as_deref() {
        Some([n]) => Ok([*n, *n]),
        Some([r, c]) => Ok([*r, *c]),
        _ => bail!("--grid `{s}`: expected N or RxC with positive integers"),
    }
}

/// The depth camera: given, else the checkpoint's depth teacher, else the sim's agent depth.
fn depth_camera(ex: &Explainer, ds: &LeRobotDataset, given: Option<&str>) -> Result<String> {
    let cam = given
        .map(str::to_owned)
        .or_else(|| ex.schema.depth_camera.clone())
        .unwrap_or_else(|| "observation.images.depth".into());
    if !ds.info.features.contains_key(&cam) {
        let visual: Vec<&str> = ds
            .info
            .features
            .iter()
            .filter(|(_, f)| f.is_visual())
            .map(|(k, _)| k.as_str())
            .collect();
        bail!(
            "{}: no depth camera `{cam}` for the probe's teacher depth (cameras: {}); pass \
             --depth-camera KEY",
            ds.root.display(),
            visual.join(", ")
        );
    }
    Ok(cam)
}

fn open(path: &Path) -> Result<LeRobotDataset> {
    LeRobotDataset::open(path).with_context(|| format!("opening dataset {}", path.display()))
}

fn frames_of(ex: &Explainer, ds: &LeRobotDataset, camera: &str, n: usize) -> Result<Vec<Frame>> {
    if n == 0 {
        bail!("the number of frames must be at least 1");
    }
    Ok(read_frames(
        ds,
        &ex.schema,
        Some(camera),
        &evenly_spaced(ds.len(), n),
    )?)
}

fn print_scores(what: &str, s: &ProbeScores) {
    println!(
        "{what:<9} {:>6} frames  RMSE probe {:.4} m | per-cell mean {:.4} m | global mean {:.4} m   \
         abs-rel probe {:.4} | {:.4} | {:.4}",
        s.frames,
        s.probe.rmse,
        s.cell_mean_baseline.rmse,
        s.global_mean_baseline.rmse,
        s.probe.abs_rel,
        s.cell_mean_baseline.abs_rel,
        s.global_mean_baseline.abs_rel
    );
}

fn train(args: &TrainArgs) -> Result<()> {
    let device = parse_device(&args.device)?;
    let grid = parse_grid(&args.grid)?;
    let ex = Explainer::load(&args.checkpoint, device)?;
    let ds = open(&args.dataset)?;
    let camera = depth_camera(&ex, &ds, args.depth_camera.as_deref())?;
    let started = Instant::now();
    let frames = frames_of(&ex, &ds, &camera, args.frames)?;
    let set = ex.probe_set(&frames, grid, args.max_depth)?;
    let first = &frames[0];
    let depth_size = first.depth.as_ref().map(|d| d.size()).unwrap_or_default();
    let h = set.h_vis.size();
    let config = ProbeConfig {
        queries: h[1],
        width: h[2],
        grid,
        hidden: args.hidden,
        max_depth: args.max_depth,
        frame_size: [first.images[0].width(), first.images[0].height()],
        depth_size: [depth_size[1] as u32, depth_size[0] as u32],
        depth_camera: camera.clone(),
    };
    let extract_s = started.elapsed().as_secs_f64();
    let tc = ProbeTrainConfig {
        steps: args.steps,
        batch_size: args.batch_size,
        lr: args.lr,
        weight_decay: args.weight_decay,
        val_fraction: args.val_fraction,
        seed: args.seed,
    };
    let started = Instant::now();
    let (probe, log) = train_probe(config, &set, &tc, device)?;
    let losses = &log.losses;
    let train_s = started.elapsed().as_secs_f64();
    let train_scores = probe.evaluate(&set)?;
    let held = match &args.eval_dataset {
        Some(path) => {
            let eds = open(path)?;
            let frames = frames_of(&ex, &eds, &camera, args.eval_frames)?;
            for f in &frames {
                inspect::explain::check_frame_size(&probe, f)?;
            }
            Some(probe.evaluate(&ex.probe_set(&frames, grid, args.max_depth)?)?)
        }
        None => None,
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| ex.checkpoint.join("depth_probe"));
    let kind = if args.hidden > 0 {
        format!("MLP (hidden {})", args.hidden)
    } else {
        "linear".into()
    };
    let report = serde_json::json!({
        "checkpoint": ex.checkpoint,
        "dataset": args.dataset,
        "eval_dataset": args.eval_dataset,
        "depth_camera": camera,
        "probe": kind,
        "train_config": tc,
        "extract_seconds": extract_s,
        "train_seconds": train_s,
        "loss_first": losses.first(),
        "loss_last": losses.last(),
        "fit_frames": log.fit_frames,
        "val_frames": log.val_frames,
        "best_step": log.best_step,
        "validation_mse": log.validation,
        "train": train_scores,
        "held_out": held,
        "baselines": "cell_mean: each grid cell predicted as its mean over the training frames; \
                      global_mean: every cell predicted as the mean depth of all training cells",
    });
    probe.save(&out, &report)?;
    println!(
        "depth probe ({kind}, {}x{} grid, H_vis {}x{}) on {} frames of {} (`{camera}`): features \
         {extract_s:.1} s, {} steps {train_s:.1} s, loss {:.5} -> {:.5}, kept step {} of the \
         lowest validation MSE ({} fit / {} validation frames)",
        grid[0],
        grid[1],
        probe.config.queries,
        probe.config.width,
        set.len(),
        args.dataset.display(),
        args.steps,
        losses.first().copied().unwrap_or(f64::NAN),
        losses.last().copied().unwrap_or(f64::NAN),
        log.best_step,
        log.fit_frames,
        log.val_frames,
    );
    print_scores("train+val", &train_scores);
    if let Some(h) = &held {
        print_scores("held-out", h);
    }
    println!("saved {}", out.display());
    if args.json {
        println!("{report}");
    }
    Ok(())
}

fn eval(args: &EvalArgs) -> Result<()> {
    let device = parse_device(&args.device)?;
    let ex = Explainer::load(&args.checkpoint, device)?;
    let dir = args
        .probe
        .clone()
        .unwrap_or_else(|| ex.checkpoint.join("depth_probe"));
    let probe = DepthProbe::load(&dir, device)
        .with_context(|| format!("loading the depth probe from {}", dir.display()))?;
    let ds = open(&args.dataset)?;
    let camera = args
        .depth_camera
        .clone()
        .unwrap_or_else(|| probe.config.depth_camera.clone());
    let camera = depth_camera(&ex, &ds, Some(&camera))?;
    let frames = frames_of(&ex, &ds, &camera, args.frames)?;
    for f in &frames {
        inspect::explain::check_frame_size(&probe, f)?;
    }
    let scores =
        probe.evaluate(&ex.probe_set(&frames, probe.config.grid, probe.config.max_depth)?)?;
    print_scores("eval", &scores);
    if args.json {
        println!("{}", serde_json::to_string(&scores)?);
    }
    Ok(())
}
