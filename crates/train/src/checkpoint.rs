//! Writing and restoring training checkpoints, in the layout [`runtime::layout`] names:
//! `<out>/checkpoints/step-NNNNNNNN/` holding the trainable policy weights
//! (`policy.safetensors`, no teacher or aux-LM weights), `policy_config.json`,
//! `optimizer.safetensors` (AdamW moments) and `trainer_state.json` (step, extra state). With an
//! EMA of the weights, `policy.safetensors` holds the average (what inference acts with) and
//! `train_weights.safetensors` the raw iterate a resumed run continues from. A
//! checkpoint is written into `step-N.tmp/` and renamed when complete, so a crash mid-write leaves
//! no directory that looks finished; only the newest `keep` checkpoints are kept.

use crate::ema::Ema;
use crate::optim::AdamW;
use crate::{Result, TrainError};
use models::checkpoint::{read_safetensors, save_safetensors, write_atomic, Weights};
use runtime::layout::{
    self, OPTIMIZER, POLICY_CONFIG, POLICY_WEIGHTS, TRAINER_STATE, TRAIN_WEIGHTS,
};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainerState {
    pub step: u64,
    /// Anything else the loop needs to continue exactly (epoch, NaN count, ...).
    #[serde(default)]
    pub extra: serde_json::Value,
}

pub struct Checkpointer {
    dir: PathBuf,
    keep: usize,
}

impl Checkpointer {
    pub fn new(out: &Path, keep: usize) -> Self {
        Self {
            dir: layout::checkpoints_dir(out),
            keep: keep.max(1),
        }
    }

    pub fn dir_for(&self, step: u64) -> PathBuf {
        self.dir.join(layout::step_dir_name(step))
    }

    /// Writes one checkpoint; returns its directory.
    pub fn save(
        &self,
        vs: &VarStore,
        config: &serde_json::Value,
        optimizer: &AdamW,
        state: &TrainerState,
    ) -> Result<PathBuf> {
        self.save_with(vs, config, optimizer, None, state, &[])
    }

    /// As [`Self::save`], with the weights' EMA when one is kept and extra files (name, bytes)
    /// inside the checkpoint (normalization stats, tokenizer reference).
    pub fn save_with(
        &self,
        vs: &VarStore,
        config: &serde_json::Value,
        optimizer: &AdamW,
        ema: Option<&Ema>,
        state: &TrainerState,
        extra: &[(&str, &[u8])],
    ) -> Result<PathBuf> {
        let tensors = SavedTensors::of(vs, optimizer, ema)?;
        self.save_tensors(&tensors, config, state, extra)
    }

    /// As [`Self::save_with`], from the tensors themselves (gathered from the ranks that own
    /// them, under ZeRO-1).
    pub fn save_tensors(
        &self,
        tensors: &SavedTensors,
        config: &serde_json::Value,
        state: &TrainerState,
        extra: &[(&str, &[u8])],
    ) -> Result<PathBuf> {
        let final_dir = self.dir_for(state.step);
        let tmp = self
            .dir
            .join(format!("{}.tmp", layout::step_dir_name(state.step)));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
        write_saved(&tmp, tensors, config, state, extra)?;
        let _ = std::fs::remove_dir_all(&final_dir);
        std::fs::rename(&tmp, &final_dir).map_err(|e| TrainError::io(&final_dir, e))?;
        self.prune()?;
        Ok(final_dir)
    }

    /// Finished checkpoints, oldest first.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        Ok(runtime::checkpoint::finished(&self.dir)?)
    }

    pub fn latest(&self) -> Result<Option<PathBuf>> {
        Ok(self.list()?.pop().map(|(_, p)| p))
    }

    fn prune(&self) -> Result<()> {
        let all = self.list()?;
        for (_, path) in all.iter().take(all.len().saturating_sub(self.keep)) {
            std::fs::remove_dir_all(path).map_err(|e| TrainError::io(path, e))?;
        }
        // leftovers of interrupted writes
        if let Ok(entries) = std::fs::read_dir(&self.dir) {
            for entry in entries.flatten() {
                let path = entry.path();
                if path.extension().is_some_and(|e| e == "tmp") {
                    let _ = std::fs::remove_dir_all(&path);
                }
            }
        }
        Ok(())
    }
}

/// [`write_saved`] of what `vs`, `optimizer` and `ema` hold.
pub fn write_checkpoint_files(
    dir: &Path,
    vs: &VarStore,
    config: &serde_json::Value,
    optimizer: &AdamW,
    ema: Option<&Ema>,
    state: &TrainerState,
    extra: &[(&str, &[u8])],
) -> Result<()> {
    write_saved(
        dir,
        &SavedTensors::of(vs, optimizer, ema)?,
        config,
        state,
        extra,
    )
}

/// The tensors of a checkpoint.
pub struct SavedTensors {
    /// Every policy weight, f32, sorted by name: the optimizer's f32 master weights where it
    /// keeps them (mixed precision), the model's own otherwise (frozen ones widened from the
    /// kind they were computed in).
    pub weights: Vec<(String, tch::Tensor)>,
    /// The AdamW moments, `m.<param>` and `v.<param>`.
    pub moments: Vec<(String, tch::Tensor)>,
    /// The EMA of the trainable weights, by name, when one is kept.
    pub ema: Option<HashMap<String, tch::Tensor>>,
}

impl SavedTensors {
    /// What `vs`, `optimizer` and `ema` hold now (shallow: nothing is copied).
    pub fn of(vs: &VarStore, optimizer: &AdamW, ema: Option<&Ema>) -> Result<Self> {
        let mut weights = vs
            .variables()
            .into_iter()
            .map(|(name, t)| {
                let t = match optimizer.master_of(&name) {
                    Some(master) => master.shallow_clone(),
                    None if t.kind() == tch::Kind::BFloat16 => t.f_to_kind(tch::Kind::Float)?,
                    None => t,
                };
                Ok((name, t))
            })
            .collect::<Result<Vec<_>>>()?;
        weights.sort_by(|a, b| a.0.cmp(&b.0));
        let ema = ema.map(|e| {
            e.averages()
                .into_iter()
                .map(|(n, t)| (n.to_string(), t.shallow_clone()))
                .collect()
        });
        Ok(Self {
            weights,
            moments: optimizer.state(),
            ema,
        })
    }
}

/// Writes the files of one checkpoint into the existing directory `dir`: weights (their EMA in
/// `policy.safetensors` when there is one, the raw ones then in `train_weights.safetensors`),
/// optimizer moments, config, the `extra` files, and the trainer state last (its presence marks
/// a complete checkpoint). Callers write into a temporary directory and rename it.
pub fn write_saved(
    dir: &Path,
    tensors: &SavedTensors,
    config: &serde_json::Value,
    state: &TrainerState,
    extra: &[(&str, &[u8])],
) -> Result<()> {
    let vars = &tensors.weights;
    let named: Vec<(&str, &tch::Tensor)> = vars.iter().map(|(k, t)| (k.as_str(), t)).collect();
    match &tensors.ema {
        Some(averages) => {
            save_safetensors(&dir.join(TRAIN_WEIGHTS), &named, None)?;
            // the averaged weights in place of the trained ones (frozen ones as they are)
            let acting = vars
                .iter()
                .map(|(name, t)| match averages.get(name.as_str()) {
                    Some(avg) => avg.f_to_kind(t.kind()),
                    None => Ok(t.shallow_clone()),
                })
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let named: Vec<(&str, &tch::Tensor)> = named
                .iter()
                .zip(&acting)
                .map(|((k, _), t)| (*k, t))
                .collect();
            save_safetensors(&dir.join(POLICY_WEIGHTS), &named, None)?;
        }
        None => save_safetensors(&dir.join(POLICY_WEIGHTS), &named, None)?,
    }
    let named: Vec<(&str, &tch::Tensor)> = tensors
        .moments
        .iter()
        .map(|(k, t)| (k.as_str(), t))
        .collect();
    save_safetensors(&dir.join(OPTIMIZER), &named, None)?;
    let json = |v: &serde_json::Value| serde_json::to_string_pretty(v).unwrap_or_default();
    write_atomic(&dir.join(POLICY_CONFIG), json(config).as_bytes())?;
    let state_json = serde_json::to_value(state).map_err(|e| TrainError::Input(e.to_string()))?;
    for (name, bytes) in extra {
        write_atomic(&dir.join(name), bytes)?;
    }
    Ok(write_atomic(
        &dir.join(TRAINER_STATE),
        json(&state_json).as_bytes(),
    )?)
}

/// Restores weights, optimizer moments and trainer state from a checkpoint directory, and the
/// weights' EMA when `ema` is given (from a checkpoint written without one, the average
/// restarts at the restored weights).
pub fn restore(
    dir: &Path,
    vs: &VarStore,
    optimizer: &mut AdamW,
    ema: Option<&mut Ema>,
) -> Result<TrainerState> {
    let state_path = dir.join(TRAINER_STATE);
    let text = std::fs::read_to_string(&state_path).map_err(|e| TrainError::io(&state_path, e))?;
    let state: TrainerState = serde_json::from_str(&text).map_err(|e| TrainError::Checkpoint {
        path: state_path.clone(),
        message: e.to_string(),
    })?;
    let raw = match dir.join(TRAIN_WEIGHTS) {
        p if p.is_file() => p,
        _ => dir.join(POLICY_WEIGHTS),
    };
    Weights::open(&raw)?.load_into(vs, "", |_| vec![])?;
    if optimizer.has_masters() {
        // the f32 weights themselves, not their rounding to the model's bf16
        optimizer
            .load_masters(&read_safetensors(&raw)?)
            .map_err(|e| TrainError::Checkpoint {
                path: raw.clone(),
                message: e.to_string(),
            })?;
    }
    if let Some(ema) = ema {
        let updates = state.extra["ema_updates"].as_u64().unwrap_or(0);
        let saved = read_safetensors(&dir.join(POLICY_WEIGHTS))?;
        ema.load(&saved, updates)
            .map_err(|e| TrainError::Checkpoint {
                path: dir.join(POLICY_WEIGHTS),
                message: e.to_string(),
            })?;
    }
    let moments = read_safetensors(&dir.join(OPTIMIZER))?;
    optimizer
        .load_state(&moments, state.step)
        .map_err(|e| TrainError::Checkpoint {
            path: dir.join(OPTIMIZER),
            message: e.to_string(),
        })?;
    Ok(state)
}
