//! `dualcot bench ...`: forward-pass timings, with the PyTorch reference timed in the same run
//! when a Python with torch + transformers is given.

use anyhow::{bail, Context, Result};
use models::bench::{synthetic_prompt, time_runs};
use models::pipeline::{parse_device, parse_dtype};
use models::presets;
use models::qwen3_vl::Qwen3Vl;
use std::path::PathBuf;
use std::process::Command;

#[derive(clap::Subcommand)]
pub enum Which {
    /// One Qwen3-VL forward (vision tower + text model) on a 224x224 image + text tokens.
    Vlm(VlmArgs),
}

#[derive(clap::Args)]
pub struct VlmArgs {
    /// Model shape: tiny, small, qwen3vl-2b, qwen3vl-4b (random weights).
    #[arg(long, default_value = "tiny")]
    preset: String,
    #[arg(long, default_value_t = 20)]
    runs: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// CPU threads for libtorch (and the reference).
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Text tokens after the image.
    #[arg(long, default_value_t = 40)]
    text_tokens: i64,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// A Python with torch + transformers (e.g. .venv-goldens/bin/python): also time
    /// transformers eager on the same shapes, in this run.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

pub fn run(which: Which) -> Result<()> {
    match which {
        Which::Vlm(args) => vlm(&args),
    }
}

fn vlm(args: &VlmArgs) -> Result<()> {
    let device = parse_device(&args.device)?;
    let kind = parse_dtype(&args.dtype)?;
    tch::set_num_threads(args.threads);
    tch::manual_seed(0);
    let cfg = presets::qwen3_vl(&args.preset)?;
    let mut vs = tch::nn::VarStore::new(device);
    vs.set_kind(kind);
    let model = Qwen3Vl::new(vs.root(), &cfg)?;
    let mut inputs = synthetic_prompt(&cfg, [1, 14, 14], args.text_tokens, device)?;
    inputs.pixel_values = inputs.pixel_values.map(|p| p.to_kind(kind));
    let seq_len = inputs.input_ids.size()[1];
    let _guard = tch::no_grad_guard();
    let ours = time_runs(device, args.warmup, args.runs, || {
        model.forward(&inputs).map(|_| ())
    })?;
    println!(
        "dualcot (tch 0.24) {} {:?} {}: median {:.2} ms (p10 {:.2}, p90 {:.2}) over {} runs, seq len {seq_len}, {} threads",
        args.preset,
        device,
        args.dtype,
        ours.median_ms,
        ours.p10_ms,
        ours.p90_ms,
        ours.runs,
        args.threads
    );
    let reference = match &args.reference {
        Some(python) => Some(reference_timing(python, args)?),
        None => None,
    };
    if let Some(r) = &reference {
        let median = r["median_ms"].as_f64().unwrap_or(f64::NAN);
        println!(
            "transformers {} eager: median {median:.2} ms -> ratio transformers/dualcot = {:.2}x",
            r["transformers"].as_str().unwrap_or("?"),
            median / ours.median_ms
        );
    }
    if args.json {
        let summary = serde_json::json!({
            "preset": args.preset,
            "device": format!("{device:?}"),
            "dtype": args.dtype,
            "threads": args.threads,
            "seq_len": seq_len,
            "dualcot": ours,
            "reference": reference,
        });
        println!("{summary}");
    }
    Ok(())
}

/// Runs `python/goldens/bench_transformers.py` and returns its JSON line.
fn reference_timing(python: &PathBuf, args: &VlmArgs) -> Result<serde_json::Value> {
    if args.device != "cpu" || args.dtype != "f32" {
        bail!("the transformers reference runs on cpu in f32 only");
    }
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../python/goldens/bench_transformers.py");
    let out = Command::new(python)
        .arg(&script)
        .args(["--config", &args.preset, "--json"])
        .args([
            "--runs",
            &args.runs.to_string(),
            "--threads",
            &args.threads.to_string(),
        ])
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
    serde_json::from_str(last)
        .with_context(|| format!("reading the reference's JSON line `{last}`"))
}
