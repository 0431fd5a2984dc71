//! The depth probe of the visual CoT (paper §4, inspection): a small network that reads the
//! frozen H_vis (`M × d`, flattened and standardised) and predicts a coarse depth map on a
//! `rows × cols` grid — linear, or one hidden GELU layer. It is trained on frozen policy
//! features (no gradient reaches the policy) against the teacher depth average-pooled to the
//! grid, and judged against constant-depth baselines taken from the same training frames.
//!
//! Saved as `depth_probe.safetensors` (layers, input standardisation, baselines) and
//! `depth_probe.json` ([`ProbeConfig`] plus the training report).

use crate::{InspectError, Result};
use models::checkpoint::{save_safetensors, write_atomic, Weights};
use models::nn::Linear;
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::nn::{Init, VarStore};
use tch::{Device, Kind, Tensor};
use train::optim::{AdamW, AdamWConfig, GroupConfig};
use train::schedule::Schedule;

pub const PROBE_WEIGHTS: &str = "depth_probe.safetensors";
pub const PROBE_CONFIG: &str = "depth_probe.json";

/// What a probe reads and predicts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeConfig {
    /// H_vis rows (M visual queries) and their width d.
    pub queries: i64,
    pub width: i64,
    /// Output grid (rows, cols); the teacher depth is average-pooled to it.
    pub grid: [i64; 2],
    /// Hidden width; 0 = a linear probe.
    pub hidden: i64,
    /// Depths at or beyond this many metres, and non-positive ones, are misses (no target).
    pub max_depth: f32,
    /// (width, height) of the camera frames and of the depth maps the probe was trained on.
    pub frame_size: [u32; 2],
    pub depth_size: [u32; 2],
    /// The dataset camera the teacher depth came from.
    pub depth_camera: String,
}

impl ProbeConfig {
    fn cells(&self) -> i64 {
        self.grid[0] * self.grid[1]
    }

    fn validate(&self) -> Result<()> {
        if self.queries <= 0 || self.width <= 0 {
            return Err(input(format!(
                "the probe needs visual queries: H_vis is {}x{}",
                self.queries, self.width
            )));
        }
        if self.grid.iter().any(|&g| g <= 0) || self.hidden < 0 {
            return Err(input(format!(
                "probe grid {:?} and hidden width {} must be positive (hidden may be 0)",
                self.grid, self.hidden
            )));
        }
        Ok(())
    }
}

/// Frozen features with their depth targets on the probe grid.
pub struct ProbeSet {
    /// `[N, M, d]`
    pub h_vis: Tensor,
    /// `[N, rows, cols]` metres, and `[N, rows, cols]` 1 where the cell has a target.
    pub depth: Tensor,
    pub valid: Tensor,
}

impl ProbeSet {
    pub fn len(&self) -> i64 {
        self.h_vis.size()[0]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeTrainConfig {
    pub steps: u64,
    pub batch_size: i64,
    pub lr: f64,
    pub weight_decay: f64,
    /// Share of the frames (the last ones) held back to pick the best step.
    pub val_fraction: f64,
    pub seed: u64,
}

impl Default for ProbeTrainConfig {
    fn default() -> Self {
        Self {
            steps: 1500,
            batch_size: 256,
            lr: 1e-3,
            weight_decay: 0.05,
            val_fraction: 0.1,
            seed: 0,
        }
    }
}

/// Error of a depth prediction over the valid cells of a set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthError {
    /// Root mean squared error, metres.
    pub rmse: f64,
    /// Mean of |pred − true| / true.
    pub abs_rel: f64,
    pub cells: i64,
}

/// `[N, H, W]` metres to the probe grid: the mean of each cell's valid pixels, and whether it
/// has any. Misses (≤ 0, ≥ `max_depth`, non-finite) are left out of the mean.
pub fn pool_depth(depth: &Tensor, grid: [i64; 2], max_depth: f32) -> Result<(Tensor, Tensor)> {
    if depth.dim() != 3 {
        return Err(input(format!(
            "depth maps must be [N, H, W], got {:?}",
            depth.size()
        )));
    }
    let d = depth.f_to_kind(Kind::Float)?;
    let valid = d
        .f_gt(0.0)?
        .f_logical_and(&d.f_lt(f64::from(max_depth))?)?
        .f_logical_and(&d.f_isfinite()?)?
        .f_to_kind(Kind::Float)?;
    let masked = d.f_nan_to_num(0.0, 0.0, 0.0)?.f_mul(&valid)?;
    let pool = |t: &Tensor| {
        t.f_unsqueeze(1)?
            .f_adaptive_avg_pool2d(grid)?
            .f_squeeze_dim(1)
    };
    let sum = pool(&masked)?;
    let count = pool(&valid)?;
    let has = count.f_gt(0.0)?.f_to_kind(Kind::Float)?;
    Ok((sum.f_div(&count.f_clamp_min(1e-12)?)?.f_mul(&has)?, has))
}

/// RMSE and abs-rel of `pred` against `target` over `valid` cells (all `[N, rows, cols]`).
pub fn depth_error(pred: &Tensor, target: &Tensor, valid: &Tensor) -> Result<DepthError> {
    if pred.size() != target.size() || valid.size() != target.size() {
        return Err(input(format!(
            "prediction {:?}, target {:?} and mask {:?} differ in shape",
            pred.size(),
            target.size(),
            valid.size()
        )));
    }
    let cells = valid.f_sum(Kind::Double)?.double_value(&[]);
    if cells == 0.0 {
        return Err(input("no valid depth cell to score"));
    }
    let err = pred.f_sub(target)?.f_to_kind(Kind::Double)?;
    let v = valid.f_to_kind(Kind::Double)?;
    let sq = err
        .f_square()?
        .f_mul(&v)?
        .f_sum(Kind::Double)?
        .double_value(&[]);
    let rel = err
        .f_abs()?
        .f_div(&target.f_to_kind(Kind::Double)?.f_clamp_min(1e-6)?)?
        .f_mul(&v)?
        .f_sum(Kind::Double)?
        .double_value(&[]);
    Ok(DepthError {
        rmse: (sq / cells).sqrt(),
        abs_rel: rel / cells,
        cells: cells as i64,
    })
}

pub struct DepthProbe {
    pub vs: VarStore,
    pub config: ProbeConfig,
    /// Standardisation of the flattened H_vis `[M·d]`.
    input_mean: Tensor,
    input_std: Tensor,
    /// The constant-depth baselines of the training frames: per cell `[rows, cols]` and global
    /// `[1]`.
    cell_mean: Tensor,
    global_mean: Tensor,
    hidden: Option<Linear>,
    out: Linear,
}

impl DepthProbe {
    /// A probe with fresh weights (libtorch's draws: seed them with
    /// [`policy::rng::seed_global`] first) and neutral standardisation and baselines;
    /// [`train_probe`] sets them from the data.
    pub fn new(config: ProbeConfig, device: Device) -> Result<Self> {
        config.validate()?;
        let vs = VarStore::new(device);
        let root = vs.root();
        let features = config.queries * config.width;
        let fixed = |group: &str, name: &str, shape: &[i64], value: f64| -> Result<Tensor> {
            let t = (&root / group).f_var(name, shape, Init::Const(value))?;
            Ok(t.set_requires_grad(false))
        };
        let input_mean = fixed("input", "mean", &[features], 0.0)?;
        let input_std = fixed("input", "std", &[features], 1.0)?;
        let cell_mean = fixed("baseline", "cell_mean", &config.grid, 0.0)?;
        let global_mean = fixed("baseline", "global_mean", &[1], 0.0)?;
        let (hidden, out_in) = if config.hidden > 0 {
            (
                Some(Linear::new(
                    &root / "hidden",
                    features,
                    config.hidden,
                    true,
                )?),
                config.hidden,
            )
        } else {
            (None, features)
        };
        let out = Linear::new(&root / "out", out_in, config.cells(), true)?;
        Ok(Self {
            vs,
            config,
            input_mean,
            input_std,
            cell_mean,
            global_mean,
            hidden,
            out,
        })
    }

    /// Depth `[N, rows, cols]` from H_vis `[N, M, d]` (with a graph when grads are on).
    pub fn forward(&self, h_vis: &Tensor) -> Result<Tensor> {
        let (m, d) = (self.config.queries, self.config.width);
        if h_vis.dim() != 3 || h_vis.size()[1..] != [m, d] {
            return Err(input(format!(
                "the probe reads H_vis [N, {m}, {d}], got {:?}: it was trained for another checkpoint layout",
                h_vis.size()
            )));
        }
        let n = h_vis.size()[0];
        let x = h_vis
            .f_to_kind(Kind::Float)?
            .f_to_device(self.vs.device())?
            .f_reshape([n, m * d])?
            .f_sub(&self.input_mean)?
            .f_div(&self.input_std)?;
        let x = match &self.hidden {
            Some(h) => h.forward(&x)?.f_gelu("none")?,
            None => x,
        };
        Ok(self
            .out
            .forward(&x)?
            .f_reshape([n, self.config.grid[0], self.config.grid[1]])?)
    }

    pub fn predict(&self, h_vis: &Tensor) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        self.forward(h_vis)
    }

    /// The two constant baselines for `n` frames: per-cell and global training means.
    pub fn baselines(&self, n: i64) -> Result<(Tensor, Tensor)> {
        let [r, c] = self.config.grid;
        Ok((
            self.cell_mean.f_unsqueeze(0)?.f_expand([n, r, c], false)?,
            self.global_mean
                .f_view([1, 1, 1])?
                .f_expand([n, r, c], false)?,
        ))
    }

    /// Scores the probe and both baselines on a set.
    pub fn evaluate(&self, set: &ProbeSet) -> Result<ProbeScores> {
        let device = self.vs.device();
        let target = set.depth.f_to_device(device)?;
        let valid = set.valid.f_to_device(device)?;
        let (cell, global) = self.baselines(set.len())?;
        Ok(ProbeScores {
            frames: set.len(),
            probe: depth_error(&self.predict(&set.h_vis)?, &target, &valid)?,
            cell_mean_baseline: depth_error(&cell, &target, &valid)?,
            global_mean_baseline: depth_error(&global, &target, &valid)?,
        })
    }

    /// Writes `depth_probe.safetensors` and `depth_probe.json` (config + `report`) into `dir`.
    pub fn save(&self, dir: &Path, report: &serde_json::Value) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| InspectError::io(dir, e))?;
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let named: Vec<(&str, &Tensor)> = vars.iter().map(|(k, t)| (k.as_str(), t)).collect();
        save_safetensors(&dir.join(PROBE_WEIGHTS), &named, None)?;
        let json = serde_json::json!({"probe": self.config, "report": report});
        let text = serde_json::to_string_pretty(&json).map_err(|e| input(e.to_string()))?;
        Ok(write_atomic(&dir.join(PROBE_CONFIG), text.as_bytes())?)
    }

    /// Loads a probe saved by [`Self::save`].
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let path = dir.join(PROBE_CONFIG);
        let text = std::fs::read_to_string(&path).map_err(|e| InspectError::io(&path, e))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| input(format!("{}: {e}", path.display())))?;
        let config: ProbeConfig = serde_json::from_value(json["probe"].clone())
            .map_err(|e| input(format!("{}: `probe`: {e}", path.display())))?;
        let probe = Self::new(config, device)?;
        Weights::open(&dir.join(PROBE_WEIGHTS))?.load_into(&probe.vs, "", |_| vec![])?;
        Ok(probe)
    }
}

/// The probe's error and that of both constant baselines on one set of frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProbeScores {
    pub frames: i64,
    pub probe: DepthError,
    /// Every cell predicted as its mean over the training frames.
    pub cell_mean_baseline: DepthError,
    /// Every cell predicted as the mean depth of all training cells.
    pub global_mean_baseline: DepthError,
}

/// What training did: per-step losses, validation MSE over time and the step kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeTraining {
    pub fit_frames: i64,
    pub val_frames: i64,
    pub losses: Vec<f64>,
    /// (step, masked MSE on the validation frames), every `steps / 50` steps.
    pub validation: Vec<(u64, f64)>,
    /// The step whose weights were kept (lowest validation MSE; the last step without
    /// validation frames).
    pub best_step: u64,
}

/// Masked MSE of the probe on (features, target, valid).
fn masked_mse(probe: &DepthProbe, h: &Tensor, y: &Tensor, m: &Tensor) -> Result<Tensor> {
    let err = probe.forward(h)?.f_sub(y)?;
    let count = m.f_sum(Kind::Float)?.double_value(&[]).max(1.0);
    Ok(err
        .f_square()?
        .f_mul(m)?
        .f_sum(Kind::Float)?
        .f_div_scalar(count)?)
}

/// Trains a probe of shape `config` on `set` with AdamW (warmup + cosine) on the masked MSE.
/// The last `val_fraction` of the frames (the dataset's last episodes when frames come in
/// order) are held back: the weights of the step with the lowest validation MSE are kept.
/// Standardisation and the constant baselines come from the other (fit) frames. The output
/// bias starts at their per-cell mean and the output weights at zero, so training starts from
/// the per-cell baseline.
pub fn train_probe(
    config: ProbeConfig,
    set: &ProbeSet,
    tc: &ProbeTrainConfig,
    device: Device,
) -> Result<(DepthProbe, ProbeTraining)> {
    if tc.batch_size <= 0 {
        return Err(input("probe batch size must be positive"));
    }
    if !(0.0..1.0).contains(&tc.val_fraction) {
        return Err(input(format!(
            "probe validation fraction {} must be in [0, 1)",
            tc.val_fraction
        )));
    }
    let total = set.len();
    let n_val = (total as f64 * tc.val_fraction).round() as i64;
    let n = total - n_val;
    if n <= 0 {
        return Err(input(format!(
            "{total} frames leave none to fit the depth probe on"
        )));
    }
    // the batch order (randperm below) is libtorch's draws from the seed, whatever else runs in
    // the process, while this guard lives
    let _rng = policy::rng::seed_global(tc.seed as i64);
    let probe = DepthProbe::new(config, device)?;
    let load = |t: &Tensor| t.f_to_kind(Kind::Float)?.f_to_device(device);
    let (h_all, y_all, m_all) = (load(&set.h_vis)?, load(&set.depth)?, load(&set.valid)?);
    let part = |t: &Tensor, from: i64, len: i64| t.f_narrow(0, from, len);
    let (h, target, valid) = (
        part(&h_all, 0, n)?,
        part(&y_all, 0, n)?,
        part(&m_all, 0, n)?,
    );
    let val = if n_val > 0 {
        Some((
            part(&h_all, n, n_val)?,
            part(&y_all, n, n_val)?,
            part(&m_all, n, n_val)?,
        ))
    } else {
        None
    };
    let valid_cells = valid.f_sum(Kind::Float)?.double_value(&[]);
    if valid_cells == 0.0 {
        return Err(input(
            "no valid teacher depth in the probe's training frames (all misses?)",
        ));
    }
    {
        let _guard = tch::no_grad_guard();
        let flat = h.f_reshape([n, -1])?;
        probe.input_mean.shallow_clone().f_copy_(&flat.f_mean_dim(
            Some([0i64].as_slice()),
            false,
            Kind::Float,
        )?)?;
        let std = flat
            .f_std_correction(Some([0i64].as_slice()), 0, false)?
            .f_clamp_min(1e-6)?;
        probe.input_std.shallow_clone().f_copy_(&std)?;
        let global = target.f_mul(&valid)?.f_sum(Kind::Float)?.double_value(&[]) / valid_cells;
        let _ = probe.global_mean.shallow_clone().f_fill_(global)?;
        // cells never seen fall back to the global mean
        let count = valid.f_sum_dim_intlist(Some([0i64].as_slice()), false, Kind::Float)?;
        let sum =
            target
                .f_mul(&valid)?
                .f_sum_dim_intlist(Some([0i64].as_slice()), false, Kind::Float)?;
        let seen = count.f_gt(0.0)?;
        let cell = sum.f_div(&count.f_clamp_min(1.0)?)?.f_where_self(
            &seen,
            &Tensor::f_scalar_tensor(global, (Kind::Float, device))?,
        )?;
        probe.cell_mean.shallow_clone().f_copy_(&cell)?;
        let _ = probe.out.weight.shallow_clone().f_zero_()?;
        if let Some(b) = &probe.out.bias {
            b.shallow_clone().f_copy_(&cell.f_reshape([-1])?)?;
        }
    }
    let trainable: Vec<(String, Tensor)> = probe
        .vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect();
    let mut opt = AdamW::new(
        trainable
            .iter()
            .map(|(name, t)| (name.clone(), t.shallow_clone(), 0))
            .collect(),
        AdamWConfig {
            groups: vec![GroupConfig {
                lr: tc.lr,
                weight_decay: tc.weight_decay,
            }],
            ..AdamWConfig::uniform(tc.lr, 1)
        },
    )?;
    let schedule = Schedule {
        warmup_steps: tc.steps / 20,
        total_steps: tc.steps,
        floor: 0.05,
    };
    let snapshot = || -> Result<Vec<Tensor>> {
        trainable
            .iter()
            .map(|(_, t)| Ok(t.f_detach()?.copy()))
            .collect()
    };
    let validate = |step: u64| -> Result<(u64, f64)> {
        let _guard = tch::no_grad_guard();
        let (vh, vy, vm) = val.as_ref().ok_or_else(|| input("no validation frames"))?;
        Ok((step, masked_mse(&probe, vh, vy, vm)?.double_value(&[])))
    };
    let every = (tc.steps / 50).max(1);
    let mut log = ProbeTraining {
        fit_frames: n,
        val_frames: n_val,
        losses: Vec::with_capacity(tc.steps as usize),
        validation: Vec::new(),
        best_step: 0,
    };
    let mut best: Option<(f64, Vec<Tensor>)> = None;
    if val.is_some() {
        let (_, mse) = validate(0)?;
        log.validation.push((0, mse));
        best = Some((mse, snapshot()?));
    }
    let batch = tc.batch_size.min(n);
    let mut order = Tensor::f_randperm(n, (Kind::Int64, device))?;
    let mut cursor = 0i64;
    for step in 0..tc.steps {
        if cursor + batch > n {
            order = Tensor::f_randperm(n, (Kind::Int64, device))?;
            cursor = 0;
        }
        let idx = order.f_narrow(0, cursor, batch)?;
        cursor += batch;
        opt.zero_grad();
        let loss = masked_mse(
            &probe,
            &h.f_index_select(0, &idx)?,
            &target.f_index_select(0, &idx)?,
            &valid.f_index_select(0, &idx)?,
        )?;
        log.losses.push(loss.double_value(&[]));
        loss.backward();
        opt.step(schedule.factor(step))?;
        let done = step + 1;
        if val.is_some() && (done % every == 0 || done == tc.steps) {
            let (_, mse) = validate(done)?;
            log.validation.push((done, mse));
            if best.as_ref().is_none_or(|(b, _)| mse < *b) {
                best = Some((mse, snapshot()?));
                log.best_step = done;
            }
        }
    }
    match best {
        Some((_, weights)) => {
            let _guard = tch::no_grad_guard();
            for ((_, t), w) in trainable.iter().zip(&weights) {
                t.shallow_clone().f_copy_(w)?;
            }
        }
        None => log.best_step = tc.steps,
    }
    Ok((probe, log))
}

fn input(message: impl Into<String>) -> InspectError {
    InspectError::Input(message.into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(hidden: i64) -> ProbeConfig {
        ProbeConfig {
            queries: 4,
            width: 8,
            grid: [2, 2],
            hidden,
            max_depth: 10.0,
            frame_size: [4, 4],
            depth_size: [4, 4],
            depth_camera: "depth".into(),
        }
    }

    /// Depth that depends on the features: cell k is 1 + 0.2·k + 0.3·x_k (x the first four
    /// features), so cells differ in mean and vary with the features.
    fn synthetic(n: i64, seed: i64) -> ProbeSet {
        let h = {
            let _rng = policy::rng::seed_global(seed);
            Tensor::randn([n, 4, 8], (Kind::Float, Device::Cpu))
        };
        let x = h.reshape([n, 32]).narrow(1, 0, 4);
        let offset = Tensor::from_slice(&[1.0f32, 1.2, 1.4, 1.6]);
        let depth = (x * 0.3 + offset).reshape([n, 2, 2]);
        let valid = depth.ones_like();
        ProbeSet {
            h_vis: h,
            depth,
            valid,
        }
    }

    #[test]
    fn pooling_averages_valid_pixels_only() {
        // one 2x4 map to a 1x2 grid: left cell {1, 2, 3, miss}, right cell all misses
        let d =
            Tensor::from_slice(&[1.0f32, 2.0, 0.0, 10.0, 3.0, 10.0, 20.0, -1.0]).view([1, 2, 4]);
        let (pooled, valid) = pool_depth(&d, [1, 2], 10.0).unwrap();
        let p: Vec<f32> = Vec::try_from(pooled.flatten(0, -1)).unwrap();
        let v: Vec<f32> = Vec::try_from(valid.flatten(0, -1)).unwrap();
        assert_eq!(v, vec![1.0, 0.0]);
        assert!((p[0] - 2.0).abs() < 1e-6, "{p:?}");
        assert_eq!(p[1], 0.0);
    }

    #[test]
    fn depth_error_matches_hand_computation() {
        let t = Tensor::from_slice(&[1.0f32, 2.0, 4.0]).view([1, 1, 3]);
        let p = Tensor::from_slice(&[1.5f32, 2.0, 100.0]).view([1, 1, 3]);
        let v = Tensor::from_slice(&[1.0f32, 1.0, 0.0]).view([1, 1, 3]);
        let e = depth_error(&p, &t, &v).unwrap();
        assert!((e.rmse - (0.25f64 / 2.0).sqrt()).abs() < 1e-9);
        assert!((e.abs_rel - 0.25).abs() < 1e-9);
        assert_eq!(e.cells, 2);
    }

    #[test]
    fn training_beats_both_constant_baselines_on_held_out_frames() {
        for hidden in [0, 16] {
            let train = synthetic(512, 1);
            let held = synthetic(128, 2);
            let tc = ProbeTrainConfig {
                steps: 300,
                batch_size: 64,
                lr: 1e-2,
                weight_decay: 0.0,
                val_fraction: 0.1,
                seed: 0,
            };
            let (probe, log) = train_probe(config(hidden), &train, &tc, Device::Cpu).unwrap();
            let losses = &log.losses;
            assert_eq!((log.fit_frames, log.val_frames), (461, 51));
            // the kept step is the validation minimum, and it beats the start (the baseline)
            let best = log
                .validation
                .iter()
                .map(|v| v.1)
                .fold(f64::INFINITY, f64::min);
            let kept = log
                .validation
                .iter()
                .find(|v| v.0 == log.best_step)
                .unwrap()
                .1;
            assert_eq!(kept, best);
            assert!(best < 0.1 * log.validation[0].1, "{:?}", log.validation);
            let s = probe.evaluate(&held).unwrap();
            // targets vary with std 0.3 around each cell's mean: a constant can do no better
            assert!(s.cell_mean_baseline.rmse > 0.25, "{s:?}");
            assert!(
                s.global_mean_baseline.rmse > s.cell_mean_baseline.rmse + 0.05,
                "{s:?}"
            );
            assert!(
                s.probe.rmse < 0.2 * s.cell_mean_baseline.rmse,
                "hidden {hidden}: {s:?}"
            );
            assert!(losses.last().unwrap() < &(0.1 * losses[0]), "{losses:?}");
            // the kept weights give the logged validation MSE
            let val = ProbeSet {
                h_vis: train.h_vis.narrow(0, 461, 51),
                depth: train.depth.narrow(0, 461, 51),
                valid: train.valid.narrow(0, 461, 51),
            };
            let rmse = probe.evaluate(&val).unwrap().probe.rmse;
            assert!(
                (rmse * rmse - kept).abs() < 1e-5 * kept.max(1e-3),
                "{rmse} vs {kept}"
            );
        }
    }

    #[test]
    fn save_and_load_round_trip_exactly() {
        let train = synthetic(64, 3);
        let tc = ProbeTrainConfig {
            steps: 20,
            batch_size: 16,
            ..Default::default()
        };
        let (probe, _) = train_probe(config(8), &train, &tc, Device::Cpu).unwrap();
        let too_few = ProbeTrainConfig {
            val_fraction: 0.999,
            ..tc.clone()
        };
        let e = train_probe(config(0), &train, &too_few, Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("none to fit"), "{e}");
        let dir = std::env::temp_dir().join(format!("probe-rt-{}", std::process::id()));
        let report = serde_json::json!({"note": "test"});
        probe.save(&dir, &report).unwrap();
        let back = DepthProbe::load(&dir, Device::Cpu).unwrap();
        assert_eq!(back.config, probe.config);
        let a = probe.predict(&train.h_vis).unwrap();
        let b = back.predict(&train.h_vis).unwrap();
        assert_eq!(a.f_sub(&b).unwrap().abs().max().double_value(&[]), 0.0);
        assert_eq!(
            probe.evaluate(&train).unwrap(),
            back.evaluate(&train).unwrap()
        );
        let wrong = Tensor::zeros([1, 3, 8], (Kind::Float, Device::Cpu));
        let e = back.predict(&wrong).unwrap_err().to_string();
        assert!(e.contains("[N, 4, 8]"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
