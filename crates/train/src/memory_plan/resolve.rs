//! The plan's inputs from a run config: the VLM's config (checkpoint or preset), the aux LM's,
//! the teacher's size and feature shape, and the sequence lengths one sample gives — read from
//! the dataset when it is there (camera frame sizes, action/state widths, the longest task
//! instruction), assumed (and said so) when it is not, so a recipe plans before its data and
//! weights are downloaded.

use super::activations::Tokens;
use super::input::PlanInput;
use crate::config::{ActivationCheckpointing, TeacherSection, TrainConfig};
use crate::{Result, TrainError};
use data::dataset::LeRobotDataset;
use models::da3::Da3Config;
use models::processor::{ImageProcessor, ImageProcessorConfig};
use models::qwen3_vl::Qwen3VlConfig;
use std::path::Path;

/// Camera frames when the dataset cannot be read: `(height, width)`.
#[derive(Debug, Clone, Copy)]
pub struct FrameSource {
    pub assumed: (usize, usize),
}

/// Tokens of Qwen's chat template around a sample (`<|im_start|>user\n` … `<|im_end|>\n
/// <|im_start|>assistant\n`).
const TEMPLATE_TOKENS: i64 = 8;
/// Instruction length assumed without a dataset (LIBERO's longest are ~20 tokens).
const ASSUMED_INSTRUCTION_TOKENS: i64 = 24;
/// LIBERO's action and state widths, assumed without a dataset.
const ASSUMED_DIMS: (i64, Option<i64>) = (7, Some(8));

/// The plan's inputs for one of `world_size` ranks (devices), each taking its share of
/// `optim.batch_size`.
pub fn resolve(
    cfg: &TrainConfig,
    frames: FrameSource,
    memory: Option<u64>,
    world_size: usize,
) -> Result<PlanInput> {
    let mut notes = Vec::new();
    let o = &cfg.optim;
    let split = world_size.max(1) * o.data_parallel.max(1);
    if !o.batch_size.is_multiple_of(split) {
        return Err(TrainError::input(format!(
            "optim.batch_size = {} does not split over {world_size} rank(s) × \
             optim.data_parallel = {}",
            o.batch_size, o.data_parallel
        )));
    }
    let vlm = match &cfg.model.vlm_preset {
        Some(p) => models::presets::qwen3_vl(p)?,
        None => Qwen3VlConfig::from_file(&cfg.model.vlm.join("config.json"))?,
    };
    let cot: policy::CotMode = cfg.model.cot.parse()?;
    let aux = if cot.linguistic() {
        Some(match cfg.model.aux_lm.strip_prefix("pretrain:") {
            Some(preset) => models::presets::qwen3_lm(preset)?,
            None => models::qwen3::Qwen3Lm::read_config(Path::new(&cfg.model.aux_lm))?,
        })
    } else {
        None
    };
    let ds = LeRobotDataset::open(&cfg.data.dataset).ok();
    let (dims, instruction, frame_sizes) = match &ds {
        Some(ds) => {
            let dims = crate::run::model::dataset_dims(cfg, ds)?;
            let tok =
                models::prompt::Tokenizer::from_file(&cfg.model.vlm.join("tokenizer.json")).ok();
            let longest = ds
                .tasks
                .values()
                .map(|t| {
                    tok.as_ref()
                        .and_then(|k| k.encode(t).ok())
                        .map_or(t.len() as i64 / 4, |ids| ids.len() as i64)
                })
                .max()
                .unwrap_or(ASSUMED_INSTRUCTION_TOKENS);
            let mut sizes = Vec::new();
            for cam in &cfg.data.cameras {
                let f = ds
                    .info
                    .feature(&ds.root, cam)
                    .map_err(|e| TrainError::input(e.to_string()))?;
                match f.shape[..] {
                    [h, w, ..] => sizes.push((h as usize, w as usize)),
                    _ => {
                        return Err(TrainError::input(format!(
                            "camera `{cam}` has shape {:?}",
                            f.shape
                        )))
                    }
                }
            }
            (dims, longest, sizes)
        }
        None => {
            notes.push(format!(
                "no dataset at {}: assumed {}×{} frames, action width {}, state width {}, \
                 instructions of {ASSUMED_INSTRUCTION_TOKENS} tokens (LIBERO)",
                cfg.data.dataset.display(),
                frames.assumed.1,
                frames.assumed.0,
                ASSUMED_DIMS.0,
                ASSUMED_DIMS.1.unwrap_or(0)
            ));
            (
                ASSUMED_DIMS,
                ASSUMED_INSTRUCTION_TOKENS,
                vec![frames.assumed; cfg.data.cameras.len()],
            )
        }
    };
    let processor = processor(cfg, &vlm)?;
    let mut vision = 0;
    let mut merged = 0;
    for &(h, w) in &frame_sizes {
        let grid = processor.grid_thw(h, w)?;
        vision += grid[0] * grid[1] * grid[2];
        merged += processor.num_merged_tokens(grid) + 2;
    }
    let (teacher_params, teacher_dims, live) = teacher(cfg, &frame_sizes, &mut notes)?;
    let aux_dim = aux.as_ref().map_or(1, |a| a.hidden_size);
    let pc = crate::run::model::policy_config(cfg, cot, dims, teacher_dims, aux_dim)?;
    let (m, n) = pc.query_counts();
    let dit = &pc.dit;
    let tokens = Tokens {
        vision,
        text: TEMPLATE_TOKENS + merged + instruction + (m + n) as i64,
        aux: if cot.linguistic() {
            n as i64 + cfg.data.max_cot_tokens as i64
        } else {
            0
        },
        dit: pc.horizon + dit.future_tokens + i64::from(pc.state_dim.is_some()),
        dit_repeats: pc.repeated_diffusion_steps,
    };
    notes.push(format!(
        "one sample: {} vision tokens, {} text tokens, {} aux-LM tokens (CoT up to \
         data.max_cot_tokens), {} DiT tokens × {} noise draws",
        tokens.vision, tokens.text, tokens.aux, tokens.dit, tokens.dit_repeats
    ));
    let cache = cfg.data.teacher_cache && cfg.model.teacher.is_some();
    let frames_total = ds.as_ref().map(|d| d.len() as u64);
    Ok(PlanInput {
        vlm,
        policy: pc,
        aux,
        teacher_params: if live && !cache { teacher_params } else { 0 },
        teacher_cache_bytes: match (cache, frames_total) {
            (true, Some(f)) => Some(f * (teacher_dims.0 * teacher_dims.1 * 4) as u64),
            _ => None,
        },
        tokens,
        precision: cfg.optim.precision,
        checkpointing: cfg.model.activation_checkpointing == ActivationCheckpointing::Layers,
        micro_batch: (cfg.optim.batch_size / split) as i64,
        world_size: world_size.max(1) as i64,
        zero: cfg.optim.zero == 1 && world_size > 1,
        grad_accumulation: cfg.optim.grad_accumulation as i64,
        memory,
        notes,
    })
}

/// The VLM's image processor: the checkpoint's preprocessor config with the trained VLM's
/// patch and merge sizes, or the Qwen3-VL defaults for them without a checkpoint.
fn processor(cfg: &TrainConfig, vlm: &Qwen3VlConfig) -> Result<ImageProcessor> {
    let path = cfg.model.vlm.join("preprocessor_config.json");
    let json = if path.is_file() {
        crate::run::model::preprocessor_for(&path, vlm)?
    } else {
        serde_json::to_vec(&serde_json::json!({
            "patch_size": vlm.vision_config.patch_size,
            "merge_size": vlm.vision_config.spatial_merge_size,
            "temporal_patch_size": vlm.vision_config.temporal_patch_size,
            "size": {"shortest_edge": 65536, "longest_edge": 16777216},
            "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
        }))
        .map_err(|e| TrainError::input(e.to_string()))?
    };
    Ok(ImageProcessor::new(ImageProcessorConfig::from_json_str(
        &String::from_utf8_lossy(&json),
    )?)?)
}

/// (parameters, feature shape (P, d_t), whether its weights stay resident) of the teacher.
fn teacher(
    cfg: &TrainConfig,
    frames: &[(usize, usize)],
    notes: &mut Vec<String>,
) -> Result<(i64, (i64, i64), bool)> {
    match &cfg.model.teacher {
        None => Ok((0, (1, 1), false)),
        Some(TeacherSection::Depth { camera, patch, .. }) => {
            let (h, w) = frames.first().copied().unwrap_or((64, 64));
            let _ = camera;
            Ok((0, ((h as i64 / patch) * (w as i64 / patch), 1), false))
        }
        Some(TeacherSection::Pointmap { patch, normals, .. }) => {
            let (h, w) = frames.first().copied().unwrap_or((64, 64));
            let channels =
                policy::pointmap_teacher::PointmapTeacher::channels(normals.unwrap_or(false));
            let patches = (h as i64 / patch) * (w as i64 / patch);
            Ok((0, (patches, channels * patch * patch), false))
        }
        Some(TeacherSection::Da3 {
            checkpoint,
            layer,
            process_res,
            ..
        }) => {
            let c = Da3Config::from_checkpoint_dir(checkpoint)?;
            let layers = layer.as_ref().map_or(1, |l| l.to_vec().len()) as i64;
            let res = process_res.unwrap_or(504) as i64;
            let (h, w) = frames.first().copied().unwrap_or((224, 224));
            // upper-bound resize: the long side to `res`, both to whole patches
            let long = h.max(w) as f64;
            let side =
                |x: usize| ((x as f64 * res as f64 / long) / c.patch_size as f64).round() as i64;
            let patches = side(h) * side(w);
            let weights = checkpoint.join("model.safetensors");
            let params = match models::checkpoint::Weights::open(checkpoint) {
                Ok(w) if weights.is_file() => w.numel_total() as i64,
                _ => {
                    notes.push(format!(
                        "no DA3 weights in {}: teacher parameters estimated from its config",
                        checkpoint.display()
                    ));
                    let d = c.embed_dim;
                    c.depth as i64 * (4 * d * d + 3 * d * c.ffn_hidden() + 12 * d)
                        + 3 * c.patch_size * c.patch_size * d
                        + c.pos_grid() * c.pos_grid() * d
                }
            };
            Ok((params, (patches, c.feature_dim() * layers), true))
        }
    }
}
