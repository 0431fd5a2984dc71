//! The run's data: the dataset, the epoch pool of `data.task_repeats`, and the state and action
//! normalisation (from the dataset's stats, or kept from the checkpoint a resumed run continues),
//! written to `<out>/normalization.json`; then the sample reader and the loader over them.

use crate::checkpoint::Checkpointer;
use crate::config::TrainConfig;
use crate::{Result, TrainError};
use data::cot::CotSource;
use data::dataset::LeRobotDataset;
use data::loader::LoaderConfig;
use data::normalize::{FeatureStats, NormMode, NormalizationStats, Normalizer};
use data::sample::{SampleReader, SampleSchema};
use runtime::layout::NORMALIZATION;
use std::path::{Path, PathBuf};

pub struct RunData {
    pub ds: LeRobotDataset,
    /// The frames an epoch draws when `data.task_repeats` reweights tasks (each frame once
    /// otherwise).
    pub pool: Option<Vec<usize>>,
    /// Samples per epoch.
    pub epoch_samples: usize,
    pub action_norm: Normalizer,
    pub state_norm: Option<Normalizer>,
    /// The newest checkpoint, when the run resumes.
    pub resume_from: Option<PathBuf>,
}

impl RunData {
    /// Opens the dataset, checks `data.task_repeats` (before the aux LM and the teacher cache
    /// take their minutes), finds the checkpoint to resume from (with `resume`), and (with
    /// `write`: rank 0, or a process alone) writes the normalisation the run trains with to
    /// `<out>/normalization.json`.
    pub fn open(
        cfg: &TrainConfig,
        resume: bool,
        checkpointer: &Checkpointer,
        write: bool,
    ) -> Result<Self> {
        let out = &cfg.output.dir;
        let mut ds = LeRobotDataset::open(&cfg.data.dataset)
            .map_err(|e| TrainError::input(e.to_string()))?;
        ds.set_frame_cache(cfg.data.frame_cache_mb << 20);
        let pool = data::loader::task_pool(&ds, &cfg.data.task_repeats)
            .map_err(|e| TrainError::input(format!("data.task_repeats: {e}")))?;
        let epoch_samples = pool.as_ref().map_or(ds.len(), Vec::len);
        if pool.is_some() {
            println!(
                "task repeats: {} task(s) reweighted, an epoch draws {epoch_samples} samples from {} frames",
                cfg.data.task_repeats.len(),
                ds.len()
            );
        }
        let (mut action_norm, mut state_norm) = dataset_normalizers(cfg)?;
        let resume_from = if resume { checkpointer.latest()? } else { None };
        let kept_scaling = match &resume_from {
            // the weights were trained on the checkpoint's scaling; the dataset's stats may differ
            // (another or a grown dataset), and rescaling under trained weights would be silent harm
            Some(dir) => keep_checkpoint_scaling(dir, cfg, &mut action_norm, state_norm.as_mut())?,
            None => None,
        };
        match kept_scaling {
            _ if !write => {}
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
                    .map_err(|e| TrainError::input(e.to_string()))?;
            }
        }
        Ok(Self {
            ds,
            pool,
            epoch_samples,
            action_norm,
            state_norm,
            resume_from,
        })
    }
}

/// The reader of training samples of `ds` over `cameras` (the VLM's, then any only the teacher
/// reads): state, action chunk and CoT text as the config names them.
pub fn reader<'a>(
    cfg: &TrainConfig,
    ds: &'a LeRobotDataset,
    cameras: Vec<String>,
) -> Result<SampleReader<'a>> {
    let schema = SampleSchema {
        cameras,
        state: cfg.data.state.clone(),
        action: cfg.data.action.clone(),
        horizon: cfg.model.horizon as usize,
        cot: cot_source(cfg),
    };
    SampleReader::new(ds, schema).map_err(|e| TrainError::input(e.to_string()))
}

/// The loader of the run's batches over `ds` (its seed, batch size, workers, epoch `pool`) and
/// the batches of an epoch; an epoch of `epoch_samples` smaller than one batch is an error.
pub fn loader(
    cfg: &TrainConfig,
    ds: &LeRobotDataset,
    pool: Option<Vec<usize>>,
    epoch_samples: usize,
) -> Result<(LoaderConfig, usize)> {
    let o = &cfg.optim;
    let loader = LoaderConfig {
        batch_size: o.batch_size,
        seed: o.seed,
        workers: cfg.data.workers,
        pool: pool.map(std::sync::Arc::new),
        ..Default::default()
    };
    let per_epoch = data::loader::epoch_batches(ds.len(), &loader, 0).len();
    if per_epoch == 0 {
        return Err(TrainError::input(format!(
            "an epoch has {epoch_samples} samples, fewer than one batch of {}",
            o.batch_size
        )));
    }
    Ok((loader, per_epoch))
}

/// Where the CoT text of a sample comes from: `data.cot_column`, or nowhere.
pub fn cot_source(cfg: &TrainConfig) -> CotSource {
    match &cfg.data.cot_column {
        Some(c) => CotSource::Text { column: c.clone() },
        None => CotSource::None,
    }
}

/// The action and state normalisers of `data.normalization` from the dataset's
/// `meta/stats.json`.
fn dataset_normalizers(cfg: &TrainConfig) -> Result<(Normalizer, Option<Normalizer>)> {
    let stats_path = cfg.data.dataset.join("meta/stats.json");
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&stats_path).map_err(|e| TrainError::io(&stats_path, e))?,
    )
    .map_err(|e| TrainError::input(format!("{}: {e}", stats_path.display())))?;
    let mode: NormMode = serde_json::from_value(serde_json::Value::String(
        cfg.data.normalization.clone(),
    ))
    .map_err(|_| {
        TrainError::input(format!(
            "data.normalization `{}` is not min_max, quantile, mean_std or identity",
            cfg.data.normalization
        ))
    })?;
    let norm = |key: &str, pass: &[usize]| -> Result<Normalizer> {
        let s = FeatureStats::from_lerobot(&stats, key)
            .map_err(|e| TrainError::input(e.to_string()))?;
        Normalizer::new(mode, s, pass).map_err(|e| TrainError::input(e.to_string()))
    };
    let action_norm = norm(&cfg.data.action, &cfg.data.action_passthrough)?;
    let state_norm = cfg
        .data
        .state
        .as_deref()
        .map(|k| norm(k, &[]))
        .transpose()?;
    Ok((action_norm, state_norm))
}

/// Replaces the dataset-derived normalisers with the ones the checkpoint `dir` was trained with,
/// saying so when they differ, and returns that file's bytes. A checkpoint without the file
/// (written before checkpoints carried one) keeps the dataset's (`None`); one without a feature
/// the run reads is an error naming it.
fn keep_checkpoint_scaling(
    dir: &Path,
    cfg: &TrainConfig,
    action: &mut Normalizer,
    state: Option<&mut Normalizer>,
) -> Result<Option<Vec<u8>>> {
    let path = dir.join(NORMALIZATION);
    if !path.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
    let saved = NormalizationStats::load(&path).map_err(|e| TrainError::input(e.to_string()))?;
    let features = std::iter::once((&cfg.data.action, action))
        .chain(cfg.data.state.as_ref().zip(state))
        .collect::<Vec<_>>();
    let mut changed = Vec::new();
    for (key, norm) in features {
        let kept = saved
            .normalizer(key)
            .map_err(|e| TrainError::input(format!("resuming from {}: {e}", dir.display())))?;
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
