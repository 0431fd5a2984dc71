//! Per-channel standardisation of the visual-CoT targets: the mean and std of every feature
//! channel (each of the d_t columns of `[P, d_t]`) over all patches of all of a dataset's frames,
//! so the targets of every teacher are about unit scale and λ_vis weighs them alike. The stats
//! are saved with the run and its checkpoints (`teacher_stats.json`); a resume reads them back
//! instead of computing others.

use crate::{Result, TrainError};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// A channel whose std over the dataset is below this is constant there: it is only centred.
const MIN_STD: f64 = 1e-6;

/// What `teacher_stats.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeacherStats {
    /// The teacher they were computed for (`model.teacher`, kind and config).
    pub teacher: serde_json::Value,
    /// Frames and patches per frame the stats are over.
    pub frames: usize,
    pub patches: i64,
    /// Per feature channel (d_t values each).
    pub mean: Vec<f64>,
    /// Per feature channel; 1 where the channel is constant over the dataset.
    pub std: Vec<f64>,
}

/// Running per-channel sums over frames' `[P, d_t]` features, in f64.
pub struct StatsAccumulator {
    sum: Tensor,
    sum_sq: Tensor,
    frames: usize,
    patches: i64,
}

impl StatsAccumulator {
    pub fn new(dim: i64) -> Result<Self> {
        let zeros = || Tensor::f_zeros([dim], (Kind::Double, Device::Cpu));
        Ok(Self {
            sum: zeros()?,
            sum_sq: zeros()?,
            frames: 0,
            patches: 0,
        })
    }

    /// Adds one frame's `[P, d_t]` features.
    pub fn add(&mut self, features: &Tensor) -> Result<()> {
        let dim = self.sum.size()[0];
        let size = features.size();
        if size.len() != 2 || size[1] != dim || (self.frames > 0 && size[0] != self.patches) {
            return Err(TrainError::input(format!(
                "teacher features of shape {size:?} among frames of [{}, {dim}]",
                self.patches
            )));
        }
        let f = features.f_to_device(Device::Cpu)?.f_to_kind(Kind::Double)?;
        let over_patches = [0i64];
        self.sum = self.sum.f_add(&f.f_sum_dim_intlist(
            over_patches.as_slice(),
            false,
            Kind::Double,
        )?)?;
        self.sum_sq = self.sum_sq.f_add(&f.f_square()?.f_sum_dim_intlist(
            over_patches.as_slice(),
            false,
            Kind::Double,
        )?)?;
        self.frames += 1;
        self.patches = size[0];
        Ok(())
    }

    /// The stats of the frames added, for `teacher`.
    pub fn finish(self, teacher: serde_json::Value) -> Result<TeacherStats> {
        if self.frames == 0 {
            return Err(TrainError::input(
                "no frames to standardise the teacher's targets over (an empty dataset?)",
            ));
        }
        let n = (self.frames as i64 * self.patches) as f64;
        let mean = self.sum.f_div_scalar(n)?;
        let var = self
            .sum_sq
            .f_div_scalar(n)?
            .f_sub(&mean.f_square()?)?
            .f_clamp_min(0.0)?;
        let mean = Vec::<f64>::try_from(mean)?;
        let std = Vec::<f64>::try_from(var.f_sqrt()?)?
            .into_iter()
            .map(|s| if s < MIN_STD { 1.0 } else { s })
            .collect();
        Ok(TeacherStats {
            teacher,
            frames: self.frames,
            patches: self.patches,
            mean,
            std,
        })
    }
}

impl TeacherStats {
    pub fn dim(&self) -> i64 {
        self.mean.len() as i64
    }

    /// The file's bytes as [`TeacherStats::save`] writes them.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        serde_json::to_vec_pretty(self).map_err(|e| TrainError::input(e.to_string()))
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        models::checkpoint::write_atomic(path, &self.to_bytes()?)?;
        Ok(())
    }

    /// Reads `path`; a missing, unreadable or inconsistent file is an error naming it.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
        let stats: Self = serde_json::from_slice(&bytes).map_err(|e| {
            TrainError::input(format!("{}: not teacher stats: {e}", path.display()))
        })?;
        if stats.mean.len() != stats.std.len()
            || !stats.std.iter().all(|s| s.is_finite() && *s > 0.0)
        {
            return Err(TrainError::input(format!(
                "{}: {} means and {} stds, the stds must be positive",
                path.display(),
                stats.mean.len(),
                stats.std.len()
            )));
        }
        Ok(stats)
    }
}

/// Applies [`TeacherStats`] to features: `(F − mean) / std` per channel.
pub struct Standardizer {
    stats: TeacherStats,
    mean: Tensor,
    std: Tensor,
}

impl Standardizer {
    pub fn new(stats: TeacherStats) -> Result<Self> {
        let mean = Tensor::f_from_slice(&stats.mean)?.f_to_kind(Kind::Float)?;
        let std = Tensor::f_from_slice(&stats.std)?.f_to_kind(Kind::Float)?;
        Ok(Self { stats, mean, std })
    }

    pub fn stats(&self) -> &TeacherStats {
        &self.stats
    }

    /// Standardised `[P, d_t]` features.
    pub fn apply(&self, features: &Tensor) -> Result<Tensor> {
        let device = features.device();
        Ok(features
            .f_to_kind(Kind::Float)?
            .f_sub(&self.mean.f_to_device(device)?)?
            .f_div(&self.std.f_to_device(device)?)?)
    }
}
