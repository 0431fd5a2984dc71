//! The output of `bench latency`: Table 3 in the paper's layout (method | VLM | action head |
//! total, medians in ms), the ratios parallel / non-CoT and AR-CoT / parallel, the PyTorch-eager
//! columns when the reference ran, and one JSON object.

use super::args::Args;
use super::setup::{parameters, Setup};
use super::timing::{Measured, Variant};
use anyhow::Result;
use serde_json::{json, Value};

pub struct Report {
    header: String,
    rows: Vec<Row>,
    reference: Option<Value>,
    summary: Value,
}

struct Row {
    key: &'static str,
    label: String,
    m: Measured,
}

impl Report {
    pub fn new(
        args: &Args,
        setup: &Setup,
        variants: &[Variant],
        measured: Vec<Measured>,
        reference: Option<Value>,
    ) -> Result<Self> {
        let pc = &setup.parallel.config;
        let weights = if setup.weights == "random" {
            "random weights".to_owned()
        } else {
            format!("weights of {}", setup.weights)
        };
        let mut header = format!(
            "Table 3 layout: VLM {} + DiT {}, {} {}, libtorch threads {}, {weights}; {} image(s), \
             K = {} Euler steps, chunk {}; medians of {} runs x {} round(s), {} warm-up runs per round (ms)",
            setup.vlm_name,
            setup.dit_name,
            args.device,
            args.dtype,
            args.threads,
            setup.obs[0].images.len(),
            pc.euler_steps,
            pc.horizon,
            args.runs,
            args.rounds,
            args.warmup
        );
        if !setup.fresh_parallel.is_empty() {
            header += &format!(
                "\nthe checkpoint has no CoT queries: the parallel-CoT row uses random ones ({} variables)",
                setup.fresh_parallel.len()
            );
        }
        let rows: Vec<Row> = variants
            .iter()
            .zip(measured)
            .map(|(v, m)| Row {
                key: v.key,
                label: v.label.clone(),
                m,
            })
            .collect();
        let mut variants_json = serde_json::Map::new();
        for r in &rows {
            variants_json.insert(
                r.key.into(),
                json!({
                    "label": r.label,
                    "vlm_ms": r.m.vlm.median_ms,
                    "head_ms": r.m.head.median_ms,
                    "total_ms": r.m.total.median_ms,
                    "vlm": r.m.vlm,
                    "head": r.m.head,
                    "total": r.m.total,
                    "context_len": r.m.context_len,
                    "max_abs_diff_vs_predict": r.m.max_abs_diff_vs_predict,
                }),
            );
        }
        let totals = |key: &str| median(&rows, key);
        let summary = json!({
            "preset": args.checkpoint.is_none().then_some(&setup.vlm_name),
            "vlm": setup.vlm_name,
            "dit": setup.dit_name,
            "device": args.device,
            "dtype": args.dtype,
            "threads": args.threads,
            "weights": setup.weights,
            "runs": args.runs,
            "rounds": args.rounds,
            "warmup": args.warmup,
            "cot_tokens": args.cot_tokens,
            "euler_steps": pc.euler_steps,
            "horizon": pc.horizon,
            "images": setup.obs[0].images.len(),
            "params": {
                "vlm": parameters(&setup.parallel, "vlm."),
                "head": parameters(&setup.parallel, "action_head."),
            },
            "variants": variants_json,
            "ratios": {
                "parallel_over_non_cot": totals("parallel_cot") / totals("non_cot"),
                "ar_over_parallel": totals("ar_cot") / totals("parallel_cot"),
            },
            "reference": reference,
        });
        Ok(Self {
            header,
            rows,
            reference,
            summary,
        })
    }

    pub fn json(&self) -> String {
        self.summary.to_string()
    }

    pub fn print_tables(&self) {
        println!("{}", self.header);
        match &self.reference {
            None => {
                println!("| method | VLM | action head | total | total p10–p90 |");
                println!("|---|---:|---:|---:|---:|");
                for r in &self.rows {
                    println!(
                        "| {} | {:.2} | {:.2} | {:.2} | {:.2}–{:.2} |",
                        r.label,
                        r.m.vlm.median_ms,
                        r.m.head.median_ms,
                        r.m.total.median_ms,
                        r.m.total.p10_ms,
                        r.m.total.p90_ms
                    );
                }
            }
            Some(reference) => {
                println!(
                    "| method | VLM | action head | total | PyTorch eager VLM | eager head | eager total | eager / dualcot |"
                );
                println!("|---|---:|---:|---:|---:|---:|---:|---:|");
                for r in &self.rows {
                    let theirs = |part: &str| eager(reference, r.key, part);
                    println!(
                        "| {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2}× |",
                        r.label,
                        r.m.vlm.median_ms,
                        r.m.head.median_ms,
                        r.m.total.median_ms,
                        theirs("vlm_ms"),
                        theirs("head_ms"),
                        theirs("total_ms"),
                        theirs("total_ms") / r.m.total.median_ms
                    );
                }
            }
        }
        let ours = |key: &str| median(&self.rows, key);
        let mut ratios = format!(
            "dualcot: parallel CoT / non-CoT = {:.2}×, AR-CoT / parallel CoT = {:.1}× (totals)",
            ours("parallel_cot") / ours("non_cot"),
            ours("ar_cot") / ours("parallel_cot")
        );
        if let Some(reference) = &self.reference {
            let theirs = |key: &str| eager(reference, key, "total_ms");
            ratios += &format!(
                "; PyTorch eager (torch {}, transformers {}): {:.2}×, {:.1}×",
                reference["torch"].as_str().unwrap_or("?"),
                reference["transformers"].as_str().unwrap_or("?"),
                theirs("parallel_cot") / theirs("non_cot"),
                theirs("ar_cot") / theirs("parallel_cot")
            );
        }
        println!("{ratios}");
        let worst = self
            .rows
            .iter()
            .map(|r| r.m.max_abs_diff_vs_predict)
            .fold(0.0, f64::max);
        println!("timed stages vs the policy's predict, same seed: max |Δ| = {worst:e}");
    }
}

fn median(rows: &[Row], key: &str) -> f64 {
    rows.iter()
        .find(|r| r.key == key)
        .map(|r| r.m.total.median_ms)
        .unwrap_or(f64::NAN)
}

fn eager(reference: &Value, key: &str, part: &str) -> f64 {
    reference["variants"][key][part]
        .as_f64()
        .unwrap_or(f64::NAN)
}
