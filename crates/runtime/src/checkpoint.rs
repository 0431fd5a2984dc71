//! Finding and checking a checkpoint: a directory resolved to a checkpoint (itself, or a
//! training output directory's newest), the finished checkpoints of a training output
//! directory, and the refusal of an action head written by another head version.

use crate::layout::{self, POLICY_CONFIG, POLICY_WEIGHTS, TRAINER_STATE};
use crate::{Result, RuntimeError};
use std::path::{Path, PathBuf};

/// The finished checkpoints in `checkpoints` (a training output directory's
/// [`layout::CHECKPOINTS`]), oldest first: the `step-N` directories holding a trainer state.
pub fn finished(checkpoints: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    let entries = match std::fs::read_dir(checkpoints) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(RuntimeError::io(checkpoints, e)),
    };
    for entry in entries {
        let path = entry.map_err(|e| RuntimeError::io(checkpoints, e))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if let Some(step) = layout::step_of(name) {
            if path.join(TRAINER_STATE).is_file() {
                out.push((step, path));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The newest finished checkpoint of the training output directory `out`.
pub fn latest(out: &Path) -> Result<Option<PathBuf>> {
    Ok(finished(&layout::checkpoints_dir(out))?
        .pop()
        .map(|(_, p)| p))
}

/// A checkpoint directory itself, or a training output directory's newest checkpoint.
pub fn resolve(dir: &Path) -> Result<PathBuf> {
    if dir.join(POLICY_WEIGHTS).is_file() {
        return Ok(dir.to_owned());
    }
    latest(dir)?.ok_or_else(|| RuntimeError::Checkpoint {
        path: dir.to_owned(),
        message: "neither a checkpoint nor a training output directory with checkpoints".into(),
    })
}

/// Refuses a checkpoint whose action head was written by another head version
/// ([`policy::action_head::HEAD_VERSION`]): its weights would load and compute another function.
pub fn check_head_version(dir: &Path) -> Result<()> {
    let path = dir.join(POLICY_CONFIG);
    let text = std::fs::read_to_string(&path).map_err(|e| RuntimeError::io(&path, e))?;
    let config: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| RuntimeError::Checkpoint {
            path: path.clone(),
            message: e.to_string(),
        })?;
    policy::action_head::DitConfig::check_version(&config["policy"]["dit"]).map_err(|e| {
        RuntimeError::Checkpoint {
            path,
            message: e.to_string(),
        }
    })
}
