//! The run's aux LM, the frozen decoder the linguistic stream is trained against: none when
//! the linguistic stream is off; `model.aux_lm = "pretrain:PRESET"` pretrains one here on the
//! dataset's CoT texts (once: it is saved under `<out>/aux_lm` and loaded from there after);
//! any other value is a Qwen3 checkpoint directory to load.

use crate::aux_pretrain::{pretrain_aux_lm, save_aux_lm, PretrainConfig};
use crate::config::TrainConfig;
use crate::{Result, TrainError};
use data::cot::CotReader;
use data::dataset::LeRobotDataset;
use models::prompt::Tokenizer;
use policy::linguistic_cot::AuxDecoder;
use policy::CotMode;
use std::path::Path;
use tch::{Device, Kind};

/// The aux LM of `cfg` for a policy of CoT mode `cot`; `tokenizer` is the VLM's (in `vlm_dir`),
/// which a pretrained-here LM shares. Only `main` (rank 0, or a process alone) pretrains one;
/// the other ranks load the one it saved.
pub fn aux_lm(
    cfg: &TrainConfig,
    ds: &LeRobotDataset,
    tokenizer: &Tokenizer,
    vlm_dir: &Path,
    cot: CotMode,
    device: Device,
    main: bool,
) -> Result<Option<AuxDecoder>> {
    let out = &cfg.output.dir;
    if !cot.linguistic() {
        return Ok(None);
    }
    let Some(preset) = cfg.model.aux_lm.strip_prefix("pretrain:") else {
        return Ok(Some(AuxDecoder::from_pretrained(
            Path::new(&cfg.model.aux_lm),
            device,
            Kind::Float,
        )?));
    };
    let aux_dir = out.join("aux_lm");
    if aux_dir.join("model.safetensors").is_file() {
        return Ok(Some(AuxDecoder::from_pretrained(
            &aux_dir,
            device,
            Kind::Float,
        )?));
    }
    if !main {
        return Err(TrainError::input(format!(
            "{} has no aux LM, which rank 0 pretrains before the other ranks start; every rank \
             must see the same output.dir",
            aux_dir.display()
        )));
    }
    let reader_cot = CotReader::new(super::dataset::cot_source(cfg))
        .map_err(|e| TrainError::input(e.to_string()))?;
    let mut texts: Vec<String> = (0..ds.len())
        .filter_map(|i| reader_cot.cot(ds, i).ok().flatten())
        .collect();
    texts.sort();
    texts.dedup();
    let lm_cfg = models::presets::qwen3_lm(preset)?;
    let pc = PretrainConfig {
        steps: cfg.model.aux_pretrain_steps,
        batch_size: 16,
        lr: 3e-3,
        max_tokens: cfg.data.max_cot_tokens,
        prefix_len: usize::try_from(cfg.model.linguistic_queries).unwrap_or(1),
        seed: cfg.optim.seed,
    };
    let (aux, losses) = pretrain_aux_lm(
        &lm_cfg,
        tokenizer,
        &texts,
        (
            tokenizer.token_id("<|im_start|>")?,
            tokenizer.token_id("<|im_end|>")?,
        ),
        &pc,
        device,
    )?;
    println!(
        "aux LM ({preset}) pretrained on {} CoT texts: CE {:.3} -> {:.3} in {} steps",
        texts.len(),
        losses.first().copied().unwrap_or(f64::NAN),
        losses.last().copied().unwrap_or(f64::NAN),
        losses.len()
    );
    save_aux_lm(&aux, &lm_cfg, &vlm_dir.join("tokenizer.json"), &aux_dir)?;
    Ok(Some(aux))
}
