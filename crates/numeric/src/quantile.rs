//! Sample quantiles by linear interpolation between the closest ranks: numpy's default
//! `method="linear"` (Hyndman & Fan's type 7). The q-quantile of n sorted samples x₀ ≤ … ≤ xₙ₋₁
//! sits at the virtual index h = (n − 1)·q and is x⌊h⌋ + (x⌊h⌋₊₁ − x⌊h⌋)·(h − ⌊h⌋), computed as
//! numpy's `_lerp` computes it, so the values agree with `np.quantile` / `np.percentile` to the
//! bit. The median is the 0.5-quantile: the middle sample, or the mean of the middle two.

/// Where the q-quantile of `n` sorted samples lies: the index of the order statistic at or
/// below it and the fraction of the way to the next one. `n` must be positive.
pub fn rank(n: usize, q: f64) -> (usize, f64) {
    let h = (n - 1) as f64 * q;
    let lo = (h.floor() as usize).min(n - 1);
    (lo, h - lo as f64)
}

/// `a + (b − a)·t` as numpy's `_lerp` computes it: from `b` backwards when `t ≥ 0.5`, so the
/// result is exact at both ends.
pub fn lerp(a: f64, b: f64, t: f64) -> f64 {
    let diff = b - a;
    if t >= 0.5 {
        b - diff * (1.0 - t)
    } else {
        a + diff * t
    }
}

/// The `q`-quantile (0 ≤ q ≤ 1) of samples sorted ascending; NaN when there are none.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let (lo, t) = rank(sorted.len(), q);
    let a = sorted[lo];
    let b = sorted.get(lo + 1).copied().unwrap_or(a);
    lerp(a, b, t)
}

/// The `q`-quantile of samples in any order (NaN when there are none).
pub fn quantile(samples: &[f64], q: f64) -> f64 {
    let mut sorted = samples.to_vec();
    sorted.sort_by(f64::total_cmp);
    quantile_sorted(&sorted, q)
}

/// The median of samples in any order (NaN when there are none).
pub fn median(samples: &[f64]) -> f64 {
    quantile(samples, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_like_numpy() {
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile_sorted(&x, 0.5), 3.0);
        assert!((quantile_sorted(&x, 0.1) - 1.4).abs() < 1e-12);
        assert!((quantile_sorted(&x, 0.9) - 4.6).abs() < 1e-12);
        assert_eq!(quantile_sorted(&x, 0.0), 1.0);
        assert_eq!(quantile_sorted(&x, 1.0), 5.0);
    }

    #[test]
    fn medians_of_odd_even_and_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
    }
}
