//! The policy's configuration: which CoT streams are on, query counts, loss weights, action
//! space and the DiT shape. Serialised next to checkpoints.

use crate::action_head::DitConfig;
use crate::{PolicyError, Result};
use serde::{Deserialize, Serialize};

/// The ablation switch of the paper's Table 4. `None` removes the query tokens from the sequence
/// entirely (the non-CoT baseline); each stream brings its own queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CotMode {
    None,
    Visual,
    Linguistic,
    Both,
}

impl CotMode {
    pub fn visual(self) -> bool {
        matches!(self, CotMode::Visual | CotMode::Both)
    }

    pub fn linguistic(self) -> bool {
        matches!(self, CotMode::Linguistic | CotMode::Both)
    }
}

impl std::str::FromStr for CotMode {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "none" => Ok(CotMode::None),
            "visual" => Ok(CotMode::Visual),
            "linguistic" => Ok(CotMode::Linguistic),
            "both" => Ok(CotMode::Both),
            other => Err(PolicyError::config(
                "cot",
                format!("unknown mode `{other}` (none, visual, linguistic, both)"),
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub cot: CotMode,
    /// M: visual query tokens Q_vis.
    pub visual_queries: i64,
    /// N: linguistic query tokens Q_lin.
    pub linguistic_queries: i64,
    /// Attention heads of the visual CoT projector (must divide the teacher width).
    pub visual_cot_heads: i64,
    /// P and d_t of the teacher's dense features (derived from the teacher).
    pub teacher_patches: i64,
    pub teacher_dim: i64,
    /// Width of the auxiliary LM (derived from its config).
    pub aux_dim: i64,
    pub lambda_vis: f64,
    pub lambda_lin: f64,
    pub lambda_act: f64,
    /// Images per observation (the cameras the policy was trained on); an observation with
    /// another count is an error, never silently encoded.
    pub cameras: i64,
    pub action_dim: i64,
    pub state_dim: Option<i64>,
    /// Action chunk length H.
    pub horizon: i64,
    /// K Euler steps at inference.
    pub euler_steps: i64,
    /// Fresh noise/time draws per batch in the flow-matching loss (starVLA uses 8).
    pub repeated_diffusion_steps: i64,
    pub dit: DitConfig,
    pub freeze_vision_tower: bool,
}

impl PolicyConfig {
    /// The paper's LIBERO setting on a given DiT preset: both streams, M = 16, N = 4, weights
    /// 0.1 / 0.1 / 1.0, two cameras, 7-D actions, 8-D state, chunk 7, 4 Euler steps.
    pub fn libero(dit: DitConfig, teacher: (i64, i64), aux_dim: i64) -> Self {
        Self {
            cot: CotMode::Both,
            visual_queries: 16,
            linguistic_queries: 4,
            visual_cot_heads: 8,
            teacher_patches: teacher.0,
            teacher_dim: teacher.1,
            aux_dim,
            lambda_vis: 0.1,
            lambda_lin: 0.1,
            lambda_act: 1.0,
            cameras: 2,
            action_dim: 7,
            state_dim: Some(8),
            horizon: 7,
            euler_steps: 4,
            repeated_diffusion_steps: 1,
            dit,
            freeze_vision_tower: false,
        }
    }

    /// Query counts actually placed in the sequence: (M, N), zero for a stream that is off.
    pub fn query_counts(&self) -> (usize, usize) {
        let m = if self.cot.visual() {
            self.visual_queries
        } else {
            0
        };
        let n = if self.cot.linguistic() {
            self.linguistic_queries
        } else {
            0
        };
        (m.max(0) as usize, n.max(0) as usize)
    }

    pub fn validate(&self) -> Result<()> {
        for (field, v) in [
            ("visual_queries", self.visual_queries),
            ("linguistic_queries", self.linguistic_queries),
            ("action_dim", self.action_dim),
            ("horizon", self.horizon),
            ("euler_steps", self.euler_steps),
            ("repeated_diffusion_steps", self.repeated_diffusion_steps),
            ("teacher_patches", self.teacher_patches),
            ("teacher_dim", self.teacher_dim),
            ("aux_dim", self.aux_dim),
        ] {
            if v <= 0 {
                return Err(PolicyError::config(
                    field,
                    format!("must be positive, got {v}"),
                ));
            }
        }
        if self.cameras < 0 {
            return Err(PolicyError::config(
                "cameras",
                format!("must be zero or more, got {}", self.cameras),
            ));
        }
        if self.horizon > self.dit.max_horizon {
            return Err(PolicyError::config(
                "horizon",
                format!(
                    "{} exceeds the DiT's max_horizon {}",
                    self.horizon, self.dit.max_horizon
                ),
            ));
        }
        self.dit.validate()
    }
}
