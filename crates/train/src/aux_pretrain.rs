//! The auxiliary-LM pretraining stage (runs without a pretrained decoder, e.g. the demo): the
//! tiny Qwen3 LM learns the dataset's CoT corpus as a language model, then is frozen — the role
//! a pretrained Qwen3-0.6B plays in the paper. With a real Qwen3-0.6B checkpoint this is skipped.

use crate::optim::{AdamW, AdamWConfig};
use crate::schedule::Schedule;
use crate::{Result, TrainError};
use models::checkpoint::{save_safetensors, write_atomic};
use models::prompt::Tokenizer;
use models::qwen3::{Qwen3Lm, TextConfig};
use policy::linguistic_cot::AuxDecoder;
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Reduction, Tensor};

#[derive(Debug, Clone)]
pub struct PretrainConfig {
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    /// CoT tokens per text, end token included (the policy's `max_cot_tokens`).
    pub max_tokens: usize,
    /// Start tokens before each text: the policy's N linguistic queries, so positions match.
    pub prefix_len: usize,
    pub seed: u64,
}

/// Trains a fresh LM of shape `cfg` on `texts`, each as `start × prefix_len, text, end`,
/// returns it frozen, with the per-step losses. The start tokens are never targets: they stand
/// where the policy's N prefix vectors P_lin(H_lin) will stand, at the same positions (and a
/// fresh policy's P_lin writes them, see
/// [`policy::linguistic_cot::LinguisticCotHead::start_at`]), so the CoT's first
/// token (`<think>`) is learnt as a target like every other and a fresh policy's L_lin starts
/// at this LM's CE.
pub fn pretrain_aux_lm(
    cfg: &TextConfig,
    tokenizer: &Tokenizer,
    texts: &[String],
    (start, end): (i64, i64),
    pc: &PretrainConfig,
    device: Device,
) -> Result<(AuxDecoder, Vec<f64>)> {
    if texts.is_empty() {
        return Err(TrainError::Input(
            "no CoT text to pretrain the aux LM on".into(),
        ));
    }
    let starts = pc.prefix_len.max(1);
    let encode = |t: &String| {
        // the policy's targets: at most `max_tokens − 1` CoT tokens, then `end`
        let mut ids = vec![start; starts];
        ids.extend(tokenizer.encode(t)?);
        ids.truncate(starts + pc.max_tokens.saturating_sub(1));
        ids.push(end);
        Ok(ids)
    };
    // tens of thousands of texts: tokenised on every core, in order
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_thread = texts.len().div_ceil(cores.max(1)).max(1);
    let corpus: Vec<Vec<i64>> = std::thread::scope(|scope| {
        let parts: Vec<_> = texts
            .chunks(per_thread)
            .map(|part| {
                scope.spawn(move || {
                    part.iter()
                        .map(encode)
                        .collect::<std::result::Result<Vec<_>, models::ModelError>>()
                })
            })
            .collect();
        let mut corpus = Vec::with_capacity(texts.len());
        for part in parts {
            let part = part
                .join()
                .map_err(|_| TrainError::Input("a tokenizer thread panicked".into()))??;
            corpus.extend(part);
        }
        Ok::<_, TrainError>(corpus)
    })?;
    // the initial weights and the shuffle are libtorch's draws from the seed, whatever else runs
    // in the process (tokenising draws nothing, so it runs before the lock is taken)
    let (vs, lm, order) = {
        let _rng = policy::rng::seed_global(pc.seed as i64);
        let vs = VarStore::new(device);
        let lm = Qwen3Lm::new(vs.root(), cfg)?;
        // a seeded shuffle: callers pass sorted, deduplicated texts, and batches taken in that
        // order would show the LM one task's CoTs at a time (and, in a short stage, only the
        // first few)
        let order = Vec::<i64>::try_from(Tensor::f_randperm(
            corpus.len() as i64,
            (tch::Kind::Int64, Device::Cpu),
        )?)?;
        (vs, lm, order)
    };
    let params: Vec<(String, Tensor, usize)> =
        vs.variables().into_iter().map(|(n, t)| (n, t, 0)).collect();
    let mut opt = AdamW::new(params, AdamWConfig::uniform(pc.lr, 1))?;
    let schedule = Schedule {
        warmup_steps: pc.steps / 20,
        total_steps: pc.steps,
        floor: 0.1,
    };
    let mut losses = Vec::with_capacity(pc.steps as usize);
    let mut cursor = 0usize;
    for step in 0..pc.steps {
        let rows: Vec<&Vec<i64>> = (0..pc.batch_size)
            .map(|k| &corpus[order[(cursor + k) % corpus.len()] as usize])
            .collect();
        cursor = (cursor + pc.batch_size) % corpus.len();
        let t = rows.iter().map(|r| r.len()).max().unwrap_or(1) as i64;
        let b = rows.len() as i64;
        let mut ids = vec![0i64; (b * t) as usize];
        let mut labels = vec![-100i64; (b * t) as usize];
        let mut mask = vec![0i64; (b * t) as usize];
        for (r, row) in rows.iter().enumerate() {
            let base = r * t as usize;
            ids[base..base + row.len()].copy_from_slice(row);
            labels[base..base + row.len()].copy_from_slice(row);
            // the starts after the first are not targets either
            labels[base..base + starts.min(row.len())].fill(-100);
            mask[base..base + row.len()].iter_mut().for_each(|m| *m = 1);
        }
        let shape = [b, t];
        let ids = Tensor::f_from_slice(&ids)?
            .f_view(shape)?
            .f_to_device(device)?;
        let labels = Tensor::f_from_slice(&labels)?
            .f_view(shape)?
            .f_to_device(device)?;
        let mask = Tensor::f_from_slice(&mask)?
            .f_view(shape)?
            .f_to_device(device)?;
        opt.zero_grad();
        let hidden = lm.forward_embeds(&lm.embed(&ids)?, Some(&mask), None)?;
        let logits = lm.logits(&hidden.f_narrow(1, 0, t - 1)?)?;
        let v = logits.size()[2];
        let loss = logits.f_reshape([-1, v])?.f_cross_entropy_loss::<Tensor>(
            &labels.f_narrow(1, 1, t - 1)?.f_reshape([-1])?,
            None,
            Reduction::Mean,
            -100,
            0.0,
        )?;
        losses.push(loss.double_value(&[]));
        loss.backward();
        opt.clip_grad_norm(Some(1.0))?;
        opt.step(schedule.factor(step))?;
    }
    Ok((AuxDecoder::frozen(vs, lm), losses))
}

/// Saves a pretrained aux LM as a Hugging Face checkpoint directory (config.json +
/// model.safetensors + tokenizer.json), loadable by [`AuxDecoder::from_pretrained`].
pub fn save_aux_lm(
    aux: &AuxDecoder,
    cfg: &TextConfig,
    tokenizer_json: &Path,
    dir: &Path,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
    let mut vars: Vec<(String, Tensor)> = aux.vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let named: Vec<(&str, &Tensor)> = vars.iter().map(|(k, t)| (k.as_str(), t)).collect();
    save_safetensors(&dir.join("model.safetensors"), &named, None)?;
    let config = serde_json::json!({
        "architectures": ["Qwen3ForCausalLM"], "model_type": "qwen3",
        "vocab_size": cfg.vocab_size, "hidden_size": cfg.hidden_size, "intermediate_size": cfg.intermediate_size,
        "num_hidden_layers": cfg.num_hidden_layers, "num_attention_heads": cfg.num_attention_heads,
        "num_key_value_heads": cfg.kv_heads(), "head_dim": cfg.head_dim(), "hidden_act": cfg.hidden_act,
        "rms_norm_eps": cfg.rms_norm_eps, "rope_theta": cfg.rope.theta,
        "tie_word_embeddings": cfg.tie_word_embeddings.unwrap_or(false),
        "max_position_embeddings": cfg.max_position_embeddings, "torch_dtype": "float32",
    });
    let text =
        serde_json::to_string_pretty(&config).map_err(|e| TrainError::Input(e.to_string()))?;
    write_atomic(&dir.join("config.json"), text.as_bytes())?;
    std::fs::copy(tokenizer_json, dir.join("tokenizer.json"))
        .map_err(|e| TrainError::io(tokenizer_json, e))?;
    Ok(())
}
