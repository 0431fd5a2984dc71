//! The run's files besides the metrics: `<out>/train_config.json` (the run config, the policy's
//! and what it takes in, which every checkpoint carries as its `policy_config.json`), and the
//! periodic checkpoints, each with the normalisation stats (and the teacher's, when its targets
//! are standardised) and the VLM's config, tokenizer and image processor exactly as training used
//! them, so a checkpoint acts on its own.

use crate::checkpoint::{Checkpointer, SavedTensors};
use crate::config::TrainConfig;
use crate::trainer::Trainer;
use crate::{Result, TrainError};
use policy::PolicyConfig;
use runtime::layout::{NORMALIZATION, PREPROCESSOR, TEACHER_STATS, TOKENIZER, VLM_CONFIG};
use runtime::schema::InputSchema;
use std::path::PathBuf;

pub const RUN_CONFIG_FILE: &str = "train_config.json";
pub const METRICS_FILE: &str = "metrics.jsonl";

pub struct RunFiles {
    checkpointer: Checkpointer,
    /// `{"train": …, "policy": …, "inputs": …}`.
    config_json: serde_json::Value,
    /// `<out>/normalization.json` as written.
    norm_bytes: Vec<u8>,
    /// The VLM's files every checkpoint carries: (name in the checkpoint, bytes).
    carried: Vec<(&'static str, Vec<u8>)>,
}

impl RunFiles {
    /// Writes `<out>/train_config.json` for a policy of config `policy` and reads what its
    /// checkpoints carry: the normalisation the run wrote, the teacher stats `teacher_stats`
    /// (when the targets are standardised), the VLM's config (a preset's when
    /// `model.vlm_preset` is set), its tokenizer and `preprocessor_json`.
    pub fn write(
        cfg: &TrainConfig,
        policy: &PolicyConfig,
        preprocessor_json: Vec<u8>,
        teacher_stats: Option<Vec<u8>>,
        checkpointer: Checkpointer,
    ) -> Result<Self> {
        let out = &cfg.output.dir;
        let inputs = InputSchema::new(
            &cfg.data.cameras,
            cfg.data.state.as_deref(),
            &cfg.data.action,
            policy,
        )?;
        let config_json = serde_json::json!({"train": cfg, "policy": policy, "inputs": inputs});
        std::fs::write(
            out.join(RUN_CONFIG_FILE),
            serde_json::to_string_pretty(&config_json).unwrap_or_default(),
        )
        .map_err(|e| TrainError::io(out, e))?;
        let norm_bytes =
            std::fs::read(out.join(NORMALIZATION)).map_err(|e| TrainError::io(out, e))?;
        let read = |name: &str| {
            let p = cfg.model.vlm.join(name);
            std::fs::read(&p).map_err(|e| TrainError::io(&p, e))
        };
        let vlm_config = match &cfg.model.vlm_preset {
            Some(preset) => models::presets::qwen3_vl_json(preset)?.into_bytes(),
            None => read("config.json")?,
        };
        let mut carried = vec![
            (VLM_CONFIG, vlm_config),
            (TOKENIZER, read("tokenizer.json")?),
            // the processor exactly as training used it
            (PREPROCESSOR, preprocessor_json),
        ];
        if let Some(stats) = teacher_stats {
            carried.push((TEACHER_STATS, stats));
        }
        Ok(Self {
            checkpointer,
            config_json,
            norm_bytes,
            carried,
        })
    }

    /// The newest checkpoint already in the output directory (a resumed run's), or an empty
    /// path.
    pub fn latest_checkpoint(&self) -> Result<PathBuf> {
        Ok(self.checkpointer.latest()?.unwrap_or_default())
    }

    /// Writes the trainer's current state (`tensors`, from [`Trainer::saved_tensors`]) as a
    /// checkpoint; `budget_total` is the total `optim.minutes` planned, once it has planned one.
    pub fn save(
        &self,
        trainer: &Trainer,
        tensors: &SavedTensors,
        budget_total: Option<u64>,
    ) -> Result<PathBuf> {
        let state = trainer.state(budget_total);
        let mut extra: Vec<(&str, &[u8])> = vec![(NORMALIZATION, &self.norm_bytes)];
        extra.extend(self.carried.iter().map(|(n, b)| (*n, b.as_slice())));
        self.checkpointer
            .save_tensors(tensors, &self.config_json, &state, &extra)
    }
}
