//! The DA3 encoder (`DinoVisionTransformer` of `depth-anything-3==0.1.1`): patch embedding,
//! class token, learned position embedding interpolated to the patch grid, then the blocks —
//! per view until `alt_start`, where the camera token replaces the class token, and from there
//! odd blocks attend across all views of a sample. A requested layer's output is the patch
//! tokens of `[last per-view output, norm(x)]` (`cat_token`) or `norm(x)`.

use super::block::{Block, DEFAULT_EPS};
use super::config::Da3Config;
use super::rope::RopeTables;
use super::views::{
    gather_views, inverse_order, reference_first_order, select_reference_view, RefViewStrategy,
    MIN_VIEWS_FOR_SELECTION,
};
use crate::nn::{weight_init, LayerNorm};
use crate::{ModelError, Result};
use tch::nn::{Init, Path};
use tch::{Kind, Tensor};

/// The package's `interpolate_offset` (a DINO-era kludge kept for its numerics).
const INTERPOLATE_OFFSET: f64 = 0.1;

#[derive(Debug)]
pub struct Da3Encoder {
    pub config: Da3Config,
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls_token: Tensor,
    /// `[1, 2, C]`: reference-view and source-view camera tokens (alternating models only).
    camera_token: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

impl Da3Encoder {
    /// Builds the encoder under `p` with the package's parameter names (`blocks.0.attn.qkv`...).
    pub fn new(p: Path, cfg: &Da3Config) -> Result<Self> {
        cfg.validate().map_err(ModelError::input)?;
        let d = cfg.embed_dim;
        let ps = cfg.patch_size;
        let grid = cfg.pos_grid();
        let pe = &p / "patch_embed" / "proj";
        let small = Init::Randn {
            mean: 0.,
            stdev: 0.02,
        };
        let blocks = (0..cfg.depth)
            .map(|i| Block::new(&p / "blocks" / i, cfg, i))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_weight: pe.f_var("weight", &[d, 3, ps, ps], weight_init())?,
            patch_bias: pe.f_var("bias", &[d], Init::Const(0.))?,
            cls_token: p.f_var("cls_token", &[1, 1, d], small)?,
            camera_token: if cfg.alternating() {
                Some(p.f_var("camera_token", &[1, 2, d], small)?)
            } else {
                None
            },
            pos_embed: p.f_var("pos_embed", &[1, grid * grid + 1, d], small)?,
            blocks,
            norm: LayerNorm::new(&p / "norm", d, DEFAULT_EPS)?,
            config: cfg.clone(),
        })
    }

    /// Width of one layer's features.
    pub fn feature_dim(&self) -> i64 {
        self.config.feature_dim()
    }

    /// Features of `layers` (block indices) for normalised images `[B, S, 3, H, W]` with H and W
    /// multiples of the patch size: one `[B, S, (H/p)(W/p), feature_dim]` tensor per layer, in
    /// the order asked. Three or more views choose a reference view with `strategy`.
    pub fn forward_layers(
        &self,
        images: &Tensor,
        layers: &[usize],
        strategy: RefViewStrategy,
    ) -> Result<Vec<Tensor>> {
        let cfg = &self.config;
        let size = images.size();
        if size.len() != 5 || size[2] != 3 {
            return Err(ModelError::input(format!(
                "DA3 expects images [B, S, 3, H, W], got {size:?}"
            )));
        }
        let (b, views, h, w) = (size[0], size[1], size[3], size[4]);
        let p = cfg.patch_size;
        if h % p != 0 || w % p != 0 || h == 0 || w == 0 {
            return Err(ModelError::input(format!(
                "image size {h}x{w} is not a positive multiple of the patch size {p}"
            )));
        }
        if let Some(&l) = layers.iter().find(|&&l| l >= cfg.depth) {
            return Err(ModelError::input(format!(
                "layer {l} requested, the encoder has blocks 0..{}",
                cfg.depth
            )));
        }
        let (rows, cols) = (h / p, w / p);
        let kind = self.pos_embed.kind();
        let mut x = self.tokens(&images.f_to_kind(kind)?, rows, cols)?; // [B, S, N, C]
        let n = x.size()[2];
        let d = cfg.embed_dim;
        let hd = cfg.head_dim();
        let dev = x.device();
        let any_rope = (0..cfg.depth).any(|i| cfg.rope(i));
        let tables = |no_diff, repeat| -> Result<Option<RopeTables>> {
            any_rope
                .then(|| RopeTables::new(hd, cfg.rope_freq, rows, cols, no_diff, repeat, kind, dev))
                .transpose()
        };
        let local_rope = tables(false, 1)?;
        let global_rope = if cfg.alternating() {
            tables(true, views)?
        } else {
            None
        };

        let mut order: Option<Vec<Vec<i64>>> = None;
        let mut local_x: Option<Tensor> = None;
        let mut outputs: Vec<(usize, Tensor)> = Vec::new();
        for (i, blk) in self.blocks.iter().enumerate() {
            let i64i = i as i64;
            if cfg.alternating() && i64i == cfg.alt_start - 1 && views >= MIN_VIEWS_FOR_SELECTION {
                let chosen: Vec<i64> = select_reference_view(&x, strategy)?.try_into()?;
                let o = reference_first_order(&chosen, views);
                x = gather_views(&x, &o)?;
                local_x = local_x.map(|l| gather_views(&l, &o)).transpose()?;
                order = Some(o);
            }
            if let (Some(cam), true) = (&self.camera_token, i64i == cfg.alt_start) {
                let reference = cam.f_narrow(1, 0, 1)?.f_expand([b, 1, d], false)?;
                let source = cam.f_narrow(1, 1, 1)?.f_expand([b, views - 1, d], false)?;
                let cam = Tensor::f_cat(&[reference, source], 1)?.f_unsqueeze(2)?;
                x = Tensor::f_cat(&[cam, x.f_narrow(2, 1, n - 1)?], 2)?;
            }
            if cfg.is_global(i) {
                let y = blk.forward(&x.f_reshape([b, views * n, d])?, global_rope.as_ref())?;
                x = y.f_reshape([b, views, n, d])?;
            } else {
                let y = blk.forward(&x.f_reshape([b * views, n, d])?, local_rope.as_ref())?;
                x = y.f_reshape([b, views, n, d])?;
                local_x = Some(x.shallow_clone());
            }
            if layers.contains(&i) {
                let out = match (&local_x, cfg.cat_token) {
                    (Some(l), true) => Tensor::f_cat(&[l, &x], -1)?,
                    _ => x.shallow_clone(),
                };
                let out = match &order {
                    Some(o) => gather_views(&out, &inverse_order(o))?,
                    None => out,
                };
                outputs.push((i, out));
            }
        }
        layers
            .iter()
            .map(|l| {
                let out = outputs
                    .iter()
                    .find(|(i, _)| i == l)
                    .map(|(_, t)| t)
                    .ok_or_else(|| ModelError::input(format!("layer {l} was not computed")))?;
                self.finish(out)
            })
            .collect()
    }

    /// Patch tokens of one block output, normalised as `get_intermediate_layers` does.
    fn finish(&self, out: &Tensor) -> Result<Tensor> {
        let d = self.config.embed_dim;
        let normed = if out.size()[3] == d {
            self.norm.forward(out)?
        } else {
            Tensor::f_cat(
                &[
                    out.f_narrow(3, 0, d)?,
                    self.norm.forward(&out.f_narrow(3, d, d)?)?,
                ],
                -1,
            )?
        };
        let n = normed.size()[2];
        Ok(normed.f_narrow(2, 1, n - 1)?)
    }

    /// `[B, S, 1 + rows·cols, C]`: class token + patch embeddings, plus position embeddings.
    fn tokens(&self, images: &Tensor, rows: i64, cols: i64) -> Result<Tensor> {
        let s = images.size();
        let (b, views) = (s[0], s[1]);
        let d = self.config.embed_dim;
        let p = self.config.patch_size;
        let flat = images.f_reshape([b * views, 3, s[3], s[4]])?;
        let patches = flat
            .f_conv2d(
                &self.patch_weight,
                Some(&self.patch_bias),
                [p, p],
                [0, 0],
                [1, 1],
                1,
            )?
            .f_flatten(2, 3)?
            .f_transpose(1, 2)?;
        let cls = self.cls_token.f_expand([b * views, 1, d], false)?;
        let x = Tensor::f_cat(&[cls, patches], 1)?;
        let x = x.f_add(&self.position_embedding(rows, cols, x.kind())?)?;
        Ok(x.f_reshape([b, views, rows * cols + 1, d])?)
    }

    /// The learned embedding for a `rows × cols` grid: as stored for the native square grid,
    /// otherwise bicubic-resized in f32 with the package's scale factors `(n + 0.1) / M`.
    fn position_embedding(&self, rows: i64, cols: i64, kind: Kind) -> Result<Tensor> {
        let m = self.config.pos_grid();
        if rows * cols == m * m && rows == cols {
            return Ok(self.pos_embed.shallow_clone());
        }
        let d = self.config.embed_dim;
        let pos = self.pos_embed.f_to_kind(Kind::Float)?;
        let class = pos.f_narrow(1, 0, 1)?;
        let grid = pos
            .f_narrow(1, 1, m * m)?
            .f_reshape([1, m, m, d])?
            .f_permute([0, 3, 1, 2])?;
        let sy = (rows as f64 + INTERPOLATE_OFFSET) / m as f64;
        let sx = (cols as f64 + INTERPOLATE_OFFSET) / m as f64;
        // torch derives the output size as floor(input · scale) and keeps the scales for the
        // sampling grid; the package asserts that this lands on the patch grid
        let (oh, ow) = (
            (m as f64 * sy).floor() as i64,
            (m as f64 * sx).floor() as i64,
        );
        if (oh, ow) != (rows, cols) {
            return Err(ModelError::input(format!(
                "position embedding resize gives {oh}x{ow}, expected {rows}x{cols}"
            )));
        }
        let resized = grid
            .f_upsample_bicubic2d([oh, ow], false, sy, sx)?
            .f_permute([0, 2, 3, 1])?
            .f_reshape([1, rows * cols, d])?;
        Ok(Tensor::f_cat(&[class, resized], 1)?.f_to_kind(kind)?)
    }
}
