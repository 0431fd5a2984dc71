//! `dualcot bench da3`: the DA3 encoder forward (random weights) against the package's own
//! `DinoVisionTransformer` timed in the same run (`python/goldens/bench_da3.py`).

use anyhow::{bail, Result};
use models::bench::{time_runs, Timings};
use models::da3::{Da3Config, Da3Encoder, RefViewStrategy};
use models::pipeline::{parse_device, parse_dtype};
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(clap::Args)]
pub struct Args {
    /// tiny (the parity fixture's shape) or a package model name: da3-small, da3-base, da3-large.
    #[arg(long, default_value = "tiny")]
    preset: String,
    #[arg(long, default_value_t = 504)]
    height: i64,
    #[arg(long, default_value_t = 504)]
    width: i64,
    #[arg(long, default_value_t = 1)]
    views: i64,
    #[arg(long, default_value_t = 10)]
    runs: usize,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Rounds of (dualcot runs, then reference runs); medians pool all rounds.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// CPU threads for libtorch (and the reference).
    #[arg(long, default_value_t = 2)]
    threads: i32,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// A Python with torch + depth-anything-3 (python/goldens/requirements-da3.txt): also time
    /// the package's encoder on the same shapes, in this run (CPU, f32).
    #[arg(long)]
    reference: Option<PathBuf>,
}

fn config(preset: &str) -> Result<Da3Config> {
    Ok(if preset == "tiny" {
        crate::assets::da3_tiny_config()?
    } else {
        Da3Config::preset(preset)?
    })
}

pub fn run(args: &Args) -> Result<()> {
    let device = parse_device(&args.device)?;
    let kind = parse_dtype(&args.dtype)?;
    tch::set_num_threads(args.threads);
    let cfg = config(&args.preset)?;
    let mut vs = tch::nn::VarStore::new(device);
    vs.set_kind(kind);
    let (model, pixels) = {
        // random weights and pixels, the same on every run
        let _rng = policy::rng::seed_global(0);
        let model = Da3Encoder::new(vs.root(), &cfg)?;
        let pixels =
            tch::Tensor::f_randn([1, args.views, 3, args.height, args.width], (kind, device))?;
        (model, pixels)
    };
    let layers = cfg.out_layers.clone();
    let _guard = tch::no_grad_guard();
    let shape = format!(
        "{} ({} x {} blocks), {} view(s) of {}x{}, layers {:?}",
        args.preset, cfg.embed_dim, cfg.depth, args.views, args.height, args.width, layers
    );
    if args.reference.is_some() && (args.device != "cpu" || args.dtype != "f32") {
        bail!("the reference runs on cpu in f32 only");
    }
    // rounds alternate the two sides, so a shared machine's load drifts over both alike
    let (mut ours_ms, mut theirs_ms) = (Vec::new(), Vec::new());
    let mut package = None;
    for round in 0..args.rounds.max(1) {
        let mut samples = Vec::new();
        time_runs(device, args.warmup, 0, || {
            model
                .forward_layers(&pixels, &layers, RefViewStrategy::default())
                .map(|_| ())
        })?;
        for _ in 0..args.runs {
            // one timed run per call: time_runs syncs CUDA before it reads the clock
            let t = time_runs(device, 0, 1, || {
                model
                    .forward_layers(&pixels, &layers, RefViewStrategy::default())
                    .map(|_| ())
            })?;
            samples.push(t.median_ms);
        }
        let t = Timings::from_samples(samples.clone());
        let mut line = format!("round {round}: dualcot median {:.2} ms", t.median_ms);
        ours_ms.extend(samples);
        if let Some(python) = &args.reference {
            let r = reference(python, &cfg, args)?;
            let times: Vec<f64> = serde_json::from_value(r["times_ms"].clone())?;
            line += &format!(
                ", package median {:.2} ms",
                r["median_ms"].as_f64().unwrap_or(f64::NAN)
            );
            theirs_ms.extend(times);
            package = Some(r);
        }
        println!("{line}");
    }
    let ours = Timings::from_samples(ours_ms);
    println!(
        "dualcot DA3 {shape}, {device:?} {}, {} threads: median {:.2} ms (p10 {:.2}, p90 {:.2}) over {} runs",
        args.dtype, args.threads, ours.median_ms, ours.p10_ms, ours.p90_ms, ours.runs
    );
    if let Some(r) = package {
        let theirs = Timings::from_samples(theirs_ms);
        println!(
            "depth-anything-3 {} (torch {}): median {:.2} ms (p10 {:.2}, p90 {:.2}) over {} runs -> ratio package/dualcot = {:.2}x",
            r["package"].as_str().unwrap_or("?"),
            r["torch"].as_str().unwrap_or("?"),
            theirs.median_ms,
            theirs.p10_ms,
            theirs.p90_ms,
            theirs.runs,
            theirs.median_ms / ours.median_ms
        );
    }
    Ok(())
}

/// Runs `python/goldens/bench_da3.py` on the same config and shapes; its last line is JSON.
fn reference(python: &Path, cfg: &Da3Config, args: &Args) -> Result<serde_json::Value> {
    let mut cmd = Command::new(python);
    cmd.arg(crate::assets::repo_file("python/goldens/bench_da3.py")?)
        .args(["--config", &serde_json::to_string(cfg)?])
        .args(["--height", &args.height.to_string()])
        .args(["--width", &args.width.to_string()])
        .args(["--views", &args.views.to_string()])
        .args(["--runs", &args.runs.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--threads", &args.threads.to_string()]);
    crate::bench_reference::reference_json(python, &mut cmd)
}
