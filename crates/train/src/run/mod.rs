//! `dualcot train`: a whole run from a [`TrainConfig`], in stages whose inputs and outputs are
//! types — the data ([`dataset::RunData`]: dataset, epoch pool, normalisation), the teacher or
//! its feature cache ([`teacher::RunTeacher`]), the VLM ([`model::Vlm`]), the aux LM
//! ([`aux_lm::aux_lm`]), the policy and its batch builder ([`model`]), the [`Trainer`]
//! (optimizer, schedule, EMA; `--resume` continues from the newest checkpoint), the run's files
//! ([`outputs::RunFiles`]), the loop ([`train_loop::train_loop`]: progress bar, JSONL metrics,
//! periodic atomic checkpoints with PNG plots next to them), and the [`RunSummary`]. Before any
//! of it, [`run_dir::prepare`] sees that a new run does not write over an earlier one and that a
//! resumed one continues the same training ([`Start`]).

mod aux_lm;
mod dataset;
pub(crate) mod model;
mod outputs;
mod run_dir;
mod teacher;
mod train_loop;

pub use outputs::{METRICS_FILE, RUN_CONFIG_FILE};
pub use run_dir::{Start, RESUMABLE, RUN_FILES};
pub use train_loop::StepMemory;

use crate::checkpoint::Checkpointer;
use crate::config::{ActivationCheckpointing, TrainConfig};
use crate::metrics::MetricsLog;
use crate::teacher_cache::CacheStatus;
use crate::trainer::Trainer;
use crate::{Result, TrainError};
use dataset::RunData;
use dist::Dist;
use model::Vlm;
use outputs::RunFiles;
use std::path::PathBuf;
use std::sync::Arc;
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

/// A whole run of `cfg` in one process; `start` says what to do with an output directory that
/// holds a run already.
pub fn run(cfg: &TrainConfig, start: Start, device: Device, progress: bool) -> Result<RunSummary> {
    run_on(cfg, start, device, progress, Arc::new(Dist::single()))
}

/// As [`run`], as one rank of `dist` (see [`crate::ranks`]): every rank trains, rank 0 alone
/// writes the run's files. Rank 0 prepares what the others then read from `output.dir` (the
/// normalisation, the teacher cache, a pretrained aux LM) while they wait, so that directory
/// must be one every rank sees, as the dataset is. Rank 0 alone checks (and with
/// [`Start::Overwrite`] clears) that directory, before anything is written.
pub fn run_on(
    cfg: &TrainConfig,
    start: Start,
    device: Device,
    progress: bool,
    dist: Arc<Dist>,
) -> Result<RunSummary> {
    let started = Instant::now();
    let out = &cfg.output.dir;
    let main = dist.is_main();
    check_ranks(cfg, &dist)?;
    if main {
        run_dir::prepare(cfg, start)?;
        std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    }
    let resume = start == Start::Resume;
    let checkpointer = Checkpointer::new(out, cfg.output.keep);
    // rank 0 checks the output directory and prepares (normalisation, teacher cache, aux LM)
    // while the others wait
    let preparation_barrier = || -> Result<()> {
        match dist.group() {
            Some(g) => g.barrier().map_err(|e| {
                TrainError::input(format!(
                    "while rank 0 prepares the run (output directory, normalisation, teacher \
                     cache, aux LM; optim.dist_timeout_s = {} s): {}",
                    cfg.optim.dist_timeout_s,
                    dist.explain(e)
                ))
            }),
            None => Ok(()),
        }
    };
    if !main {
        preparation_barrier()?;
    }

    // data
    let data = RunData::open(cfg, resume, &checkpointer, main)?;
    let teacher = RunTeacher::prepare(cfg, &data.ds, device, main, data.resume_from.as_deref())?;
    let reader = dataset::reader(cfg, &data.ds, teacher.cameras)?;

    // VLM, aux LM, policy
    let vlm = Vlm::open(cfg)?;
    let cot: policy::CotMode = cfg.model.cot.parse()?;
    let aux = aux_lm::aux_lm(cfg, &data.ds, &vlm.tokenizer, &vlm.dir, cot, device, main)?;
    if main {
        preparation_barrier()?;
    }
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
    let mut trainer = Trainer::new_on(policy, aux, &cfg.optim, Some(dist.clone()))?;
    let mut resumed_total = None;
    if let Some(dir) = &data.resume_from {
        let state = trainer.resume(dir)?;
        resumed_total = state.extra["budget_total_steps"].as_u64();
        println!("resumed from {} at step {}", dir.display(), trainer.steps);
    }
    let mut budget = Budget::new(cfg, started, &mut trainer, resumed_total);
    // copies of the policy for the other cores, made after a resume so they start from its weights
    trainer.spawn_replicas(cfg.optim.data_parallel, &vlm.config, device)?;

    // the run's files, written by rank 0
    let files = main
        .then(|| {
            let stats = teacher.stats.clone();
            RunFiles::write(
                cfg,
                &trainer.policy.config,
                preprocessor_json,
                stats,
                checkpointer,
            )
        })
        .transpose()?;
    let mut metrics = main
        .then(|| MetricsLog::open(&out.join(METRICS_FILE)))
        .transpose()?;

    // the loop
    let (mut loader, per_epoch) = dataset::loader(cfg, &data.ds, data.pool, data.epoch_samples)?;
    if dist.world() > 1 {
        loader.shard = Some((dist.rank(), dist.world()));
    }
    let bar = (progress && main).then(|| train_loop::progress_bar(cfg.optim.steps, trainer.steps));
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
        files.as_ref(),
        metrics.as_mut(),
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
        wall_seconds: started.elapsed().as_secs_f64(),
        teacher_cache: teacher.cache,
        memory: end.memory,
    })
}

/// What a multi-rank run needs of its config, checked on every rank before any work: each
/// rank's share of a batch splits into `optim.data_parallel` micro-batches, the step count does
/// not depend on one rank's pace, and every rank runs the same config.
fn check_ranks(cfg: &TrainConfig, dist: &Arc<Dist>) -> Result<()> {
    let world = dist.world();
    let o = &cfg.optim;
    if world == 1 {
        return Ok(());
    }
    if !o.batch_size.is_multiple_of(world * o.data_parallel) {
        return Err(TrainError::input(format!(
            "optim.batch_size = {} does not split over {world} ranks (WORLD_SIZE) × \
             optim.data_parallel = {} micro-batches each: make it a multiple of {}",
            o.batch_size,
            o.data_parallel,
            world * o.data_parallel
        )));
    }
    if o.minutes.is_some() {
        return Err(TrainError::input(format!(
            "optim.minutes plans the step count from one process's pace; with {world} ranks set \
             optim.steps instead"
        )));
    }
    let Some(group) = dist.group() else {
        return Ok(());
    };
    let bytes = serde_json::to_vec(cfg).map_err(|e| TrainError::input(e.to_string()))?;
    let hash = crate::ranks::fnv1a(&bytes) as i64;
    let all = group
        .gather_values(hash)
        .map_err(|e| TrainError::Dist(dist.explain(e)))?;
    let differ: Vec<String> = (1..all.len())
        .filter(|&r| all[r] != all[0])
        .map(|r| r.to_string())
        .collect();
    if differ.is_empty() {
        return Ok(());
    }
    Err(TrainError::input(format!(
        "rank {} of {world}: the training config of rank(s) {} differs from rank 0's; start \
         every rank with the same --config and overrides",
        dist.rank(),
        differ.join(", ")
    )))
}
