//! The decoder stack itself: rotary tables, self-attention, decoder layers, the LM head and
//! [`TextModel`] (token embedding + layers + final norm).

use super::cache::KvCache;
use super::config::TextConfig;
use crate::nn::{self, Activation, Embedding, GatedMlp, Linear, RmsNorm};
use crate::{ModelError, Result};
use recompute::Shared;
use tch::nn::Path;
use tch::{Kind, Tensor};

/// Cos/sin tables for the text rotary embedding. With an `mrope_section` (Qwen3-VL), the
/// frequency `i` of `head_dim/2` takes its position from axis t, h or w in the interleaved
/// pattern `[t h w t h w … t t]`: h at `i ≡ 1 (mod 3)` for `i < 3·section[1]`, w at
/// `i ≡ 2 (mod 3)` for `i < 3·section[2]`, t elsewhere.
#[derive(Debug)]
pub struct TextRotary {
    /// `[head_dim / 2]`, f32: `1 / θ^(2i/head_dim)`.
    inv_freq: Tensor,
    /// For each frequency, the position axis (0 = t, 1 = h, 2 = w) it reads.
    axis_of_freq: Option<Tensor>,
}

impl TextRotary {
    pub fn new(cfg: &TextConfig, device: tch::Device) -> Result<Self> {
        let dim = cfg.head_dim();
        let exponent = Tensor::f_arange_start_step(0, dim, 2, (Kind::Int64, device))?
            .f_to_kind(Kind::Float)?
            .f_div_scalar(dim as f64)?;
        if !(cfg.rope.theta.is_finite() && cfg.rope.theta > 0.0) {
            return Err(ModelError::input(format!(
                "text RoPE θ {} is not a positive number (config not resolved?)",
                cfg.rope.theta
            )));
        }
        let inv_freq = Tensor::f_pow_scalar(cfg.rope.theta, &exponent)?.f_reciprocal()?;
        let axis_of_freq = match cfg.mrope_section() {
            None => None,
            Some(section) => {
                let half = dim / 2;
                let axes: Vec<i64> = (0..half)
                    .map(|i| {
                        if i % 3 == 1 && i < 3 * section[1] {
                            1
                        } else if i % 3 == 2 && i < 3 * section[2] {
                            2
                        } else {
                            0
                        }
                    })
                    .collect();
                Some(Tensor::f_from_slice(&axes)?.f_to_device(device)?)
            }
        };
        Ok(Self {
            inv_freq,
            axis_of_freq,
        })
    }

    /// `position_ids`: `[3, B, L]` (t, h, w) or `[B, L]`. Returns `(cos, sin)`, each
    /// `[B, 1, L, head_dim]` in `dtype`, ready to broadcast over heads.
    pub fn cos_sin(&self, position_ids: &Tensor, dtype: Kind) -> Result<(Tensor, Tensor)> {
        let pos = match position_ids.dim() {
            2 => position_ids.f_unsqueeze(0)?.f_expand([3, -1, -1], false)?,
            3 if position_ids.size()[0] == 3 => position_ids.shallow_clone(),
            _ => {
                return Err(ModelError::input(format!(
                    "position_ids must be [B, L] or [3, B, L], got {:?}",
                    position_ids.size()
                )))
            }
        };
        // freqs[a, b, l, i] = pos[a, b, l] · inv_freq[i], in f32 as the reference does.
        let freqs = pos
            .f_to_kind(Kind::Float)?
            .f_unsqueeze(-1)?
            .f_mul(&self.inv_freq)?;
        let freqs = match &self.axis_of_freq {
            None => freqs.f_select(0, 0)?,
            Some(axes) => {
                // pick, per frequency, the axis the interleaving assigns to it
                let s = freqs.size();
                let index = axes
                    .f_view([1, 1, 1, -1])?
                    .f_expand([1, s[1], s[2], s[3]], false)?;
                freqs.f_gather(0, &index, false)?.f_squeeze_dim(0)?
            }
        };
        let emb = Tensor::f_cat(&[&freqs, &freqs], -1)?;
        let cos = emb.f_cos()?.f_to_kind(dtype)?.f_unsqueeze(1)?;
        let sin = emb.f_sin()?.f_to_kind(dtype)?.f_unsqueeze(1)?;
        Ok((cos, sin))
    }
}

/// Grouped-query self-attention with per-head q/k RMSNorm before RoPE.
#[derive(Debug)]
struct SelfAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    heads: i64,
    kv_heads: i64,
    head_dim: i64,
}

impl SelfAttention {
    fn new(p: Path, cfg: &TextConfig) -> Result<Self> {
        let (d, h, kv, hd) = (
            cfg.hidden_size,
            cfg.num_attention_heads,
            cfg.kv_heads(),
            cfg.head_dim(),
        );
        let bias = cfg.attention_bias;
        Ok(Self {
            q_proj: Linear::new(&p / "q_proj", d, h * hd, bias)?,
            k_proj: Linear::new(&p / "k_proj", d, kv * hd, bias)?,
            v_proj: Linear::new(&p / "v_proj", d, kv * hd, bias)?,
            o_proj: Linear::new(&p / "o_proj", h * hd, d, bias)?,
            q_norm: RmsNorm::new(&p / "q_norm", hd, cfg.rms_norm_eps)?,
            k_norm: RmsNorm::new(&p / "k_norm", hd, cfg.rms_norm_eps)?,
            heads: h,
            kv_heads: kv,
            head_dim: hd,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        ctx: &LayerContext,
        cache: Option<(&mut KvCache, usize)>,
    ) -> Result<Tensor> {
        let s = x.size();
        let (b, l) = (s[0], s[1]);
        let split = |t: Tensor, heads: i64| t.f_view([b, l, heads, self.head_dim]);
        let q = self
            .q_norm
            .forward(&split(self.q_proj.forward(x)?, self.heads)?)?;
        let k = self
            .k_norm
            .forward(&split(self.k_proj.forward(x)?, self.kv_heads)?)?;
        let v = split(self.v_proj.forward(x)?, self.kv_heads)?;
        let q = nn::apply_rotary(&q.f_transpose(1, 2)?, &ctx.cos, &ctx.sin)?;
        let k = nn::apply_rotary(&k.f_transpose(1, 2)?, &ctx.cos, &ctx.sin)?;
        let v = v.f_transpose(1, 2)?;
        let (k, v) = match cache {
            Some((cache, layer)) => cache.update(layer, k, v)?,
            None => (k, v),
        };
        let rep = self.heads / self.kv_heads;
        let out = nn::attend(
            &q,
            &nn::repeat_kv(&k, rep)?,
            &nn::repeat_kv(&v, rep)?,
            Some(&ctx.mask),
            (self.head_dim as f64).powf(-0.5),
        )?;
        let out = out
            .f_transpose(1, 2)?
            .f_reshape([b, l, self.heads * self.head_dim])?;
        self.o_proj.forward(&out)
    }
}

#[derive(Debug)]
struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: SelfAttention,
    post_attention_layernorm: RmsNorm,
    mlp: GatedMlp,
}

impl DecoderLayer {
    fn new(p: Path, cfg: &TextConfig, act: Activation) -> Result<Self> {
        let eps = cfg.rms_norm_eps;
        Ok(Self {
            input_layernorm: RmsNorm::new(&p / "input_layernorm", cfg.hidden_size, eps)?,
            self_attn: SelfAttention::new(&p / "self_attn", cfg)?,
            post_attention_layernorm: RmsNorm::new(
                &p / "post_attention_layernorm",
                cfg.hidden_size,
                eps,
            )?,
            mlp: GatedMlp::new(&p / "mlp", cfg.hidden_size, cfg.intermediate_size, act)?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        ctx: &LayerContext,
        cache: Option<(&mut KvCache, usize)>,
    ) -> Result<Tensor> {
        let h = x.f_add(&self.self_attn.forward(
            &self.input_layernorm.forward(x)?,
            ctx,
            cache,
        )?)?;
        Ok(h.f_add(
            &self
                .mlp
                .forward(&self.post_attention_layernorm.forward(&h)?)?,
        )?)
    }
}

/// What every layer of one forward shares: rotary tables and the attention mask.
#[derive(Debug)]
struct LayerContext {
    cos: Tensor,
    sin: Tensor,
    mask: Tensor,
}

/// DeepStack (Qwen3-VL): after decoder layer `i < embeds.len()`, `embeds[i]` (one row per
/// visual token, in sequence order over the batch) is added to the hidden states at the
/// positions where `visual_mask` ([B, L] bool) is true.
pub struct Deepstack<'a> {
    pub visual_mask: &'a Tensor,
    pub embeds: &'a [Tensor],
}

/// The LM head: its own `lm_head.weight`, or the token embedding when the checkpoint ties them.
#[derive(Debug)]
pub(crate) struct LmHead(Option<Linear>);

impl LmHead {
    pub(crate) fn new(p: Path, cfg: &TextConfig, tied: bool) -> Result<Self> {
        Ok(Self(if tied {
            None
        } else {
            Some(Linear::new(p, cfg.hidden_size, cfg.vocab_size, false)?)
        }))
    }

    /// Vocabulary logits `[.., vocab]` of hidden states.
    pub(crate) fn logits(&self, hidden: &Tensor, embedding: &Embedding) -> Result<Tensor> {
        match &self.0 {
            Some(head) => head.forward(hidden),
            None => Ok(hidden.f_linear::<Tensor>(&embedding.weight, None)?),
        }
    }
}

/// Token embedding + decoder layers + final norm, under `<prefix>.embed_tokens`,
/// `<prefix>.layers.N`, `<prefix>.norm`.
#[derive(Debug)]
pub struct TextModel {
    pub embed_tokens: Embedding,
    layers: Vec<Shared<DecoderLayer>>,
    norm: RmsNorm,
    rotary: TextRotary,
    pub config: TextConfig,
    /// Recompute each layer during backward instead of keeping its activations.
    checkpoint_layers: bool,
}

impl TextModel {
    pub fn new(p: Path, cfg: &TextConfig) -> Result<Self> {
        let act = cfg.activation().ok_or_else(|| {
            ModelError::input(format!("unsupported hidden_act `{}`", cfg.hidden_act))
        })?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| Ok(Shared::new(DecoderLayer::new(&p / "layers" / i, cfg, act)?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            embed_tokens: Embedding::new(&p / "embed_tokens", cfg.vocab_size, cfg.hidden_size)?,
            layers,
            norm: RmsNorm::new(&p / "norm", cfg.hidden_size, cfg.rms_norm_eps)?,
            rotary: TextRotary::new(cfg, p.device())?,
            config: cfg.clone(),
            checkpoint_layers: false,
        })
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// With `on`, a training forward keeps only each decoder layer's input and recomputes the
    /// layer during backward (activation checkpointing); the numbers are the same.
    pub fn set_activation_checkpointing(&mut self, on: bool) {
        self.checkpoint_layers = on;
    }

    pub fn activation_checkpointing(&self) -> bool {
        self.checkpoint_layers
    }

    /// Runs the stack on input embeddings `[B, L, d]` and returns the final-norm hidden states
    /// of all positions `[B, L, d]`.
    ///
    /// - `position_ids`: `[3, B, L]` (M-RoPE) or `[B, L]`, absolute (include the cache length).
    /// - `attention_mask`: `[B, S]` over all keys (cached + current), nonzero = real token.
    /// - `cache`: appended to; its length is the number of past positions.
    pub fn forward(
        &self,
        embeds: &Tensor,
        position_ids: &Tensor,
        attention_mask: Option<&Tensor>,
        mut cache: Option<&mut KvCache>,
        deepstack: Option<&Deepstack>,
    ) -> Result<Tensor> {
        let s = embeds.size();
        if s.len() != 3 || s[2] != self.config.hidden_size {
            return Err(ModelError::input(format!(
                "input embeddings must be [B, L, {}], got {s:?}",
                self.config.hidden_size
            )));
        }
        let (b, l) = (s[0], s[1]);
        let past = cache.as_ref().map_or(0, |c| c.seq_len());
        let (cos, sin) = self.rotary.cos_sin(position_ids, embeds.kind())?;
        if cos.size()[0] != b || cos.size()[2] != l {
            return Err(ModelError::input(format!(
                "position_ids {:?} do not match embeddings [{b}, {l}, _]",
                position_ids.size()
            )));
        }
        let mask = nn::causal_padding_mask(b, l, past, attention_mask, embeds.device())?;
        let ctx = LayerContext { cos, sin, mask };
        let mut h = embeds.shallow_clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = match cache.as_deref_mut() {
                Some(c) => layer.forward(&h, &ctx, Some((c, i)))?,
                None if self.checkpoint_layers => checkpointed_layer(layer, &h, &ctx)?,
                None => layer.forward(&h, &ctx, None)?,
            };
            if let Some(ds) = deepstack.filter(|ds| i < ds.embeds.len()) {
                h = add_at_mask(&h, ds.visual_mask, &ds.embeds[i])?;
            }
        }
        self.norm.forward(&h)
    }
}

/// `layer(h)` as one recomputed segment: its inputs are the hidden states and the shared
/// rotary tables and mask.
fn checkpointed_layer(
    layer: &Shared<DecoderLayer>,
    h: &Tensor,
    ctx: &LayerContext,
) -> Result<Tensor> {
    let layer = layer.clone();
    let mut out = recompute::checkpoint(&[h, &ctx.cos, &ctx.sin, &ctx.mask], 1, move |xs| {
        let ctx = LayerContext {
            cos: xs[1].shallow_clone(),
            sin: xs[2].shallow_clone(),
            mask: xs[3].shallow_clone(),
        };
        Ok(vec![layer
            .forward(&xs[0], &ctx, None)
            .map_err(|e| e.to_string())?])
    })?;
    Ok(out.remove(0))
}

/// `h` with `rows` added at the positions where `mask` ([B, L] bool) is true, in order. Built
/// from a scatter into zeros so the backward reaches both `h` and `rows`.
fn add_at_mask(h: &Tensor, mask: &Tensor, rows: &Tensor) -> Result<Tensor> {
    let n = mask.f_sum(Kind::Int64)?.int64_value(&[]);
    if n != rows.size()[0] {
        return Err(ModelError::input(format!(
            "{} visual positions but {} DeepStack feature rows",
            n,
            rows.size()[0]
        )));
    }
    let mask3 = mask.f_unsqueeze(-1)?.f_expand_as(h)?;
    let delta = h
        .f_zeros_like()?
        .f_masked_scatter(&mask3, &rows.f_to_kind(h.kind())?)?;
    Ok(h.f_add(&delta)?)
}
