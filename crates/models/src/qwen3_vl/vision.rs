//! The Qwen3-VL vision tower: patch embedding, learned position embedding interpolated to each
//! image's patch grid, 2-D rotary attention per image, the 2×2 patch merger, and the DeepStack
//! mergers that hand intermediate features to the text model.
//!
//! Patches arrive flattened and already grouped by merge block (the processor's order), so four
//! consecutive tokens form one merged token.

use super::config::VisionConfig;
use crate::nn::{self, Activation, Embedding, LayerNorm, Linear, Mlp};
use crate::{ModelError, Result};
use recompute::Shared;
use tch::nn::{Init, Path};
use tch::{Kind, Tensor};

/// Grid of one image in patches: (t, h, w), as in `image_grid_thw`.
pub type GridThw = [i64; 3];

/// The tower's output for a batch of images.
#[derive(Debug)]
pub struct VisionOutput {
    /// Merged tokens of all images, concatenated in order: `[Σ t·h·w / 4, out_hidden]`.
    pub image_embeds: Tensor,
    /// One `[Σ t·h·w / 4, out_hidden]` tensor per DeepStack level.
    pub deepstack: Vec<Tensor>,
}

/// Conv3d with kernel = stride, written as the equivalent linear map of a flattened patch. The
/// weight keeps the checkpoint's 5-D shape `[hidden, C, T, P, P]`.
#[derive(Debug)]
struct PatchEmbed {
    weight: Tensor,
    bias: Tensor,
}

impl PatchEmbed {
    fn new(p: Path, cfg: &VisionConfig) -> Result<Self> {
        let shape = [
            cfg.hidden_size,
            cfg.in_channels,
            cfg.temporal_patch_size,
            cfg.patch_size,
            cfg.patch_size,
        ];
        let weight = p.f_var("weight", &shape, nn::weight_init())?;
        let bias = p.f_var("bias", &[cfg.hidden_size], Init::Const(0.))?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, patches: &Tensor) -> Result<Tensor> {
        let w = self.weight.f_reshape([self.weight.size()[0], -1])?;
        Ok(patches
            .f_to_kind(w.kind())?
            .f_linear(&w, Some(&self.bias))?)
    }
}

#[derive(Debug)]
struct VisionAttention {
    qkv: Linear,
    proj: Linear,
    heads: i64,
    head_dim: i64,
}

impl VisionAttention {
    /// `x: [S, hidden]` of all images; attention stays within each frame (`frames` = token count
    /// of each frame, in order).
    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor, frames: &[i64]) -> Result<Tensor> {
        let (s, hidden) = (x.size()[0], x.size()[1]);
        let qkv = self
            .qkv
            .forward(x)?
            .f_reshape([s, 3, self.heads, self.head_dim])?;
        let dtype = x.kind();
        // rotary in f32, as the reference does
        let rot = |t: Tensor| -> Result<Tensor> {
            nn::apply_rotary(&t.f_to_kind(Kind::Float)?, cos, sin)?
                .f_to_kind(dtype)
                .map_err(Into::into)
        };
        let q = rot(qkv.f_select(1, 0)?)?;
        let k = rot(qkv.f_select(1, 1)?)?;
        let v = qkv.f_select(1, 2)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let same_size = frames.windows(2).all(|w| w[0] == w[1]);
        let out = if same_size && !frames.is_empty() {
            // one batched call: [n, heads, len, hd]
            let (n, len) = (frames.len() as i64, frames[0]);
            let batch = |t: &Tensor| {
                t.f_reshape([n, len, self.heads, self.head_dim])?
                    .f_transpose(1, 2)
            };
            let o = nn::attend(&batch(&q)?, &batch(&k)?, &batch(&v)?, None, scale)?;
            o.f_transpose(1, 2)?.f_reshape([s, hidden])?
        } else {
            let mut outs = Vec::with_capacity(frames.len());
            let mut start = 0;
            for &len in frames {
                let chunk =
                    |t: &Tensor| t.f_narrow(0, start, len)?.f_transpose(0, 1)?.f_unsqueeze(0);
                let o = nn::attend(&chunk(&q)?, &chunk(&k)?, &chunk(&v)?, None, scale)?;
                outs.push(
                    o.f_squeeze_dim(0)?
                        .f_transpose(0, 1)?
                        .f_reshape([len, hidden])?,
                );
                start += len;
            }
            Tensor::f_cat(&outs, 0)?
        };
        self.proj.forward(&out)
    }
}

#[derive(Debug)]
struct VisionBlock {
    norm1: LayerNorm,
    norm2: LayerNorm,
    attn: VisionAttention,
    mlp: Mlp,
}

impl VisionBlock {
    fn new(p: Path, cfg: &VisionConfig, act: Activation) -> Result<Self> {
        let d = cfg.hidden_size;
        Ok(Self {
            norm1: LayerNorm::new(&p / "norm1", d, 1e-6)?,
            norm2: LayerNorm::new(&p / "norm2", d, 1e-6)?,
            attn: VisionAttention {
                qkv: Linear::new(&p / "attn" / "qkv", d, 3 * d, true)?,
                proj: Linear::new(&p / "attn" / "proj", d, d, true)?,
                heads: cfg.num_heads,
                head_dim: cfg.head_dim(),
            },
            mlp: Mlp::new(&p / "mlp", (d, cfg.intermediate_size, d), act)?,
        })
    }

    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor, frames: &[i64]) -> Result<Tensor> {
        let h = x.f_add(
            &self
                .attn
                .forward(&self.norm1.forward(x)?, cos, sin, frames)?,
        )?;
        Ok(h.f_add(&self.mlp.forward(&self.norm2.forward(&h)?)?)?)
    }
}

/// 2×2 merge of neighbouring patches: LayerNorm (before the shuffle over `hidden`, or after it
/// over `4·hidden` for the DeepStack mergers), then Linear–GELU–Linear to the text width.
#[derive(Debug)]
struct PatchMerger {
    norm: LayerNorm,
    mlp: Mlp,
    merged_dim: i64,
    postshuffle_norm: bool,
}

impl PatchMerger {
    fn new(p: Path, cfg: &VisionConfig, postshuffle_norm: bool) -> Result<Self> {
        let merged_dim = cfg.hidden_size * cfg.spatial_merge_size * cfg.spatial_merge_size;
        let norm_dim = if postshuffle_norm {
            merged_dim
        } else {
            cfg.hidden_size
        };
        Ok(Self {
            norm: LayerNorm::new(&p / "norm", norm_dim, 1e-6)?,
            mlp: Mlp::new(
                p,
                (merged_dim, merged_dim, cfg.out_hidden_size),
                Activation::Gelu,
            )?,
            merged_dim,
            postshuffle_norm,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let merged = if self.postshuffle_norm {
            self.norm.forward(&x.f_reshape([-1, self.merged_dim])?)?
        } else {
            self.norm.forward(x)?.f_reshape([-1, self.merged_dim])?
        };
        self.mlp.forward(&merged)
    }
}

#[derive(Debug)]
pub struct VisionModel {
    patch_embed: PatchEmbed,
    pos_embed: Embedding,
    blocks: Vec<Shared<VisionBlock>>,
    merger: PatchMerger,
    deepstack_merger_list: Vec<PatchMerger>,
    /// `[head_dim / 4]`: inverse frequencies of the 2-D rotary (each axis gets half the
    /// rotary width).
    rotary_inv_freq: Tensor,
    pub config: VisionConfig,
    /// Recompute each block during backward instead of keeping its activations.
    checkpoint_blocks: bool,
}

impl VisionModel {
    pub fn new(p: Path, cfg: &VisionConfig) -> Result<Self> {
        let act = Activation::from_hf(&cfg.hidden_act).ok_or_else(|| {
            ModelError::input(format!(
                "unsupported vision hidden_act `{}`",
                cfg.hidden_act
            ))
        })?;
        let rotary_dim = cfg.head_dim() / 2;
        let exponent = Tensor::f_arange_start_step(0, rotary_dim, 2, (Kind::Float, p.device()))?
            .f_div_scalar(rotary_dim as f64)?;
        let theta = cfg.rope_theta_resolved;
        if !(theta.is_finite() && theta > 0.0) {
            return Err(ModelError::input(format!(
                "vision RoPE θ {theta} is not a positive number (config not resolved?)"
            )));
        }
        let rotary_inv_freq = Tensor::f_pow_scalar(theta, &exponent)?.f_reciprocal()?;
        Ok(Self {
            patch_embed: PatchEmbed::new(&p / "patch_embed" / "proj", cfg)?,
            pos_embed: Embedding::new(
                &p / "pos_embed",
                cfg.num_position_embeddings,
                cfg.hidden_size,
            )?,
            blocks: (0..cfg.depth)
                .map(|i| Ok(Shared::new(VisionBlock::new(&p / "blocks" / i, cfg, act)?)))
                .collect::<Result<_>>()?,
            merger: PatchMerger::new(&p / "merger", cfg, false)?,
            deepstack_merger_list: (0..cfg.deepstack_visual_indexes.len())
                .map(|i| PatchMerger::new(&p / "deepstack_merger_list" / i, cfg, true))
                .collect::<Result<_>>()?,
            rotary_inv_freq,
            config: cfg.clone(),
            checkpoint_blocks: false,
        })
    }

    /// With `on`, a training forward keeps only each block's input and recomputes the block
    /// during backward (activation checkpointing); the numbers are the same.
    pub fn set_activation_checkpointing(&mut self, on: bool) {
        self.checkpoint_blocks = on;
    }

    /// Number of merged (LLM) tokens of an image grid.
    pub fn merged_tokens(&self, grid: GridThw) -> i64 {
        let m = self.config.spatial_merge_size;
        grid[0] * grid[1] * grid[2] / (m * m)
    }

    /// Encodes `pixel_values` `[Σ t·h·w, C·T·P·P]` of the images with these grids.
    pub fn forward(&self, pixel_values: &Tensor, grids: &[GridThw]) -> Result<VisionOutput> {
        self.check_inputs(pixel_values, grids)?;
        let x = self.patch_embed.forward(pixel_values)?;
        let x = x.f_add(&self.position_embeddings(grids)?)?;
        let (cos, sin) = self.rotary(grids)?;
        let frames: Vec<i64> = grids
            .iter()
            .flat_map(|g| std::iter::repeat_n(g[1] * g[2], g[0] as usize))
            .collect();
        let mut x = x;
        let mut deepstack = Vec::new();
        for (i, block) in self.blocks.iter().enumerate() {
            x = if self.checkpoint_blocks {
                let (block, frames) = (block.clone(), frames.clone());
                recompute::checkpoint(&[&x, &cos, &sin], 1, move |xs| {
                    let y = block.forward(&xs[0], &xs[1], &xs[2], &frames);
                    Ok(vec![y.map_err(|e| e.to_string())?])
                })?
                .remove(0)
            } else {
                block.forward(&x, &cos, &sin, &frames)?
            };
            if let Some(level) = self
                .config
                .deepstack_visual_indexes
                .iter()
                .position(|&d| d == i as i64)
            {
                deepstack.push(self.deepstack_merger_list[level].forward(&x)?);
            }
        }
        Ok(VisionOutput {
            image_embeds: self.merger.forward(&x)?,
            deepstack,
        })
    }

    fn check_inputs(&self, pixel_values: &Tensor, grids: &[GridThw]) -> Result<()> {
        let m = self.config.spatial_merge_size;
        if let Some(g) = grids
            .iter()
            .find(|g| g.iter().any(|&d| d <= 0) || g[1] % m != 0 || g[2] % m != 0)
        {
            return Err(ModelError::input(format!(
                "image grid {g:?}: t, h, w must be positive and h, w multiples of the merge size {m}"
            )));
        }
        let tokens: i64 = grids.iter().map(|g| g[0] * g[1] * g[2]).sum();
        let expected = [tokens, self.config.patch_dim()];
        if pixel_values.size() != expected {
            return Err(ModelError::input(format!(
                "pixel_values has shape {:?}, the image grids {grids:?} need {expected:?}",
                pixel_values.size()
            )));
        }
        Ok(())
    }

    /// The learned `side × side` position table, bilinearly resampled to each image's patch
    /// grid (corners aligned), repeated over frames and put in merge-block order. Computed once
    /// per distinct grid: a batch of same-sized camera frames costs one resampling, not one per
    /// image (its ~25 small ops and their backward each).
    fn position_embeddings(&self, grids: &[GridThw]) -> Result<Tensor> {
        let mut distinct: Vec<(GridThw, Tensor)> = Vec::new();
        let mut per_image = Vec::with_capacity(grids.len());
        for &grid in grids {
            let pe = match distinct.iter().find(|(g, _)| *g == grid) {
                Some((_, pe)) => pe.shallow_clone(),
                None => {
                    let pe = self.position_embedding(grid)?;
                    distinct.push((grid, pe.shallow_clone()));
                    pe
                }
            };
            per_image.push(pe);
        }
        Ok(Tensor::f_cat(&per_image, 0)?)
    }

    /// [`Self::position_embeddings`] of one image.
    fn position_embedding(&self, [t, h, w]: GridThw) -> Result<Tensor> {
        let side = self.config.grid_per_side();
        let m = self.config.spatial_merge_size;
        let weight = &self.pos_embed.weight;
        // coordinates of each patch row / column on the table, and its 2 neighbours
        let axis = |n: i64| -> Result<(Tensor, Tensor, Tensor)> {
            let pos =
                Tensor::f_linspace(0.0, (side - 1) as f64, n, (Kind::Float, weight.device()))?;
            let lo = pos.f_to_kind(Kind::Int64)?;
            let hi = lo.f_add_scalar(1)?.f_clamp_max(side - 1)?;
            let frac = pos.f_sub(&lo)?;
            Ok((lo, hi, frac))
        };
        let (h_lo, h_hi, dh) = axis(h)?;
        let (w_lo, w_hi, dw) = axis(w)?;
        let corner = |rows: &Tensor, cols: &Tensor| -> Result<Tensor> {
            let idx = rows
                .f_mul_scalar(side)?
                .f_unsqueeze(1)?
                .f_add(&cols.f_unsqueeze(0)?)?
                .f_flatten(0, 1)?;
            Ok(weight.f_index_select(0, &idx)?)
        };
        let outer = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
            Ok(a.f_unsqueeze(1)?
                .f_mul(&b.f_unsqueeze(0)?)?
                .f_flatten(0, 1)?
                .f_unsqueeze(1)?
                .f_to_kind(weight.kind())?)
        };
        let one_minus = |t: &Tensor| t.f_neg()?.f_add_scalar(1.0);
        let (ndh, ndw) = (one_minus(&dh)?, one_minus(&dw)?);
        let pe = corner(&h_lo, &w_lo)?
            .f_mul(&outer(&ndh, &ndw)?)?
            .f_add(&corner(&h_lo, &w_hi)?.f_mul(&outer(&ndh, &dw)?)?)?
            .f_add(&corner(&h_hi, &w_lo)?.f_mul(&outer(&dh, &ndw)?)?)?
            .f_add(&corner(&h_hi, &w_hi)?.f_mul(&outer(&dh, &dw)?)?)?;
        let d = pe.size()[1];
        let pe = pe
            .f_repeat([t, 1])?
            .f_view([t, h / m, m, w / m, m, d])?
            .f_permute([0, 1, 3, 2, 4, 5])?
            .f_reshape([t * h * w, d])?;
        Ok(pe)
    }

    /// Cos/sin `[S, 1, head_dim]` (f32) of the 2-D rotary: the first half of the rotary width
    /// encodes the patch row, the second half the column.
    fn rotary(&self, grids: &[GridThw]) -> Result<(Tensor, Tensor)> {
        let m = self.config.spatial_merge_size;
        let mut rows = Vec::new();
        let mut cols = Vec::new();
        for &[t, h, w] in grids {
            for _ in 0..t {
                for br in 0..h / m {
                    for bc in 0..w / m {
                        for ir in 0..m {
                            for ic in 0..m {
                                rows.push(br * m + ir);
                                cols.push(bc * m + ic);
                            }
                        }
                    }
                }
            }
        }
        let device = self.rotary_inv_freq.device();
        let angle = |pos: &[i64]| -> Result<Tensor> {
            let pos = Tensor::f_from_slice(pos)?
                .f_to_device(device)?
                .f_to_kind(Kind::Float)?;
            Ok(pos
                .f_unsqueeze(1)?
                .f_mul(&self.rotary_inv_freq.f_unsqueeze(0)?)?)
        };
        let freqs = Tensor::f_cat(&[angle(&rows)?, angle(&cols)?], 1)?;
        let emb = Tensor::f_cat(&[&freqs, &freqs], 1)?.f_unsqueeze(1)?;
        Ok((emb.f_cos()?, emb.f_sin()?))
    }
}
