//! `dualcot bench da3`: the DA3 encoder forward (random weights) against the package's own
//! `DinoVisionTransformer` timed in the same run (`python/goldens/bench_da3.py`).

use anyhow::{bail, Context, Result};
use models::bench::time_runs;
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

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn config(preset: &str) -> Result<Da3Config> {
    Ok(if preset == "tiny" {
        Da3Config::from_checkpoint_dir(&repo().join("fixtures/da3_tiny"))?
    } else {
        Da3Config::preset(preset)?
    })
}

pub fn run(args: &Args) -> Result<()> {
    let device = parse_device(&args.device)?;
    let kind = parse_dtype(&args.dtype)?;
    tch::set_num_threads(args.threads);
    tch::manual_seed(0);
    let cfg = config(&args.preset)?;
    let mut vs = tch::nn::VarStore::new(device);
    vs.set_kind(kind);
    let model = Da3Encoder::new(vs.root(), &cfg)?;
    let pixels = tch::Tensor::randn([1, args.views, 3, args.height, args.width], (kind, device));
    let layers = cfg.out_layers.clone();
    let _guard = tch::no_grad_guard();
    let ours = time_runs(device, args.warmup, args.runs, || {
        model
            .forward_layers(&pixels, &layers, RefViewStrategy::default())
            .map(|_| ())
    })?;
    let shape = format!(
        "{} ({} x {} blocks), {} view(s) of {}x{}, layers {:?}",
        args.preset, cfg.embed_dim, cfg.depth, args.views, args.height, args.width, layers
    );
    println!(
        "dualcot DA3 {shape}, {device:?} {}, {} threads: median {:.2} ms (p10 {:.2}, p90 {:.2}) over {} runs",
        args.dtype, args.threads, ours.median_ms, ours.p10_ms, ours.p90_ms, ours.runs
    );
    if let Some(python) = &args.reference {
        if args.device != "cpu" || args.dtype != "f32" {
            bail!("the reference runs on cpu in f32 only");
        }
        let r = reference(python, &cfg, args)?;
        let median = r["median_ms"].as_f64().unwrap_or(f64::NAN);
        println!(
            "depth-anything-3 {} (torch {}): median {median:.2} ms (p10 {:.2}, p90 {:.2}) -> ratio package/dualcot = {:.2}x",
            r["package"].as_str().unwrap_or("?"),
            r["torch"].as_str().unwrap_or("?"),
            r["p10_ms"].as_f64().unwrap_or(f64::NAN),
            r["p90_ms"].as_f64().unwrap_or(f64::NAN),
            median / ours.median_ms
        );
    }
    Ok(())
}

/// Runs `python/goldens/bench_da3.py` on the same config and shapes; its last line is JSON.
fn reference(python: &Path, cfg: &Da3Config, args: &Args) -> Result<serde_json::Value> {
    let out = Command::new(python)
        .arg(repo().join("python/goldens/bench_da3.py"))
        .args(["--config", &serde_json::to_string(cfg)?])
        .args(["--height", &args.height.to_string()])
        .args(["--width", &args.width.to_string()])
        .args(["--views", &args.views.to_string()])
        .args(["--runs", &args.runs.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--threads", &args.threads.to_string()])
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    if !out.status.success() {
        bail!(
            "reference benchmark failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or("");
    serde_json::from_str(last).with_context(|| format!("reading the reference's JSON `{last}`"))
}
