//! What a memory plan is computed from: the model configs, the teacher, one sample's token
//! counts, the precision and checkpointing, the micro-batch and the device memory.

use super::activations::Tokens;
use crate::config::Precision;
use models::qwen3::TextConfig;
use models::qwen3_vl::Qwen3VlConfig;
use policy::PolicyConfig;

/// Everything the plan is computed from.
#[derive(Debug, Clone)]
pub struct PlanInput {
    pub vlm: Qwen3VlConfig,
    pub policy: PolicyConfig,
    /// The frozen aux LM, when the linguistic stream is on.
    pub aux: Option<TextConfig>,
    /// Parameters of a teacher resident during the steps (a live DA3 model; 0 for the depth
    /// teacher or when its features come from the cache).
    pub teacher_params: i64,
    /// Size of the teacher-feature cache file (memory-mapped host memory, not device memory).
    pub teacher_cache_bytes: Option<u64>,
    pub tokens: Tokens,
    pub precision: Precision,
    pub checkpointing: bool,
    /// Samples per micro-batch on this device.
    pub micro_batch: i64,
    /// Ranks the run is planned for (one device each).
    pub world_size: i64,
    /// ZeRO-1: master weights and moments sharded over the ranks.
    pub zero: bool,
    pub grad_accumulation: i64,
    /// The device's memory, when known.
    pub memory: Option<u64>,
    /// How the inputs were chosen (dataset read, or assumed), printed with the plan.
    pub notes: Vec<String>,
}
