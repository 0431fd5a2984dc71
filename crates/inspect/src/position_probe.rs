//! A linear read-out of 3-D position from frozen hidden states: ridge regression from a
//! checkpoint's features (H_vis, or the final states of the image tokens) to the xyz of the
//! object an instruction names, fitted on one set of episodes and scored on held-out ones.
//! How much of "where is the bowl" a linear map reads from H_vis is the question the visual
//! CoT's teacher should change (DualCoT-VLA's claim: the visual stream carries 3-D geometry).

use crate::{InspectError, Result};
use tch::{Device, Kind, Tensor};

/// Ridge penalties tried, relative to the mean squared singular value of the standardised
/// features (so the grid means the same for any feature width).
pub const LAMBDAS: [f64; 7] = [1e-4, 1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0];

/// A fitted linear map `y = ((x − mean) / std) · w + b`.
pub struct Ridge {
    mean: Tensor,
    std: Tensor,
    w: Tensor,
    b: Tensor,
    /// The penalty chosen on the validation split, relative (see [`LAMBDAS`]).
    pub lambda: f64,
}

fn check_rows(x: &Tensor, y: &Tensor) -> Result<()> {
    let (xs, ys) = (x.size(), y.size());
    if xs.len() != 2 || ys.len() != 2 || xs[0] != ys[0] || xs[0] < 2 {
        return Err(InspectError::Input(format!(
            "a probe needs [N, d] features and [N, k] targets with N >= 2, got {xs:?} and {ys:?}"
        )));
    }
    Ok(())
}

/// The solutions for every relative penalty in `lambdas`, from one SVD of the standardised
/// features `X = U S Vᵀ`: `w(λ) = V diag(s / (s² + λ·mean(s²))) Uᵀ (y − ȳ)`.
fn fit_all(x: &Tensor, y: &Tensor, lambdas: &[f64]) -> Result<Vec<Ridge>> {
    check_rows(x, y)?;
    let x = x.f_to_kind(Kind::Double)?;
    let y = y.f_to_kind(Kind::Double)?;
    let mean = x.f_mean_dim(0, false, Kind::Double)?;
    // a feature constant over the frames carries nothing: keep its scale 1 instead of 0
    let sd = x.f_std_dim(0, false, false)?;
    let std = sd.f_where_self(&sd.f_gt(1e-8)?, &Tensor::from(1.0f64))?;
    let xs = (&x - &mean) / &std;
    let b = y.f_mean_dim(0, false, Kind::Double)?;
    let yc = &y - &b;
    // reduced SVD: U [N, r], S [r], V [d, r]
    let (u, s, v) = xs.f_svd(true, true)?;
    let uty = u.f_transpose(0, 1)?.f_matmul(&yc)?;
    let scale = s.f_square()?.f_mean(Kind::Double)?.f_double_value(&[])?;
    lambdas
        .iter()
        .map(|&l| {
            let d = (&s / (s.f_square()? + l * scale)).f_unsqueeze(1)?;
            let w = v.f_matmul(&(&uty * d))?;
            Ok(Ridge {
                mean: mean.shallow_clone(),
                std: std.shallow_clone(),
                w,
                b: b.shallow_clone(),
                lambda: l,
            })
        })
        .collect()
}

impl Ridge {
    /// Fits on `x`/`y` `[N, d]`/`[N, k]`, choosing the penalty with the lowest mean error on
    /// the rows where `val` is true, then refitting on every row at that penalty.
    pub fn fit(x: &Tensor, y: &Tensor, val: &[bool]) -> Result<Ridge> {
        check_rows(x, y)?;
        if val.len() as i64 != x.size()[0] || !val.iter().any(|v| *v) || val.iter().all(|v| *v) {
            return Err(InspectError::Input(format!(
                "the validation split must mark some but not all of the {} rows",
                x.size()[0]
            )));
        }
        let rows = |keep: bool| {
            let idx: Vec<i64> = (0..val.len() as i64)
                .filter(|&i| val[i as usize] == keep)
                .collect();
            Tensor::from_slice(&idx)
        };
        let (tr, va) = (rows(false), rows(true));
        let candidates = fit_all(
            &x.f_index_select(0, &tr)?,
            &y.f_index_select(0, &tr)?,
            &LAMBDAS,
        )?;
        let (xv, yv) = (x.f_index_select(0, &va)?, y.f_index_select(0, &va)?);
        let mut best = (f64::INFINITY, LAMBDAS[0]);
        for r in &candidates {
            let e = mean_distance(&r.predict(&xv)?, &yv)?;
            if e < best.0 {
                best = (e, r.lambda);
            }
        }
        fit_all(x, y, &[best.1])?
            .pop()
            .ok_or_else(|| InspectError::Input("no ridge solution".into()))
    }

    /// `[N, k]` predictions (f64) for features `[N, d]`.
    pub fn predict(&self, x: &Tensor) -> Result<Tensor> {
        let xs = (x.f_to_kind(Kind::Double)? - &self.mean) / &self.std;
        Ok(xs.f_matmul(&self.w)? + &self.b)
    }
}

/// Mean Euclidean distance between rows of `pred` and `target` `[N, k]`.
pub fn mean_distance(pred: &Tensor, target: &Tensor) -> Result<f64> {
    let d = (pred.f_to_kind(Kind::Double)? - target.f_to_kind(Kind::Double)?)
        .f_square()?
        .f_sum_dim_intlist(1, false, Kind::Double)?
        .f_sqrt()?;
    Ok(d.f_mean(Kind::Double)?.f_double_value(&[])?)
}

/// Per row, the mean of the training targets that share its group (e.g. its instruction):
/// what a read-out knowing only the task would say. Groups unseen in training get the overall
/// training mean.
pub fn group_mean_prediction(
    train_y: &Tensor,
    train_groups: &[usize],
    groups: &[usize],
) -> Result<Tensor> {
    let y = train_y.f_to_kind(Kind::Double)?.f_to_device(Device::Cpu)?;
    let overall = y.f_mean_dim(0, false, Kind::Double)?;
    let mut rows = Vec::with_capacity(groups.len());
    for g in groups {
        let idx: Vec<i64> = train_groups
            .iter()
            .enumerate()
            .filter(|(_, tg)| *tg == g)
            .map(|(i, _)| i as i64)
            .collect();
        rows.push(if idx.is_empty() {
            overall.shallow_clone()
        } else {
            y.f_index_select(0, &Tensor::from_slice(&idx))?
                .f_mean_dim(0, false, Kind::Double)?
        });
    }
    Ok(Tensor::f_stack(&rows, 0)?)
}

/// How alike the M query states of a frame are: the mean cosine similarity over the M(M−1)/2
/// pairs, averaged over the frames of `h` `[N, M, d]`. 1 means the queries collapsed to one
/// state (the M slots carry one vector's worth); near 0, they point different ways.
pub fn query_similarity(h: &Tensor) -> Result<f64> {
    let s = h.size();
    if s.len() != 3 || s[1] < 2 {
        return Err(InspectError::Input(format!(
            "query states must be [N, M >= 2, d], got {s:?}"
        )));
    }
    let m = s[1];
    let h = h.f_to_kind(Kind::Double)?;
    let unit = &h / h.f_norm_scalaropt_dim(2.0, [2], true)?.f_clamp_min(1e-12)?;
    let gram = unit.f_matmul(&unit.f_transpose(1, 2)?)?;
    // the sum over all pairs (i, j) less the diagonal's M ones, halved
    let pairs = (gram.f_sum_dim_intlist([1, 2].as_slice(), false, Kind::Double)? - m as f64) / 2.0;
    let per_frame = pairs / (m * (m - 1) / 2) as f64;
    Ok(per_frame.f_mean(Kind::Double)?.f_double_value(&[])?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn randn(shape: &[i64], seed: i64) -> Tensor {
        let _seeded = policy::rng::seed_global(seed);
        Tensor::randn(shape, (Kind::Double, Device::Cpu))
    }

    #[test]
    fn recovers_a_linear_map_and_ignores_noise_features() {
        let x = randn(&[400, 30], 1);
        let w = randn(&[30, 3], 2);
        let y = x.matmul(&w) + 0.5;
        let val: Vec<bool> = (0..400).map(|i| i % 5 == 0).collect();
        let r = Ridge::fit(&x, &y, &val).unwrap();
        let e = mean_distance(&r.predict(&x).unwrap(), &y).unwrap();
        assert!(
            e < 1e-2 * mean_distance(&y, &y.zeros_like()).unwrap(),
            "{e}"
        );
        // features unrelated to the targets read nothing out of sample
        let noise = randn(&[400, 30], 3);
        let r = Ridge::fit(&noise, &y, &val).unwrap();
        let x_new = randn(&[200, 30], 4);
        let y_new = x_new.matmul(&w) + 0.5;
        let probe = mean_distance(&r.predict(&x_new).unwrap(), &y_new).unwrap();
        let mean = y.mean_dim(0, true, Kind::Double).expand_as(&y_new);
        let base = mean_distance(&mean, &y_new).unwrap();
        assert!(probe > 0.95 * base, "noise probe {probe} vs mean {base}");
    }

    #[test]
    fn group_means_and_similarity() {
        let y = Tensor::from_slice(&[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 10.0, 0.0, 0.0]).view([3, 3]);
        let p = group_mean_prediction(&y, &[0, 0, 1], &[1, 0, 7]).unwrap();
        let want = Tensor::from_slice(&[10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 4.0, 2.0 / 3.0, 2.0 / 3.0])
            .view([3, 3]);
        assert!(p.allclose(&want, 1e-12, 1e-12, false));
        // identical queries: 1; orthogonal ones: 0
        let same = Tensor::ones([2, 4, 8], (Kind::Float, Device::Cpu));
        assert!((query_similarity(&same).unwrap() - 1.0).abs() < 1e-9);
        let eye = Tensor::eye(4, (Kind::Float, Device::Cpu)).unsqueeze(0);
        assert!(query_similarity(&eye).unwrap().abs() < 1e-9);
        assert!(query_similarity(&Tensor::ones([2, 1, 8], (Kind::Float, Device::Cpu))).is_err());
    }
}
