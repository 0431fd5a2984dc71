//! `dualcot bench latency`: the paper's Table 3. The three architectures on the same backbone
//! and head — non-CoT, AR-CoT (L CoT tokens generated with a KV cache, then the head) and
//! parallel CoT (M + N query tokens in the one forward) — each timed as VLM stage, action head
//! (cross-attention K/V once + K Euler steps) and total, medians over interleaved runs. With
//! `--reference PYTHON` the same three variants run in PyTorch eager (transformers' Qwen3-VL +
//! a plain torch DiT, `python/bench_latency.py`) in the same command.

mod args;
mod reference;
mod report;
mod setup;
mod timing;

use anyhow::{bail, Result};
use models::pipeline::{parse_device, parse_dtype};

pub use args::Args;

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
