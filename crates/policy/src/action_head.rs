//! The flow-matching action head: the function of starVLA's `FlowmatchingActionHead` (the
//! "QwenGR00T" head, GR00T N1.5's DiT), checked against that code's own outputs
//! (`fixtures/goldens/starvla_dit`, `tests/starvla_parity.rs`).
//!
//! It predicts the velocity `v_θ(a_t, t | H_vlm, s)` of the straight path
//! `a_t = t·A + (1 − t)·a_0` (t = 0 is noise `a_0 ~ N(0, I)`, t = 1 the action chunk `A`), whose
//! target is `A − a_0` (see [`crate::flow_matching`]). t enters as the bucket `⌊1000·t⌋`.
//!
//! Token sequence: `[state token?] ++ [future tokens] ++ [action tokens]`, where an action token is
//! `W3(swish(W2([W1(a_t); τ(t)]))) + pos` (GR00T's action encoder; τ is `[sin, cos]` with
//! frequencies `10000^(−i/(w/2))`). With `interleave_self_attention` even blocks cross-attend to
//! the VLM features H_vlm and odd blocks self-attend; without it every block cross-attends. Each
//! block is `x += drop(attn(AdaLN(x, temb)))`, `x += FF(norm3(x))`, with
//! `AdaLN(x) = LN(x)·(1 + scale) + shift`, `(scale, shift) = Linear(SiLU(temb))`, and temb the
//! timestep MLP on diffusers' `Timesteps(256, flip_sin_to_cos, downscale_freq_shift = 1)`
//! features (`[cos, sin]`, frequencies `10000^(−i/127)`). The output is `LN(x)·(1 + scale) + shift`
//! with `(shift, scale) = proj_out_1(SiLU(temb))` (reverse order, as GR00T), then `proj_out_2`,
//! and the last `horizon` tokens go through the action decoder MLP. Dropout (training only) sits
//! where diffusers puts it: after each attention's output projection and after the GELU, and with
//! `final_dropout` once more on the attention output and on the feed-forward's output.
//!
//! The cross-attention keys/values only depend on H_vlm, so [`ActionHead::context`] computes them
//! once per chunk ([`DitContext`]) and every Euler step reuses them; the references recompute
//! them at every step. Parameter names are starVLA's checkpoint keys without its `action_model.`
//! prefix (`model.transformer_blocks.0.attn1.to_q`, `action_encoder.layer1`, `future_tokens`, ...).

use crate::rng::Rng;
use crate::{PolicyError, Result};
use models::nn::{attend, weight_init, Activation, LayerNorm, Linear};
use tch::nn::{Init, Path};
use tch::{Device, Kind, Tensor};

/// GR00T discretises t ∈ [0, 1] into this many buckets before embedding it.
pub const TIME_BUCKETS: f64 = 1000.0;
/// The version of the head's function that checkpoints record (`dit.version`). Version 1 (no
/// field) used `10000^(−i/128)` timestep features, `[cos, sin]` for τ(t), an affine `norm3` and
/// no dropout; its checkpoints are refused rather than silently computing something else.
pub const HEAD_VERSION: u32 = 2;
/// Width of the sinusoidal time features fed to the timestep MLP.
const TIME_PROJ_DIM: i64 = 256;
const ADA_NORM_EPS: f64 = 1e-5;
const FF_NORM_EPS: f64 = 1e-5;
const OUT_NORM_EPS: f64 = 1e-6;

/// Sizes of the DiT action head.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct DitConfig {
    /// Transformer blocks (even ones cross-attend to H_vlm, odd ones self-attend).
    pub layers: i64,
    pub heads: i64,
    pub head_dim: i64,
    /// Learned tokens between the state token and the action tokens (GR00T: 32; may be 0).
    pub future_tokens: i64,
    /// Rows of the learned position embedding: the longest action chunk the head accepts.
    pub max_horizon: i64,
    /// Hidden width of the state encoder MLP.
    pub state_hidden: i64,
    /// Hidden width of the action decoder MLP.
    pub decoder_hidden: i64,
    /// Width of the DiT output projection (the action decoder's input).
    pub output_dim: i64,
    /// Odd blocks self-attend (QwenGR00T's default); false: every block cross-attends to H_vlm
    /// (the reference DiT's own default, "all-cross").
    pub interleave_self_attention: bool,
    /// `norm3`, the LayerNorm before each feed-forward, has weight and bias (the reference's
    /// `norm_elementwise_affine`; QwenGR00T: false).
    pub norm_elementwise_affine: bool,
    /// Dropout probability in training, after each attention's output projection and after the
    /// feed-forward's GELU (starVLA / GR00T N1.5: 0.2). Never at inference.
    pub dropout: f64,
    /// Dropout once more on each attention output and on each feed-forward output (diffusers'
    /// `final_dropout`; starVLA / GR00T N1.5: true).
    pub final_dropout: bool,
    /// [`HEAD_VERSION`] of the code that wrote it.
    pub version: u32,
}

impl DitConfig {
    pub const PRESETS: [&'static str; 4] = ["dit-b", "dit-l", "small", "tiny"];

    /// `dit-b` (12 heads × 64), `dit-l` (32 heads × 48), both 16 blocks as starVLA; `tiny` for
    /// tests. All with QwenGR00T's defaults: interleaved, `norm3` without affine, dropout 0.2 with
    /// final dropout.
    pub fn preset(name: &str) -> Result<Self> {
        let sized = |layers, heads, head_dim, future_tokens, max_horizon, hidden| DitConfig {
            layers,
            heads,
            head_dim,
            future_tokens,
            max_horizon,
            state_hidden: hidden,
            decoder_hidden: hidden,
            output_dim: hidden,
            interleave_self_attention: true,
            norm_elementwise_affine: false,
            dropout: 0.2,
            final_dropout: true,
            version: HEAD_VERSION,
        };
        match name {
            "dit-b" => Ok(sized(16, 12, 64, 32, 1024, 1024)),
            "dit-l" => Ok(sized(16, 32, 48, 32, 1024, 1024)),
            "small" => Ok(sized(4, 4, 32, 8, 32, 128)),
            "tiny" => Ok(sized(2, 2, 16, 4, 32, 32)),
            other => Err(PolicyError::config(
                "preset",
                format!(
                    "unknown DiT preset `{other}`; known presets: {}",
                    Self::PRESETS.join(", ")
                ),
            )),
        }
    }

    /// The DiT's inner width `heads · head_dim`.
    pub fn width(&self) -> i64 {
        self.heads * self.head_dim
    }

    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("layers", self.layers),
            ("heads", self.heads),
            ("head_dim", self.head_dim),
            ("max_horizon", self.max_horizon),
            ("state_hidden", self.state_hidden),
            ("decoder_hidden", self.decoder_hidden),
            ("output_dim", self.output_dim),
        ];
        for (field, value) in positive {
            if value < 1 {
                return Err(PolicyError::config(
                    field,
                    format!("must be positive, got {value}"),
                ));
            }
        }
        if self.future_tokens < 0 {
            return Err(PolicyError::config(
                "future_tokens",
                format!("must be zero or more, got {}", self.future_tokens),
            ));
        }
        if self.version != HEAD_VERSION {
            return Err(PolicyError::config(
                "version",
                format!(
                    "action head version {} is not this build's {HEAD_VERSION}",
                    self.version
                ),
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(PolicyError::config(
                "dropout",
                format!("must be in [0, 1), got {}", self.dropout),
            ));
        }
        // The action encoder's sinusoidal time code has `width` channels: half sin, half cos.
        if self.width() % 2 != 0 {
            return Err(PolicyError::config(
                "head_dim",
                format!(
                    "heads · head_dim = {} must be even (sinusoidal time encoding)",
                    self.width()
                ),
            ));
        }
        Ok(())
    }

    /// Refuses a checkpoint's `dit` config (JSON) written by another head version, with what
    /// changed, before it is parsed: a version-1 head would load and compute another function.
    pub fn check_version(dit: &serde_json::Value) -> Result<()> {
        match dit.get("version").and_then(serde_json::Value::as_u64) {
            Some(v) if v == HEAD_VERSION as u64 => Ok(()),
            found => Err(PolicyError::config(
                "dit.version",
                format!(
                    "this checkpoint's action head is version {} and this build computes version \
                     {HEAD_VERSION}: version 2 follows starVLA's FlowmatchingActionHead (timestep \
                     features 10000^(-i/127), τ(t) as [sin, cos], norm3 without affine by default, \
                     dropout 0.2), so the old weights would give other actions; retrain the \
                     checkpoint, or use the dualcot release that wrote it",
                    found.map_or("1 (from before versions were recorded)".to_string(), |v| v
                        .to_string())
                ),
            )),
        }
    }
}

/// diffusers' `Timesteps(256, flip_sin_to_cos = True, downscale_freq_shift = 1)` of the time
/// buckets `[N]`: `[cos(b·f_i), sin(b·f_i)]`, `f_i = exp(−ln(10000)·i/127)`, in the reference's
/// order of f32 operations; `[N, 256]`.
fn timestep_features(bucket: &Tensor) -> Result<Tensor> {
    let half = TIME_PROJ_DIM / 2;
    let freqs = Tensor::f_arange(half, (Kind::Float, bucket.device()))?
        .f_mul_scalar(-(10000f64).ln())?
        .f_div_scalar((half - 1) as f64)?
        .f_exp()?;
    let args = bucket.f_unsqueeze(-1)?.f_mul(&freqs)?;
    Ok(Tensor::f_cat(&[args.f_cos()?, args.f_sin()?], -1)?)
}

/// GR00T's `SinusoidalPositionalEncoding(width)` of the time buckets `[N]` (the action encoder's
/// τ(t)): `[sin(b·f_i), cos(b·f_i)]`, `f_i = exp(−i·ln(10000)/half)`, `half = width/2`, with
/// ln(10000) taken in f32 as the reference does; `[N, width]`.
fn action_time_code(bucket: &Tensor, width: i64) -> Result<Tensor> {
    let half = width / 2;
    let device = bucket.device();
    let step = Tensor::f_from_slice(&[10000f32])?
        .f_to_device(device)?
        .f_log()?
        .f_div_scalar(half as f64)?;
    let freqs = Tensor::f_arange(half, (Kind::Float, device))?
        .f_neg()?
        .f_mul(&step)?
        .f_exp()?;
    let args = bucket.f_unsqueeze(-1)?.f_mul(&freqs)?;
    Ok(Tensor::f_cat(&[args.f_sin()?, args.f_cos()?], -1)?)
}

/// The keep masks of one training forward's dropout, drawn up front (with the flow-matching
/// noise, [`crate::flow_matching::FlowDraws`]) so that micro-batches computed on several threads
/// get what a sequential run draws. Kept entries are scaled by `1/(1 − p)`, as `nn.Dropout`.
#[derive(Debug)]
pub struct DropoutMasks {
    p: f64,
    rows: i64,
    len: i64,
    blocks: Vec<BlockMasks>,
}

/// One block's boolean keep masks, `[N, L, w]` (the feed-forward's hidden one `[N, L, 4w]`).
#[derive(Debug)]
struct BlockMasks {
    /// diffusers' `attn1.to_out[1]`.
    attn_out: Tensor,
    /// The block's `final_dropout` on the attention output.
    attn_final: Option<Tensor>,
    /// `ff.net[1]`, after the GELU.
    ff_hidden: Tensor,
    /// `ff.net[3]`, with `final_dropout`.
    ff_final: Option<Tensor>,
}

impl DropoutMasks {
    /// The fraction of entries kept, over all masks (about `1 − p`).
    pub fn kept_fraction(&self) -> Result<f64> {
        let (mut kept, mut total) = (0.0, 0.0);
        for b in &self.blocks {
            let masks = [
                Some(&b.attn_out),
                b.attn_final.as_ref(),
                Some(&b.ff_hidden),
                b.ff_final.as_ref(),
            ];
            for m in masks.into_iter().flatten() {
                kept += m.f_sum(Kind::Float)?.f_double_value(&[])?;
                total += m.numel() as f64;
            }
        }
        Ok(kept / total.max(1.0))
    }

    /// The same masks on `device`.
    pub fn to_device(&self, device: Device) -> Result<Self> {
        let on = |t: &Tensor| t.f_to_device(device);
        let blocks = self
            .blocks
            .iter()
            .map(|b| {
                Ok(BlockMasks {
                    attn_out: on(&b.attn_out)?,
                    attn_final: b.attn_final.as_ref().map(on).transpose()?,
                    ff_hidden: on(&b.ff_hidden)?,
                    ff_final: b.ff_final.as_ref().map(on).transpose()?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            p: self.p,
            rows: self.rows,
            len: self.len,
            blocks,
        })
    }

    /// A set with no masks, carrying only the rate (what one block's recompute needs).
    fn rate_only(p: f64) -> Self {
        Self {
            p,
            rows: 0,
            len: 0,
            blocks: Vec::new(),
        }
    }

    fn apply(&self, x: &Tensor, keep: &Tensor) -> Result<Tensor> {
        Ok(x.f_mul(keep)?.f_mul_scalar(1.0 / (1.0 - self.p))?)
    }

    fn apply_opt(&self, x: Tensor, keep: &Option<Tensor>) -> Result<Tensor> {
        match keep {
            Some(k) => self.apply(&x, k),
            None => Ok(x),
        }
    }
}

/// `nn.Linear` with PyTorch's default init, `U(±1/√fan_in)` for weight and bias, which the
/// reference DiT and MLPs keep (only the embeddings get normal(0, 0.02)); zeros while a
/// `models::nn::skip_init` guard lives.
fn linear(p: Path, in_dim: i64, out_dim: i64) -> Result<Linear> {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let init = match weight_init() {
        Init::Const(c) => Init::Const(c),
        _ => Init::Uniform {
            lo: -bound,
            up: bound,
        },
    };
    Ok(Linear {
        weight: p.f_var("weight", &[out_dim, in_dim], init)?,
        bias: Some(p.f_var("bias", &[out_dim], init)?),
    })
}

/// LayerNorm without affine parameters over the last dimension.
fn plain_norm(x: &Tensor, width: i64, eps: f64) -> Result<Tensor> {
    Ok(x.f_layer_norm([width], None::<&Tensor>, None::<&Tensor>, eps, false)?)
}

/// One AdaLN modulation `x·(1 + scale) + shift`, kept as `(1 + scale, shift)` shaped
/// `[B, 1, w]` to broadcast over the tokens.
#[derive(Debug)]
struct Modulation {
    one_plus_scale: Tensor,
    shift: Tensor,
}

impl Modulation {
    /// From per-sample `scale, shift: [N, w]`.
    fn new(scale: &Tensor, shift: &Tensor) -> Result<Self> {
        Ok(Self {
            one_plus_scale: scale.f_unsqueeze(1)?.f_add_scalar(1.0)?,
            shift: shift.f_unsqueeze(1)?,
        })
    }

    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_mul(&self.one_plus_scale)?.f_add(&self.shift)?)
    }

    /// Samples `start..start + len`.
    fn rows(&self, start: i64, len: i64) -> Result<Self> {
        Ok(Self {
            one_plus_scale: self.one_plus_scale.f_narrow(0, start, len)?,
            shift: self.shift.f_narrow(0, start, len)?,
        })
    }
}

/// Everything a forward takes from the time t alone: the action encoder's sinusoidal code τ(t)
/// `[N, w]`, each block's AdaLN modulation and the output modulation. For sampling it is computed
/// for all K Euler steps at once (one matmul per block instead of K) and sliced per step.
#[derive(Debug)]
struct TimeTerms {
    tau: Tensor,
    blocks: Vec<Modulation>,
    out: Modulation,
}

impl TimeTerms {
    fn rows(&self, start: i64, len: i64) -> Result<Self> {
        Ok(Self {
            tau: self.tau.f_narrow(0, start, len)?,
            blocks: self
                .blocks
                .iter()
                .map(|m| m.rows(start, len))
                .collect::<Result<_>>()?,
            out: self.out.rows(start, len)?,
        })
    }
}

/// What a forward takes from neither t nor the noisy actions: the `[state token, future
/// tokens]` prefix `[B, P, w]` (`None` when both are absent) and the position embedding of the
/// action tokens `[1, H, w]`.
#[derive(Debug)]
struct ChunkTerms {
    prefix: Option<Tensor>,
    position: Tensor,
}

/// The loop-invariant part of K Euler steps of one chunk, from [`ActionHead::euler_plan`]: the
/// inputs are validated once and only the action tokens are computed per step.
#[derive(Debug)]
pub struct EulerPlan {
    time: TimeTerms,
    chunk: ChunkTerms,
    batch: i64,
    horizon: i64,
    steps: i64,
}

impl EulerPlan {
    pub fn steps(&self) -> i64 {
        self.steps
    }
}

fn shape_of(t: &Tensor) -> String {
    format!("{:?}", t.size())
}

/// diffusers' `Attention` as used by GR00T: biased q/k/v, `to_out.0` with bias.
#[derive(Debug)]
struct Attention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    heads: i64,
    head_dim: i64,
}

impl Attention {
    fn new(p: Path, width: i64, kv_dim: i64, heads: i64, head_dim: i64) -> Result<Self> {
        Ok(Self {
            to_q: linear(&p / "to_q", width, width)?,
            to_k: linear(&p / "to_k", kv_dim, width)?,
            to_v: linear(&p / "to_v", kv_dim, width)?,
            to_out: linear(&p / "to_out" / "0", width, width)?,
            heads,
            head_dim,
        })
    }

    /// `[B, L, w] -> [B, heads, L, head_dim]`
    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let s = x.size();
        Ok(x.f_view([s[0], s[1], self.heads, self.head_dim])?
            .f_transpose(1, 2)?)
    }

    /// Keys and values of `source: [B, S, kv_dim]`, split into heads.
    fn keys_values(&self, source: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((
            self.split_heads(&self.to_k.forward(source)?)?,
            self.split_heads(&self.to_v.forward(source)?)?,
        ))
    }

    fn forward(&self, x: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let s = x.size();
        let q = self.split_heads(&self.to_q.forward(x)?)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let out = attend(&q, k, v, mask, scale)?
            .f_transpose(1, 2)?
            .f_reshape([s[0], s[1], self.heads * self.head_dim])?;
        Ok(self.to_out.forward(&out)?)
    }
}

/// The keys/values one block attends to.
#[derive(Clone, Copy)]
enum BlockKeys<'a> {
    /// Its own input (a self-attending block).
    Own,
    /// Precomputed `(K, V)` and the padding mask.
    Kv(&'a Tensor, &'a Tensor, Option<&'a Tensor>),
    /// Projected from H_vlm in the block, with the padding mask.
    Raw(&'a Tensor, Option<&'a Tensor>),
}

/// Where a cross-attending block takes its keys/values from.
enum Keys<'a> {
    /// Precomputed once per chunk.
    Cached(&'a DitContext),
    /// Recomputed from H_vlm in every block (the reference's way).
    Raw {
        h_vlm: &'a Tensor,
        mask: Option<&'a Tensor>,
    },
}

#[derive(Debug)]
struct Block {
    /// AdaLayerNorm's `linear` (w → 2w: scale, shift).
    norm1: Linear,
    attn1: Attention,
    /// With weight and bias when `norm_elementwise_affine`, else a plain LayerNorm.
    norm3: Option<LayerNorm>,
    ff_in: Linear,
    ff_out: Linear,
    /// Index among the cross-attending blocks, `None` for a self-attending block.
    cross: Option<usize>,
    width: i64,
}

impl Block {
    fn new(p: Path, cfg: &DitConfig, vlm_dim: i64, cross: Option<usize>) -> Result<Self> {
        let w = cfg.width();
        let kv_dim = if cross.is_some() { vlm_dim } else { w };
        Ok(Self {
            norm1: linear(&p / "norm1" / "linear", w, 2 * w)?,
            attn1: Attention::new(&p / "attn1", w, kv_dim, cfg.heads, cfg.head_dim)?,
            norm3: if cfg.norm_elementwise_affine {
                Some(LayerNorm::new(&p / "norm3", w, FF_NORM_EPS)?)
            } else {
                None
            },
            ff_in: linear(&p / "ff" / "net" / "0" / "proj", w, 4 * w)?,
            ff_out: linear(&p / "ff" / "net" / "2", 4 * w, w)?,
            cross,
            width: w,
        })
    }

    /// AdaLN's `(scale, shift)` of `SiLU(temb)` `[N, w]`.
    fn modulation(&self, temb_act: &Tensor) -> Result<Modulation> {
        let emb = self.norm1.forward(temb_act)?.f_chunk(2, 1)?;
        Modulation::new(&emb[0], &emb[1])
    }

    /// What this block attends to, out of a forward's `keys`.
    fn keys<'a>(&self, keys: &'a Keys) -> BlockKeys<'a> {
        match (self.cross, keys) {
            (None, _) => BlockKeys::Own,
            (Some(i), Keys::Cached(ctx)) => {
                BlockKeys::Kv(&ctx.kv[i].0, &ctx.kv[i].1, ctx.mask.as_ref())
            }
            (Some(_), Keys::Raw { h_vlm, mask }) => BlockKeys::Raw(h_vlm, *mask),
        }
    }

    fn forward(
        &self,
        x: &Tensor,
        ada: &Modulation,
        keys: BlockKeys,
        drop: Option<(&DropoutMasks, &BlockMasks)>,
    ) -> Result<Tensor> {
        let h = ada.apply(&plain_norm(x, self.width, ADA_NORM_EPS)?)?;
        let attn = match keys {
            BlockKeys::Own => {
                let (k, v) = self.attn1.keys_values(&h)?;
                self.attn1.forward(&h, &k, &v, None)?
            }
            BlockKeys::Kv(k, v, mask) => self.attn1.forward(&h, k, v, mask)?,
            BlockKeys::Raw(h_vlm, mask) => {
                let (k, v) = self.attn1.keys_values(h_vlm)?;
                self.attn1.forward(&h, &k, &v, mask)?
            }
        };
        let attn = match drop {
            Some((d, m)) => d.apply_opt(d.apply(&attn, &m.attn_out)?, &m.attn_final)?,
            None => attn,
        };
        let x = x.f_add(&attn)?;
        let normed = match &self.norm3 {
            Some(n) => n.forward(&x)?,
            None => plain_norm(&x, self.width, FF_NORM_EPS)?,
        };
        let hidden = Activation::GeluTanh.forward(&self.ff_in.forward(&normed)?)?;
        let ff = match drop {
            Some((d, m)) => {
                let hidden = d.apply(&hidden, &m.ff_hidden)?;
                d.apply_opt(self.ff_out.forward(&hidden)?, &m.ff_final)?
            }
            None => self.ff_out.forward(&hidden)?,
        };
        Ok(x.f_add(&ff)?)
    }
}

/// Cross-attention keys/values of H_vlm for every cross-attending block, computed once per chunk.
#[derive(Debug)]
pub struct DitContext {
    /// Per cross block: `(K, V)`, each `[B, heads, S, head_dim]`.
    kv: Vec<(Tensor, Tensor)>,
    /// Boolean `[B, 1, 1, S]` (true = real token), `None` when nothing is padded.
    mask: Option<Tensor>,
    batch: i64,
    len: i64,
}

impl DitContext {
    /// The batch tiled `r` times (`[ctx; ctx; ...]`, sample `j·B + i` is sample `i`), for repeated
    /// noise draws on one VLM forward. Autograd flows back to the original.
    pub fn repeat(&self, r: i64) -> Result<DitContext> {
        if r < 1 {
            return Err(PolicyError::input(format!(
                "context repeat count must be at least 1, got {r}"
            )));
        }
        let tile = |t: &Tensor| t.f_repeat([r, 1, 1, 1]);
        let kv = self
            .kv
            .iter()
            .map(|(k, v)| Ok((tile(k)?, tile(v)?)))
            .collect::<Result<Vec<_>>>()?;
        let mask = self.mask.as_ref().map(tile).transpose()?;
        Ok(DitContext {
            kv,
            mask,
            batch: self.batch * r,
            len: self.len,
        })
    }

    pub fn batch(&self) -> i64 {
        self.batch
    }

    /// Number of VLM tokens S (padding included).
    pub fn len(&self) -> i64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// GR00T's flow-matching DiT action head (see the module docs).
#[derive(Debug)]
pub struct ActionHead {
    cfg: DitConfig,
    vlm_dim: i64,
    action_dim: i64,
    state_dim: Option<i64>,
    time_linear_1: Linear,
    time_linear_2: Linear,
    blocks: Vec<recompute::Shared<Block>>,
    /// Recompute each block during backward instead of keeping its activations.
    checkpoint_blocks: bool,
    proj_out_1: Linear,
    proj_out_2: Linear,
    enc_layer1: Linear,
    enc_layer2: Linear,
    enc_layer3: Linear,
    state_encoder: Option<(Linear, Linear)>,
    dec_layer1: Linear,
    dec_layer2: Linear,
    /// `[future_tokens, w]`, absent when the config asks for none.
    future_tokens: Option<Tensor>,
    /// `[max_horizon, w]`
    position_embedding: Tensor,
}

impl ActionHead {
    pub fn new(
        p: Path,
        cfg: &DitConfig,
        vlm_dim: i64,
        action_dim: i64,
        state_dim: Option<i64>,
    ) -> Result<Self> {
        cfg.validate()?;
        if vlm_dim < 1 {
            return Err(PolicyError::config(
                "vlm_dim",
                format!("must be positive, got {vlm_dim}"),
            ));
        }
        if action_dim < 1 {
            return Err(PolicyError::config(
                "action_dim",
                format!("must be positive, got {action_dim}"),
            ));
        }
        if let Some(d) = state_dim.filter(|&d| d < 1) {
            return Err(PolicyError::config(
                "state_dim",
                format!("must be positive when given, got {d}"),
            ));
        }
        let w = cfg.width();
        let model = &p / "model";
        let time = &model / "timestep_encoder" / "timestep_embedder";
        let mut blocks = Vec::with_capacity(cfg.layers as usize);
        let mut n_cross = 0;
        for i in 0..cfg.layers {
            let cross = (!cfg.interleave_self_attention || i % 2 == 0).then(|| {
                n_cross += 1;
                n_cross - 1
            });
            let bp = &model / "transformer_blocks" / i.to_string();
            blocks.push(recompute::Shared::new(Block::new(bp, cfg, vlm_dim, cross)?));
        }
        let enc = &p / "action_encoder";
        let state_encoder = match state_dim {
            Some(d) => {
                let sp = &p / "state_encoder";
                Some((
                    linear(&sp / "layer1", d, cfg.state_hidden)?,
                    linear(&sp / "layer2", cfg.state_hidden, w)?,
                ))
            }
            None => None,
        };
        let dec = &p / "action_decoder";
        let future_tokens = if cfg.future_tokens > 0 {
            Some((&p / "future_tokens").f_var("weight", &[cfg.future_tokens, w], weight_init())?)
        } else {
            None
        };
        let position_embedding =
            (&p / "position_embedding").f_var("weight", &[cfg.max_horizon, w], weight_init())?;
        let proj_out_2 = linear(&model / "proj_out_2", w, cfg.output_dim)?;
        Ok(Self {
            cfg: cfg.clone(),
            vlm_dim,
            action_dim,
            state_dim,
            time_linear_1: linear(&time / "linear_1", TIME_PROJ_DIM, w)?,
            time_linear_2: linear(&time / "linear_2", w, w)?,
            blocks,
            checkpoint_blocks: false,
            proj_out_1: linear(&model / "proj_out_1", w, 2 * w)?,
            proj_out_2,
            enc_layer1: linear(&enc / "layer1", action_dim, w)?,
            enc_layer2: linear(&enc / "layer2", 2 * w, w)?,
            enc_layer3: linear(&enc / "layer3", w, w)?,
            state_encoder,
            dec_layer1: linear(&dec / "layer1", cfg.output_dim, cfg.decoder_hidden)?,
            dec_layer2: linear(&dec / "layer2", cfg.decoder_hidden, action_dim)?,
            future_tokens,
            position_embedding,
        })
    }

    /// With `on`, a training forward keeps only each DiT block's inputs and recomputes the
    /// block during backward (activation checkpointing); the numbers are the same.
    pub fn set_activation_checkpointing(&mut self, on: bool) {
        self.checkpoint_blocks = on;
    }

    pub fn action_dim(&self) -> i64 {
        self.action_dim
    }

    pub fn state_dim(&self) -> Option<i64> {
        self.state_dim
    }

    pub fn vlm_dim(&self) -> i64 {
        self.vlm_dim
    }

    pub fn config(&self) -> &DitConfig {
        &self.cfg
    }

    /// Device of the parameters (read live, so a moved VarStore is followed).
    pub fn device(&self) -> Device {
        self.proj_out_2.weight.device()
    }

    /// Kind of the parameters (read live, so `VarStore::bfloat16` is followed); inputs are cast
    /// to it and outputs come in it.
    pub fn kind(&self) -> Kind {
        self.proj_out_2.weight.f_kind().unwrap_or(Kind::Float)
    }

    /// Checks H_vlm `[B, S, vlm_dim]` and its mask `[B, S]`; returns them on the head's
    /// device/kind, the mask as boolean `[B, 1, 1, S]`.
    fn prepare_vlm(
        &self,
        h_vlm: &Tensor,
        mask: Option<&Tensor>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let s = h_vlm.size();
        if s.len() != 3 || s[2] != self.vlm_dim || s[1] < 1 || s[0] < 1 {
            return Err(PolicyError::input(format!(
                "VLM features have shape {s:?}, expected [B, S, {}] with B, S ≥ 1",
                self.vlm_dim
            )));
        }
        if !h_vlm.f_is_floating_point()? {
            return Err(PolicyError::input(format!(
                "VLM features must be floating point, got {:?}",
                h_vlm.f_kind()?
            )));
        }
        let h = h_vlm.f_to_device(self.device())?.f_to_kind(self.kind())?;
        let mask = match mask {
            None => None,
            Some(m) => {
                if m.size() != [s[0], s[1]] {
                    return Err(PolicyError::input(format!(
                        "VLM attention mask has shape {}, expected [{}, {}]",
                        shape_of(m),
                        s[0],
                        s[1]
                    )));
                }
                let valid = m.f_to_device(self.device())?.f_ne(0)?;
                // A sample with no real token would softmax over nothing (NaN).
                let empty = valid
                    .f_any_dim(1, false)?
                    .f_logical_not()?
                    .f_nonzero()?
                    .f_view([-1])?;
                if empty.size()[0] > 0 {
                    return Err(PolicyError::input(format!(
                        "VLM attention mask has no real token in sample {}",
                        empty.f_int64_value(&[0])?
                    )));
                }
                Some(valid.f_view([s[0], 1, 1, s[1]])?)
            }
        };
        Ok((h, mask))
    }

    /// Runs every cross block's `to_k`/`to_v` on H_vlm `[B, S, vlm_dim]` once; `mask: [B, S]`,
    /// nonzero = real token.
    pub fn context(&self, h_vlm: &Tensor, mask: Option<&Tensor>) -> Result<DitContext> {
        let (h, mask) = self.prepare_vlm(h_vlm, mask)?;
        let kv = self
            .blocks
            .iter()
            .filter(|b| b.cross.is_some())
            .map(|b| b.attn1.keys_values(&h))
            .collect::<Result<Vec<_>>>()?;
        let s = h.size();
        Ok(DitContext {
            kv,
            mask,
            batch: s[0],
            len: s[1],
        })
    }

    /// Predicted velocity `[B, H, action_dim]` for noisy actions `[B, H, action_dim]`, times
    /// `t: [B]` in [0, 1] and `state: [B, state_dim]` (given iff the head has a state encoder).
    pub fn velocity(
        &self,
        ctx: &DitContext,
        noisy: &Tensor,
        t: &Tensor,
        state: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.check_context(ctx)?;
        self.forward(ctx.batch, noisy, t, state, Keys::Cached(ctx), None)
    }

    /// [`Self::velocity`] in training: dropout with the given masks ([`Self::draw_dropout`] for
    /// this batch and horizon), none when `dropout` is `None` (a head with p = 0).
    pub fn velocity_train(
        &self,
        ctx: &DitContext,
        noisy: &Tensor,
        t: &Tensor,
        state: Option<&Tensor>,
        dropout: Option<&DropoutMasks>,
    ) -> Result<Tensor> {
        self.check_context(ctx)?;
        self.forward(ctx.batch, noisy, t, state, Keys::Cached(ctx), dropout)
    }

    /// The sequence length of the DiT for chunks of `horizon`: state token, future tokens,
    /// action tokens.
    fn sequence_len(&self, horizon: i64) -> i64 {
        self.state_dim.map_or(0, |_| 1) + self.cfg.future_tokens + horizon
    }

    /// Keep masks of one training forward of `rows` chunks of `horizon`, drawn from `rng` and
    /// placed on the head's device; `None` (nothing drawn) when the head has no dropout. Per
    /// block, in order: the attention output's, its final one, the feed-forward's hidden one,
    /// its final one.
    pub fn draw_dropout(
        &self,
        rows: i64,
        horizon: i64,
        rng: &mut Rng,
    ) -> Result<Option<DropoutMasks>> {
        let p = self.cfg.dropout;
        if p == 0.0 {
            return Ok(None);
        }
        let (w, len) = (self.cfg.width(), self.sequence_len(horizon));
        let device = self.device();
        let mut keep = |width: i64| -> Result<Tensor> {
            Ok(rng.keep_mask(&[rows, len, width], p)?.f_to_device(device)?)
        };
        let final_dropout = self.cfg.final_dropout;
        let blocks = (0..self.blocks.len())
            .map(|_| {
                let attn_out = keep(w)?;
                let attn_final = final_dropout.then(|| keep(w)).transpose()?;
                let ff_hidden = keep(4 * w)?;
                let ff_final = final_dropout.then(|| keep(w)).transpose()?;
                Ok(BlockMasks {
                    attn_out,
                    attn_final,
                    ff_hidden,
                    ff_final,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Some(DropoutMasks {
            p,
            rows,
            len,
            blocks,
        }))
    }

    fn check_context(&self, ctx: &DitContext) -> Result<()> {
        if ctx.kv.len() != self.blocks.iter().filter(|b| b.cross.is_some()).count() {
            return Err(PolicyError::input(
                "DiT context was built by a head with a different number of cross blocks",
            ));
        }
        Ok(())
    }

    /// Same as [`Self::velocity`], recomputing the keys/values from H_vlm inside every cross
    /// block (the reference's way; used to test the cache).
    pub fn velocity_uncached(
        &self,
        h_vlm: &Tensor,
        mask: Option<&Tensor>,
        noisy: &Tensor,
        t: &Tensor,
        state: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (h, mask) = self.prepare_vlm(h_vlm, mask)?;
        let batch = h.size()[0];
        let keys = Keys::Raw {
            h_vlm: &h,
            mask: mask.as_ref(),
        };
        self.forward(batch, noisy, t, state, keys, None)
    }

    /// Validates `noisy`, `t` and `state` against the head and a context of `batch` samples.
    fn check_inputs(
        &self,
        batch: i64,
        noisy: &Tensor,
        t: &Tensor,
        state: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        let s = noisy.size();
        if s.len() != 3 {
            return Err(PolicyError::input(format!(
                "noisy actions have shape {s:?}, expected [B, horizon, action_dim]"
            )));
        }
        if s[2] != self.action_dim {
            return Err(PolicyError::input(format!(
                "action dim mismatch: noisy actions have shape {s:?}, the head's action_dim is {}",
                self.action_dim
            )));
        }
        if s[0] != batch {
            return Err(PolicyError::input(format!(
                "batch mismatch: noisy actions have shape {s:?}, the VLM context has batch {batch}"
            )));
        }
        if s[1] < 1 || s[1] > self.cfg.max_horizon {
            return Err(PolicyError::input(format!(
                "horizon {} out of range: must be in 1..={} (max_horizon)",
                s[1], self.cfg.max_horizon
            )));
        }
        if t.size() != [batch] {
            return Err(PolicyError::input(format!(
                "time has shape {}, expected [{batch}]",
                shape_of(t)
            )));
        }
        let t = t.f_to_device(self.device())?.f_to_kind(Kind::Float)?;
        let (lo, hi) = (
            t.f_min()?.f_double_value(&[])?,
            t.f_max()?.f_double_value(&[])?,
        );
        if !(lo >= 0.0 && hi <= 1.0) {
            return Err(PolicyError::input(format!(
                "time must lie in [0, 1], got values in [{lo}, {hi}]"
            )));
        }
        let state = match (self.state_dim, state) {
            (Some(d), Some(x)) => {
                if x.size() != [batch, d] {
                    return Err(PolicyError::input(format!(
                        "state has shape {}, expected [{batch}, {d}] (state_dim {d})",
                        shape_of(x)
                    )));
                }
                Some(x.f_to_device(self.device())?.f_to_kind(self.kind())?)
            }
            (Some(d), None) => {
                return Err(PolicyError::input(format!(
                    "missing state: the head has a state encoder (state_dim {d})"
                )))
            }
            (None, Some(x)) => {
                return Err(PolicyError::input(format!(
                    "unexpected state of shape {}: the head was built without a state encoder",
                    shape_of(x)
                )))
            }
            (None, None) => None,
        };
        let noisy = noisy.f_to_device(self.device())?.f_to_kind(self.kind())?;
        Ok((noisy, t, state))
    }

    fn forward(
        &self,
        batch: i64,
        noisy: &Tensor,
        t: &Tensor,
        state: Option<&Tensor>,
        keys: Keys,
        dropout: Option<&DropoutMasks>,
    ) -> Result<Tensor> {
        let (noisy, t, state) = self.check_inputs(batch, noisy, t, state)?;
        let horizon = noisy.size()[1];
        if let Some(d) = dropout {
            let len = self.sequence_len(horizon);
            if (d.rows, d.len, d.blocks.len()) != (batch, len, self.blocks.len()) {
                return Err(PolicyError::input(format!(
                    "dropout masks for {} rows × {} tokens × {} blocks; this forward has {batch} × {len} × {}",
                    d.rows,
                    d.len,
                    d.blocks.len(),
                    self.blocks.len()
                )));
            }
        }
        // GR00T embeds the bucket index (t·1000).long(), not t itself.
        let bucket = t.f_mul_scalar(TIME_BUCKETS)?.f_floor()?;
        let time = self.time_terms(&bucket)?;
        let chunk = self.chunk_terms(batch, horizon, state.as_ref())?;
        self.forward_terms(&noisy, &time, &chunk, &keys, dropout)
    }

    /// The time-only terms for the time buckets `[N]` (f32 integers in 0..=1000).
    fn time_terms(&self, bucket: &Tensor) -> Result<TimeTerms> {
        let w = self.cfg.width();
        let temb = self.time_linear_2.forward(
            &self
                .time_linear_1
                .forward(&timestep_features(bucket)?.f_to_kind(self.kind())?)?
                .f_silu()?,
        )?;
        // Every consumer of temb (AdaLN, output modulation) takes SiLU(temb).
        let temb_act = temb.f_silu()?;
        let blocks = self
            .blocks
            .iter()
            .map(|b| b.modulation(&temb_act))
            .collect::<Result<_>>()?;
        // the output layer's projection gives (shift, scale): the reverse of AdaLN's order
        let out = self.proj_out_1.forward(&temb_act)?.f_chunk(2, 1)?;
        Ok(TimeTerms {
            tau: action_time_code(bucket, w)?.f_to_kind(self.kind())?,
            blocks,
            out: Modulation::new(&out[1], &out[0])?,
        })
    }

    /// The state/future prefix and the position embedding for `batch` chunks of `horizon`.
    fn chunk_terms(&self, batch: i64, horizon: i64, state: Option<&Tensor>) -> Result<ChunkTerms> {
        let w = self.cfg.width();
        let mut prefix = Vec::with_capacity(2);
        if let (Some((l1, l2)), Some(s)) = (&self.state_encoder, state) {
            prefix.push(l2.forward(&l1.forward(s)?.f_relu()?)?.f_unsqueeze(1)?);
        }
        if let Some(f) = &self.future_tokens {
            prefix.push(
                f.f_unsqueeze(0)?
                    .f_expand([batch, self.cfg.future_tokens, w], false)?,
            );
        }
        let prefix = match prefix.len() {
            0 => None,
            1 => prefix.pop(),
            _ => Some(Tensor::f_cat(&prefix, 1)?),
        };
        Ok(ChunkTerms {
            prefix,
            position: self
                .position_embedding
                .f_narrow(0, 0, horizon)?
                .f_unsqueeze(0)?,
        })
    }

    /// The DiT on validated noisy actions `[B, H, A]` (head kind) with precomputed terms.
    fn forward_terms(
        &self,
        noisy: &Tensor,
        time: &TimeTerms,
        chunk: &ChunkTerms,
        keys: &Keys,
        dropout: Option<&DropoutMasks>,
    ) -> Result<Tensor> {
        let w = self.cfg.width();
        let (batch, horizon) = (noisy.size()[0], noisy.size()[1]);
        let tau = time
            .tau
            .f_unsqueeze(1)?
            .f_expand([batch, horizon, w], false)?;
        let a_emb = self.enc_layer1.forward(noisy)?;
        let actions = self.enc_layer3.forward(
            &self
                .enc_layer2
                .forward(&Tensor::f_cat(&[a_emb, tau], -1)?)?
                .f_silu()?,
        )?;
        let actions = actions.f_add(&chunk.position)?;
        let mut x = match &chunk.prefix {
            Some(p) => Tensor::f_cat(&[p, &actions], 1)?,
            None => actions,
        };
        for (i, (block, ada)) in self.blocks.iter().zip(&time.blocks).enumerate() {
            let drop = dropout.map(|d| (d, &d.blocks[i]));
            x = if self.checkpoint_blocks {
                checkpointed::block(block, &x, ada, block.keys(keys), drop)?
            } else {
                block.forward(&x, ada, block.keys(keys), drop)?
            };
        }
        let x = time.out.apply(&plain_norm(&x, w, OUT_NORM_EPS)?)?;
        let len = x.size()[1];
        // Only the action tokens are decoded; slicing first saves the decoder the rest.
        let x = self
            .proj_out_2
            .forward(&x.f_narrow(1, len - horizon, horizon)?)?;
        Ok(self
            .dec_layer2
            .forward(&self.dec_layer1.forward(&x)?.f_relu()?)?)
    }

    /// Validates a sampling run of `steps` Euler steps of `batch = ctx.batch()` chunks of
    /// `horizon` once, and computes what does not change from step to step: the time terms of
    /// all steps `t_k = k/K` in one batch (buckets `int(k/K·1000)` in f64, as the reference's
    /// Python floats), the state/future prefix, the position embedding.
    pub fn euler_plan(
        &self,
        ctx: &DitContext,
        state: Option<&Tensor>,
        horizon: i64,
        steps: i64,
    ) -> Result<EulerPlan> {
        self.check_context(ctx)?;
        if steps < 1 {
            return Err(PolicyError::input(format!(
                "Euler needs at least 1 step, got {steps}"
            )));
        }
        let batch = ctx.batch;
        let probe = Tensor::f_zeros(
            [batch, horizon, self.action_dim],
            (self.kind(), self.device()),
        )?;
        let zero = Tensor::f_zeros([batch], (Kind::Float, self.device()))?;
        let (_, _, state) = self.check_inputs(batch, &probe, &zero, state)?;
        // sample k·B + i is step k of chunk i
        let buckets: Vec<f32> = (0..steps)
            .flat_map(|k| {
                let bucket = (k as f64 / steps as f64 * TIME_BUCKETS).trunc() as f32;
                std::iter::repeat_n(bucket, batch as usize)
            })
            .collect();
        let bucket = Tensor::f_from_slice(&buckets)?.f_to_device(self.device())?;
        Ok(EulerPlan {
            time: self.time_terms(&bucket)?,
            chunk: self.chunk_terms(batch, horizon, state.as_ref())?,
            batch,
            horizon,
            steps,
        })
    }

    /// The velocity at Euler step `step` (time `step/K`) of `plan` for noisy actions
    /// `[B, H, A]`: [`Self::velocity`] without the per-call validation and time-only work.
    pub fn planned_velocity(
        &self,
        ctx: &DitContext,
        plan: &EulerPlan,
        noisy: &Tensor,
        step: i64,
    ) -> Result<Tensor> {
        if !(0..plan.steps).contains(&step) {
            return Err(PolicyError::input(format!(
                "Euler step {step} outside the plan's 0..{}",
                plan.steps
            )));
        }
        if noisy.size() != [plan.batch, plan.horizon, self.action_dim] || ctx.batch != plan.batch {
            return Err(PolicyError::input(format!(
                "noisy actions {:?} / context batch {} do not match the plan's [{}, {}, {}]",
                noisy.size(),
                ctx.batch,
                plan.batch,
                plan.horizon,
                self.action_dim
            )));
        }
        let time = plan.time.rows(step * plan.batch, plan.batch)?;
        let noisy = noisy.f_to_kind(self.kind())?;
        self.forward_terms(&noisy, &time, &plan.chunk, &Keys::Cached(ctx), None)
    }
}

/// One DiT block as a recomputed segment (activation checkpointing): its tensors — the tokens,
/// the AdaLN modulation, the keys/values or H_vlm it attends to, the dropout masks drawn for
/// it — go in as the segment's inputs, so the block keeps none of its activations and the
/// recompute sees exactly what the forward saw (the masks are inputs, not redrawn).
mod checkpointed {
    use super::{Block, BlockKeys, BlockMasks, DropoutMasks, Modulation};
    use crate::{PolicyError, Result};
    use recompute::Shared;
    use tch::Tensor;

    /// Which optional tensors follow the fixed ones in the segment's inputs.
    #[derive(Clone, Copy)]
    struct Layout {
        /// 0 = own keys, 2 = (K, V), 1 = H_vlm.
        key_tensors: usize,
        key_mask: bool,
        /// The dropout rate, when masks follow.
        dropout: Option<f64>,
        attn_final: bool,
        ff_final: bool,
    }

    /// `block.forward(x, ada, keys, drop)`, recomputed during backward.
    pub(super) fn block(
        block: &Shared<Block>,
        x: &Tensor,
        ada: &Modulation,
        keys: BlockKeys,
        drop: Option<(&DropoutMasks, &BlockMasks)>,
    ) -> Result<Tensor> {
        let mut inputs: Vec<&Tensor> = vec![x, &ada.one_plus_scale, &ada.shift];
        let key_mask = match keys {
            BlockKeys::Own => None,
            BlockKeys::Kv(k, v, mask) => {
                inputs.extend([k, v]);
                mask
            }
            BlockKeys::Raw(h_vlm, mask) => {
                inputs.push(h_vlm);
                mask
            }
        };
        inputs.extend(key_mask);
        let layout = Layout {
            key_tensors: match keys {
                BlockKeys::Own => 0,
                BlockKeys::Kv(..) => 2,
                BlockKeys::Raw(..) => 1,
            },
            key_mask: key_mask.is_some(),
            dropout: drop.map(|(d, _)| d.p),
            attn_final: drop.is_some_and(|(_, m)| m.attn_final.is_some()),
            ff_final: drop.is_some_and(|(_, m)| m.ff_final.is_some()),
        };
        if let Some((_, m)) = drop {
            inputs.push(&m.attn_out);
            inputs.extend(m.attn_final.as_ref());
            inputs.push(&m.ff_hidden);
            inputs.extend(m.ff_final.as_ref());
        }
        let block = block.clone();
        let mut out = recompute::checkpoint(&inputs, 1, move |xs| {
            run(&block, xs, layout)
                .map(|y| vec![y])
                .map_err(|e| e.to_string())
        })
        .map_err(PolicyError::from)?;
        Ok(out.remove(0))
    }

    /// The block on the unpacked inputs.
    fn run(block: &Block, xs: &[Tensor], layout: Layout) -> Result<Tensor> {
        let mut rest = xs[3..].iter();
        let mut next = || {
            rest.next()
                .ok_or_else(|| PolicyError::input("checkpointed DiT block: too few inputs"))
        };
        let ada = Modulation {
            one_plus_scale: xs[1].shallow_clone(),
            shift: xs[2].shallow_clone(),
        };
        let (k, v) = match layout.key_tensors {
            2 => (Some(next()?), Some(next()?)),
            1 => (Some(next()?), None),
            _ => (None, None),
        };
        let mask = if layout.key_mask { Some(next()?) } else { None };
        let keys = match (k, v) {
            (Some(k), Some(v)) => BlockKeys::Kv(k, v, mask),
            (Some(h_vlm), None) => BlockKeys::Raw(h_vlm, mask),
            _ => BlockKeys::Own,
        };
        let masks = match layout.dropout {
            None => None,
            Some(p) => {
                let attn_out = next()?.shallow_clone();
                let attn_final = if layout.attn_final {
                    Some(next()?.shallow_clone())
                } else {
                    None
                };
                let ff_hidden = next()?.shallow_clone();
                let ff_final = if layout.ff_final {
                    Some(next()?.shallow_clone())
                } else {
                    None
                };
                let one = BlockMasks {
                    attn_out,
                    attn_final,
                    ff_hidden,
                    ff_final,
                };
                // only the rate is read from the set; the block's own masks come in `one`
                Some((DropoutMasks::rate_only(p), one))
            }
        };
        block.forward(&xs[0], &ada, keys, masks.as_ref().map(|(d, m)| (d, m)))
    }
}
