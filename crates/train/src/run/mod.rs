//! `dualcot train`: a whole run from a [`TrainConfig`], in stages whose inputs and outputs are
//! types — the data ([`dataset::RunData`]: dataset, epoch pool, normalisation), the teacher or
//! its feature cache ([`teacher::RunTeacher`]), the VLM ([`model::Vlm`]), the aux LM
//! ([`aux_lm::aux_lm`]), the policy and its batch builder ([`model`]), the [`Trainer`]
//! (optimizer, schedule, EMA; `--resume` continues from the newest checkpoint), the run's files
//! ([`outputs::RunFiles`]), the loop ([`train_loop::train_loop`]: progress bar, JSONL metrics,
//! periodic atomic checkpoints with PNG plots next to them), and the [`RunSummary`].

mod aux_lm;
mod dataset;
pub(crate) mod model;
mod outputs;
mod teacher;
mod train_loop;

pub use outputs::{METRICS_FILE, RUN_CONFIG_FILE};
pub use train_loop::StepMemory;

use crate::checkpoint::Checkpointer;
use crate::config::{ActivationCheckpointing, TrainConfig};
use crate::metrics::MetricsLog;
use crate::teacher_cache::CacheStatus;
use crate::trainer::Trainer;
use crate::{Result, TrainError};
use dataset::RunData;
use model::Vlm;
use outputs::RunFiles;
use std::path::PathBuf;
use std::time::Instant;
use tch::Device;
use teacher::RunTeacher;
use train_loop::{Batches, Budget};

#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub final_loss: f64,
    pub checkpoint: PathBuf,
    pub wall_seconds: f64,
    /// The teacher-feature cache, when one was used.
    pub teacher_cache: Option<CacheStatus>,
    /// Resident memory before the steps and its peak during them (CPU runs on Linux).
    pub memory: Option<train_loop::StepMemory>,
}

pub fn run(cfg: &TrainConfig, resume: bool, device: Device, progress: bool) -> Result<RunSummary> {
    let start = Instant::now();
    let out = &cfg.output.dir;
    std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    let checkpointer = Checkpointer::new(out, cfg.output.keep);

    // data
    let data = RunData::open(cfg, resume, &checkpointer)?;
    let teacher = RunTeacher::prepare(cfg, &data.ds, device)?;
    let reader = dataset::reader(cfg, &data.ds, teacher.cameras)?;

    // VLM, aux LM, policy
    let vlm = Vlm::open(cfg)?;
    let cot: policy::CotMode = cfg.model.cot.parse()?;
    let cot_source = dataset::cot_source(cfg);
    let aux = aux_lm::aux_lm(
        cfg,
        &data.ds,
        &cot_source,
        &vlm.tokenizer,
        &vlm.dir,
        cot,
        device,
    )?;
    let mut aux = aux;
    let mut policy =
        model::build_policy(cfg, &data.ds, &vlm, cot, teacher.dims, aux.as_ref(), device)?;
    let checkpointing = cfg.model.activation_checkpointing == ActivationCheckpointing::Layers;
    policy.set_activation_checkpointing(checkpointing);
    if let Some(a) = aux.as_mut() {
        a.set_activation_checkpointing(checkpointing);
    }
    let preprocessor_json = vlm.preprocessor_json()?;
    let builder = model::batch_builder(
        cfg,
        vlm.tokenizer,
        &vlm.dir,
        &preprocessor_json,
        (data.action_norm, data.state_norm),
        teacher.input,
        device,
    )?;

    // the trainer, resumed
    let mut trainer = Trainer::new(policy, aux, &cfg.optim)?;
    let mut resumed_total = None;
    if let Some(dir) = &data.resume_from {
        let state = trainer.resume(dir)?;
        resumed_total = state.extra["budget_total_steps"].as_u64();
        println!("resumed from {} at step {}", dir.display(), trainer.steps);
    }
    let mut budget = Budget::new(cfg, start, &mut trainer, resumed_total);
    // copies of the policy for the other cores, made after a resume so they start from its weights
    trainer.spawn_replicas(cfg.optim.data_parallel, &vlm.config, device)?;

    // the run's files
    let files = RunFiles::write(cfg, &trainer.policy.config, preprocessor_json, checkpointer)?;
    let mut metrics = MetricsLog::open(&out.join(METRICS_FILE))?;

    // the loop
    let (loader, per_epoch) = dataset::loader(cfg, &data.ds, data.pool, data.epoch_samples)?;
    let bar = progress.then(|| train_loop::progress_bar(cfg.optim.steps, trainer.steps));
    let batches = Batches {
        reader: &reader,
        loader: &loader,
        per_epoch,
        builder: &builder,
    };
    let end = train_loop::train_loop(
        cfg,
        &batches,
        &mut trainer,
        &mut budget,
        &files,
        &mut metrics,
        bar.as_ref(),
    )?;

    // finish
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if let Some(e) = end.error {
        return Err(e);
    }
    Ok(RunSummary {
        steps: trainer.steps,
        final_loss: trainer.last_loss,
        checkpoint: end.checkpoint,
        wall_seconds: start.elapsed().as_secs_f64(),
        teacher_cache: teacher.cache,
        memory: end.memory,
    })
}
