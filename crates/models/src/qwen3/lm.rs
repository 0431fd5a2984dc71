//! The Qwen3 causal LM (`Qwen3ForCausalLM`): the decoder stack under `model.`, plus the LM head
//! (tied to the token embedding unless the checkpoint has `lm_head.weight`). In DualCoT it is the
//! frozen auxiliary decoder: it reads prefix vectors + embedded CoT tokens.

use super::cache::KvCache;
use super::config::TextConfig;
use super::text::{LmHead, TextModel};
use crate::checkpoint::{read_text, Weights};
use crate::{ModelError, Result};
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

#[derive(Debug)]
pub struct Qwen3Lm {
    pub model: TextModel,
    lm_head: LmHead,
}

impl Qwen3Lm {
    /// Builds the modules under `p` (keys `p.model.*`, `p.lm_head.weight`).
    pub fn new(p: tch::nn::Path, cfg: &TextConfig) -> Result<Self> {
        let model = TextModel::new(&p / "model", cfg)?;
        let lm_head = LmHead::new(
            &p / "lm_head",
            cfg,
            cfg.tie_word_embeddings.unwrap_or(false),
        )?;
        Ok(Self { model, lm_head })
    }

    /// Reads `config.json` of a Qwen3 checkpoint directory.
    pub fn read_config(dir: &Path) -> Result<TextConfig> {
        let path = dir.join("config.json");
        TextConfig::qwen3_from_json(&read_text(&path)?, &path)
    }

    /// Loads a Hugging Face Qwen3 checkpoint directory into a fresh VarStore on `device`, with
    /// parameters in `kind`.
    pub fn from_pretrained(dir: &Path, device: Device, kind: Kind) -> Result<(VarStore, Self)> {
        let cfg = Self::read_config(dir)?;
        let mut vs = VarStore::new(device);
        vs.set_kind(kind);
        let lm = {
            let _zeros = crate::nn::skip_init();
            Self::new(vs.root(), &cfg)?
        };
        Weights::open(dir)?.load_into(&vs, "", |_| vec![])?;
        Ok((vs, lm))
    }

    pub fn config(&self) -> &TextConfig {
        &self.model.config
    }

    /// Token embeddings `[B, T, d]` of `ids` `[B, T]`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.model.embed_tokens.forward(ids)
    }

    /// Final hidden states `[B, L, d]` for input embeddings, positions `past..past+L` (the
    /// reference's default when no position ids are given).
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        attention_mask: Option<&Tensor>,
        cache: Option<&mut KvCache>,
    ) -> Result<Tensor> {
        let s = embeds.size();
        if s.len() != 3 {
            return Err(ModelError::input(format!(
                "input embeddings must be [B, L, d], got {s:?}"
            )));
        }
        let past = cache.as_ref().map_or(0, |c| c.seq_len());
        let positions = Tensor::f_arange_start(past, past + s[1], (Kind::Int64, embeds.device()))?
            .f_unsqueeze(0)?
            .f_expand([s[0], s[1]], false)?;
        self.model
            .forward(embeds, &positions, attention_mask, cache, None)
    }

    /// Vocabulary logits `[.., vocab]` of hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.logits(hidden, &self.model.embed_tokens)
    }

    /// Greedy decoding of `max_new` tokens after the prompt `embeds` `[1, L, d]` with a KV cache;
    /// stops early at `eos`. Returns the new token ids.
    pub fn generate_greedy(
        &self,
        embeds: &Tensor,
        max_new: usize,
        eos: Option<i64>,
    ) -> Result<Vec<i64>> {
        let _guard = tch::no_grad_guard();
        if embeds.size().first() != Some(&1) {
            return Err(ModelError::input(
                "greedy generation takes one sequence (batch 1)",
            ));
        }
        let mut cache = KvCache::new(self.model.num_layers());
        let mut out = Vec::with_capacity(max_new);
        let mut input = embeds.shallow_clone();
        for _ in 0..max_new {
            let hidden = self.forward_embeds(&input, None, Some(&mut cache))?;
            let last = hidden.f_narrow(1, hidden.size()[1] - 1, 1)?;
            let next = self.logits(&last)?.f_argmax(-1, false)?; // [1, 1]
            let id = next.int64_value(&[0, 0]);
            out.push(id);
            if Some(id) == eos {
                break;
            }
            input = self.embed(&next)?;
        }
        Ok(out)
    }
}
