//! The run's model: the VLM it builds on (`model.vlm`, or a `model.vlm_preset` architecture with
//! the checkpoint's tokenizer), the DualCoT policy of the config on it, and the batch builder
//! that turns samples into that policy's inputs with the VLM's tokenizer and image processor.

use crate::batch::BatchBuilder;
use crate::config::TrainConfig;
use crate::teacher::TeacherInput;
use crate::{Result, TrainError};
use data::dataset::LeRobotDataset;
use data::normalize::Normalizer;
use models::processor::{ImageProcessor, ImageProcessorConfig};
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::sequence::PromptTokens;
use policy::{CotMode, DualCotPolicy, PolicyConfig};
use std::path::{Path, PathBuf};
use tch::Device;

/// The VLM checkpoint the policy is built on.
pub struct Vlm {
    pub dir: PathBuf,
    /// Its architecture: the checkpoint's `config.json`, or `model.vlm_preset`'s.
    pub config: Qwen3VlConfig,
    pub tokenizer: Tokenizer,
}

impl Vlm {
    pub fn open(cfg: &TrainConfig) -> Result<Self> {
        let dir = cfg.model.vlm.clone();
        let config = match &cfg.model.vlm_preset {
            Some(preset) => models::presets::qwen3_vl(preset)?,
            None => Qwen3VlConfig::from_file(&dir.join("config.json"))?,
        };
        let tokenizer = Tokenizer::from_file(&dir.join("tokenizer.json"))?;
        Ok(Self {
            dir,
            config,
            tokenizer,
        })
    }

    /// The checkpoint's `preprocessor_config.json`, with the patch and merge sizes of the VLM
    /// that is trained (they differ when `model.vlm_preset` replaces the checkpoint's
    /// architecture).
    pub fn preprocessor_json(&self) -> Result<Vec<u8>> {
        preprocessor_for(&self.dir.join("preprocessor_config.json"), &self.config)
    }
}

/// The policy configuration of `cfg` for a dataset's action and state widths
/// (`dims`), a teacher of features `teacher_dims` and an aux LM of width `aux_dim` (1 without).
pub fn policy_config(
    cfg: &TrainConfig,
    cot: CotMode,
    dims: (i64, Option<i64>),
    teacher_dims: (i64, i64),
    aux_dim: i64,
) -> Result<PolicyConfig> {
    let mut pc = PolicyConfig::libero(cfg.model.dit_config()?, teacher_dims, aux_dim);
    pc.cot = cot;
    pc.visual_queries = cfg.model.visual_queries;
    pc.linguistic_queries = cfg.model.linguistic_queries;
    pc.visual_cot_heads = [8, 4, 2, 1]
        .into_iter()
        .find(|h| teacher_dims.1 % h == 0)
        .unwrap_or(1);
    pc.horizon = cfg.model.horizon;
    pc.cameras = cfg.data.cameras.len() as i64;
    pc.euler_steps = cfg.model.euler_steps;
    pc.repeated_diffusion_steps = cfg.model.repeated_diffusion_steps;
    pc.freeze_vision_tower = cfg.model.freeze_vision_tower;
    cfg.model.apply_loss_weights(&mut pc);
    pc.action_dim = dims.0;
    pc.state_dim = dims.1;
    Ok(pc)
}

/// The dataset's widths of `cfg`'s action and state features.
pub fn dataset_dims(cfg: &TrainConfig, ds: &LeRobotDataset) -> Result<(i64, Option<i64>)> {
    let input = |e: data::DataError| TrainError::input(e.to_string());
    let action = ds.info.width(&ds.root, &cfg.data.action).map_err(input)? as i64;
    let state = match &cfg.data.state {
        Some(k) => Some(ds.info.width(&ds.root, k).map_err(input)? as i64),
        None => None,
    };
    Ok((action, state))
}

/// The policy of `cfg` on `vlm` for a dataset `ds` (action and state widths), a teacher of
/// features `teacher_dims` and an aux LM (its width), initialised from `optim.seed` with the
/// VLM's weights loaded (unless a preset replaces them).
pub fn build_policy(
    cfg: &TrainConfig,
    ds: &LeRobotDataset,
    vlm: &Vlm,
    cot: CotMode,
    teacher_dims: (i64, i64),
    aux: Option<&AuxDecoder>,
    device: Device,
) -> Result<DualCotPolicy> {
    let aux_dim = aux.map_or(1, |a| a.width());
    let pc = policy_config(cfg, cot, dataset_dims(cfg, ds)?, teacher_dims, aux_dim)?;
    // the initial weights are libtorch's draws from the seed, whatever else runs in the process
    let policy = {
        let _rng = policy::rng::seed_global(cfg.optim.seed as i64);
        DualCotPolicy::new(
            &vlm.config,
            PromptTokens::from_tokenizer(&vlm.tokenizer)?,
            pc,
            device,
        )?
    };
    if cfg.model.vlm_preset.is_none() {
        policy.load_vlm(&vlm.dir)?;
    }
    if let Some(aux) = aux {
        // the start token a pretrained-here LM read CoTs after (a Qwen3 checkpoint's own turn
        // start otherwise); a resumed run loads P_lin over this
        policy.start_linguistic_prefix_at(aux, vlm.tokenizer.token_id("<|im_start|>")?)?;
    }
    Ok(policy)
}

/// The batch builder of the run: images through the processor `preprocessor_json` describes,
/// instructions through the VLM's tokenizer, CoT targets through the aux LM's own tokenizer
/// (its `tokenizer.json` when it has one, the VLM's otherwise), state and actions normalised,
/// teacher features from `teacher`.
pub fn batch_builder(
    cfg: &TrainConfig,
    tokenizer: Tokenizer,
    vlm_dir: &Path,
    preprocessor_json: &[u8],
    norms: (Normalizer, Option<Normalizer>),
    teacher: TeacherInput,
    device: Device,
) -> Result<BatchBuilder> {
    let (action, state) = norms;
    let aux_tokenizer_path = match cfg.model.aux_lm.strip_prefix("pretrain:") {
        None if Path::new(&cfg.model.aux_lm)
            .join("tokenizer.json")
            .is_file() =>
        {
            Path::new(&cfg.model.aux_lm).join("tokenizer.json")
        }
        _ => vlm_dir.join("tokenizer.json"),
    };
    let aux_tokenizer = Tokenizer::from_file(&aux_tokenizer_path)?;
    Ok(BatchBuilder {
        processor: ImageProcessor::new(ImageProcessorConfig::from_json_str(
            &String::from_utf8_lossy(preprocessor_json),
        )?)?,
        cot_end: aux_tokenizer.token_id("<|im_end|>").ok(),
        tokenizer,
        aux_tokenizer,
        max_cot_tokens: cfg.data.max_cot_tokens,
        vlm_cameras: cfg.data.cameras.len(),
        transform: Default::default(),
        state,
        action,
        teacher,
        horizon: cfg.model.horizon as usize,
        device,
    })
}

pub(crate) fn preprocessor_for(path: &Path, vlm: &Qwen3VlConfig) -> Result<Vec<u8>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    let mut json: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| TrainError::input(format!("{}: {e}", path.display())))?;
    let obj = json
        .as_object_mut()
        .ok_or_else(|| TrainError::input(format!("{}: not a JSON object", path.display())))?;
    let v = &vlm.vision_config;
    obj.insert("patch_size".into(), v.patch_size.into());
    obj.insert("merge_size".into(), v.spatial_merge_size.into());
    obj.insert("temporal_patch_size".into(), v.temporal_patch_size.into());
    Ok(serde_json::to_vec_pretty(&json).unwrap_or_default())
}
