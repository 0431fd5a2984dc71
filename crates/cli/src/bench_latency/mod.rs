//! `dualcot bench latency`: the paper's Table 3. The three architectures on the same backbone
//! and head — non-CoT, AR-CoT (L CoT tokens generated with a KV cache, then the head) and
//! parallel CoT (M + N query tokens in the one forward) — each timed as VLM stage, action head
//! (cross-attention K/V once + K Euler steps) and total, medians over interleaved runs. With
//! `--reference PYTHON` the same three variants run in PyTorch eager (transformers' Qwen3-VL +
//! a plain torch DiT, `python/bench_latency.py`) in the same command.

mod reference;
mod report;
mod setup;
mod timing;

use anyhow::{bail, Result};
use models::pipeline::{parse_device, parse_dtype};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// VLM shape with random weights: tiny, small, qwen3vl-2b, qwen3vl-4b (default tiny).
    #[arg(long, conflicts_with = "checkpoint")]
    preset: Option<String>,
    /// DiT shape: tiny, small, dit-b, dit-l (default: tiny for the tiny/demo VLM, else dit-b).
    #[arg(long, conflicts_with = "checkpoint")]
    dit: Option<String>,
    /// A policy checkpoint (a `dualcot train` run or step directory, or `dualcot init`): its
    /// weights instead of random ones.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// f32 or bf16 (weights and activations).
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// Timed runs per variant (variants interleaved run by run).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Untimed runs per variant at the start of each round.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Rounds of (dualcot runs, then reference runs); medians pool all rounds, so a shared
    /// machine's load drift falls on both sides alike.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// CoT tokens the AR-CoT variant generates before acting (L).
    #[arg(long, default_value_t = 64)]
    cot_tokens: usize,
    /// CPU threads for libtorch (and the reference).
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Cameras in the observation (224x224 each).
    #[arg(long, default_value_t = 1)]
    images: usize,
    /// A Python with torch + transformers (e.g. .venv-goldens/bin/python): also time the three
    /// variants in PyTorch eager on the same shapes, in this run.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

pub fn run(args: &Args) -> Result<()> {
    let device = parse_device(&args.device)?;
    let kind = parse_dtype(&args.dtype)?;
    if !matches!(kind, tch::Kind::Float | tch::Kind::BFloat16) {
        bail!("--dtype {}: bench latency runs f32 or bf16", args.dtype);
    }
    if args.runs == 0 || args.rounds == 0 {
        bail!("--runs and --rounds must be at least 1");
    }
    if args.images == 0 {
        bail!("--images must be at least 1");
    }
    tch::set_num_threads(args.threads);
    let setup = setup::Setup::build(args, device, kind)?;
    let variants = setup.variants(args.cot_tokens);
    let _guard = tch::no_grad_guard();
    let mut samples: Vec<timing::Samples> = variants.iter().map(|_| Default::default()).collect();
    let mut eager = Vec::new();
    for _ in 0..args.rounds {
        timing::round(
            &variants,
            &setup.obs,
            device,
            args.warmup,
            args.runs,
            &mut samples,
        )?;
        if let Some(python) = &args.reference {
            eager.push(reference::run(python, args, &setup, &variants)?);
        }
    }
    let measured = timing::summarise(&variants, &setup.obs, samples)?;
    let reference = match eager.is_empty() {
        true => None,
        false => Some(reference::pool(eager)?),
    };
    let report = report::Report::new(args, &setup, &variants, measured, reference)?;
    report.print_tables();
    if args.json {
        println!("{}", report.json());
    }
    Ok(())
}
