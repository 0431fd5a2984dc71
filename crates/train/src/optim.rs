//! AdamW with parameter groups, written over tensors so its state can be checkpointed and a
//! resumed run continues exactly (tch's optimizer keeps its moments out of reach).
//!
//! m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p − lr·( m̂/(√v̂ + ε) + λ·p ), with bias-corrected
//! m̂, v̂ and decoupled weight decay λ (not applied to 1-D parameters: norms, biases, queries'
//! scales).

use crate::fused_cpu::{self, AdamWCoefficients, AdamWItem, RawF32};
use crate::{Result, TrainError};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use tch::{Kind, Tensor};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupConfig {
    pub lr: f64,
    pub weight_decay: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Indexed by parameter group.
    pub groups: Vec<GroupConfig>,
}

impl AdamWConfig {
    /// starVLA's defaults for (VLM, queries + projectors, action head): 1e-5 / 2.5e-5 / 1e-4,
    /// betas (0.9, 0.95).
    pub fn starvla() -> Self {
        let g = |lr| GroupConfig {
            lr,
            weight_decay: 0.01,
        };
        Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            groups: vec![g(1e-5), g(2.5e-5), g(1e-4)],
        }
    }

    /// One learning rate for every group (the paper's 2.5e-5 on LIBERO).
    pub fn uniform(lr: f64, groups: usize) -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            groups: vec![
                GroupConfig {
                    lr,
                    weight_decay: 0.01
                };
                groups
            ],
        }
    }
}

struct Param {
    name: String,
    tensor: Tensor,
    group: usize,
    m: Tensor,
    v: Tensor,
}

pub struct AdamW {
    cfg: AdamWConfig,
    params: Vec<Param>,
    /// Optimizer steps taken.
    pub step: u64,
    /// Update contiguous f32 CPU parameters with [`fused_cpu`]'s loops instead of tensor ops.
    fused_cpu: bool,
}

impl AdamW {
    /// `params`: (name, tensor, group). Tensors that do not require grad (frozen) are left out.
    pub fn new(params: Vec<(String, Tensor, usize)>, cfg: AdamWConfig) -> Result<Self> {
        let mut out = Vec::new();
        for (name, tensor, group) in params {
            if !tensor.requires_grad() {
                continue;
            }
            if group >= cfg.groups.len() {
                return Err(TrainError::Input(format!(
                    "parameter `{name}` is in group {group} but only {} groups are configured",
                    cfg.groups.len()
                )));
            }
            let m = tensor.f_zeros_like()?.f_to_kind(Kind::Float)?;
            let v = m.f_zeros_like()?;
            out.push(Param {
                name,
                tensor,
                group,
                m,
                v,
            });
        }
        Ok(Self {
            cfg,
            params: out,
            step: 0,
            fused_cpu: true,
        })
    }

    /// Whether CPU f32 parameters are updated by one fused loop each (the default) or by
    /// libtorch ops like every other parameter; both compute the same formula (tests compare).
    pub fn set_fused_cpu(&mut self, on: bool) {
        self.fused_cpu = on;
    }

    pub fn len(&self) -> usize {
        self.params.len()
    }

    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Names of the optimised parameters.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.params.iter().map(|p| p.name.as_str())
    }

    pub fn zero_grad(&self) {
        for p in &self.params {
            let mut g = p.tensor.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Global L2 norm of all gradients; scales them down to `max` when above it. Returns the
    /// norm before clipping.
    pub fn clip_grad_norm(&self, max: Option<f64>) -> Result<f64> {
        let _guard = tch::no_grad_guard();
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|p| p.tensor.grad())
            .filter(Tensor::defined)
            .collect();
        let (raw, other): (Vec<&Tensor>, Vec<&Tensor>) = grads
            .iter()
            .partition(|g| self.fused_cpu && RawF32::of(g).is_some());
        let raw_views = || raw.iter().filter_map(|g| RawF32::of(g)).collect::<Vec<_>>();
        // SAFETY: `grads` keeps every gradient alive; each is a separate tensor, and nothing
        // else touches them during the call
        let mut sq = unsafe { fused_cpu::sum_of_squares(raw_views()) };
        for g in &other {
            sq += g
                .f_to_kind(Kind::Double)?
                .f_square()?
                .f_sum(Kind::Double)?
                .double_value(&[]);
        }
        let norm = sq.sqrt();
        if let Some(max) = max {
            if norm > max && norm.is_finite() {
                let scale = max / (norm + 1e-6);
                // SAFETY: as above
                let scale32 = scale as f32;
                unsafe { fused_cpu::apply(raw_views(), |g| g * scale32) };
                for g in other {
                    let _ = g.shallow_clone().f_mul_scalar_(scale)?;
                }
            }
        }
        Ok(norm)
    }

    /// One update with every group's learning rate multiplied by `lr_factor` (the schedule).
    pub fn step(&mut self, lr_factor: f64) -> Result<()> {
        let _guard = tch::no_grad_guard();
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2, eps) = (self.cfg.beta1, self.cfg.beta2, self.cfg.eps);
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        // the gradients are held here until the fused loops have returned
        let mut grads = Vec::with_capacity(self.params.len());
        let mut fused = Vec::with_capacity(self.params.len());
        for p in &mut self.params {
            let g = p.tensor.grad();
            if !g.defined() {
                continue;
            }
            let group = &self.cfg.groups[p.group];
            let lr = group.lr * lr_factor;
            let weight_decay = if group.weight_decay > 0.0 && p.tensor.dim() > 1 {
                group.weight_decay
            } else {
                0.0
            };
            if self.fused_cpu {
                let raw = (
                    RawF32::of(&p.tensor),
                    RawF32::of(&g),
                    RawF32::of(&p.m),
                    RawF32::of(&p.v),
                );
                if let (Some(param), Some(grad), Some(m), Some(v)) = raw {
                    // one length for all four: autograd and `load_state` keep the shapes, so a
                    // mismatch is a bug, reported before the loops could read past an end
                    let n = param.len();
                    if grad.len() != n || m.len() != n || v.len() != n {
                        return Err(TrainError::Input(format!(
                            "parameter `{}` has {n} values but its gradient / moments have {} / {} / {}",
                            p.name,
                            grad.len(),
                            m.len(),
                            v.len()
                        )));
                    }
                    fused.push(AdamWItem {
                        param,
                        grad,
                        m,
                        v,
                        coef: AdamWCoefficients {
                            beta1: b1 as f32,
                            beta2: b2 as f32,
                            one_minus_beta1: (1.0 - b1) as f32,
                            one_minus_beta2: (1.0 - b2) as f32,
                            eps: eps as f32,
                            c1: c1 as f32,
                            c2: c2 as f32,
                            lr: lr as f32,
                            weight_decay: weight_decay as f32,
                        },
                    });
                    grads.push(g);
                    continue;
                }
            }
            let g = g.f_to_kind(Kind::Float)?;
            p.m = p.m.f_mul_scalar(b1)?.f_add(&g.f_mul_scalar(1.0 - b1)?)?;
            p.v =
                p.v.f_mul_scalar(b2)?
                    .f_add(&g.f_square()?.f_mul_scalar(1.0 - b2)?)?;
            let mut update =
                p.m.f_div_scalar(c1)?
                    .f_div(&p.v.f_div_scalar(c2)?.f_sqrt()?.f_add_scalar(eps)?)?;
            if weight_decay > 0.0 {
                update = update.f_add(
                    &p.tensor
                        .f_to_kind(Kind::Float)?
                        .f_mul_scalar(weight_decay)?,
                )?;
            }
            let new = p
                .tensor
                .f_to_kind(Kind::Float)?
                .f_sub(&update.f_mul_scalar(lr)?)?;
            p.tensor.f_copy_(&new.f_to_kind(p.tensor.kind())?)?;
        }
        // SAFETY: parameters, moments and the gradients in `grads` are live, distinct tensors
        // (the moments are made per parameter, a gradient is its parameter's own), and nothing
        // else runs on them until this returns
        unsafe { fused_cpu::adamw(fused) };
        drop(grads);
        Ok(())
    }

    /// The moments by name (`m.<param>`, `v.<param>`), for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .flat_map(|p| {
                [
                    (format!("m.{}", p.name), p.m.shallow_clone()),
                    (format!("v.{}", p.name), p.v.shallow_clone()),
                ]
            })
            .collect()
    }

    /// Restores moments saved by [`Self::state`] and the step count; every parameter must be
    /// present with its shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for p in &mut self.params {
            for (prefix, slot) in [("m", &mut p.m), ("v", &mut p.v)] {
                *slot = saved_like(
                    state,
                    &format!("{prefix}.{}", p.name),
                    slot,
                    "optimizer state",
                )?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// `saved[key]` as an f32 tensor on `like`'s device, checked to have `like`'s shape; errors name
/// `what` (the file's role) and the key.
pub fn saved_like(
    saved: &HashMap<String, Tensor>,
    key: &str,
    like: &Tensor,
    what: &str,
) -> Result<Tensor> {
    let t = saved
        .get(key)
        .ok_or_else(|| TrainError::Input(format!("{what} has no `{key}`")))?;
    if t.size() != like.size() {
        return Err(TrainError::Input(format!(
            "{what} `{key}` has shape {:?}, the parameter has {:?}",
            t.size(),
            like.size()
        )));
    }
    Ok(t.f_to_kind(Kind::Float)?.f_to_device(like.device())?)
}
