//! `dualcot bench train --precision f32,bf16-mixed --activation-checkpointing none,layers
//! [--vlm-preset demo,deep]`: every combination trained in a child process of its own (so one
//! setting's memory peak cannot hide in another's), side by side: median ms/step, samples/s,
//! the process's peak resident memory over the steps, the part of it the steps added
//! (gradients and activations), and the memory plan of the same config beside the measurement.

use anyhow::{bail, Context, Result};
use std::path::Path;
use std::process::Command;

/// One setting of the grid.
#[derive(Debug, Clone)]
pub struct Setting {
    pub preset: Option<String>,
    pub precision: String,
    pub activation_checkpointing: String,
}

impl Setting {
    fn overrides(&self) -> Vec<String> {
        let mut sets = vec![
            format!("optim.precision={}", self.precision),
            format!(
                "model.activation_checkpointing={}",
                self.activation_checkpointing
            ),
        ];
        if let Some(p) = &self.preset {
            sets.push(format!("model.vlm_preset={p}"));
        }
        sets
    }
}

/// The grid of `presets` × `precisions` × `checkpointing` (empty lists: the config's own).
pub fn grid(presets: &[String], precisions: &[String], checkpointing: &[String]) -> Vec<Setting> {
    let or = |v: &[String], d: &str| {
        if v.is_empty() {
            vec![d.to_string()]
        } else {
            v.to_vec()
        }
    };
    let presets: Vec<Option<String>> = if presets.is_empty() {
        vec![None]
    } else {
        presets.iter().cloned().map(Some).collect()
    };
    let mut out = Vec::new();
    for preset in &presets {
        for precision in or(precisions, "f32") {
            for ck in or(checkpointing, "none") {
                out.push(Setting {
                    preset: preset.clone(),
                    precision: precision.clone(),
                    activation_checkpointing: ck,
                });
            }
        }
    }
    out
}

/// What a child reports (its last stdout line).
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
pub struct ChildReport {
    pub ms_per_step: f64,
    /// Medians of the step's forward, backward and optimizer (clip + update) milliseconds.
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
    pub samples_per_s: f64,
    /// Peak resident memory of the child over its steps.
    pub peak_bytes: u64,
    /// Resident memory when the child started (libtorch loaded, nothing built).
    pub start_bytes: u64,
    /// Resident memory when the steps began (model, optimizer state, data).
    pub before_steps_bytes: u64,
    /// The plan's total and its parts for this setting.
    pub plan_total_bytes: u64,
    pub plan_by_part: std::collections::BTreeMap<String, u64>,
}

/// Runs one setting in a child `dualcot bench train --child-setting ...` and reads its report.
pub fn run_child(base_args: &[String], setting: &Setting) -> Result<ChildReport> {
    let exe = std::env::current_exe().context("locating the dualcot binary")?;
    let mut cmd = Command::new(exe);
    cmd.args(["bench", "train", "--child-setting"])
        .args(base_args);
    // glibc serves large blocks from its heap once it has freed one (its mmap threshold rises),
    // and a fragmented heap keeps freed pages resident: with a fixed threshold every tensor of
    // 64 KiB or more is its own mapping, returned when freed, so the peak resident set is the
    // peak of live tensors
    cmd.env("MALLOC_MMAP_THRESHOLD_", "65536");
    for s in setting.overrides() {
        cmd.args(["--set", &s]);
    }
    let out = cmd.output().context("starting a benchmark child")?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        bail!(
            "the {} / {} / {} run failed ({}):\n{}{}",
            setting.preset.as_deref().unwrap_or("config"),
            setting.precision,
            setting.activation_checkpointing,
            out.status,
            stdout,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let last = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(last).with_context(|| format!("reading the child's report `{last}`"))
}

/// The child's side: one training run of `cfg`, timed and measured, with its plan.
pub fn child(
    cfg: &train::config::TrainConfig,
    device: tch::Device,
    warmup: u64,
    start_bytes: u64,
) -> Result<ChildReport> {
    let frames = train::memory_plan::FrameSource {
        assumed: (224, 224),
    };
    let plan = train::memory_plan::plan(&train::memory_plan::resolve(cfg, frames, None, 1)?);
    let summary = train::run::run(cfg, train::run::Start::New, device, false)?;
    let memory = summary
        .memory
        .context("this platform does not report the process's memory (/proc/self/status)")?;
    let records = train::metrics::MetricsLog::read(&cfg.output.dir.join(train::run::METRICS_FILE))?;
    let steps = per_step(&records, "step_ms", warmup);
    let t = models::bench::Timings::from_samples(steps);
    let median = |field: &str| {
        models::bench::Timings::from_samples(per_step(&records, field, warmup)).median_ms
    };
    Ok(ChildReport {
        ms_per_step: t.median_ms,
        forward_ms: median("forward_ms"),
        backward_ms: median("backward_ms"),
        optimizer_ms: median("optimizer_ms"),
        samples_per_s: cfg.optim.batch_size as f64 * 1e3 / t.median_ms,
        peak_bytes: memory.peak,
        start_bytes,
        before_steps_bytes: memory.before_steps,
        plan_total_bytes: plan.total_bytes,
        plan_by_part: plan.by_part,
    })
}

/// Prints the grid's table and ratios; returns the JSON rows.
pub fn report(rows: &[(Setting, ChildReport)], config: &Path) -> Vec<serde_json::Value> {
    use train::memory::gib;
    println!(
        "\n| preset | precision | checkpointing | ms/step | forward / backward / optimizer ms | samples/s | peak RSS | added by the steps | plan | plan / peak |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut json = Vec::new();
    for (s, r) in rows {
        let preset = s
            .preset
            .clone()
            .unwrap_or_else(|| config.display().to_string());
        let added = r.peak_bytes.saturating_sub(r.before_steps_bytes);
        println!(
            "| {preset} | {} | {} | {:.1} | {:.0} / {:.0} / {:.0} | {:.2} | {} | {} | {} | {:.2} |",
            s.precision,
            s.activation_checkpointing,
            r.ms_per_step,
            r.forward_ms,
            r.backward_ms,
            r.optimizer_ms,
            r.samples_per_s,
            gib(r.peak_bytes),
            gib(added),
            gib(r.plan_total_bytes),
            r.plan_total_bytes as f64 / r.peak_bytes.max(1) as f64
        );
        json.push(serde_json::json!({
            "preset": preset,
            "precision": s.precision,
            "activation_checkpointing": s.activation_checkpointing,
            "ms_per_step": r.ms_per_step,
            "forward_ms": r.forward_ms,
            "backward_ms": r.backward_ms,
            "optimizer_ms": r.optimizer_ms,
            "samples_per_s": r.samples_per_s,
            "peak_bytes": r.peak_bytes,
            "steps_added_bytes": added,
            "start_bytes": r.start_bytes,
            "plan_total_bytes": r.plan_total_bytes,
            "plan_by_part": r.plan_by_part,
        }));
    }
    // checkpointing's effect per preset and precision: the steps' added memory and time
    for (a, ra) in rows
        .iter()
        .filter(|(s, _)| s.activation_checkpointing == "none")
    {
        let twin = rows.iter().find(|(b, _)| {
            b.activation_checkpointing == "layers"
                && b.preset == a.preset
                && b.precision == a.precision
        });
        if let Some((_, rb)) = twin {
            let grads = ra.plan_by_part.get("gradients").copied().unwrap_or(0);
            let act = |r: &ChildReport| {
                r.peak_bytes
                    .saturating_sub(r.before_steps_bytes)
                    .saturating_sub(grads)
                    .max(1)
            };
            println!(
                "{} {}: checkpointing cuts the steps' activation memory {:.2}x (peak over the \
                 steps − before them − gradients), at {:.2}x the step time",
                a.preset.as_deref().unwrap_or("config"),
                a.precision,
                act(ra) as f64 / act(rb) as f64,
                rb.ms_per_step / ra.ms_per_step
            );
        }
    }
    for (a, ra) in rows.iter().filter(|(s, _)| s.precision == "f32") {
        let twin = rows.iter().find(|(b, _)| {
            b.precision == "bf16-mixed"
                && b.preset == a.preset
                && b.activation_checkpointing == a.activation_checkpointing
        });
        if let Some((_, rb)) = twin {
            println!(
                "{} checkpointing {}: bf16-mixed / f32 step time {:.2}x",
                a.preset.as_deref().unwrap_or("config"),
                a.activation_checkpointing,
                rb.ms_per_step / ra.ms_per_step
            );
        }
    }
    json
}

/// A per-step time (`step_ms`, `batch_ms`) of every step after the warm-up, from a run's
/// metrics.
pub(crate) fn per_step(records: &[serde_json::Value], field: &str, warmup: u64) -> Vec<f64> {
    records
        .iter()
        .filter(|r| r["step"].as_u64().is_some_and(|s| s >= warmup))
        .filter_map(|r| r[field].as_f64())
        .collect()
}
