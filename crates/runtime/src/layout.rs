//! The checkpoint directory layout: the name of every file a checkpoint holds, and where
//! checkpoints sit in a training output directory.
//!
//! A training run writes `<out>/checkpoints/step-NNNNNNNN/`; each such directory holds
//!
//! - [`POLICY_WEIGHTS`]: the trainable policy weights (their EMA when one is kept), no teacher
//!   or aux-LM weights: what acting loads;
//! - [`POLICY_CONFIG`]: `{"train": …, "policy": PolicyConfig, "inputs": InputSchema}`, the run
//!   config, the policy's architecture and what it takes in ([`crate::schema`]);
//! - [`NORMALIZATION`]: the state and action normalisation stats training used;
//! - [`TEACHER_STATS`]: the per-channel mean and std the visual-CoT targets were standardised
//!   with, when the teacher standardises them;
//! - [`VLM_CONFIG`], [`TOKENIZER`], [`PREPROCESSOR`]: the VLM's config, tokenizer and image
//!   processor exactly as training used them;
//! - for resuming training only: [`OPTIMIZER`] (AdamW moments), [`TRAIN_WEIGHTS`] (the raw
//!   iterate, when [`POLICY_WEIGHTS`] holds the EMA) and [`TRAINER_STATE`] (step and the loop's
//!   extra state), written last, so its presence marks a complete checkpoint.

use std::path::{Path, PathBuf};

pub const POLICY_WEIGHTS: &str = "policy.safetensors";
pub const POLICY_CONFIG: &str = "policy_config.json";
pub const NORMALIZATION: &str = "normalization.json";
pub const TEACHER_STATS: &str = "teacher_stats.json";
pub const VLM_CONFIG: &str = "vlm_config.json";
pub const TOKENIZER: &str = "tokenizer.json";
pub const PREPROCESSOR: &str = "preprocessor_config.json";
pub const OPTIMIZER: &str = "optimizer.safetensors";
/// The raw trained weights, written only when `policy.safetensors` holds their EMA.
pub const TRAIN_WEIGHTS: &str = "train_weights.safetensors";
pub const TRAINER_STATE: &str = "trainer_state.json";

/// The directory of a training output directory that holds its checkpoints.
pub const CHECKPOINTS: &str = "checkpoints";

/// `<out>/checkpoints`.
pub fn checkpoints_dir(out: &Path) -> PathBuf {
    out.join(CHECKPOINTS)
}

/// The name of step `step`'s checkpoint directory: `step-NNNNNNNN`.
pub fn step_dir_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// The step of a checkpoint directory named by [`step_dir_name`] (`None` for any other name).
pub fn step_of(name: &str) -> Option<u64> {
    name.strip_prefix("step-")
        .and_then(|s| s.parse::<u64>().ok())
}
