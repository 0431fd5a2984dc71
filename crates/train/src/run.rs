//! `dualcot train`: a whole run from a [`TrainConfig`] — dataset, normalisation, VLM checkpoint,
//! aux LM (loaded or pretrained), teacher (or its feature cache), policy, optimizer; then steps
//! with a progress bar, JSONL metrics, periodic atomic checkpoints with PNG plots next to them,
//! and `--resume` from the newest one.

use crate::aux_pretrain::{pretrain_aux_lm, save_aux_lm, PretrainConfig};
use crate::batch::BatchBuilder;
use crate::budget::StepBudget;
use crate::checkpoint::{restore, Checkpointer, TrainerState};
use crate::config::{TeacherSection, TrainConfig};
use crate::ema::Ema;
use crate::metrics::MetricsLog;
use crate::optim::{AdamW, AdamWConfig, GroupConfig};
use crate::params::policy_parameters;
use crate::replicas::Replicas;
use crate::schedule::Schedule;
use crate::step::{train_step, StepConfig, StepModels};
use crate::teacher::{attach, CacheSpec, TeacherInput};
use crate::teacher_cache::CacheStatus;
use crate::{Result, TrainError};
use data::cot::{CotReader, CotSource};
use data::dataset::LeRobotDataset;
use data::loader::{run_epoch, Flow, LoaderConfig};
use data::normalize::{FeatureStats, NormMode, NormalizationStats, Normalizer};
use data::sample::{SampleReader, SampleSchema};
use models::processor::{ImageProcessor, ImageProcessorConfig};
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::sequence::PromptTokens;
use policy::visual_cot::DepthPatchTeacher;
use policy::{CotMode, DualCotPolicy, PolicyConfig};
use runtime::layout::{NORMALIZATION, PREPROCESSOR, TOKENIZER, VLM_CONFIG};
use runtime::schema::InputSchema;
use std::path::PathBuf;
use std::time::Instant;
use tch::{Device, Kind};

pub const RUN_CONFIG_FILE: &str = "train_config.json";
pub const METRICS_FILE: &str = "metrics.jsonl";

#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub final_loss: f64,
    pub checkpoint: PathBuf,
    pub wall_seconds: f64,
    /// The teacher-feature cache, when one was used.
    pub teacher_cache: Option<CacheStatus>,
}

fn input(message: impl Into<String>) -> TrainError {
    TrainError::Input(message.into())
}

/// Replaces the dataset-derived normalisers with the ones the checkpoint `dir` was trained with,
/// saying so when they differ, and returns that file's bytes. A checkpoint without the file
/// (written before checkpoints carried one) keeps the dataset's (`None`); one without a feature
/// the run reads is an error naming it.
fn keep_checkpoint_scaling(
    dir: &std::path::Path,
    cfg: &TrainConfig,
    action: &mut Normalizer,
    state: Option<&mut Normalizer>,
) -> Result<Option<Vec<u8>>> {
    let path = dir.join(NORMALIZATION);
    if !path.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
    let saved = NormalizationStats::load(&path).map_err(|e| input(e.to_string()))?;
    let features = std::iter::once((&cfg.data.action, action))
        .chain(cfg.data.state.as_ref().zip(state))
        .collect::<Vec<_>>();
    let mut changed = Vec::new();
    for (key, norm) in features {
        let kept = saved
            .normalizer(key)
            .map_err(|e| input(format!("resuming from {}: {e}", dir.display())))?;
        if !kept.same_scaling(norm) {
            changed.push(key.as_str());
            *norm = kept;
        }
    }
    if !changed.is_empty() {
        println!(
            "resume: keeping {}'s normalisation of {}; the dataset's meta/stats.json (or \
             data.normalization) now gives other values",
            dir.display(),
            changed.join(", ")
        );
    }
    Ok(Some(bytes))
}

pub fn run(cfg: &TrainConfig, resume: bool, device: Device, progress: bool) -> Result<RunSummary> {
    let start = Instant::now();
    let out = &cfg.output.dir;
    std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    let ds = LeRobotDataset::open(&cfg.data.dataset).map_err(|e| input(e.to_string()))?;
    // checked before the aux LM and the teacher cache take their minutes
    let pool = data::loader::task_pool(&ds, &cfg.data.task_repeats)
        .map_err(|e| input(format!("data.task_repeats: {e}")))?;
    let epoch_samples = pool.as_ref().map_or(ds.len(), Vec::len);
    if pool.is_some() {
        println!(
            "task repeats: {} task(s) reweighted, an epoch draws {epoch_samples} samples from {} frames",
            cfg.data.task_repeats.len(),
            ds.len()
        );
    }

    // normalisation from the dataset's stats
    let stats_path = cfg.data.dataset.join("meta/stats.json");
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&stats_path).map_err(|e| TrainError::io(&stats_path, e))?,
    )
    .map_err(|e| input(format!("{}: {e}", stats_path.display())))?;
    let mode: NormMode = serde_json::from_value(serde_json::Value::String(
        cfg.data.normalization.clone(),
    ))
    .map_err(|_| {
        input(format!(
            "data.normalization `{}` is not min_max, quantile, mean_std or identity",
            cfg.data.normalization
        ))
    })?;
    let norm = |key: &str, pass: &[usize]| -> Result<Normalizer> {
        let s = FeatureStats::from_lerobot(&stats, key).map_err(|e| input(e.to_string()))?;
        Normalizer::new(mode, s, pass).map_err(|e| input(e.to_string()))
    };
    let mut action_norm = norm(&cfg.data.action, &cfg.data.action_passthrough)?;
    let mut state_norm = cfg
        .data
        .state
        .as_deref()
        .map(|k| norm(k, &[]))
        .transpose()?;
    let checkpointer = Checkpointer::new(out, cfg.output.keep);
    let resume_from = if resume { checkpointer.latest()? } else { None };
    let kept_scaling = match &resume_from {
        // the weights were trained on the checkpoint's scaling; the dataset's stats may differ
        // (another or a grown dataset), and rescaling under trained weights would be silent harm
        Some(dir) => keep_checkpoint_scaling(dir, cfg, &mut action_norm, state_norm.as_mut())?,
        None => None,
    };
    match kept_scaling {
        // byte for byte: a re-serialised copy may differ in the last digit
        Some(bytes) => models::checkpoint::write_atomic(&out.join(NORMALIZATION), &bytes)?,
        None => {
            let mut norm_file = NormalizationStats::default();
            norm_file.insert(cfg.data.action.clone(), &action_norm);
            if let (Some(k), Some(n)) = (&cfg.data.state, &state_norm) {
                norm_file.insert(k.clone(), n);
            }
            norm_file
                .save(out.join(NORMALIZATION))
                .map_err(|e| input(e.to_string()))?;
        }
    }

    // cameras (+ the depth camera the teacher reads)
    let mut cameras = cfg.data.cameras.clone();
    let teacher = match &cfg.model.teacher {
        Some(TeacherSection::Depth { camera, patch }) => {
            let f = ds
                .info
                .feature(&ds.root, camera)
                .map_err(|e| input(e.to_string()))?;
            let t = DepthPatchTeacher::new(f.shape[0], f.shape[1], *patch)?;
            cameras.push(camera.clone());
            TeacherInput::PackedDepth {
                camera: cameras.len() - 1,
                teacher: t,
            }
        }
        Some(section @ TeacherSection::Da3 { camera, .. }) => {
            let index = match cameras.iter().position(|c| c == camera) {
                Some(i) => i,
                None => {
                    cameras.push(camera.clone());
                    cameras.len() - 1
                }
            };
            let f = ds
                .info
                .feature(&ds.root, camera)
                .map_err(|e| input(e.to_string()))?;
            TeacherInput::Da3 {
                camera: index,
                teacher: Box::new(crate::da3::teacher(section, &f.shape, device)?),
            }
        }
        None => TeacherInput::None,
    };
    let teacher_dims = teacher.dims().unwrap_or((1, 1));
    let (teacher, teacher_cache) = if cfg.data.teacher_cache {
        let spec = CacheSpec {
            dir: cfg
                .data
                .teacher_cache_dir
                .clone()
                .unwrap_or_else(|| out.join("teacher_cache")),
            teacher: serde_json::to_value(&cfg.model.teacher).unwrap_or_default(),
            action: cfg.data.action.clone(),
            workers: cfg.data.workers,
        };
        attach(&ds, &mut cameras, cfg.data.cameras.len(), teacher, &spec)?
    } else {
        (teacher, None)
    };
    if let Some(c) = &teacher_cache {
        match &c.built {
            Some(why) => println!(
                "teacher cache: built {} ({} frames, {:.1} s; {why})",
                c.path.display(),
                c.frames,
                c.seconds
            ),
            None => println!(
                "teacher cache: reusing {} ({} frames)",
                c.path.display(),
                c.frames
            ),
        }
    }
    let horizon = cfg.model.horizon as usize;
    let cot_source = match &cfg.data.cot_column {
        Some(c) => CotSource::Text { column: c.clone() },
        None => CotSource::None,
    };
    let schema = SampleSchema {
        cameras,
        state: cfg.data.state.clone(),
        action: cfg.data.action.clone(),
        horizon,
        cot: cot_source.clone(),
    };
    let reader = SampleReader::new(&ds, schema).map_err(|e| input(e.to_string()))?;

    // the VLM checkpoint's tokenizer and processor
    let vlm_dir = &cfg.model.vlm;
    let vlm_cfg = match &cfg.model.vlm_preset {
        Some(preset) => models::presets::qwen3_vl(preset)?,
        None => Qwen3VlConfig::from_file(&vlm_dir.join("config.json"))?,
    };
    let tokenizer = Tokenizer::from_file(&vlm_dir.join("tokenizer.json"))?;
    let cot: CotMode = cfg.model.cot.parse()?;

    // the aux LM: loaded, or pretrained here on the dataset's CoT
    let aux = if !cot.linguistic() {
        None
    } else if let Some(preset) = cfg.model.aux_lm.strip_prefix("pretrain:") {
        let aux_dir = out.join("aux_lm");
        if aux_dir.join("model.safetensors").is_file() {
            Some(AuxDecoder::from_pretrained(&aux_dir, device, Kind::Float)?)
        } else {
            let reader_cot =
                CotReader::new(cot_source.clone()).map_err(|e| input(e.to_string()))?;
            let mut texts: Vec<String> = (0..ds.len())
                .filter_map(|i| reader_cot.cot(&ds, i).ok().flatten())
                .collect();
            texts.sort();
            texts.dedup();
            let lm_cfg = models::presets::qwen3_lm(preset)?;
            let pc = PretrainConfig {
                steps: cfg.model.aux_pretrain_steps,
                batch_size: 16,
                lr: 3e-3,
                max_tokens: cfg.data.max_cot_tokens,
                prefix_len: usize::try_from(cfg.model.linguistic_queries).unwrap_or(1),
                seed: cfg.optim.seed,
            };
            let (aux, losses) = pretrain_aux_lm(
                &lm_cfg,
                &tokenizer,
                &texts,
                (
                    tokenizer.token_id("<|im_start|>")?,
                    tokenizer.token_id("<|im_end|>")?,
                ),
                &pc,
                device,
            )?;
            println!(
                "aux LM ({preset}) pretrained on {} CoT texts: CE {:.3} -> {:.3} in {} steps",
                texts.len(),
                losses.first().copied().unwrap_or(f64::NAN),
                losses.last().copied().unwrap_or(f64::NAN),
                losses.len()
            );
            save_aux_lm(&aux, &lm_cfg, &vlm_dir.join("tokenizer.json"), &aux_dir)?;
            Some(aux)
        }
    } else {
        Some(AuxDecoder::from_pretrained(
            std::path::Path::new(&cfg.model.aux_lm),
            device,
            Kind::Float,
        )?)
    };
    let aux_dim = aux.as_ref().map_or(1, |a| a.width());

    let mut pc = PolicyConfig::libero(cfg.model.dit_config()?, teacher_dims, aux_dim);
    pc.cot = cot;
    pc.visual_queries = cfg.model.visual_queries;
    pc.linguistic_queries = cfg.model.linguistic_queries;
    pc.visual_cot_heads = [8, 4, 2, 1]
        .into_iter()
        .find(|h| teacher_dims.1 % h == 0)
        .unwrap_or(1);
    pc.horizon = cfg.model.horizon;
    pc.cameras = cfg.data.cameras.len() as i64;
    pc.euler_steps = cfg.model.euler_steps;
    pc.repeated_diffusion_steps = cfg.model.repeated_diffusion_steps;
    pc.freeze_vision_tower = cfg.model.freeze_vision_tower;
    cfg.model.apply_loss_weights(&mut pc);
    pc.action_dim = ds
        .info
        .width(&ds.root, &cfg.data.action)
        .map_err(|e| input(e.to_string()))? as i64;
    pc.state_dim = match &cfg.data.state {
        Some(k) => Some(
            ds.info
                .width(&ds.root, k)
                .map_err(|e| input(e.to_string()))? as i64,
        ),
        None => None,
    };
    tch::manual_seed(cfg.optim.seed as i64);
    let policy = DualCotPolicy::new(
        &vlm_cfg,
        PromptTokens::from_tokenizer(&tokenizer)?,
        pc,
        device,
    )?;
    if cfg.model.vlm_preset.is_none() {
        policy.load_vlm(vlm_dir)?;
    }
    if let Some(aux) = &aux {
        // the start token a pretrained-here LM read CoTs after (a Qwen3 checkpoint's own turn
        // start otherwise); a resumed run loads P_lin over this
        policy.start_linguistic_prefix_at(aux, tokenizer.token_id("<|im_start|>")?)?;
    }

    // CoT targets are tokenised for the aux LM: its own tokenizer.json when it has one
    let aux_tokenizer_path = match cfg.model.aux_lm.strip_prefix("pretrain:") {
        None if std::path::Path::new(&cfg.model.aux_lm)
            .join("tokenizer.json")
            .is_file() =>
        {
            std::path::Path::new(&cfg.model.aux_lm).join("tokenizer.json")
        }
        _ => vlm_dir.join("tokenizer.json"),
    };
    let aux_tokenizer = Tokenizer::from_file(&aux_tokenizer_path)?;
    let preprocessor_json = preprocessor_for(&vlm_dir.join("preprocessor_config.json"), &vlm_cfg)?;
    let builder = BatchBuilder {
        processor: ImageProcessor::new(ImageProcessorConfig::from_json_str(
            &String::from_utf8_lossy(&preprocessor_json),
        )?)?,
        cot_end: aux_tokenizer.token_id("<|im_end|>").ok(),
        tokenizer,
        aux_tokenizer,
        max_cot_tokens: cfg.data.max_cot_tokens,
        vlm_cameras: cfg.data.cameras.len(),
        transform: Default::default(),
        state: state_norm,
        action: action_norm,
        teacher,
        horizon,
        device,
    };

    let o = &cfg.optim;
    let group = |lr| GroupConfig {
        lr,
        weight_decay: o.weight_decay,
    };
    let opt_cfg = AdamWConfig {
        beta1: o.beta1,
        beta2: o.beta2,
        eps: 1e-8,
        groups: vec![group(o.lr_vlm), group(o.lr_cot), group(o.lr_head)],
    };
    let params = policy_parameters(&policy);
    let mut ema = o.ema_decay.map(|d| Ema::new(&params, d)).transpose()?;
    let mut opt = AdamW::new(params, opt_cfg)?;
    let mut schedule = Schedule {
        warmup_steps: o.warmup_steps,
        total_steps: o.steps,
        floor: o.lr_floor,
    };
    let step_cfg = StepConfig {
        seed: o.seed,
        max_grad_norm: o.max_grad_norm,
    };
    let mut step = 0u64;
    let mut nan_steps = 0u64;
    // the latest total `optim.minutes` planned, once it has planned one
    let mut budget_total: Option<u64> = None;
    if let Some(dir) = &resume_from {
        runtime::checkpoint::check_head_version(dir)?;
        let state = restore(dir, &policy.vs, &mut opt, ema.as_mut())?;
        step = state.step;
        nan_steps = state.extra["nan_steps"].as_u64().unwrap_or(0);
        opt.step = state.extra["optimizer_step"].as_u64().unwrap_or(step);
        if o.minutes.is_some() {
            budget_total = state.extra["budget_total_steps"].as_u64();
        }
        println!("resumed from {} at step {step}", dir.display());
    }
    // `optim.minutes`: the total is planned from the pace at the end of the warm-up and again
    // every few hundred steps; a resume keeps the last saved total, one before the first plan
    // times its own steps against a fresh budget
    if let Some(total) = budget_total {
        schedule.total_steps = total;
    }
    let mut budget = match (o.minutes, budget_total) {
        (Some(m), None) => Some(StepBudget::new(
            start + std::time::Duration::from_secs_f64(m * 60.0),
            step,
            o.warmup_steps,
        )),
        _ => None,
    };
    // copies of the policy for the other cores, made after a resume so they start from its weights
    let replicas = match o.data_parallel {
        0 | 1 => None,
        _ if device != Device::Cpu => {
            return Err(input(format!(
                "optim.data_parallel = {} splits batches over CPU threads; on {device:?} use 1",
                o.data_parallel
            )))
        }
        n => Some(Replicas::spawn(n - 1, &policy, &vlm_cfg, aux.as_ref())?),
    };
    let inputs = InputSchema::new(
        &cfg.data.cameras,
        cfg.data.state.as_deref(),
        &cfg.data.action,
        &policy.config,
    )?;
    let config_json = serde_json::json!({"train": cfg, "policy": policy.config, "inputs": inputs});
    std::fs::write(
        out.join(RUN_CONFIG_FILE),
        serde_json::to_string_pretty(&config_json).unwrap_or_default(),
    )
    .map_err(|e| TrainError::io(out, e))?;
    let norm_bytes = std::fs::read(out.join(NORMALIZATION)).map_err(|e| TrainError::io(out, e))?;
    // the checkpoint carries what inference needs besides weights
    let read = |name: &str| {
        let p = vlm_dir.join(name);
        std::fs::read(&p).map_err(|e| TrainError::io(&p, e))
    };
    let vlm_config = match &cfg.model.vlm_preset {
        Some(preset) => models::presets::qwen3_vl_json(preset)?.into_bytes(),
        None => read("config.json")?,
    };
    // the processor exactly as training used it
    let carried: Vec<(&str, Vec<u8>)> = vec![
        (VLM_CONFIG, vlm_config),
        (TOKENIZER, read("tokenizer.json")?),
        (PREPROCESSOR, preprocessor_json),
    ];
    let mut metrics = MetricsLog::open(&out.join(METRICS_FILE))?;

    let loader = LoaderConfig {
        batch_size: o.batch_size,
        seed: o.seed,
        workers: cfg.data.workers,
        pool: pool.map(std::sync::Arc::new),
        ..Default::default()
    };
    let per_epoch = data::loader::epoch_batches(ds.len(), &loader, 0).len();
    if per_epoch == 0 {
        return Err(input(format!(
            "an epoch has {epoch_samples} samples, fewer than one batch of {}",
            o.batch_size
        )));
    }
    let bar = progress.then(|| {
        let b = indicatif::ProgressBar::new(o.steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} steps {per_sec} ETA {eta} | {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_position(step);
        b
    });
    let mut last_loss = f64::NAN;
    let mut last_ckpt = checkpointer.latest()?.unwrap_or_default();
    // the micro-batches of the step being gathered: `data_parallel` per loader batch
    let mut pending: Vec<(Vec<policy::Observation>, policy::Targets)> = Vec::new();
    let mut pending_batches = 0usize;
    let save = |policy: &DualCotPolicy,
                opt: &AdamW,
                ema: Option<&Ema>,
                step: u64,
                budget_total: Option<u64>,
                nan_steps: u64|
     -> Result<PathBuf> {
        let state = TrainerState {
            step,
            extra: serde_json::json!({
                "nan_steps": nan_steps,
                "optimizer_step": opt.step,
                "budget_total_steps": budget_total,
                "ema_updates": ema.map_or(0, |e| e.updates),
            }),
        };
        let mut extra: Vec<(&str, &[u8])> = vec![(NORMALIZATION, &norm_bytes)];
        extra.extend(carried.iter().map(|(n, b)| (*n, b.as_slice())));
        checkpointer.save_with(&policy.vs, &config_json, opt, ema, &state, &extra)
    };
    let mut error: Option<TrainError> = None;
    let mut last_step = Instant::now();
    // main-thread time turning samples into tensors (images, tokens, teacher features)
    let mut batch_seconds = 0.0;
    while step < schedule.total_steps && error.is_none() {
        let micro = step * o.grad_accumulation as u64 + pending_batches as u64;
        let (epoch, first) = (
            micro / per_epoch as u64,
            (micro % per_epoch as u64) as usize,
        );
        run_epoch(&reader, &loader, epoch, first, |_, samples| {
            let built = Instant::now();
            let shard = samples.len().div_ceil(o.data_parallel.max(1)).max(1);
            for part in samples.chunks(shard) {
                match builder.build(part) {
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
            let micro: Vec<(&[policy::Observation], &policy::Targets)> =
                pending.iter().map(|(ob, t)| (&ob[..], t)).collect();
            let models = StepModels {
                policy: &policy,
                aux: aux.as_ref(),
                replicas: replicas.as_ref(),
            };
            let report = match train_step(&models, &mut opt, &schedule, &step_cfg, step, &micro) {
                Ok(r) => r,
                Err(e) => {
                    error = Some(e);
                    return Ok(Flow::Stop);
                }
            };
            pending.clear();
            pending_batches = 0;
            step += 1;
            if report.skipped {
                nan_steps += 1;
                eprintln!(
                    "step {}: non-finite loss or gradient, step skipped ({nan_steps} so far)",
                    report.step
                );
                if nan_steps > o.max_nan_steps {
                    error = Some(input(format!(
                        "aborting: {nan_steps} steps had NaN/Inf losses (limit {})",
                        o.max_nan_steps
                    )));
                    return Ok(Flow::Stop);
                }
            } else {
                last_loss = report.loss;
                if let Some(e) = ema.as_mut() {
                    if let Err(err) = e.update() {
                        error = Some(err);
                        return Ok(Flow::Stop);
                    }
                }
            }
            // wall time since the previous step ended: loading, batching and the step itself
            let step_seconds = last_step.elapsed().as_secs_f64().max(1e-9);
            let samples_per_s = (o.batch_size * o.grad_accumulation) as f64 / step_seconds;
            let batch_ms = std::mem::take(&mut batch_seconds) * 1e3;
            last_step = Instant::now();
            if let Some(d) = budget
                .as_mut()
                .and_then(|b| b.after_step(step, last_step, o.steps))
            {
                let first = budget_total.is_none();
                schedule.total_steps = d.total_steps;
                budget_total = Some(d.total_steps);
                let line = format!(
                    "optim.minutes = {}: {:.0} ms per step over {} steps, so {} steps fit (at most optim.steps = {})",
                    o.minutes.unwrap_or_default(),
                    d.seconds_per_step * 1e3,
                    d.timed_steps,
                    d.total_steps,
                    o.steps
                );
                if let Some(b) = &bar {
                    b.set_length(d.total_steps);
                }
                // the first plan is printed; later ones are in metrics.jsonl (`total_steps`)
                if first {
                    match &bar {
                        Some(b) if !b.is_hidden() => b.println(line),
                        _ => println!("{line}"),
                    }
                }
            }
            let last = step == schedule.total_steps;
            if step.is_multiple_of(cfg.output.log_every) || last {
                let mut record = serde_json::to_value(&report).unwrap_or_default();
                record["lr_vlm"] = serde_json::json!(o.lr_vlm * report.lr_factor);
                record["lr_cot"] = serde_json::json!(o.lr_cot * report.lr_factor);
                record["lr_head"] = serde_json::json!(o.lr_head * report.lr_factor);
                record["samples_per_s"] = serde_json::json!(samples_per_s);
                record["step_ms"] = serde_json::json!(step_seconds * 1e3);
                record["batch_ms"] = serde_json::json!(batch_ms);
                record["total_steps"] = serde_json::json!(schedule.total_steps);
                if let Err(e) = metrics.log(&record) {
                    error = Some(e);
                    return Ok(Flow::Stop);
                }
            }
            if let Some(b) = &bar {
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
                match save(
                    &policy,
                    &opt,
                    ema.as_ref(),
                    step,
                    budget_total,
                    nan_steps,
                ) {
                    Ok(dir) => last_ckpt = dir,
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
            Ok(if step >= schedule.total_steps {
                Flow::Stop
            } else {
                Flow::Continue
            })
        })
        .map_err(|e| input(e.to_string()))?;
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if let Some(e) = error {
        return Err(e);
    }
    Ok(RunSummary {
        steps: step,
        final_loss: last_loss,
        checkpoint: last_ckpt,
        wall_seconds: start.elapsed().as_secs_f64(),
        teacher_cache,
    })
}

/// The checkpoint's `preprocessor_config.json`, with the patch and merge sizes of the VLM that
/// is trained (they differ when `model.vlm_preset` replaces the checkpoint's architecture).
fn preprocessor_for(path: &std::path::Path, vlm: &Qwen3VlConfig) -> Result<Vec<u8>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    let mut json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| input(format!("{}: {e}", path.display())))?;
    let obj = json
        .as_object_mut()
        .ok_or_else(|| input(format!("{}: not a JSON object", path.display())))?;
    let v = &vlm.vision_config;
    obj.insert("patch_size".into(), v.patch_size.into());
    obj.insert("merge_size".into(), v.spatial_merge_size.into());
    obj.insert("temporal_patch_size".into(), v.temporal_patch_size.into());
    Ok(serde_json::to_vec_pretty(&json).unwrap_or_default())
}
