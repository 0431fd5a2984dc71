//! Reference-view selection for three or more views (`reference_view_selector.py`): before the
//! block preceding `alt_start`, one view per sample is chosen from its class tokens and moved to
//! the front (it gets the reference camera token); outputs are put back in the input order.

use crate::{ModelError, Result};
use tch::{Kind, Tensor};

/// The package's strategies; `saddle_balanced` is its default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RefViewStrategy {
    First,
    Middle,
    #[default]
    SaddleBalanced,
    SaddleSimRange,
}

impl std::str::FromStr for RefViewStrategy {
    type Err = ModelError;

    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "first" => Self::First,
            "middle" => Self::Middle,
            "saddle_balanced" => Self::SaddleBalanced,
            "saddle_sim_range" => Self::SaddleSimRange,
            other => {
                return Err(ModelError::input(format!(
                "unknown reference view strategy `{other}` (first, middle, saddle_balanced, saddle_sim_range)"
            )))
            }
        })
    }
}

/// The package selects a reference view only from this many views on (`THRESH_FOR_REF_SELECTION`).
pub const MIN_VIEWS_FOR_SELECTION: i64 = 3;

/// The chosen view per sample, `[B]` int64, from tokens `x: [B, S, N, C]`.
pub fn select_reference_view(x: &Tensor, strategy: RefViewStrategy) -> Result<Tensor> {
    let s = x.size();
    let (b, views) = (s[0], s[1]);
    let opts = (Kind::Int64, x.device());
    match strategy {
        _ if views <= 1 => return Ok(Tensor::f_zeros([b], opts)?),
        RefViewStrategy::First => return Ok(Tensor::f_zeros([b], opts)?),
        RefViewStrategy::Middle => return Ok(Tensor::f_full([b], views / 2, opts)?),
        _ => {}
    }
    let cls = x.f_select(2, 0)?; // [B, S, C]
    let norm = cls.f_norm_scalaropt_dim(2, [-1], true)?;
    let feat = cls.f_div(&norm)?;
    let sim = feat.f_matmul(&feat.f_transpose(1, 2)?)?; // [B, S, S]
    let eye = Tensor::f_eye(views, (sim.kind(), sim.device()))?.f_unsqueeze(0)?;
    let no_diag = sim.f_sub(&eye)?;
    Ok(match strategy {
        RefViewStrategy::SaddleBalanced => {
            let sim_score = no_diag
                .f_sum_dim_intlist(&[-1i64][..], false, no_diag.kind())?
                .f_div_scalar((views - 1) as f64)?;
            let feat_norm = cls.f_norm_scalaropt_dim(2, [-1], false)?;
            let feat_var = feat.f_var_dim(&[-1i64][..], true, false)?;
            let centred = |m: &Tensor| -> Result<Tensor> {
                let lo = m.f_amin([1], true)?;
                let hi = m.f_amax([1], true)?;
                let unit = m.f_sub(&lo)?.f_div(&hi.f_sub(&lo)?.f_add_scalar(1e-8)?)?;
                Ok(unit.f_sub_scalar(0.5)?.f_abs()?)
            };
            let score = centred(&sim_score)?
                .f_add(&centred(&feat_norm)?)?
                .f_add(&centred(&feat_var)?)?;
            score.f_argmin(1, false)?
        }
        _ => {
            let range = no_diag
                .f_amax([-1], false)?
                .f_sub(&no_diag.f_amin([-1], false)?)?;
            range.f_argmax(1, false)?
        }
    })
}

/// Per sample, the view order with `chosen[b]` first and the others in their order: `[B, S]`.
pub fn reference_first_order(chosen: &[i64], views: i64) -> Vec<Vec<i64>> {
    chosen
        .iter()
        .map(|&r| {
            std::iter::once(r)
                .chain((0..views).filter(|&v| v != r))
                .collect()
        })
        .collect()
}

/// `x[b, order[b][s]]` for `x: [B, S, ...]`.
pub fn gather_views(x: &Tensor, order: &[Vec<i64>]) -> Result<Tensor> {
    let rows = order
        .iter()
        .enumerate()
        .map(|(b, o)| {
            let idx = Tensor::f_from_slice(o)?.f_to_device(x.device())?;
            Ok(x.f_get(b as i64)?.f_index_select(0, &idx)?)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::f_stack(&rows, 0)?)
}

/// The inverse permutations of `order`.
pub fn inverse_order(order: &[Vec<i64>]) -> Vec<Vec<i64>> {
    order
        .iter()
        .map(|o| {
            let mut inv = vec![0; o.len()];
            for (pos, &v) in o.iter().enumerate() {
                inv[v as usize] = pos as i64;
            }
            inv
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_puts_reference_first_and_inverse_restores() {
        let order = reference_first_order(&[2, 0], 4);
        assert_eq!(order, vec![vec![2, 0, 1, 3], vec![0, 1, 2, 3]]);
        let x = Tensor::from_slice(&[0i64, 1, 2, 3, 10, 11, 12, 13]).view([2, 4]);
        let moved = gather_views(&x, &order).unwrap();
        assert_eq!(
            Vec::<i64>::try_from(moved.flatten(0, -1)).unwrap(),
            vec![2, 0, 1, 3, 10, 11, 12, 13]
        );
        let back = gather_views(&moved, &inverse_order(&order)).unwrap();
        assert_eq!(back.flatten(0, -1), x.flatten(0, -1));
    }
}
