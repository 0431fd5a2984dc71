//! `dualcot init`: a randomly initialised policy checkpoint in the layout `dualcot train` writes
//! (weights, policy + run config, optimizer moments, trainer state at step 0, the VLM's config,
//! tokenizer and processor, identity normalisation stats), for tests, serving smoke tests and
//! benchmarks. It loads wherever a trained checkpoint does. Its action head may come from a
//! starVLA checkpoint instead (`--starvla-head`).

use crate::checkpoint::{write_checkpoint_files, TrainerState};
use crate::optim::{AdamW, AdamWConfig};
use crate::params::policy_parameters;
use crate::starvla_head::StarVlaHead;
use crate::{Result, TrainError};
use data::normalize::{FeatureStats, NormMode, NormalizationStats, Normalizer};
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::action_head::DitConfig;
use policy::sequence::PromptTokens;
use policy::{CotMode, DualCotPolicy, PolicyConfig};
use runtime::layout::{NORMALIZATION, PREPROCESSOR, TOKENIZER, VLM_CONFIG};
use runtime::schema::InputSchema;
use std::path::{Path, PathBuf};
use tch::Device;

/// The tiny preset's VLM: the transformers-made fixture's config, tokenizer and processor
/// (its weights are not used: everything is initialised from the seed).
const TINY_VLM: [(&str, &[u8]); 3] = [
    (
        VLM_CONFIG,
        include_bytes!("../../../fixtures/qwen3vl_tiny/config.json"),
    ),
    (
        TOKENIZER,
        include_bytes!("../../../fixtures/qwen3vl_tiny/tokenizer.json"),
    ),
    (
        PREPROCESSOR,
        include_bytes!("../../../fixtures/qwen3vl_tiny/preprocessor_config.json"),
    ),
];
pub const PRESETS: &[&str] = &["tiny"];
const STATE: &str = "observation.state";
const ACTION: &str = "action";

/// The observation and action layout the checkpoint is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schema {
    /// LIBERO in LeRobot: two 224×224 cameras, 8-D state, 7-D actions, a text prompt; chunk 7.
    Libero,
    /// `dualcot sim record`'s datasets: two 64×64 cameras (+ depth for the teacher), 8-D state,
    /// 7-D actions; chunk 8.
    Sim,
}

impl std::str::FromStr for Schema {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "libero" => Ok(Schema::Libero),
            "sim" => Ok(Schema::Sim),
            other => Err(TrainError::Input(format!(
                "schema `{other}`: expected libero or sim"
            ))),
        }
    }
}

impl Schema {
    pub fn name(self) -> &'static str {
        match self {
            Schema::Libero => "libero",
            Schema::Sim => "sim",
        }
    }

    /// Camera keys and their (square) side in pixels.
    pub fn cameras(self) -> (Vec<String>, u32) {
        let keys = vec![
            "observation.images.image".to_owned(),
            "observation.images.wrist_image".to_owned(),
        ];
        match self {
            Schema::Libero => (keys, 224),
            Schema::Sim => (keys, 64),
        }
    }

    fn horizon(self) -> i64 {
        match self {
            Schema::Libero => 7,
            Schema::Sim => 8,
        }
    }

    /// The visual-CoT teacher of the schema's training runs.
    fn teacher(self) -> serde_json::Value {
        match self {
            // no depth camera in LIBERO; the head is sized like the sim's depth teacher
            Schema::Libero => serde_json::Value::Null,
            Schema::Sim => serde_json::json!({
                "kind": "depth", "camera": "observation.images.depth", "patch": 16
            }),
        }
    }
}

#[derive(Debug, Clone)]
pub struct InitSpec {
    pub preset: String,
    pub schema: Schema,
    pub seed: u64,
    /// Take the action head (its sizes, action/state dims, horizon and weights) from this
    /// starVLA checkpoint instead of drawing the tiny DiT ([`crate::starvla_head`]).
    pub starvla_head: Option<PathBuf>,
}

/// Identity statistics: the dataset's units pass through unchanged.
fn identity(dim: usize) -> Result<Normalizer> {
    let stats = FeatureStats {
        min: vec![-1.0; dim],
        max: vec![1.0; dim],
        mean: vec![0.0; dim],
        std: vec![1.0; dim],
        q01: vec![-1.0; dim],
        q99: vec![1.0; dim],
        count: 0,
    };
    Normalizer::new(NormMode::Identity, stats, &[]).map_err(|e| TrainError::Input(e.to_string()))
}

/// The tiny preset's policy: the tiny DiT (or a starVLA head's), M = 16 and N = 4 queries, a
/// visual-CoT head for 16 patches × 256 (a 64×64 depth map in 16×16 tiles) and the tiny aux
/// LM's width.
fn tiny_policy(schema: Schema, head: Option<&StarVlaHead>) -> Result<PolicyConfig> {
    let aux = models::presets::qwen3_lm("tiny")?;
    let mut pc = PolicyConfig::libero(DitConfig::preset("tiny")?, (16, 256), aux.hidden_size);
    pc.cot = CotMode::Both;
    pc.horizon = schema.horizon();
    pc.cameras = schema.cameras().0.len() as i64;
    if let Some(h) = head {
        pc.dit = h.dit.clone();
        pc.action_dim = h.action_dim;
        pc.state_dim = h.state_dim;
        pc.horizon = h.horizon;
        pc.euler_steps = h.euler_steps;
        pc.repeated_diffusion_steps = h.repeated_diffusion_steps;
    }
    pc.validate()?;
    Ok(pc)
}

/// Writes the checkpoint into `out` (which must not exist or be empty), via `<out>.tmp` and a
/// rename. Returns `out`.
pub fn init_checkpoint(out: &Path, spec: &InitSpec) -> Result<PathBuf> {
    if spec.preset != "tiny" {
        return Err(TrainError::Input(format!(
            "preset `{}`: known presets are {}",
            spec.preset,
            PRESETS.join(", ")
        )));
    }
    if let Ok(mut entries) = std::fs::read_dir(out) {
        if entries.next().is_some() {
            return Err(TrainError::Input(format!(
                "{} exists and is not empty; choose another --out",
                out.display()
            )));
        }
    }
    let mut staging = out.as_os_str().to_owned();
    staging.push(".tmp");
    let staging = PathBuf::from(staging);
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).map_err(|e| TrainError::io(&staging, e))?;
    let written = write_into(&staging, spec);
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    let _ = std::fs::remove_dir(out); // empty, checked above
    std::fs::rename(&staging, out).map_err(|e| TrainError::io(out, e))?;
    Ok(out.to_owned())
}

fn write_into(dir: &Path, spec: &InitSpec) -> Result<()> {
    for (name, bytes) in TINY_VLM {
        let p = dir.join(name);
        std::fs::write(&p, bytes).map_err(|e| TrainError::io(&p, e))?;
    }
    let vlm_cfg = Qwen3VlConfig::from_file(&dir.join(VLM_CONFIG))?;
    let tokenizer = Tokenizer::from_file(&dir.join(TOKENIZER))?;
    let head = spec
        .starvla_head
        .as_deref()
        .map(StarVlaHead::open)
        .transpose()?;
    if let Some(h) = &head {
        let width = vlm_cfg.text_config.hidden_size;
        if h.vlm_dim != width {
            return Err(TrainError::Input(format!(
                "{}: the head cross-attends to {}-wide VLM features, the {} preset's VLM is {width} wide",
                h.weights.display(),
                h.vlm_dim,
                spec.preset
            )));
        }
    }
    let pc = tiny_policy(spec.schema, head.as_ref())?;
    // the weights are libtorch's draws from the seed, whatever else runs in the process
    let policy = {
        let _rng = policy::rng::seed_global(spec.seed as i64);
        DualCotPolicy::new(
            &vlm_cfg,
            PromptTokens::from_tokenizer(&tokenizer)?,
            pc,
            Device::Cpu,
        )?
    };
    if let Some(h) = &head {
        h.load_into(&policy.vs, "action_head.")?;
    }
    let mut norm = NormalizationStats::default();
    norm.insert(ACTION, &identity(policy.config.action_dim as usize)?);
    if let Some(d) = policy.config.state_dim {
        norm.insert(STATE, &identity(d as usize)?);
    }
    norm.save(dir.join(NORMALIZATION))
        .map_err(|e| TrainError::Input(e.to_string()))?;
    let (cameras, side) = spec.schema.cameras();
    let state_key = policy.config.state_dim.map(|_| STATE);
    let inputs = InputSchema::new(&cameras, state_key, ACTION, &policy.config)?;
    let dit = match &spec.starvla_head {
        Some(p) => format!("starvla:{}", p.display()),
        None => "tiny".to_owned(),
    };
    // the run config's fields that readers of a checkpoint use, as `dualcot train` writes them
    let config = serde_json::json!({
        "train": {
            "model": {"vlm": "preset:tiny", "cot": "both", "dit": dit,
                      "horizon": policy.config.horizon, "teacher": spec.schema.teacher()},
            "data": {"dataset": null, "cameras": cameras, "state": state_key, "action": ACTION,
                     "normalization": "identity"},
        },
        "policy": policy.config,
        "inputs": inputs,
        "init": {"preset": spec.preset, "schema": spec.schema.name(), "seed": spec.seed,
                 "image_size": [side, side]},
    });
    // zero moments, as a fresh optimizer has
    let opt = AdamW::new(policy_parameters(&policy), AdamWConfig::uniform(0.0, 3))?;
    let state = TrainerState {
        step: 0,
        extra: serde_json::json!({"nan_steps": 0, "optimizer_step": 0}),
    };
    write_checkpoint_files(dir, &policy.vs, &config, &opt, None, &state, &[])
}
