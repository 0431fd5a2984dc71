//! DA3's 2-D rotary embedding (`RotaryPositionEmbedding2D`): the first half of each head's
//! channels rotates with the token's row, the second half with its column; within each half the
//! HF `rotate_half` convention applies with frequencies `1 / freq^(2i / half)`.
//!
//! Positions: patch `(y, x)` sits at `(y + 1, x + 1)` and the class/camera token at `(0, 0)` for
//! per-view attention. Cross-view attention uses `(1, 1)` for every patch and `(0, 0)` for the
//! special token ("no-diff" positions), so only the token kind is encoded there.

use crate::nn::rotate_half;
use crate::Result;
use tch::{Device, Kind, Tensor};

/// cos/sin per token for both halves, shaped `[1, 1, N, half]` to broadcast over `[B, H, N, D/2]`.
#[derive(Debug)]
pub struct RopeTables {
    cos_y: Tensor,
    sin_y: Tensor,
    cos_x: Tensor,
    sin_x: Tensor,
}

impl RopeTables {
    /// Tables for one view of `rows × cols` patches plus the leading special token; `no_diff`
    /// gives the cross-view positions. `repeat` tiles them for `repeat` views in one sequence.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        head_dim: i64,
        freq: f64,
        rows: i64,
        cols: i64,
        no_diff: bool,
        repeat: i64,
        kind: Kind,
        device: Device,
    ) -> Result<Self> {
        let half = head_dim / 2;
        let n = rows * cols;
        let opts = (Kind::Int64, device);
        let (ys, xs) = if no_diff {
            let ones = Tensor::f_ones([n], opts)?;
            (ones.shallow_clone(), ones)
        } else {
            let idx = Tensor::f_arange(n, opts)?;
            (
                idx.f_floor_divide_scalar(cols)?.f_add_scalar(1)?,
                idx.f_remainder(cols)?.f_add_scalar(1)?,
            )
        };
        let zero = Tensor::f_zeros([1], opts)?;
        let ys = Tensor::f_cat(&[&zero, &ys], 0)?.f_repeat([repeat])?;
        let xs = Tensor::f_cat(&[&zero, &xs], 0)?.f_repeat([repeat])?;
        let max_pos = rows.max(cols) + 1;
        let (cos, sin) = frequency_tables(half, max_pos, freq, kind, device)?;
        let pick = |table: &Tensor, pos: &Tensor| -> Result<Tensor> {
            Ok(table
                .f_index_select(0, pos)?
                .f_unsqueeze(0)?
                .f_unsqueeze(0)?)
        };
        Ok(Self {
            cos_y: pick(&cos, &ys)?,
            sin_y: pick(&sin, &ys)?,
            cos_x: pick(&cos, &xs)?,
            sin_x: pick(&sin, &xs)?,
        })
    }

    /// Rotates `t: [B, H, N, D]`.
    pub fn apply(&self, t: &Tensor) -> Result<Tensor> {
        let half = t.size()[3] / 2;
        let vertical = t.f_narrow(3, 0, half)?;
        let horizontal = t.f_narrow(3, half, half)?;
        let rot = |x: &Tensor, cos: &Tensor, sin: &Tensor| -> Result<Tensor> {
            Ok(x.f_mul(cos)?.f_add(&rotate_half(x)?.f_mul(sin)?)?)
        };
        Ok(Tensor::f_cat(
            &[
                rot(&vertical, &self.cos_y, &self.sin_y)?,
                rot(&horizontal, &self.cos_x, &self.sin_x)?,
            ],
            3,
        )?)
    }
}

/// `cos`/`sin` of `position · inv_freq` for positions `0..len`, `[len, dim]`, computed as the
/// package does: angles in f32, cast to the model dtype, then cos/sin.
fn frequency_tables(
    dim: i64,
    len: i64,
    base: f64,
    kind: Kind,
    device: Device,
) -> Result<(Tensor, Tensor)> {
    let exponents = Tensor::f_arange_start_step(0, dim, 2, (Kind::Int64, device))?
        .f_to_kind(Kind::Float)?
        .f_div_scalar(dim as f64)?;
    let inv_freq = Tensor::f_pow_scalar(base, &exponents)?.f_reciprocal()?;
    let positions = Tensor::f_arange(len, (Kind::Float, device))?;
    let angles = positions
        .f_unsqueeze(1)?
        .f_mul(&inv_freq.f_unsqueeze(0)?)?
        .f_to_kind(kind)?;
    let angles = Tensor::f_cat(&[&angles, &angles], -1)?;
    Ok((angles.f_cos()?, angles.f_sin()?))
}
