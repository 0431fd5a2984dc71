//! An exponential moving average (EMA) of the trainable weights, the weights a flow-matching
//! policy acts with (Diffusion Policy, openpi): the raw iterate of a high learning rate jitters
//! from step to step, and the average of the last few hundred steps acts more precisely.
//!
//! θ̄ ← d·θ̄ + (1 − d)·θ after every optimizer step, with d = min(decay, (1 + n) / (10 + n)) after
//! n updates, so the first steps (when θ moves fastest) are not averaged over a long window.

use crate::optim::saved_like;
use crate::{Result, TrainError};
use std::collections::HashMap;
use tch::{Kind, Tensor};

pub struct Ema {
    decay: f64,
    /// (name, live parameter, its average), sorted by name.
    params: Vec<(String, Tensor, Tensor)>,
    /// Updates made.
    pub updates: u64,
}

impl Ema {
    /// Starts the average at the current values of `params` (name, tensor); `decay` in (0, 1).
    /// Parameters that do not require grad (frozen) are left out: they never change.
    pub fn new(params: &[(String, Tensor, usize)], decay: f64) -> Result<Self> {
        let trained = params
            .iter()
            .filter(|(_, t, _)| t.requires_grad())
            .map(|(name, t, _)| (name.clone(), t.shallow_clone()))
            .collect();
        Self::over(trained, decay)
    }

    /// Starts the average of exactly `weights` (name, the f32 tensor the optimizer moves: the
    /// master weights under mixed precision) at their current values.
    pub fn over(weights: Vec<(String, Tensor)>, decay: f64) -> Result<Self> {
        if !(decay > 0.0 && decay < 1.0) {
            return Err(TrainError::Input(format!(
                "optim.ema_decay must be in (0, 1), got {decay}"
            )));
        }
        let mut out = Vec::new();
        for (name, t) in weights {
            let avg = t.detach().f_to_kind(Kind::Float)?.copy();
            out.push((name, t, avg));
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self {
            decay,
            params: out,
            updates: 0,
        })
    }

    /// The decay the next update uses.
    pub fn current_decay(&self) -> f64 {
        let n = self.updates as f64;
        self.decay.min((1.0 + n) / (10.0 + n))
    }

    /// Folds the live parameters into the average.
    pub fn update(&mut self) -> Result<()> {
        let _guard = tch::no_grad_guard();
        let d = self.current_decay();
        for (_, live, avg) in &mut self.params {
            // avg + (1 − d)(live − avg) = d·avg + (1 − d)·live
            let _ = avg.f_lerp_(&live.f_to_kind(Kind::Float)?, 1.0 - d)?;
        }
        self.updates += 1;
        Ok(())
    }

    /// The averaged tensor of each tracked parameter, by name.
    pub fn averages(&self) -> HashMap<&str, &Tensor> {
        self.params
            .iter()
            .map(|(name, _, avg)| (name.as_str(), avg))
            .collect()
    }

    /// Replaces the averages with saved ones (a resumed run); every tracked parameter must be
    /// present with its shape.
    pub fn load(&mut self, saved: &HashMap<String, Tensor>, updates: u64) -> Result<()> {
        for (name, _, avg) in &mut self.params {
            *avg = saved_like(saved, name, avg, "the EMA of the weights")?;
        }
        self.updates = updates;
        Ok(())
    }
}
