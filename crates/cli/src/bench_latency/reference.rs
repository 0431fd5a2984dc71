//! The PyTorch-eager side of `bench latency`: `python/bench_latency.py` builds transformers'
//! Qwen3-VL from the same `config.json` and a plain torch DiT of the same shape (random init),
//! and times the three variants on the same token sequences. The spec travels as a JSON file;
//! the parameter counts coming back prove the shapes match.

use super::args::Args;
use super::setup::{parameters, Setup};
use super::timing::Variant;
use anyhow::{bail, Context, Result};
use models::bench::Timings;
use policy::sequence::layout;
use std::path::{Path, PathBuf};
use std::process::Command;

fn script() -> Result<PathBuf> {
    crate::assets::repo_file("python/bench_latency.py")
}

/// The shapes and sequences of this run, as the reference reads them.
fn spec(args: &Args, setup: &Setup, variants: &[Variant]) -> Result<serde_json::Value> {
    let policy = &setup.parallel;
    let obs = &setup.obs[0];
    let counts: Vec<i64> = obs
        .images
        .iter()
        .map(|i| policy.vlm.visual.merged_tokens(i.grid))
        .collect();
    let (m, n) = policy.config.query_counts();
    let plain = layout(&policy.tokens, &counts, &obs.instruction_ids, 0, 0);
    let with_queries = layout(&policy.tokens, &counts, &obs.instruction_ids, m, n);
    let range = |r: &std::ops::Range<usize>| [r.start, r.end];
    let cot_tokens = variants
        .iter()
        .find_map(|v| v.ar_tokens)
        .unwrap_or(args.cot_tokens);
    let vlm_config: serde_json::Value =
        serde_json::from_str(&setup.vlm_json).context("reading the VLM config JSON")?;
    let pc = &policy.config;
    Ok(serde_json::json!({
        "vlm_config": vlm_config,
        "dit": pc.dit,
        "action_dim": pc.action_dim,
        "state_dim": pc.state_dim,
        "horizon": pc.horizon,
        "euler_steps": pc.euler_steps,
        "image_grids": obs.images.iter().map(|i| i.grid).collect::<Vec<_>>(),
        "sequences": {
            "non_cot": {"ids": plain.ids},
            "ar_cot": {"ids": plain.ids, "cot_tokens": cot_tokens},
            "parallel_cot": {
                "ids": with_queries.ids,
                "q_vis": range(&with_queries.q_vis),
                "q_lin": range(&with_queries.q_lin),
            },
        },
        "runs": args.runs,
        "warmup": args.warmup,
        "threads": args.threads,
        "device": args.device,
        "dtype": args.dtype,
    }))
}

/// Runs one round of the reference and returns its JSON line, after checking it built the same
/// shapes.
pub fn run(
    python: &Path,
    args: &Args,
    setup: &Setup,
    variants: &[Variant],
) -> Result<serde_json::Value> {
    let spec = spec(args, setup, variants)?;
    let file =
        std::env::temp_dir().join(format!("dualcot-bench-latency-{}.json", std::process::id()));
    std::fs::write(&file, serde_json::to_string(&spec)?)
        .with_context(|| format!("writing {}", file.display()))?;
    let mut cmd = Command::new(python);
    cmd.arg(script()?).arg("--spec").arg(&file);
    let result = crate::bench_reference::reference_json(python, &mut cmd);
    let _ = std::fs::remove_file(&file);
    let result = result?;
    for (part, prefix) in [("vlm", "vlm."), ("head", "action_head.")] {
        let ours = parameters(&setup.parallel, prefix);
        let theirs = result["params"][part].as_i64().unwrap_or(-1);
        if ours != theirs {
            bail!(
                "the reference's {part} has {theirs} parameters, ours {ours}: not the same shape"
            );
        }
    }
    Ok(result)
}

/// The rounds' JSON lines as one: the first's metadata, each variant's medians over the pooled
/// per-run samples (`samples.{vlm,head,total}`, in ms).
pub fn pool(rounds: Vec<serde_json::Value>) -> Result<serde_json::Value> {
    let mut pooled = rounds[0].clone();
    for key in ["non_cot", "ar_cot", "parallel_cot"] {
        let mut v = rounds[0]["variants"][key].clone();
        for part in ["vlm", "head", "total"] {
            let mut all = Vec::new();
            for r in &rounds {
                let ms: Vec<f64> =
                    serde_json::from_value(r["variants"][key]["samples"][part].clone())
                        .with_context(|| format!("the reference's {key}.samples.{part}"))?;
                all.extend(ms);
            }
            let t = Timings::from_samples(all);
            v[format!("{part}_ms")] = t.median_ms.into();
            v[part] = serde_json::to_value(&t)?;
        }
        v.as_object_mut().map(|o| o.remove("samples"));
        pooled["variants"][key] = v;
    }
    pooled["rounds"] = rounds.len().into();
    Ok(pooled)
}
