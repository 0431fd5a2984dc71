//! The loop: batches from the loader, `data_parallel` micro-batches per loader batch and
//! `grad_accumulation` loader batches per step, each step through [`Trainer::step`]; then the
//! step's timing, the `optim.minutes` plan, a JSONL metrics record every `output.log_every`
//! steps, the progress bar, and a checkpoint (with PNG plots of the metrics next to it) every
//! `output.checkpoint_every` steps and at the last.

use super::outputs::{RunFiles, METRICS_FILE};
use crate::batch::BatchBuilder;
use crate::budget::StepBudget;
use crate::config::TrainConfig;
use crate::metrics::MetricsLog;
use crate::trainer::Trainer;
use crate::{Result, TrainError};
use data::loader::{run_epoch, Flow, LoaderConfig};
use data::sample::SampleReader;
use indicatif::ProgressBar;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The `optim.minutes` budget: the step total it plans from the pace of the steps so far.
pub struct Budget {
    planner: Option<StepBudget>,
    /// The latest total planned (or kept from the checkpoint a run resumes), once there is one.
    pub total: Option<u64>,
}

impl Budget {
    /// A budget ending `optim.minutes` after `start`, for a trainer at its current step;
    /// `resumed_total` is the total the checkpoint it resumed from had planned. A resume keeps
    /// that total (and sets the schedule to it); one before the first plan times its own steps
    /// against a fresh budget. No budget without `optim.minutes`.
    pub fn new(
        cfg: &TrainConfig,
        start: Instant,
        trainer: &mut Trainer,
        resumed_total: Option<u64>,
    ) -> Self {
        let o = &cfg.optim;
        let total = resumed_total.filter(|_| o.minutes.is_some());
        if let Some(total) = total {
            trainer.schedule.total_steps = total;
        }
        let planner = match (o.minutes, total) {
            (Some(m), None) => Some(StepBudget::new(
                start + Duration::from_secs_f64(m * 60.0),
                trainer.steps,
                o.warmup_steps,
            )),
            _ => None,
        };
        Self { planner, total }
    }
}

/// The progress bar of a run at step `step` of `total`.
pub fn progress_bar(total: u64, step: u64) -> ProgressBar {
    let b = ProgressBar::new(total);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps {per_sec} ETA {eta} | {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b.set_position(step);
    b
}

/// Where the loop stopped: the newest checkpoint, and the error that stopped it early, if one
/// did.
pub struct LoopEnd {
    pub checkpoint: PathBuf,
    pub error: Option<TrainError>,
    /// The process's resident memory when the steps began and its peak over the steps (read
    /// after each step, before any checkpoint is written), where the platform reports them.
    pub memory: Option<StepMemory>,
}

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct StepMemory {
    pub before_steps: u64,
    pub peak: u64,
}

/// What the loop reads its batches with.
pub struct Batches<'r> {
    pub reader: &'r SampleReader<'r>,
    pub loader: &'r LoaderConfig,
    /// Loader batches per epoch.
    pub per_epoch: usize,
    pub builder: &'r BatchBuilder,
}

/// Steps `trainer` until the schedule's total. A failing step, metrics record or checkpoint
/// ends the loop with its error in [`LoopEnd::error`]; a failing loader is this function's
/// error. `files` and `metrics` are rank 0's (or a process alone's); the other ranks of a job
/// have none and only take part in the steps and in gathering checkpoints.
pub fn train_loop(
    cfg: &TrainConfig,
    batches: &Batches,
    trainer: &mut Trainer,
    budget: &mut Budget,
    files: Option<&RunFiles>,
    mut metrics: Option<&mut MetricsLog>,
    bar: Option<&ProgressBar>,
) -> Result<LoopEnd> {
    let o = &cfg.optim;
    let out = &cfg.output.dir;
    let mut last_ckpt = match files {
        Some(f) => f.latest_checkpoint()?,
        None => PathBuf::new(),
    };
    // the micro-batches of the step being gathered: `data_parallel` per loader batch
    let mut pending: Vec<(Vec<policy::Observation>, policy::Targets)> = Vec::new();
    let mut pending_batches = 0usize;
    let mut error: Option<TrainError> = None;
    let mut last_step = Instant::now();
    // main-thread time turning samples into tensors (images, tokens, teacher features)
    let mut batch_seconds = 0.0;
    let per_epoch = batches.per_epoch as u64;
    let mut memory = crate::memory::rss().map(|(now, _)| StepMemory {
        before_steps: now,
        peak: now,
    });
    if !crate::memory::reset_peak() {
        memory = None;
    }
    while trainer.steps < trainer.schedule.total_steps && error.is_none() {
        let micro = trainer.steps * o.grad_accumulation as u64 + pending_batches as u64;
        let (epoch, first) = (micro / per_epoch, (micro % per_epoch) as usize);
        run_epoch(
            batches.reader,
            batches.loader,
            epoch,
            first,
            |_, samples| {
                let built = Instant::now();
                let shard = samples.len().div_ceil(o.data_parallel.max(1)).max(1);
                for part in samples.chunks(shard) {
                    match batches.builder.build(part) {
                        Ok(b) => pending.push(b),
                        Err(e) => {
                            error = Some(e);
                            return Ok(Flow::Stop);
                        }
                    }
                }
                batch_seconds += built.elapsed().as_secs_f64();
                pending_batches += 1;
                if pending_batches < o.grad_accumulation {
                    return Ok(Flow::Continue);
                }
                let report = match trainer.step(&pending) {
                    Ok(r) => r,
                    Err(e) => {
                        error = Some(e);
                        return Ok(Flow::Stop);
                    }
                };
                pending.clear();
                pending_batches = 0;
                let step = trainer.steps;
                if let (Some(m), Some((_, peak))) = (memory.as_mut(), crate::memory::rss()) {
                    m.peak = m.peak.max(peak);
                }
                // wall time since the previous step ended: loading, batching and the step itself
                let step_seconds = last_step.elapsed().as_secs_f64().max(1e-9);
                let samples_per_s = (o.batch_size * o.grad_accumulation) as f64 / step_seconds;
                let batch_ms = std::mem::take(&mut batch_seconds) * 1e3;
                last_step = Instant::now();
                replan(cfg, budget, trainer, step, last_step, bar);
                let last = step == trainer.schedule.total_steps;
                if step.is_multiple_of(cfg.output.log_every) || last {
                    let mut record = serde_json::to_value(&report).unwrap_or_default();
                    record["lr_vlm"] = serde_json::json!(o.lr_vlm * report.lr_factor);
                    record["lr_cot"] = serde_json::json!(o.lr_cot * report.lr_factor);
                    record["lr_head"] = serde_json::json!(o.lr_head * report.lr_factor);
                    record["samples_per_s"] = serde_json::json!(samples_per_s);
                    record["step_ms"] = serde_json::json!(step_seconds * 1e3);
                    record["batch_ms"] = serde_json::json!(batch_ms);
                    record["total_steps"] = serde_json::json!(trainer.schedule.total_steps);
                    if let Some(m) = &memory {
                        record["peak_rss_bytes"] = serde_json::json!(m.peak);
                    }
                    if let Some(Err(e)) = metrics.as_mut().map(|m| m.log(&record)) {
                        error = Some(e);
                        return Ok(Flow::Stop);
                    }
                }
                if let Some(b) = bar {
                    b.set_position(step);
                    b.set_message(format!(
                        "loss {:.3} act {:.3} vis {} lin {}",
                        report.loss,
                        report.action,
                        report.visual.map_or("-".into(), |v| format!("{v:.4}")),
                        report.linguistic.map_or("-".into(), |v| format!("{v:.3}"))
                    ));
                }
                if step.is_multiple_of(cfg.output.checkpoint_every) || last {
                    // every rank takes part (ZeRO-1 gathers the owners' state); rank 0 writes
                    let saved =
                        trainer
                            .saved_tensors()
                            .and_then(|tensors| match (files, tensors) {
                                (Some(f), Some(t)) => f.save(trainer, &t, budget.total).map(Some),
                                _ => Ok(None),
                            });
                    match saved {
                        Ok(Some(dir)) => last_ckpt = dir,
                        Ok(None) => return Ok(next(step, trainer)),
                        Err(e) => {
                            error = Some(e);
                            return Ok(Flow::Stop);
                        }
                    }
                    // plots are a view of metrics.jsonl: a failure is reported, not fatal
                    if let Err(e) = crate::plots::plot_metrics(&out.join(METRICS_FILE), out) {
                        eprintln!("step {step}: plots not written: {e}");
                    }
                }
                Ok(next(step, trainer))
            },
        )
        .map_err(|e| TrainError::input(e.to_string()))?;
    }
    Ok(LoopEnd {
        checkpoint: last_ckpt,
        error,
        memory,
    })
}

/// Whether the loop goes on after step `step`.
fn next(step: u64, trainer: &Trainer) -> Flow {
    if step >= trainer.schedule.total_steps {
        Flow::Stop
    } else {
        Flow::Continue
    }
}

/// After step `step` ended at `now`: with `optim.minutes`, plans the total anew when the
/// budget says so, sets the schedule (and the bar) to it, and prints the first plan.
fn replan(
    cfg: &TrainConfig,
    budget: &mut Budget,
    trainer: &mut Trainer,
    step: u64,
    now: Instant,
    bar: Option<&ProgressBar>,
) {
    let o = &cfg.optim;
    let Some(d) = budget
        .planner
        .as_mut()
        .and_then(|b| b.after_step(step, now, o.steps))
    else {
        return;
    };
    let first = budget.total.is_none();
    trainer.schedule.total_steps = d.total_steps;
    budget.total = Some(d.total_steps);
    let line = format!(
        "optim.minutes = {}: {:.0} ms per step over {} steps, so {} steps fit (at most optim.steps = {})",
        o.minutes.unwrap_or_default(),
        d.seconds_per_step * 1e3,
        d.timed_steps,
        d.total_steps,
        o.steps
    );
    if let Some(b) = bar {
        b.set_length(d.total_steps);
    }
    // the first plan is printed; later ones are in metrics.jsonl (`total_steps`)
    if first {
        match bar {
            Some(b) if !b.is_hidden() => b.println(line),
            _ => println!("{line}"),
        }
    }
}
