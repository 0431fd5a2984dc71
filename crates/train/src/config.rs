//! `dualcot train --config run.toml [--set key=value ...]`: the run configuration. Every field is
//! documented here; unknown keys are an error naming the key.

use crate::{Result, TrainError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelSection,
    pub data: DataSection,
    pub optim: OptimSection,
    pub output: OutputSection,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// Hugging Face Qwen3-VL checkpoint directory (its config.json, safetensors, tokenizer.json,
    /// preprocessor_config.json are used).
    pub vlm: PathBuf,
    /// Train the VLM from random init at this preset's shape (`models::presets`: tiny, demo,
    /// small, ...) instead of loading the weights in `vlm`, which still provides tokenizer.json
    /// and preprocessor_config.json. For runs where no pretrained checkpoint of a fitting size
    /// exists (the demo); omitted = load `vlm`'s weights.
    #[serde(default)]
    pub vlm_preset: Option<String>,
    /// Hugging Face Qwen3 checkpoint directory of the frozen aux LM, or `pretrain:<preset>` to
    /// pretrain that preset on the dataset's CoT first (the demo's path).
    pub aux_lm: String,
    /// none | visual | linguistic | both
    pub cot: String,
    #[serde(default = "sixteen")]
    pub visual_queries: i64,
    #[serde(default = "four")]
    pub linguistic_queries: i64,
    /// DiT preset: tiny | small | dit-b | dit-l (starVLA QwenGR00T's defaults: interleaved
    /// cross/self attention, `norm3` without affine, dropout 0.2 with final dropout).
    pub dit: String,
    /// The DiT's training dropout; omitted = the preset's (0.2).
    #[serde(default)]
    pub dit_dropout: Option<f64>,
    /// diffusers' `final_dropout` (a second dropout on the attention and feed-forward outputs);
    /// omitted = the preset's (true).
    #[serde(default)]
    pub dit_final_dropout: Option<bool>,
    /// Odd DiT blocks self-attend (true) or every block cross-attends to the VLM (false);
    /// omitted = the preset's (true).
    #[serde(default)]
    pub dit_interleave_self_attention: Option<bool>,
    /// `norm3` with weight and bias; omitted = the preset's (false).
    #[serde(default)]
    pub dit_norm_elementwise_affine: Option<bool>,
    /// Action chunk length H.
    pub horizon: i64,
    #[serde(default = "four")]
    pub euler_steps: i64,
    #[serde(default = "one")]
    pub repeated_diffusion_steps: i64,
    #[serde(default)]
    pub freeze_vision_tower: bool,
    /// Teacher of the visual CoT; omitted = none (then `cot` must not include visual).
    #[serde(default)]
    pub teacher: Option<TeacherSection>,
    /// Aux-LM pretraining steps when `aux_lm = "pretrain:..."`.
    #[serde(default = "pretrain_steps")]
    pub aux_pretrain_steps: u64,
    /// Weights of the loss terms, λ_vis·L_vis + λ_lin·L_lin + λ_act·L_act; an omitted one
    /// keeps the policy's default (the paper's 0.1, 0.1, 1.0).
    #[serde(default)]
    pub lambda_vis: Option<f64>,
    #[serde(default)]
    pub lambda_lin: Option<f64>,
    #[serde(default)]
    pub lambda_act: Option<f64>,
    /// `none` keeps every activation for backward; `layers` keeps only the input of each vision
    /// block, text decoder layer, DiT block and aux-LM layer and recomputes the layer during
    /// backward (the same gradients, about one more forward of time, a fraction of the
    /// activation memory).
    #[serde(default)]
    pub activation_checkpointing: ActivationCheckpointing,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivationCheckpointing {
    #[default]
    None,
    Layers,
}

/// The arithmetic of training (`optim.precision`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// Everything in f32.
    #[default]
    F32,
    /// Forward and backward in bf16 (weights and activations; the frozen aux LM and teacher
    /// too), loss terms in f32, f32 master weights and moments in the optimizer, gradients
    /// summed and clipped in f32. Checkpoints hold the f32 master weights.
    Bf16Mixed,
}

impl Precision {
    /// The kind the model computes in.
    pub fn compute_kind(self) -> tch::Kind {
        match self {
            Self::F32 => tch::Kind::Float,
            Self::Bf16Mixed => tch::Kind::BFloat16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16Mixed => "bf16-mixed",
        }
    }
}

impl ModelSection {
    /// The DiT preset with this section's overrides.
    pub fn dit_config(&self) -> policy::Result<policy::action_head::DitConfig> {
        let mut dit = policy::action_head::DitConfig::preset(&self.dit)?;
        if let Some(p) = self.dit_dropout {
            dit.dropout = p;
        }
        if let Some(f) = self.dit_final_dropout {
            dit.final_dropout = f;
        }
        if let Some(i) = self.dit_interleave_self_attention {
            dit.interleave_self_attention = i;
        }
        if let Some(a) = self.dit_norm_elementwise_affine {
            dit.norm_elementwise_affine = a;
        }
        dit.validate()?;
        Ok(dit)
    }

    /// Sets the loss weights this section names on the policy's config.
    pub fn apply_loss_weights(&self, pc: &mut policy::PolicyConfig) {
        for (weight, set) in [
            (&mut pc.lambda_vis, self.lambda_vis),
            (&mut pc.lambda_lin, self.lambda_lin),
            (&mut pc.lambda_act, self.lambda_act),
        ] {
            if let Some(w) = set {
                *weight = w;
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum TeacherSection {
    /// Simulator depth stored as packed 16-bit millimetres in an image feature, tiled in
    /// `patch × patch` patches.
    Depth {
        camera: String,
        patch: i64,
        /// Standardise the targets per channel over the dataset (default false).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardize: Option<bool>,
    },
    /// The geometric teacher: from a packed depth feature and the intrinsics recorded in its
    /// `info`, per `patch × patch` tile the camera-frame points and unit rays
    /// (`policy::pointmap_teacher`).
    Pointmap {
        camera: String,
        patch: i64,
        /// Add the surface normals from the pointmap's finite differences (default false).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        normals: Option<bool>,
        /// Standardise the targets per channel over the dataset (default true).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardize: Option<bool>,
    },
    /// Depth Anything 3 on an RGB camera (a VLM camera or another one): the dense features of
    /// `layer` (a block index or a list, concatenated; default the model's last output layer)
    /// of the DA3 checkpoint directory `checkpoint`, after the package's preprocessing at
    /// `process_res` (default 504) with `resize` (default `upper_bound_resize`).
    Da3 {
        checkpoint: PathBuf,
        camera: String,
        #[serde(default)]
        layer: Option<Da3Layers>,
        #[serde(default)]
        process_res: Option<u32>,
        #[serde(default)]
        resize: Option<String>,
        /// Standardise the targets per channel over the dataset (default false).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardize: Option<bool>,
    },
}

impl TeacherSection {
    /// Whether the targets are standardised per channel over the dataset (`standardize`; by
    /// default only the pointmap's are).
    pub fn standardize(&self) -> bool {
        match self {
            Self::Pointmap { standardize, .. } => standardize.unwrap_or(true),
            Self::Depth { standardize, .. } | Self::Da3 { standardize, .. } => {
                standardize.unwrap_or(false)
            }
        }
    }
}

/// `layer = 11` or `layer = [5, 11]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Da3Layers {
    One(usize),
    Many(Vec<usize>),
}

impl Da3Layers {
    pub fn to_vec(&self) -> Vec<usize> {
        match self {
            Self::One(l) => vec![*l],
            Self::Many(v) => v.clone(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// LeRobot dataset root.
    pub dataset: PathBuf,
    /// Camera features fed to the VLM, in order.
    pub cameras: Vec<String>,
    #[serde(default)]
    pub state: Option<String>,
    pub action: String,
    /// Per-frame CoT text column (frames without CoT just skip L_lin).
    #[serde(default)]
    pub cot_column: Option<String>,
    /// min_max | quantile | mean_std | identity, from the dataset's meta/stats.json.
    pub normalization: String,
    /// Action dimensions left unnormalised (e.g. the gripper, as starVLA does on LIBERO).
    #[serde(default)]
    pub action_passthrough: Vec<usize>,
    /// CoT tokens per frame kept as the L_lin target, end token included (longer CoTs are cut;
    /// the demo's run uses 224, which holds a whole CoT of the embedded benchmark).
    #[serde(default = "max_cot_tokens")]
    pub max_cot_tokens: usize,
    #[serde(default = "two")]
    pub workers: usize,
    /// MiB of decoded camera frames kept in memory between batches (least recently used leave
    /// first): a dataset whose frames fit is decoded once, in its first epoch. 0 = off.
    #[serde(default)]
    pub frame_cache_mb: usize,
    /// Compute the frozen teacher's features of every frame once, store them in a file and
    /// memory-map it for the steps after, instead of running the teacher (and decoding its
    /// camera) at every step. Sound because the teacher reads the recorded frames as they are:
    /// the image transforms change only what the VLM sees and nothing is randomly augmented. A
    /// cache made by another teacher, teacher code version, feature shape or dataset version is
    /// rebuilt, not used.
    /// Default true; no effect without `model.teacher`.
    #[serde(default = "yes")]
    pub teacher_cache: bool,
    /// Directory of the teacher cache (one `teacher-<hash>.bin` per teacher config); default
    /// `<output.dir>/teacher_cache`. Point runs on one dataset at one directory (e.g. next to
    /// the dataset) to build it once for all of them.
    #[serde(default)]
    pub teacher_cache_dir: Option<PathBuf>,
    /// Weighted sampling by task: each frame of a task named here (exactly as in the dataset's
    /// `meta/tasks`) is drawn this many times per epoch, 0 leaves the task out; other tasks'
    /// frames once. E.g. `"put the bowl on the plate" = 2` draws that task's frames twice.
    #[serde(default)]
    pub task_repeats: std::collections::BTreeMap<String, usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimSection {
    /// Learning rates of the three groups: VLM, queries + projectors, action head.
    pub lr_vlm: f64,
    pub lr_cot: f64,
    pub lr_head: f64,
    #[serde(default = "wd")]
    pub weight_decay: f64,
    #[serde(default = "beta1")]
    pub beta1: f64,
    #[serde(default = "beta2")]
    pub beta2: f64,
    /// Training steps; with `minutes`, the most the run may take.
    pub steps: u64,
    /// Wall-clock budget of the whole `train` command in minutes (aux-LM pretraining, caches
    /// and steps). The run times its steps until the warm-up ends (at least 30 steps; the
    /// warm-up's learning rate does not depend on the total), sets the total to what fits (at
    /// most `steps`) and plans again every 250 steps from the last ones' pace, so the cosine
    /// decay ends at the floor when the time is up. The total is saved with every checkpoint
    /// and `--resume` keeps it; runs on machines of different speed train different step
    /// counts (`total_steps` in metrics.jsonl). Off when absent: exactly `steps`.
    #[serde(default)]
    pub minutes: Option<f64>,
    #[serde(default)]
    pub warmup_steps: u64,
    /// Final learning rate as a fraction of the peak (cosine decay).
    #[serde(default = "floor")]
    pub lr_floor: f64,
    pub batch_size: usize,
    #[serde(default = "one_usize")]
    pub grad_accumulation: usize,
    /// CPU data parallelism: each batch is split into this many equal micro-batches, computed
    /// at once by as many copies of the policy on as many threads (one libtorch thread each)
    /// and their gradients added, i.e. gradient accumulation run concurrently
    /// (`crates/train/src/replicas.rs`). Set it to the number of cores; it must divide
    /// `batch_size`. 1 (the default) trains one copy with libtorch's own threads. On a GPU the
    /// micro-batches run one after another (gradient accumulation within the batch).
    #[serde(default = "one_usize")]
    pub data_parallel: usize,
    #[serde(default)]
    pub max_grad_norm: Option<f64>,
    #[serde(default)]
    pub seed: u64,
    /// Abort after this many skipped (NaN/Inf) steps.
    #[serde(default = "nan_abort")]
    pub max_nan_steps: u64,
    /// Keep an exponential moving average of the trainable weights with this decay (e.g.
    /// 0.995 ≈ the last 200 steps) and act with it: checkpoints then hold the average in
    /// `policy.safetensors` and the raw weights in `train_weights.safetensors`. Off when absent.
    #[serde(default)]
    pub ema_decay: Option<f64>,
    /// `f32` (default) or `bf16-mixed` (see [`Precision`]).
    #[serde(default)]
    pub precision: Precision,
    /// Optimizer sharding over the ranks of a `torchrun`/`srun` job (`crates/train/src/ranks.rs`):
    /// 0 (default) keeps the whole optimizer on every rank, as DDP does; 1 (ZeRO-1) gives each
    /// rank the f32 master weights, AdamW moments and EMA of its share of the parameters only,
    /// reduces each gradient to its owner and broadcasts the updated weights from it. No
    /// effect in a single process.
    #[serde(default)]
    pub zero: u8,
    /// Seconds a rank waits for the others (a collective, or rank 0 preparing the teacher cache
    /// and aux LM before the first step) before it fails naming the ranks that stopped
    /// responding. PyTorch's default is 1800.
    #[serde(default = "dist_timeout")]
    pub dist_timeout_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSection {
    pub dir: PathBuf,
    #[serde(default = "hundred")]
    pub checkpoint_every: u64,
    #[serde(default = "three")]
    pub keep: usize,
    #[serde(default = "ten")]
    pub log_every: u64,
}

fn yes() -> bool {
    true
}
fn sixteen() -> i64 {
    16
}
fn four() -> i64 {
    4
}
fn one() -> i64 {
    1
}
fn one_usize() -> usize {
    1
}
fn two() -> usize {
    2
}
fn three() -> usize {
    3
}
fn ten() -> u64 {
    10
}
fn hundred() -> u64 {
    100
}
fn pretrain_steps() -> u64 {
    300
}
fn max_cot_tokens() -> usize {
    96
}
fn wd() -> f64 {
    0.01
}
fn beta1() -> f64 {
    0.9
}
fn beta2() -> f64 {
    0.95
}
fn floor() -> f64 {
    0.1
}
fn dist_timeout() -> f64 {
    1800.0
}
fn nan_abort() -> u64 {
    10
}

impl TrainConfig {
    /// Reads `path`, applies `key=value` overrides (dotted keys, TOML values; a bare word is a
    /// string), and checks the result.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        Self::parse(&text, overrides)
            .map_err(|e| TrainError::Input(format!("{}: {e}", path.display())))
    }

    pub fn parse(text: &str, overrides: &[String]) -> std::result::Result<Self, String> {
        let mut value: toml::Value = toml::from_str(text).map_err(|e| e.to_string())?;
        for item in overrides {
            let (key, raw) = item
                .split_once('=')
                .ok_or_else(|| format!("override `{item}` is not key=value"))?;
            let parsed: toml::Value = toml::from_str(&format!("v = {raw}"))
                .ok()
                .and_then(|t: toml::Table| t.get("v").cloned())
                .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
            set_path(&mut value, key, parsed)?;
        }
        let cfg: TrainConfig = value
            .try_into()
            .map_err(|e: toml::de::Error| e.to_string())?;
        cfg.check()?;
        Ok(cfg)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let o = &self.optim;
        if o.steps == 0 || o.batch_size == 0 || o.grad_accumulation == 0 {
            return Err(
                "optim.steps, optim.batch_size and optim.grad_accumulation must be positive".into(),
            );
        }
        if o.data_parallel == 0 || !o.batch_size.is_multiple_of(o.data_parallel) {
            return Err(format!(
                "optim.data_parallel must be positive and divide optim.batch_size ({}), got {}",
                o.batch_size, o.data_parallel
            ));
        }
        if o.precision == Precision::Bf16Mixed && o.data_parallel > 1 {
            return Err(format!(
                "optim.precision = \"bf16-mixed\" sums gradients in f32 on one copy of the model; \
                 optim.data_parallel = {} adds the CPU replicas' gradients in the model's bf16: set \
                 optim.data_parallel = 1 (use optim.grad_accumulation for larger batches)",
                o.data_parallel
            ));
        }
        if o.zero > 1 {
            return Err(format!(
                "optim.zero = {}: 0 (no sharding) and 1 (optimizer state sharded) are implemented",
                o.zero
            ));
        }
        if !(o.dist_timeout_s.is_finite() && o.dist_timeout_s > 0.0) {
            return Err(format!(
                "optim.dist_timeout_s must be a positive number of seconds, got {}",
                o.dist_timeout_s
            ));
        }
        if let Some(m) = o.minutes.filter(|m| !(m.is_finite() && *m > 0.0)) {
            return Err(format!(
                "optim.minutes must be a positive number of minutes, got {m}"
            ));
        }
        if let Some(d) = o.ema_decay.filter(|d| !(*d > 0.0 && *d < 1.0)) {
            return Err(format!("optim.ema_decay must be in (0, 1), got {d}"));
        }
        if self.data.cameras.is_empty() {
            return Err("data.cameras: at least one camera".into());
        }
        if (self.model.cot == "visual" || self.model.cot == "both") && self.model.teacher.is_none()
        {
            return Err("model.teacher: the visual CoT needs a teacher".into());
        }
        let m = &self.model;
        for (name, w) in [
            ("lambda_vis", m.lambda_vis),
            ("lambda_lin", m.lambda_lin),
            ("lambda_act", m.lambda_act),
        ] {
            let Some(w) = w else { continue };
            if !(w.is_finite() && w >= 0.0) {
                return Err(format!(
                    "model.{name} must be a finite weight >= 0, got {w}"
                ));
            }
        }
        if self.output.checkpoint_every == 0 || self.output.log_every == 0 {
            return Err("output.checkpoint_every and output.log_every must be positive".into());
        }
        Ok(())
    }
}

fn set_path(
    value: &mut toml::Value,
    key: &str,
    new: toml::Value,
) -> std::result::Result<(), String> {
    let mut cur = value;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let table = cur
            .as_table_mut()
            .ok_or_else(|| format!("override `{key}`: `{part}` is not inside a table"))?;
        if i + 1 == parts.len() {
            table.insert((*part).to_owned(), new);
            return Ok(());
        }
        cur = table
            .entry((*part).to_owned())
            .or_insert_with(|| toml::Value::Table(Default::default()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::TrainConfig;

    const TINY: &str = include_str!("../../../configs/sim_tiny.toml");

    fn paper_policy() -> policy::PolicyConfig {
        let dit = policy::action_head::DitConfig::preset("small").unwrap();
        policy::PolicyConfig::libero(dit, (64, 256), 64)
    }

    fn with(sets: &[&str]) -> Result<TrainConfig, String> {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        TrainConfig::parse(TINY, &sets)
    }

    #[test]
    fn loss_weights_default_to_the_papers_and_can_be_set() {
        let weights = |sets: &[&str]| {
            let mut pc = paper_policy();
            with(sets).unwrap().model.apply_loss_weights(&mut pc);
            (pc.lambda_vis, pc.lambda_lin, pc.lambda_act)
        };
        assert_eq!(weights(&[]), (0.1, 0.1, 1.0));
        assert_eq!(
            weights(&["model.lambda_lin=1.5", "model.lambda_act=2"]),
            (0.1, 1.5, 2.0)
        );
    }

    #[test]
    fn bad_loss_weights_and_unknown_keys_are_named() {
        let err = with(&["model.lambda_vis=-0.5"]).unwrap_err();
        assert!(err.contains("model.lambda_vis"), "{err}");
        let err = with(&["model.lambda_foo=1"]).unwrap_err();
        assert!(err.contains("lambda_foo"), "{err}");
    }

    #[test]
    fn data_parallel_must_divide_the_batch() {
        assert_eq!(with(&[]).unwrap().optim.data_parallel, 1, "off by default");
        let ok = with(&["optim.batch_size=16", "optim.data_parallel=4"]).unwrap();
        assert_eq!(ok.optim.data_parallel, 4);
        for bad in ["optim.data_parallel=3", "optim.data_parallel=0"] {
            let err = with(&["optim.batch_size=16", bad]).unwrap_err();
            assert!(
                err.contains("optim.data_parallel") && err.contains("optim.batch_size (16)"),
                "{err}"
            );
        }
    }

    #[test]
    fn task_repeats_read_from_a_table_or_an_override() {
        assert!(with(&[]).unwrap().data.task_repeats.is_empty());
        let text = format!("{TINY}\n[data.task_repeats]\n\"open the drawer\" = 3\n");
        let cfg =
            TrainConfig::parse(&text, &["data.task_repeats.pick up the cup=0".into()]).unwrap();
        let got: Vec<(&str, usize)> = cfg
            .data
            .task_repeats
            .iter()
            .map(|(t, k)| (t.as_str(), *k))
            .collect();
        assert_eq!(got, [("open the drawer", 3), ("pick up the cup", 0)]);
        let err = with(&["data.task_repeats.open the drawer=-1"]).unwrap_err();
        assert!(err.contains("task_repeats"), "{err}");
    }
}
