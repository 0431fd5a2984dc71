//! Qwen3-VL (`Qwen3VLForConditionalGeneration`): vision tower under `model.visual`, Qwen3 text
//! model under `model.language_model`, LM head `lm_head` (tied in the 2B/4B checkpoints).
//!
//! The API is built for DualCoT: [`Qwen3Vl::forward_embeds`] takes input embeddings (so learnable
//! query vectors can be spliced anywhere) and returns the final hidden states of every position.

mod config;
mod rope_index;
mod vision;

pub use config::{Qwen3VlConfig, VisionConfig};
pub use rope_index::{rope_index, RopeIndex, VisionTokens};
pub use vision::{GridThw, VisionModel, VisionOutput};

use crate::checkpoint::Weights;
use crate::qwen3::{Deepstack, KvCache, LmHead, TextModel};
use crate::{ModelError, Result};
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

#[derive(Debug)]
pub struct Qwen3Vl {
    pub visual: VisionModel,
    pub language_model: TextModel,
    lm_head: LmHead,
    pub config: Qwen3VlConfig,
}

/// A tokenised multimodal batch, as the processor produces it.
#[derive(Debug)]
pub struct VlInputs {
    /// `[B, L]` i64, images as runs of `image_token_id`.
    pub input_ids: Tensor,
    /// `[B, L]`, nonzero = real token; None = no padding.
    pub attention_mask: Option<Tensor>,
    /// `[Σ t·h·w, C·T·P·P]` for all images of the batch, in order; None = text only.
    pub pixel_values: Option<Tensor>,
    pub image_grid_thw: Vec<GridThw>,
}

/// The result of a forward.
#[derive(Debug)]
pub struct VlOutput {
    /// `[B, L, d]` after the final norm.
    pub last_hidden_state: Tensor,
    /// `[3, B, L]` multimodal positions used.
    pub position_ids: Tensor,
    /// `[B]`: add to the cache length to continue positions while decoding.
    pub rope_deltas: Vec<i64>,
}

impl Qwen3Vl {
    /// Builds the modules under `p` (`p.model.visual`, `p.model.language_model`, `p.lm_head`).
    pub fn new(p: tch::nn::Path, cfg: &Qwen3VlConfig) -> Result<Self> {
        let model = &p / "model";
        let lm_head = LmHead::new(&p / "lm_head", &cfg.text_config, cfg.tied_embeddings())?;
        Ok(Self {
            visual: VisionModel::new(&model / "visual", &cfg.vision_config)?,
            language_model: TextModel::new(&model / "language_model", &cfg.text_config)?,
            lm_head,
            config: cfg.clone(),
        })
    }

    /// Loads a Hugging Face Qwen3-VL checkpoint directory (config.json + safetensors, sharded or
    /// not) into a fresh VarStore on `device` with parameters in `kind`.
    pub fn from_pretrained(dir: &Path, device: Device, kind: Kind) -> Result<(VarStore, Self)> {
        let cfg = Qwen3VlConfig::from_file(&dir.join("config.json"))?;
        let mut vs = VarStore::new(device);
        vs.set_kind(kind);
        let model = {
            let _zeros = crate::nn::skip_init();
            Self::new(vs.root(), &cfg)?
        };
        Weights::open(dir)?.load_into(&vs, "", checkpoint_aliases)?;
        Ok((vs, model))
    }

    /// Activation checkpointing of every vision block and text decoder layer (see
    /// [`VisionModel::set_activation_checkpointing`]).
    pub fn set_activation_checkpointing(&mut self, on: bool) {
        self.visual.set_activation_checkpointing(on);
        self.language_model.set_activation_checkpointing(on);
    }

    pub fn vision_tokens(&self) -> VisionTokens {
        VisionTokens {
            image: self.config.image_token_id,
            vision_start: self.config.vision_start_token_id,
            merge_size: self.config.vision_config.spatial_merge_size,
        }
    }

    /// Token embeddings `[B, L, d]`.
    pub fn embed_tokens(&self, ids: &Tensor) -> Result<Tensor> {
        self.language_model.embed_tokens.forward(ids)
    }

    /// Multimodal positions `[3, B, L]` and decoding deltas for a batch of token ids.
    pub fn position_ids(
        &self,
        input_ids: &Tensor,
        attention_mask: Option<&Tensor>,
        grids: &[GridThw],
    ) -> Result<(Tensor, Vec<i64>)> {
        let ids = rows_i64(input_ids)?;
        let valid = attention_mask
            .map(|m| -> Result<Vec<Vec<bool>>> {
                Ok(rows_i64(m)?
                    .into_iter()
                    .map(|r| r.into_iter().map(|v| v != 0).collect())
                    .collect())
            })
            .transpose()?;
        let index = rope_index(&ids, valid.as_deref(), grids, self.vision_tokens())?;
        let flat: Vec<i64> = index
            .positions
            .iter()
            .flatten()
            .flatten()
            .copied()
            .collect();
        let (b, l) = (ids.len() as i64, ids.first().map_or(0, Vec::len) as i64);
        let t = Tensor::f_from_slice(&flat)?
            .f_view([3, b, l])?
            .f_to_device(input_ids.device())?;
        Ok((t, index.deltas))
    }

    /// The full forward of a tokenised batch: embed, encode and splice images, multimodal
    /// positions, text model with DeepStack.
    pub fn forward(&self, inputs: &VlInputs) -> Result<VlOutput> {
        let embeds = self.embed_tokens(&inputs.input_ids)?;
        let image_mask = inputs.input_ids.f_eq(self.config.image_token_id)?;
        let vision = match &inputs.pixel_values {
            Some(pv) => Some(self.visual.forward(pv, &inputs.image_grid_thw)?),
            None => None,
        };
        let (position_ids, rope_deltas) = self.position_ids(
            &inputs.input_ids,
            inputs.attention_mask.as_ref(),
            &inputs.image_grid_thw,
        )?;
        let last_hidden_state = self.forward_embeds(
            &embeds,
            vision.as_ref().map(|v| (&image_mask, v)),
            &position_ids,
            inputs.attention_mask.as_ref(),
            None,
        )?;
        Ok(VlOutput {
            last_hidden_state,
            position_ids,
            rope_deltas,
        })
    }

    /// The text model on input embeddings `[B, L, d]`. With `vision = (image_mask, features)`,
    /// the rows of `features.image_embeds` replace the embeddings where `image_mask` ([B, L]
    /// bool) is true, in order, and the DeepStack features are added at those positions.
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        vision: Option<(&Tensor, &VisionOutput)>,
        position_ids: &Tensor,
        attention_mask: Option<&Tensor>,
        cache: Option<&mut KvCache>,
    ) -> Result<Tensor> {
        let Some((mask, features)) = vision else {
            return self
                .language_model
                .forward(embeds, position_ids, attention_mask, cache, None);
        };
        let slots = mask.f_sum(Kind::Int64)?.int64_value(&[]);
        let rows = features.image_embeds.size()[0];
        if slots != rows {
            return Err(ModelError::input(format!(
                "image features and image tokens do not match: {slots} image tokens in the prompt, {rows} merged image features"
            )));
        }
        let mask3 = mask.f_unsqueeze(-1)?.f_expand_as(embeds)?;
        let embeds =
            embeds.f_masked_scatter(&mask3, &features.image_embeds.f_to_kind(embeds.kind())?)?;
        let deepstack = Deepstack {
            visual_mask: mask,
            embeds: &features.deepstack,
        };
        self.language_model.forward(
            &embeds,
            position_ids,
            attention_mask,
            cache,
            Some(&deepstack),
        )
    }

    /// Vocabulary logits of hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head
            .logits(hidden, &self.language_model.embed_tokens)
    }

    /// Greedy decoding of up to `max_new` tokens for one prompt (batch 1), with a KV cache and
    /// positions continued by the rope delta. Returns the new ids.
    pub fn generate_greedy(
        &self,
        inputs: &VlInputs,
        max_new: usize,
        eos: Option<i64>,
    ) -> Result<Vec<i64>> {
        Ok(self.generate(inputs, max_new, eos, false)?.ids)
    }

    /// As [`Self::generate_greedy`], and also the final hidden states of the whole sequence,
    /// prompt and generated tokens alike (`[1, L + n, d]`) — what an AR-CoT policy conditions
    /// its action head on.
    pub fn generate_with_hidden(
        &self,
        inputs: &VlInputs,
        max_new: usize,
        eos: Option<i64>,
    ) -> Result<Generation> {
        self.generate(inputs, max_new, eos, true)
    }

    fn generate(
        &self,
        inputs: &VlInputs,
        max_new: usize,
        eos: Option<i64>,
        keep_hidden: bool,
    ) -> Result<Generation> {
        let _guard = tch::no_grad_guard();
        if inputs.input_ids.size().first() != Some(&1) {
            return Err(ModelError::input(
                "greedy generation takes one prompt (batch 1)",
            ));
        }
        let embeds = self.embed_tokens(&inputs.input_ids)?;
        let image_mask = inputs.input_ids.f_eq(self.config.image_token_id)?;
        let vision = match &inputs.pixel_values {
            Some(pv) => Some(self.visual.forward(pv, &inputs.image_grid_thw)?),
            None => None,
        };
        let (positions, deltas) =
            self.position_ids(&inputs.input_ids, None, &inputs.image_grid_thw)?;
        let mut cache = KvCache::new(self.language_model.num_layers());
        let mut hidden = self.forward_embeds(
            &embeds,
            vision.as_ref().map(|v| (&image_mask, v)),
            &positions,
            None,
            Some(&mut cache),
        )?;
        let mut all_hidden = vec![hidden.shallow_clone()];
        let mut ids = Vec::with_capacity(max_new);
        for _ in 0..max_new {
            let last = hidden.f_narrow(1, hidden.size()[1] - 1, 1)?;
            let next = self.logits(&last)?.f_argmax(-1, false)?; // [1, 1]
            let id = next.int64_value(&[0, 0]);
            ids.push(id);
            let done = Some(id) == eos || ids.len() == max_new;
            if done && !keep_hidden {
                break;
            }
            let pos = cache.seq_len() + deltas[0];
            let pos = Tensor::f_full([3, 1, 1], pos, (Kind::Int64, embeds.device()))?;
            hidden = self.forward_embeds(
                &self.embed_tokens(&next)?,
                None,
                &pos,
                None,
                Some(&mut cache),
            )?;
            all_hidden.push(hidden.shallow_clone());
            if done {
                break;
            }
        }
        let hidden = if keep_hidden {
            Some(Tensor::f_cat(&all_hidden, 1)?)
        } else {
            None
        };
        Ok(Generation { ids, hidden })
    }

    /// Copies a Hugging Face Qwen3-VL checkpoint into the variables of `vs` under `prefix`
    /// (e.g. `vlm.` when the model was built at `vs.root() / "vlm"`).
    pub fn load_weights(vs: &VarStore, prefix: &str, dir: &Path) -> Result<()> {
        Weights::open(dir)?.load_into(vs, prefix, checkpoint_aliases)?;
        Ok(())
    }
}

/// Output of greedy generation.
#[derive(Debug)]
pub struct Generation {
    pub ids: Vec<i64>,
    /// `[1, L + n, d]` when asked for.
    pub hidden: Option<Tensor>,
}

/// Older key layouts of the same weights: Qwen2-VL-style `visual.*` / `model.*` files.
fn checkpoint_aliases(name: &str) -> Vec<String> {
    if let Some(rest) = name.strip_prefix("model.visual.") {
        vec![format!("visual.{rest}")]
    } else if let Some(rest) = name.strip_prefix("model.language_model.") {
        vec![
            format!("model.{rest}"),
            format!("language_model.model.{rest}"),
        ]
    } else {
        vec![]
    }
}

/// A 2-D i64 tensor as rows.
fn rows_i64(t: &Tensor) -> Result<Vec<Vec<i64>>> {
    let s = t.size();
    if s.len() != 2 {
        return Err(ModelError::input(format!(
            "expected a [B, L] tensor, got {s:?}"
        )));
    }
    let flat = t
        .f_to_kind(Kind::Int64)?
        .f_to_device(Device::Cpu)?
        .f_contiguous()?;
    let mut v = vec![0i64; flat.numel()];
    flat.f_copy_data(&mut v, flat.numel())?;
    Ok(v.chunks(s[1].max(1) as usize)
        .map(<[i64]>::to_vec)
        .collect())
}
