//! Per-dimension feature statistics and the normalisers built on them.
//!
//! - [`FeatureStats`]: min / max / mean / std / q01 / q99 / count per dimension, computed from rows
//!   ([`FeatureStats::compute`]), read from LeRobot's `meta/stats.json`
//!   ([`FeatureStats::from_lerobot`]) or pooled from per-episode statistics
//!   ([`FeatureStats::aggregate`], for v2.1's `meta/episodes_stats.jsonl`).
//! - [`NormMode`] and [`Normalizer`]: min-max and quantile scaling to [-1, 1] (the quantile one is
//!   openpi's pi0.5 normalisation and clamps), mean-std standardisation, identity; dimensions can
//!   opt out (e.g. the gripper of LIBERO actions in starVLA).
//! - [`NormalizationStats`]: the JSON file written next to a checkpoint, from which the server
//!   rebuilds the normaliser to unnormalise actions.

use numeric::quantile;
use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use tch::{Kind, Tensor};

use crate::{DataError, Result};

/// Ranges and standard deviations below this are treated as zero: the dimension normalises to 0
/// and unnormalises back to its (constant) value.
pub const EPS: f64 = 1e-8;

/// Statistics of one feature, one entry per dimension (`count` is the number of rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    /// Population standard deviation (divides by `count`, as numpy's default and LeRobot).
    pub std: Vec<f64>,
    /// 1st percentile; empty when the source had none (LeRobot files before v3.0).
    #[serde(default)]
    pub q01: Vec<f64>,
    /// 99th percentile; empty when the source had none.
    #[serde(default)]
    pub q99: Vec<f64>,
    pub count: u64,
}

/// Welford's running mean and sum of squared deviations, in f64.
#[derive(Clone, Copy)]
struct Running {
    mean: f64,
    m2: f64,
}

/// `np.quantile(values, q)` with numpy's default `method="linear"` ([`numeric::quantile`]):
/// the two order statistics around the rank found by selection rather than a full sort
/// (reorders `values`). `values` must not be empty.
fn quantile_linear(values: &mut [f32], q: f64) -> f64 {
    let (lo, gamma) = quantile::rank(values.len(), q);
    let (_, a, right) = values.select_nth_unstable_by(lo, f32::total_cmp);
    let a = *a as f64;
    let b = right
        .iter()
        .copied()
        .min_by(f32::total_cmp)
        .map_or(a, |v| v as f64);
    quantile::lerp(a, b, gamma)
}

/// Appends the numbers of a (possibly nested) JSON list to `out`; a bare number counts as a list
/// of one. False when something else is found.
fn flatten_numbers(value: &Value, out: &mut Vec<f64>) -> bool {
    match value {
        Value::Number(n) => match n.as_f64() {
            Some(x) => {
                out.push(x);
                true
            }
            None => false,
        },
        Value::Array(items) => items.iter().all(|v| flatten_numbers(v, out)),
        _ => false,
    }
}

impl FeatureStats {
    /// Number of dimensions (the length of `mean`).
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Whether both q01 and q99 are present.
    pub fn has_quantiles(&self) -> bool {
        !self.q01.is_empty() && !self.q99.is_empty()
    }

    /// Checks that every list has the same length (q01/q99 may be empty) and holds finite values.
    pub fn validate(&self) -> Result<()> {
        let d = self.dim();
        if d == 0 {
            return Err(DataError::input("feature stats have no dimensions"));
        }
        let lists: [(&str, &Vec<f64>, bool); 6] = [
            ("min", &self.min, false),
            ("max", &self.max, false),
            ("mean", &self.mean, false),
            ("std", &self.std, false),
            ("q01", &self.q01, true),
            ("q99", &self.q99, true),
        ];
        for (name, list, optional) in lists {
            if optional && list.is_empty() {
                continue;
            }
            if list.len() != d {
                return Err(DataError::input(format!(
                    "feature stats: '{name}' has {} values but 'mean' has {d}",
                    list.len()
                )));
            }
            if let Some(i) = list.iter().position(|v| !v.is_finite()) {
                return Err(DataError::input(format!(
                    "feature stats: '{name}'[{i}] is {} (not finite)",
                    list[i]
                )));
            }
        }
        if let Some(i) = self.std.iter().position(|&s| s < 0.0) {
            return Err(DataError::input(format!(
                "feature stats: 'std'[{i}] is negative ({})",
                self.std[i]
            )));
        }
        Ok(())
    }

    /// Statistics of `rows` (each one frame's values of the feature, all of the same length):
    /// min / max / mean / population std in one pass (Welford, f64) and exact q01 / q99 per
    /// dimension (numpy's default linear-interpolation percentile). Errors on no rows, rows of
    /// different lengths, and NaN or infinite values, naming the row (and dimension).
    pub fn compute<'a, I>(rows: I) -> Result<Self>
    where
        I: IntoIterator<Item = &'a [f32]>,
    {
        let mut dim = 0usize;
        let mut min = Vec::new();
        let mut max = Vec::new();
        let mut run: Vec<Running> = Vec::new();
        let mut columns: Vec<Vec<f32>> = Vec::new();
        let mut count = 0u64;
        for (r, row) in rows.into_iter().enumerate() {
            if r == 0 {
                dim = row.len();
                if dim == 0 {
                    return Err(DataError::input("feature stats: row 0 has no values"));
                }
                min = vec![f64::INFINITY; dim];
                max = vec![f64::NEG_INFINITY; dim];
                run = vec![Running { mean: 0.0, m2: 0.0 }; dim];
                columns = vec![Vec::new(); dim];
            } else if row.len() != dim {
                return Err(DataError::input(format!(
                    "feature stats: row {r} has {} values but row 0 has {dim} (ragged rows)",
                    row.len()
                )));
            }
            count += 1;
            let n = count as f64;
            for (d, &v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(DataError::input(format!(
                        "feature stats: row {r}, dim {d} is {v} (not finite)"
                    )));
                }
                let x = v as f64;
                min[d] = min[d].min(x);
                max[d] = max[d].max(x);
                let s = &mut run[d];
                let delta = x - s.mean;
                s.mean += delta / n;
                s.m2 += delta * (x - s.mean);
                columns[d].push(v);
            }
        }
        if count == 0 {
            return Err(DataError::input("feature stats: no rows"));
        }
        let n = count as f64;
        let mean = run.iter().map(|s| s.mean).collect();
        let std = run.iter().map(|s| (s.m2 / n).max(0.0).sqrt()).collect();
        let mut q01 = Vec::with_capacity(dim);
        let mut q99 = Vec::with_capacity(dim);
        for col in &mut columns {
            q01.push(quantile_linear(col, 0.01));
            q99.push(quantile_linear(col, 0.99));
        }
        Ok(FeatureStats {
            min,
            max,
            mean,
            std,
            q01,
            q99,
            count,
        })
    }

    /// Reads one feature of LeRobot's `meta/stats.json` (v3.0 entries hold `min`, `max`, `mean`,
    /// `std`, `count` (as `[n]`), `q01`, `q10`, `q50`, `q90`, `q99`; older files lack the
    /// quantiles, which are then left empty). `value` may be the whole file (an object keyed by
    /// feature, from which `key` is taken) or the feature's own entry (then `key` only names it in
    /// errors); this also reads the `stats` object of a v2.1 `episodes_stats.jsonl` line. Nested
    /// lists (image stats are shaped `[3, 1, 1]`) are flattened.
    pub fn from_lerobot(value: &Value, key: &str) -> Result<Self> {
        let entry = match value.get(key) {
            Some(v) => v,
            None if value.get("mean").is_some() => value,
            None => {
                return Err(DataError::input(format!(
                    "stats: no entry for feature '{key}'"
                )))
            }
        };
        let obj = entry.as_object().ok_or_else(|| {
            DataError::input(format!("stats for feature '{key}': not a JSON object"))
        })?;
        let list = |field: &str, required: bool| -> Result<Vec<f64>> {
            match obj.get(field) {
                None if !required => Ok(Vec::new()),
                None => Err(DataError::input(format!(
                    "stats for feature '{key}': missing field '{field}'"
                ))),
                Some(v) => {
                    let mut out = Vec::new();
                    if !flatten_numbers(v, &mut out) {
                        return Err(DataError::input(format!(
                            "stats for feature '{key}': field '{field}' is not a list of numbers"
                        )));
                    }
                    Ok(out)
                }
            }
        };
        let min = list("min", true)?;
        let max = list("max", true)?;
        let mean = list("mean", true)?;
        let std = list("std", true)?;
        let q01 = list("q01", false)?;
        let q99 = list("q99", false)?;
        let counts = list("count", true)?;
        let count = match counts.as_slice() {
            [n] if *n >= 0.0 && n.fract() == 0.0 && *n <= u64::MAX as f64 => *n as u64,
            _ => {
                return Err(DataError::input(format!(
                    "stats for feature '{key}': field 'count' must be one non-negative integer \
                     (or a list of one), got {}",
                    obj["count"]
                )))
            }
        };
        let stats = FeatureStats {
            min,
            max,
            mean,
            std,
            q01,
            q99,
            count,
        };
        stats.validate().map_err(|e| {
            DataError::input(format!("stats for feature '{key}': {}", plain_message(&e)))
        })?;
        Ok(stats)
    }

    /// Pools per-episode statistics: min / max / count exactly, mean as the count-weighted mean and
    /// std from the pooled (population) variance `sum n_i (std_i^2 + (mean_i - mean)^2) / N`.
    /// Quantiles cannot be pooled exactly; like LeRobot's `aggregate_stats`, each is the
    /// count-weighted mean of the parts' quantiles — left empty when any part lacks it.
    pub fn aggregate(parts: &[FeatureStats]) -> Result<Self> {
        let first = parts
            .first()
            .ok_or_else(|| DataError::input("aggregate stats: no parts"))?;
        let d = first.dim();
        for (i, p) in parts.iter().enumerate() {
            p.validate().map_err(|e| {
                DataError::input(format!("aggregate stats: part {i}: {}", plain_message(&e)))
            })?;
            if p.dim() != d {
                return Err(DataError::input(format!(
                    "aggregate stats: part {i} has {} dimensions but part 0 has {d}",
                    p.dim()
                )));
            }
        }
        let total: u64 = parts.iter().map(|p| p.count).sum();
        if total == 0 {
            return Err(DataError::input("aggregate stats: every part has count 0"));
        }
        let n = total as f64;
        // Parts with count 0 hold no frames; their min/max would be meaningless.
        let live: Vec<&FeatureStats> = parts.iter().filter(|p| p.count > 0).collect();
        let weighted = |f: &dyn Fn(&FeatureStats) -> &Vec<f64>| -> Vec<f64> {
            (0..d)
                .map(|k| live.iter().map(|p| p.count as f64 * f(p)[k]).sum::<f64>() / n)
                .collect()
        };
        let min = (0..d)
            .map(|k| live.iter().map(|p| p.min[k]).fold(f64::INFINITY, f64::min))
            .collect();
        let max = (0..d)
            .map(|k| {
                live.iter()
                    .map(|p| p.max[k])
                    .fold(f64::NEG_INFINITY, f64::max)
            })
            .collect();
        let mean = weighted(&|p| &p.mean);
        let std = (0..d)
            .map(|k| {
                let var = live
                    .iter()
                    .map(|p| {
                        let dm = p.mean[k] - mean[k];
                        p.count as f64 * (p.std[k] * p.std[k] + dm * dm)
                    })
                    .sum::<f64>()
                    / n;
                var.max(0.0).sqrt()
            })
            .collect();
        let q01 = if live.iter().all(|p| !p.q01.is_empty()) {
            weighted(&|p| &p.q01)
        } else {
            Vec::new()
        };
        let q99 = if live.iter().all(|p| !p.q99.is_empty()) {
            weighted(&|p| &p.q99)
        } else {
            Vec::new()
        };
        Ok(FeatureStats {
            min,
            max,
            mean,
            std,
            q01,
            q99,
            count: total,
        })
    }
}

/// The message of an error without the "invalid input: " prefix, for nesting.
fn plain_message(e: &DataError) -> String {
    match e {
        DataError::Input(m) => m.clone(),
        other => other.to_string(),
    }
}

/// How a feature is normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// `y = 2 (x - min) / (max - min) - 1`, to [-1, 1] over the data's range.
    MinMax,
    /// openpi's pi0.5 normalisation: `y = 2 (x - q01) / (q99 - q01) - 1`, clamped to [-1, 1].
    Quantile,
    /// `y = (x - mean) / std`.
    MeanStd,
    /// `y = x`.
    Identity,
}

/// One dimension's map `out = (in - a) * m + b`, clamped to [-1, 1] when `clamp`.
#[derive(Clone, Copy)]
struct Affine {
    a: f64,
    m: f64,
    b: f64,
    clamp: bool,
}

const PASS: Affine = Affine {
    a: 0.0,
    m: 1.0,
    b: 0.0,
    clamp: false,
};

/// A feature's normaliser: a mode, its statistics, and the dimensions passed through unchanged
/// (`keep[d] == true`). Build it with [`Normalizer::new`], which checks the statistics; the
/// methods check again, so a hand-built value with inconsistent fields errors rather than panics.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    pub mode: NormMode,
    pub stats: FeatureStats,
    /// `keep[d] == true`: dimension `d` is passed through unchanged in both directions.
    pub keep: Vec<bool>,
}

impl Normalizer {
    /// A normaliser over `stats.dim()` dimensions; `passthrough_dims` are left unchanged. Errors
    /// when a passthrough index is out of range, the statistics are inconsistent, or the mode
    /// needs statistics that are missing (quantile mode without q01/q99).
    pub fn new(mode: NormMode, stats: FeatureStats, passthrough_dims: &[usize]) -> Result<Self> {
        stats.validate()?;
        let d = stats.dim();
        let mut keep = vec![false; d];
        for &i in passthrough_dims {
            if i >= d {
                return Err(DataError::input(format!(
                    "normalizer: passthrough dimension {i} is out of range (the feature has {d} \
                     dimensions)"
                )));
            }
            keep[i] = true;
        }
        let n = Normalizer { mode, stats, keep };
        n.params(false)?;
        Ok(n)
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.stats.dim()
    }

    /// Whether `other` maps values as this one does: same mode and passthrough dimensions, and
    /// statistics equal to within 1e-9 (relative above 1, absolute below: a JSON round trip may
    /// move the last digit); the row count does not enter the maps.
    pub fn same_scaling(&self, other: &Normalizer) -> bool {
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-9 * x.abs().max(y.abs()).max(1.0))
        };
        let (a, b) = (&self.stats, &other.stats);
        self.mode == other.mode
            && self.keep == other.keep
            && close(&a.min, &b.min)
            && close(&a.max, &b.max)
            && close(&a.mean, &b.mean)
            && close(&a.std, &b.std)
            && close(&a.q01, &b.q01)
            && close(&a.q99, &b.q99)
    }

    /// The indices of the passthrough dimensions.
    pub fn passthrough_dims(&self) -> Vec<usize> {
        (0..self.keep.len()).filter(|&i| self.keep[i]).collect()
    }

    /// Per-dimension affine maps for normalising (`inverse == false`) or unnormalising.
    fn params(&self, inverse: bool) -> Result<Vec<Affine>> {
        let s = &self.stats;
        let d = s.dim();
        if self.keep.len() != d {
            return Err(DataError::input(format!(
                "normalizer: keep has {} entries but the stats have {d} dimensions",
                self.keep.len()
            )));
        }
        let need = |name: &str, list: &Vec<f64>| -> Result<()> {
            if list.len() == d {
                Ok(())
            } else if list.is_empty() && (name == "q01" || name == "q99") {
                Err(DataError::input(format!(
                    "normalizer: quantile mode needs q01/q99 statistics but '{name}' is missing \
                     (LeRobot stats before v3.0 have none; recompute the stats or use min_max)"
                )))
            } else {
                Err(DataError::input(format!(
                    "normalizer: '{name}' has {} values but the stats have {d} dimensions",
                    list.len()
                )))
            }
        };
        let range_map =
            |lo: &Vec<f64>, hi: &Vec<f64>, names: (&str, &str)| -> Result<Vec<Affine>> {
                need(names.0, lo)?;
                need(names.1, hi)?;
                (0..d)
                    .map(|k| {
                        if self.keep[k] {
                            return Ok(PASS);
                        }
                        let range = hi[k] - lo[k];
                        if range < 0.0 {
                            return Err(DataError::input(format!(
                                "normalizer: dim {k}: {} = {} is below {} = {}",
                                names.1, hi[k], names.0, lo[k]
                            )));
                        }
                        let clamp = self.mode == NormMode::Quantile;
                        Ok(if inverse {
                            Affine {
                                a: -1.0,
                                m: range / 2.0,
                                b: lo[k],
                                clamp: false,
                            }
                        } else if range < EPS {
                            Affine {
                                a: 0.0,
                                m: 0.0,
                                b: 0.0,
                                clamp,
                            }
                        } else {
                            Affine {
                                a: lo[k],
                                m: 2.0 / range,
                                b: -1.0,
                                clamp,
                            }
                        })
                    })
                    .collect()
            };
        match self.mode {
            NormMode::Identity => Ok(vec![PASS; d]),
            NormMode::MinMax => range_map(&s.min, &s.max, ("min", "max")),
            NormMode::Quantile => range_map(&s.q01, &s.q99, ("q01", "q99")),
            NormMode::MeanStd => {
                need("mean", &s.mean)?;
                need("std", &s.std)?;
                Ok((0..d)
                    .map(|k| {
                        if self.keep[k] {
                            PASS
                        } else if inverse {
                            Affine {
                                a: 0.0,
                                m: s.std[k],
                                b: s.mean[k],
                                clamp: false,
                            }
                        } else if s.std[k] < EPS {
                            Affine {
                                a: 0.0,
                                m: 0.0,
                                b: 0.0,
                                clamp: false,
                            }
                        } else {
                            Affine {
                                a: s.mean[k],
                                m: 1.0 / s.std[k],
                                b: 0.0,
                                clamp: false,
                            }
                        }
                    })
                    .collect())
            }
        }
    }

    fn apply(&self, x: &[f32], inverse: bool) -> Result<Vec<f32>> {
        let p = self.params(inverse)?;
        if x.len() != p.len() {
            return Err(DataError::input(format!(
                "normalizer: got {} values but the feature has {} dimensions",
                x.len(),
                p.len()
            )));
        }
        Ok(x.iter()
            .zip(&p)
            .map(|(&v, t)| {
                let y = (v as f64 - t.a) * t.m + t.b;
                (if t.clamp { y.clamp(-1.0, 1.0) } else { y }) as f32
            })
            .collect())
    }

    /// Normalises one row of `dim()` values.
    pub fn normalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        self.apply(x, false)
    }

    /// Inverts [`Normalizer::normalize`] (up to quantile mode's clamping): `x = (y + 1) / 2 (hi -
    /// lo) + lo` or `x = y std + mean`.
    pub fn unnormalize(&self, y: &[f32]) -> Result<Vec<f32>> {
        self.apply(y, true)
    }

    fn apply_tensor(&self, x: &Tensor, inverse: bool) -> Result<Tensor> {
        let p = self.params(inverse)?;
        let size = x.size();
        let last = size.last().copied();
        if last != Some(p.len() as i64) {
            return Err(DataError::input(format!(
                "normalizer: tensor of shape {size:?} must end in the feature's {} dimensions",
                p.len()
            )));
        }
        let kind = match x.f_kind()? {
            k @ (Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16) => k,
            _ => Kind::Float,
        };
        let device = x.device();
        let vector = |f: &dyn Fn(&Affine) -> f64| -> Result<Tensor> {
            let v: Vec<f64> = p.iter().map(f).collect();
            Ok(Tensor::f_from_slice(&v)?
                .f_to_kind(kind)?
                .f_to_device(device)?)
        };
        let x = x.f_to_kind(kind)?;
        let y = x
            .f_sub(&vector(&|t| t.a)?)?
            .f_mul(&vector(&|t| t.m)?)?
            .f_add(&vector(&|t| t.b)?)?;
        if p.iter().any(|t| t.clamp) {
            let lo = vector(&|t| if t.clamp { -1.0 } else { f64::NEG_INFINITY })?;
            let hi = vector(&|t| if t.clamp { 1.0 } else { f64::INFINITY })?;
            Ok(y.f_clamp_tensor(Some(&lo), Some(&hi))?)
        } else {
            Ok(y)
        }
    }

    /// Normalises a tensor `[..., D]` (any leading dimensions, on any device). Floating kinds are
    /// kept; other kinds become f32. Errors when the last dimension is not `D`.
    pub fn normalize_tensor(&self, x: &Tensor) -> Result<Tensor> {
        self.apply_tensor(x, false)
    }

    /// Unnormalises a tensor `[..., D]`, as [`Normalizer::unnormalize`].
    pub fn unnormalize_tensor(&self, y: &Tensor) -> Result<Tensor> {
        self.apply_tensor(y, true)
    }
}

/// A feature's normaliser as stored in [`NormalizationStats`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormalizerSpec {
    pub mode: NormMode,
    pub stats: FeatureStats,
    /// Dimensions passed through unchanged.
    #[serde(default)]
    pub passthrough: Vec<usize>,
}

impl NormalizerSpec {
    /// The normaliser this spec describes (checked as by [`Normalizer::new`]).
    pub fn normalizer(&self) -> Result<Normalizer> {
        Normalizer::new(self.mode, self.stats.clone(), &self.passthrough)
    }
}

impl From<&Normalizer> for NormalizerSpec {
    fn from(n: &Normalizer) -> Self {
        NormalizerSpec {
            mode: n.mode,
            stats: n.stats.clone(),
            passthrough: n.passthrough_dims(),
        }
    }
}

/// The normalisation of every feature a policy reads or writes, keyed by feature name (e.g.
/// `"action"`, `"observation.state"`); saved as pretty JSON next to a checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct NormalizationStats {
    pub features: BTreeMap<String, NormalizerSpec>,
}

impl NormalizationStats {
    /// Writes the file as pretty JSON, atomically (temporary file + rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut bytes = serde_json::to_vec_pretty(self).map_err(|e| {
            DataError::format(path, format!("cannot serialise normalisation stats: {e}"))
        })?;
        bytes.push(b'\n');
        models::checkpoint::write_atomic(path, &bytes)?;
        Ok(())
    }

    /// Reads a file written by [`NormalizationStats::save`] and checks every feature's spec;
    /// errors name the file and the feature.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let stats: NormalizationStats = serde_json::from_slice(&bytes)
            .map_err(|e| DataError::format(path, format!("invalid normalisation stats: {e}")))?;
        for (key, spec) in &stats.features {
            spec.normalizer().map_err(|e| {
                DataError::format(path, format!("feature '{key}': {}", plain_message(&e)))
            })?;
        }
        Ok(stats)
    }

    /// Adds (or replaces) a feature's normaliser.
    pub fn insert(&mut self, key: impl Into<String>, normalizer: &Normalizer) {
        self.features.insert(key.into(), normalizer.into());
    }

    /// The normaliser of feature `key`.
    pub fn normalizer(&self, key: &str) -> Result<Normalizer> {
        let spec = self.features.get(key).ok_or_else(|| {
            let have: Vec<&str> = self.features.keys().map(String::as_str).collect();
            DataError::input(format!(
                "no normalisation stats for feature '{key}' (have: {})",
                if have.is_empty() {
                    "none".to_string()
                } else {
                    have.join(", ")
                }
            ))
        })?;
        spec.normalizer()
            .map_err(|e| DataError::input(format!("feature '{key}': {}", plain_message(&e))))
    }
}
