//! `dualcot bench ...`: forward-pass timings, with the PyTorch reference timed in the same run
//! when a Python with torch + transformers is given.

use anyhow::{bail, Result};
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
    /// Table 3: non-CoT, AR-CoT and parallel CoT inference, VLM / action head / total, with
    /// PyTorch eager on the same shapes (`--reference`).
    Latency(crate::bench_latency::Args),
    /// Shuffled samples/s of the data loader by camera storage (PNG, AV1, H.264) and threads,
    /// with stock LeRobot's loader on the same datasets (`--reference lerobot`).
    Loader(crate::bench_loader::LoaderArgs),
    /// Policy server under N concurrent loopback clients, with and without batching.
    Serve(crate::bench_serve::ServeBenchArgs),
    /// The Depth Anything 3 encoder forward, against the depth-anything-3 package.
    Da3(crate::bench_da3::Args),
    /// Training throughput (ms/step, samples/s) with the teacher-feature cache off and on, or
    /// over precisions × activation checkpointing × presets with each setting's peak memory.
    Train(crate::bench_train::TrainBenchArgs),
    /// The policy's training forward and gradients on a device against the CPU (f32, bf16).
    DeviceParity(crate::bench_device::DeviceParityArgs),
}

/// How timings are taken.
#[derive(clap::Args)]
pub struct TimingArgs {
    #[arg(long, default_value_t = 20)]
    runs: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// CPU threads for libtorch (and the reference).
    #[arg(long, default_value_t = 2)]
    threads: i32,
}

#[derive(clap::Args)]
pub struct VlmArgs {
    /// Model shape: tiny, small, qwen3vl-2b, qwen3vl-4b (random weights).
    #[arg(long, default_value = "tiny")]
    preset: String,
    #[command(flatten)]
    timing: TimingArgs,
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
        Which::Latency(args) => crate::bench_latency::run(&args),
        Which::Loader(args) => crate::bench_loader::run(&args),
        Which::Serve(args) => crate::bench_serve::run(&args),
        Which::Da3(args) => crate::bench_da3::run(&args),
        Which::Train(args) => crate::bench_train::run(&args),
        Which::DeviceParity(args) => crate::bench_device::run(&args),
    }
}

fn vlm(args: &VlmArgs) -> Result<()> {
    let device = parse_device(&args.device)?;
    let kind = parse_dtype(&args.dtype)?;
    tch::set_num_threads(args.timing.threads);
    let cfg = presets::qwen3_vl(&args.preset)?;
    let mut vs = tch::nn::VarStore::new(device);
    vs.set_kind(kind);
    let (model, mut inputs) = {
        // random weights and prompt, the same on every run
        let _rng = policy::rng::seed_global(0);
        let model = Qwen3Vl::new(vs.root(), &cfg)?;
        let inputs = synthetic_prompt(&cfg, [1, 14, 14], args.text_tokens, device)?;
        (model, inputs)
    };
    inputs.pixel_values = inputs.pixel_values.map(|p| p.to_kind(kind));
    let seq_len = inputs.input_ids.size()[1];
    let _guard = tch::no_grad_guard();
    let ours = time_runs(device, args.timing.warmup, args.timing.runs, || {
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
        args.timing.threads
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
            "threads": args.timing.threads,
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
    let script = crate::assets::repo_file("python/goldens/bench_transformers.py")?;
    let mut cmd = Command::new(python);
    cmd.arg(&script)
        .args(["--config", &args.preset, "--json"])
        .args([
            "--runs",
            &args.timing.runs.to_string(),
            "--threads",
            &args.timing.threads.to_string(),
        ]);
    crate::bench_reference::reference_json(python, &mut cmd)
}
