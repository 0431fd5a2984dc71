//! A starVLA action-head checkpoint (QwenGR00T and the other `FlowmatchingActionHead`
//! frameworks) as dualcot's head: the sizes from the run's `config.yaml`
//! (`framework.action_model`, with the reference's own defaults for absent keys), the weights
//! from its `checkpoints/steps_N_model.safetensors` under the `action_model.` prefix. Anything
//! the config asks for that our head does not compute, and any head tensor we cannot place, is
//! an error naming it.

use crate::{Result, TrainError};
use models::checkpoint::Weights;
use policy::action_head::{DitConfig, HEAD_VERSION};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;

/// Where a starVLA framework keeps its action head in the state dict.
pub const PREFIX: &str = "action_model.";

/// The head of one starVLA checkpoint, ready to build and load.
#[derive(Debug, Clone, PartialEq)]
pub struct StarVlaHead {
    pub dit: DitConfig,
    /// Width of the VLM features it cross-attends to (`cross_attention_dim`).
    pub vlm_dim: i64,
    pub action_dim: i64,
    pub state_dim: Option<i64>,
    /// `action_horizon`.
    pub horizon: i64,
    /// `num_inference_timesteps`.
    pub euler_steps: i64,
    pub repeated_diffusion_steps: i64,
    pub weights: PathBuf,
}

#[derive(Deserialize)]
struct RunConfig {
    framework: Framework,
}

#[derive(Deserialize)]
struct Framework {
    action_model: ActionModel,
}

/// `framework.action_model`: the fields `FlowmatchingActionHead` reads, with its defaults.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionModel {
    action_model_type: String,
    action_dim: i64,
    #[serde(default)]
    state_dim: Option<i64>,
    action_horizon: i64,
    #[serde(default = "d_hidden")]
    hidden_size: i64,
    #[serde(default = "d_true")]
    add_pos_embed: bool,
    #[serde(default = "d_max_seq")]
    max_seq_len: i64,
    #[serde(default = "d_future")]
    num_target_vision_tokens: i64,
    num_inference_timesteps: i64,
    #[serde(default = "d_buckets")]
    num_timestep_buckets: i64,
    #[serde(default = "d_alpha")]
    noise_beta_alpha: f64,
    #[serde(default = "d_beta")]
    noise_beta_beta: f64,
    #[serde(default = "d_noise_s")]
    noise_s: f64,
    /// QwenGR00T's own default (the framework reads it with `.get(..., 4)`).
    #[serde(default = "d_repeats")]
    repeated_diffusion_steps: i64,
    diffusion_model_cfg: DiffusionModel,
    // Keys of starVLA's framework defaults that the head does not read.
    #[serde(default, rename = "action_hidden_dim")]
    _action_hidden_dim: Option<serde_yaml::Value>,
    #[serde(default, rename = "future_action_window_size")]
    _future_action_window_size: Option<serde_yaml::Value>,
    #[serde(default, rename = "past_action_window_size")]
    _past_action_window_size: Option<serde_yaml::Value>,
}

/// `diffusion_model_cfg`, the DiT's constructor arguments, with the DiT class's defaults.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DiffusionModel {
    /// starVLA sets it to the VLM's width when it builds the head, so run configs may lack it.
    #[serde(default)]
    cross_attention_dim: Option<i64>,
    #[serde(default)]
    num_attention_heads: Option<i64>,
    #[serde(default)]
    attention_head_dim: Option<i64>,
    #[serde(default = "d_layers")]
    num_layers: i64,
    #[serde(default = "d_output")]
    output_dim: i64,
    #[serde(default = "d_dropout")]
    dropout: f64,
    #[serde(default = "d_true")]
    final_dropout: bool,
    #[serde(default)]
    interleave_self_attention: Option<bool>,
    /// The deprecated alias of `interleave_self_attention`, which wins when given.
    #[serde(default)]
    use_canonical_forward: Option<bool>,
    #[serde(default = "d_ada_norm")]
    norm_type: String,
    #[serde(default)]
    norm_elementwise_affine: bool,
    #[serde(default = "d_eps")]
    norm_eps: f64,
    #[serde(default = "d_sinusoidal")]
    positional_embeddings: Option<String>,
    #[serde(default = "d_true")]
    attention_bias: bool,
    #[serde(default = "d_gelu")]
    activation_fn: String,
    #[serde(default)]
    upcast_attention: bool,
    #[serde(default, rename = "max_num_positional_embeddings")]
    _max_num_positional_embeddings: Option<i64>,
    #[serde(default, rename = "num_embeds_ada_norm")]
    _num_embeds_ada_norm: Option<i64>,
    #[serde(default, rename = "compute_dtype")]
    _compute_dtype: Option<serde_yaml::Value>,
}

fn d_hidden() -> i64 {
    1024
}
fn d_true() -> bool {
    true
}
fn d_max_seq() -> i64 {
    1024
}
fn d_future() -> i64 {
    32
}
fn d_buckets() -> i64 {
    1000
}
fn d_alpha() -> f64 {
    1.5
}
fn d_beta() -> f64 {
    1.0
}
fn d_noise_s() -> f64 {
    0.999
}
fn d_repeats() -> i64 {
    4
}
fn d_layers() -> i64 {
    12
}
fn d_output() -> i64 {
    26
}
fn d_dropout() -> f64 {
    0.1
}
fn d_ada_norm() -> String {
    "ada_norm".into()
}
fn d_eps() -> f64 {
    1e-5
}
fn d_sinusoidal() -> Option<String> {
    Some("sinusoidal".into())
}
fn d_gelu() -> String {
    "gelu-approximate".into()
}

/// `QwenGR00TDefaultConfig.action_model` (starVLA 0ed0aad): what a QwenGR00T run's YAML
/// overrides. `cross_attention_dim` is left out: starVLA sets it to the VLM's width at run time.
const QWEN_GR00T_DEFAULTS: &str = "
action_model_type: DiT-B
action_hidden_dim: 1024
hidden_size: 1024
add_pos_embed: true
max_seq_len: 1024
action_dim: 7
state_dim: 7
action_horizon: 8
repeated_diffusion_steps: 8
noise_beta_alpha: 1.5
noise_beta_beta: 1.0
noise_s: 0.999
num_timestep_buckets: 1000
num_inference_timesteps: 4
num_target_vision_tokens: 32
diffusion_model_cfg:
  dropout: 0.2
  final_dropout: true
  interleave_self_attention: true
  norm_type: ada_norm
  num_layers: 16
  output_dim: 1024
  positional_embeddings: null
";

/// Puts each key of `defaults` into `value` where `value` lacks it, recursively into maps.
fn merge_under(value: &mut serde_yaml::Value, defaults: &serde_yaml::Value) {
    let (serde_yaml::Value::Mapping(have), serde_yaml::Value::Mapping(want)) = (value, defaults)
    else {
        return;
    };
    for (k, d) in want {
        match have.get_mut(k) {
            Some(v) => merge_under(v, d),
            None => {
                have.insert(k.clone(), d.clone());
            }
        }
    }
}

/// starVLA's `DiTConfig` table: (inner width, heads, head dim).
fn dit_type(name: &str) -> Option<(i64, i64, i64)> {
    match name {
        "DiT-B" => Some((768, 12, 64)),
        "DiT-L" => Some((1536, 32, 48)),
        _ => None,
    }
}

impl StarVlaHead {
    /// `checkpoint` is a starVLA `<run>/checkpoints/steps_N_model.safetensors`; the run's
    /// `config.yaml` is read from two directories up, as starVLA's own loader does.
    pub fn open(checkpoint: &Path) -> Result<Self> {
        let run = checkpoint.parent().and_then(Path::parent).ok_or_else(|| {
            bad(
                checkpoint,
                "expected <run>/checkpoints/<name>.safetensors".into(),
            )
        })?;
        let config_path = run.join("config.yaml");
        let text =
            std::fs::read_to_string(&config_path).map_err(|e| TrainError::io(&config_path, e))?;
        let mut yaml: serde_yaml::Value =
            serde_yaml::from_str(&text).map_err(|e| bad(&config_path, e.to_string()))?;
        // starVLA builds a QwenGR00T head from its framework defaults under the run's YAML
        // (`merge_framework_config`), so keys the YAML leaves out take those, not the classes'.
        let name = yaml["framework"]["name"].as_str().map(str::to_owned);
        match name.as_deref() {
            Some("QwenGR00T") => {
                let defaults: serde_yaml::Value = serde_yaml::from_str(QWEN_GR00T_DEFAULTS)
                    .map_err(|e| bad(&config_path, e.to_string()))?;
                merge_under(&mut yaml["framework"]["action_model"], &defaults);
            }
            other => println!(
                "{}: framework {}: no framework defaults applied, so keys left out of \
                 action_model take FlowmatchingActionHead's and the DiT's own defaults",
                config_path.display(),
                other.map_or("not named".to_string(), |n| format!("`{n}`"))
            ),
        }
        let cfg: RunConfig =
            serde_path_to_error::deserialize(yaml).map_err(|e| bad(&config_path, e.to_string()))?;
        let mut a = cfg.framework.action_model;
        if a.diffusion_model_cfg.cross_attention_dim.is_none() {
            // the width block 0 (a cross-attention block in both layouts) reads
            let key = format!("{PREFIX}model.transformer_blocks.0.attn1.to_k.weight");
            let weights = Weights::open(checkpoint)?;
            let width = weights
                .shape(&key)
                .and_then(|s| s.get(1).copied())
                .ok_or_else(|| {
                    bad(
                        checkpoint,
                        format!(
                        "{} gives no diffusion_model_cfg.cross_attention_dim and the checkpoint \
                         has no `{key}` to read the VLM width from",
                        config_path.display()
                    ),
                    )
                })?;
            a.diffusion_model_cfg.cross_attention_dim = Some(width);
        }
        Self::from_config(a, checkpoint).map_err(|message| bad(&config_path, message))
    }

    fn from_config(a: ActionModel, weights: &Path) -> std::result::Result<Self, String> {
        let d = a.diffusion_model_cfg;
        let key = |k: &str| format!("framework.action_model.{k}");
        let dk = |k: &str| format!("framework.action_model.diffusion_model_cfg.{k}");
        let unsupported =
            |k: String, v: &dyn std::fmt::Debug, why: &str| Err(format!("`{k}` = {v:?}: {why}"));
        // The table gives the action encoder's width; diffusion_model_cfg may override the DiT's.
        let table = dit_type(&a.action_model_type);
        let (heads, head_dim) = match (d.num_attention_heads, d.attention_head_dim, table) {
            (Some(h), Some(hd), _) => (h, hd),
            (h, hd, Some((_, th, thd))) => (h.unwrap_or(th), hd.unwrap_or(thd)),
            _ => {
                return Err(format!(
                    "`{}` = {:?} is not DiT-B or DiT-L; give diffusion_model_cfg's \
                     num_attention_heads and attention_head_dim",
                    key("action_model_type"),
                    a.action_model_type
                ))
            }
        };
        if let Some((width, _, _)) = table {
            if width != heads * head_dim {
                return Err(format!(
                    "{} has an action-encoder width of {width}, but its DiT is {heads} heads × \
                     {head_dim}: starVLA would fail to build this head",
                    a.action_model_type
                ));
            }
        }
        if !a.add_pos_embed {
            return unsupported(
                key("add_pos_embed"),
                &false,
                "the head always adds its position embedding",
            );
        }
        if a.num_timestep_buckets != 1000 {
            return unsupported(
                key("num_timestep_buckets"),
                &a.num_timestep_buckets,
                "the head buckets t in 1000",
            );
        }
        if (a.noise_beta_alpha, a.noise_beta_beta, a.noise_s) != (1.5, 1.0, 0.999) {
            return unsupported(
                key("noise_beta_alpha / noise_beta_beta / noise_s"),
                &(a.noise_beta_alpha, a.noise_beta_beta, a.noise_s),
                "training samples t as (0.999 − X)/0.999, X ~ Beta(1.5, 1)",
            );
        }
        if d.norm_type != "ada_norm" {
            return unsupported(
                dk("norm_type"),
                &d.norm_type,
                "only ada_norm is implemented",
            );
        }
        if let Some(p) = &d.positional_embeddings {
            return unsupported(
                dk("positional_embeddings"),
                p,
                "only null (no per-block positional embedding) is implemented",
            );
        }
        if d.norm_eps != 1e-5 {
            return unsupported(dk("norm_eps"), &d.norm_eps, "the head's norms use 1e-5");
        }
        if !d.attention_bias {
            return unsupported(dk("attention_bias"), &false, "the head's q/k/v have biases");
        }
        if d.activation_fn != "gelu-approximate" {
            return unsupported(
                dk("activation_fn"),
                &d.activation_fn,
                "the feed-forward is GELU(tanh)",
            );
        }
        if d.upcast_attention {
            return unsupported(
                dk("upcast_attention"),
                &true,
                "attention runs in the weights' precision",
            );
        }
        let state_dim = a.state_dim.filter(|&s| s > 0);
        let dit = DitConfig {
            layers: d.num_layers,
            heads,
            head_dim,
            future_tokens: a.num_target_vision_tokens,
            max_horizon: a.max_seq_len,
            state_hidden: a.hidden_size,
            decoder_hidden: a.hidden_size,
            output_dim: d.output_dim,
            interleave_self_attention: d
                .use_canonical_forward
                .or(d.interleave_self_attention)
                .unwrap_or(false),
            norm_elementwise_affine: d.norm_elementwise_affine,
            dropout: d.dropout,
            final_dropout: d.final_dropout,
            version: HEAD_VERSION,
        };
        dit.validate().map_err(|e| e.to_string())?;
        Ok(Self {
            dit,
            vlm_dim: d
                .cross_attention_dim
                .ok_or_else(|| dk("cross_attention_dim") + " is missing")?,
            action_dim: a.action_dim,
            state_dim,
            horizon: a.action_horizon,
            euler_steps: a.num_inference_timesteps,
            repeated_diffusion_steps: a.repeated_diffusion_steps,
            weights: weights.to_owned(),
        })
    }

    /// Copies the head's tensors into the variables of `vs` under `prefix` (an [`ActionHead`]
    /// built from [`Self::dit`] there). The backbone's tensors are skipped; a head tensor that
    /// finds no variable is an error naming it.
    ///
    /// [`ActionHead`]: policy::action_head::ActionHead
    pub fn load_into(&self, vs: &VarStore, prefix: &str) -> Result<()> {
        let weights = Weights::open(&self.weights)?;
        if let Some(k) = weights.keys().find(|k| k.starts_with("action_head.")) {
            return Err(bad(
                &self.weights,
                format!(
                    "`{k}`: this is an Isaac-GR00T checkpoint (its head is `action_head.*`, with \
                     per-embodiment encoders and a VL self-attention stage before the DiT), not \
                     a starVLA one; it is not supported"
                ),
            ));
        }
        let unused = weights.load_into(vs, prefix, |name| vec![format!("{PREFIX}{name}")])?;
        let unplaced: Vec<&String> = unused.iter().filter(|k| k.starts_with(PREFIX)).collect();
        if !unplaced.is_empty() {
            return Err(bad(
                &self.weights,
                format!(
                    "{} action-head tensor(s) have no place in dualcot's head: {}",
                    unplaced.len(),
                    unplaced
                        .iter()
                        .map(|k| k.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        Ok(())
    }
}

fn bad(path: &Path, message: String) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_owned(),
        message,
    }
}
