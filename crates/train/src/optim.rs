//! AdamW with parameter groups, written over tensors so its state can be checkpointed and a
//! resumed run continues exactly (tch's optimizer keeps its moments out of reach).
//!
//! m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p − lr·( m̂/(√v̂ + ε) + λ·p ), with bias-corrected
//! m̂, v̂ and decoupled weight decay λ (not applied to 1-D parameters: norms, biases, queries'
//! scales).
//!
//! Mixed precision (`optim.precision = "bf16-mixed"`): the model computes with bf16 weights and
//! the optimizer keeps f32 master weights ([`AdamW::keep_f32_masters`]); the update reads the
//! gradients in f32 (summed over micro-batches in an f32 buffer when there are several), moves
//! the masters, and rounds them into the model's weights. Moments are f32 either way.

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
    /// The model's weights, which the forward reads (f32, or bf16 under mixed precision).
    tensor: Tensor,
    group: usize,
    /// The f32 weights the update moves when `tensor` is in a lower precision; `tensor` is
    /// their rounding.
    master: Option<Tensor>,
    /// The f32 sum of the micro-batches' gradients so far (mixed precision with several
    /// micro-batches per step).
    acc: Option<Tensor>,
    m: Tensor,
    v: Tensor,
}

impl Param {
    /// The f32 weights the update moves.
    fn weights(&self) -> &Tensor {
        self.master.as_ref().unwrap_or(&self.tensor)
    }
}

pub struct AdamW {
    cfg: AdamWConfig,
    params: Vec<Param>,
    /// Optimizer steps taken.
    pub step: u64,
    /// Update contiguous f32 CPU parameters with [`fused_cpu`]'s loops instead of tensor ops.
    fused_cpu: bool,
    /// The clipping factor for the gradients of master-weight parameters, applied as the
    /// update reads them (their bf16 gradients are not scaled in place).
    master_grad_scale: f64,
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
                master: None,
                acc: None,
                m,
                v,
            });
        }
        Ok(Self {
            cfg,
            params: out,
            step: 0,
            fused_cpu: true,
            master_grad_scale: 1.0,
        })
    }

    /// Keeps f32 master weights, copied from the parameters' current (f32) values: call it
    /// before casting the model to bf16, so the masters start exact.
    pub fn keep_f32_masters(&mut self) -> Result<()> {
        for p in &mut self.params {
            if p.master.is_none() {
                if p.tensor.kind() != Kind::Float {
                    return Err(TrainError::Input(format!(
                        "parameter `{}` is already {:?}: master weights are copied from f32",
                        p.name,
                        p.tensor.kind()
                    )));
                }
                let mut master = p.tensor.f_zeros_like()?;
                master.f_copy_(&p.tensor.detach())?;
                p.master = Some(master);
            }
        }
        Ok(())
    }

    /// Whether the optimizer keeps f32 master weights (mixed precision).
    pub fn has_masters(&self) -> bool {
        self.params.iter().any(|p| p.master.is_some())
    }

    /// The f32 weights the optimizer moves, by name (the masters under mixed precision, else
    /// the parameters): what a checkpoint saves and an EMA averages.
    pub fn trained_weights(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .map(|p| (p.name.clone(), p.weights().shallow_clone()))
            .collect()
    }

    /// The f32 master weights of `name`, when it has them.
    pub fn master_of(&self, name: &str) -> Option<&Tensor> {
        self.params
            .iter()
            .find(|p| p.name == name)
            .and_then(|p| p.master.as_ref())
    }

    /// Adds the model's (bf16) gradients of the master-weight parameters into their f32
    /// buffers and zeroes them: call after each micro-batch's backward when a step has
    /// several, so the sum is taken in f32.
    pub fn accumulate_micro_batch(&mut self) -> Result<()> {
        let _guard = tch::no_grad_guard();
        for p in self.params.iter_mut().filter(|p| p.master.is_some()) {
            let mut g = p.tensor.grad();
            if !g.defined() {
                continue;
            }
            let g32 = g.f_to_kind(Kind::Float)?;
            match &mut p.acc {
                Some(acc) => {
                    let _ = acc.f_add_(&g32)?;
                }
                None => p.acc = Some(g32),
            }
            let _ = g.f_zero_()?;
        }
        Ok(())
    }

    /// A master-weight parameter's gradient, flattened: its f32 sum over micro-batches, or the
    /// model's own (bf16) gradient, which is read in f32 one chunk at a time; `None` when it got
    /// none.
    fn master_grad(p: &Param) -> Result<Option<Tensor>> {
        let g = match &p.acc {
            Some(acc) => acc.shallow_clone(),
            None => p.tensor.grad(),
        };
        Ok(if g.defined() {
            Some(g.f_reshape([-1])?)
        } else {
            None
        })
    }

    /// Replaces the master weights with saved f32 ones (a resumed run); every master must be
    /// present with its shape.
    pub fn load_masters(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        let _guard = tch::no_grad_guard();
        for p in &mut self.params {
            if let Some(master) = &mut p.master {
                let t = saved_like(saved, &p.name, master, "the f32 weights")?;
                master.f_copy_(&t)?;
            }
        }
        Ok(())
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

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            let mut g = p.tensor.grad();
            if g.defined() {
                let _ = g.zero_();
            }
            p.acc = None;
        }
        self.master_grad_scale = 1.0;
    }

    /// Global L2 norm of all gradients; scales them down to `max` when above it. Returns the
    /// norm before clipping.
    ///
    /// The norm is read from the device once (the per-tensor sums stay on it until then), so
    /// a CUDA step does not wait on the host per gradient.
    pub fn clip_grad_norm(&mut self, max: Option<f64>) -> Result<f64> {
        let norm = self.grad_sq_sum()?.sqrt();
        self.clip_to(norm, max)?;
        Ok(norm)
    }

    /// The gradients of the master-weight parameters (flattened) and of the others.
    fn split_grads(&self) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let mut grads: Vec<Tensor> = Vec::new();
        let mut master_grads: Vec<Tensor> = Vec::new();
        for p in &self.params {
            if p.master.is_some() {
                master_grads.extend(Self::master_grad(p)?);
            } else {
                let g = p.tensor.grad();
                if g.defined() {
                    grads.push(g);
                }
            }
        }
        Ok((grads, master_grads))
    }

    /// The sum of squares of every gradient this optimizer holds (f64).
    pub fn grad_sq_sum(&self) -> Result<f64> {
        let _guard = tch::no_grad_guard();
        let (grads, master_grads) = self.split_grads()?;
        let (raw, other): (Vec<&Tensor>, Vec<&Tensor>) = grads
            .iter()
            .partition(|g| self.fused_cpu && RawF32::of(g).is_some());
        let raw_views = raw.iter().filter_map(|g| RawF32::of(g)).collect::<Vec<_>>();
        // SAFETY: `grads` keeps every gradient alive; each is a separate tensor, and nothing
        // else touches them during the call
        let mut sq = unsafe { fused_cpu::sum_of_squares(raw_views) };
        let mut sums = Vec::new();
        let cores = tch::get_num_threads().max(1) as usize;
        for g in &master_grads {
            // in chunks, so the f32 copy of a large bf16 gradient (an embedding) stays small
            for chunk in g.f_split(CHUNK, 0)? {
                let g32 = chunk.f_to_kind(Kind::Float)?.f_contiguous()?;
                match RawF32::of(&g32).filter(|_| self.fused_cpu) {
                    // SAFETY: `g32` is a fresh tensor held until the call returns
                    Some(raw) => sq += unsafe { fused_cpu::sum_of_squares(raw.split(cores)) },
                    None => sums.push(
                        g32.f_to_kind(Kind::Double)?
                            .f_square()?
                            .f_sum(Kind::Double)?
                            .f_to_device(tch::Device::Cpu)?,
                    ),
                }
            }
        }
        for g in &other {
            // in chunks, so the f64 copy of a large gradient stays small
            let flat = g.f_reshape([-1])?;
            for chunk in flat.f_split(CHUNK, 0)? {
                sums.push(
                    chunk
                        .f_to_kind(Kind::Double)?
                        .f_square()?
                        .f_sum(Kind::Double)?
                        .f_to_device(tch::Device::Cpu)?,
                );
            }
        }
        if !sums.is_empty() {
            sq += Tensor::f_stack(&sums, 0)?
                .f_sum(Kind::Double)?
                .f_double_value(&[])?;
        }
        Ok(sq)
    }

    /// Scales the gradients down to norm `max` when their global norm `norm` is above it
    /// (master-weight gradients by the factor the update applies as it reads them).
    pub fn clip_to(&mut self, norm: f64, max: Option<f64>) -> Result<()> {
        let _guard = tch::no_grad_guard();
        let Some(max) = max else { return Ok(()) };
        if !(norm > max && norm.is_finite()) {
            return Ok(());
        }
        let scale = max / (norm + 1e-6);
        let (grads, _) = self.split_grads()?;
        let (raw, other): (Vec<&Tensor>, Vec<&Tensor>) = grads
            .iter()
            .partition(|g| self.fused_cpu && RawF32::of(g).is_some());
        let scale32 = scale as f32;
        // SAFETY: `grads` keeps every gradient alive; each is a separate tensor
        unsafe {
            fused_cpu::apply(raw.iter().filter_map(|g| RawF32::of(g)).collect(), |g| {
                g * scale32
            })
        };
        for g in other {
            let _ = g.shallow_clone().f_mul_scalar_(scale)?;
        }
        self.master_grad_scale = scale;
        Ok(())
    }

    /// Every parameter's gradient as the update will read it, by name: the f32 sum over
    /// micro-batches where it keeps one, else the model's gradient (made zeros where backward
    /// gave none, so every rank has the same tensors to reduce).
    pub fn gradients(&self) -> Result<Vec<(String, Tensor)>> {
        self.params
            .iter()
            .map(|p| {
                let g = match &p.acc {
                    Some(acc) => acc.shallow_clone(),
                    None => defined_grad(&p.tensor)?,
                };
                Ok((p.name.clone(), g))
            })
            .collect()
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
        let master_grad_scale = std::mem::replace(&mut self.master_grad_scale, 1.0);
        for p in &mut self.params {
            let group = &self.cfg.groups[p.group];
            let lr = group.lr * lr_factor;
            let weight_decay = if group.weight_decay > 0.0 && p.tensor.dim() > 1 {
                group.weight_decay
            } else {
                0.0
            };
            let coef = AdamWCoefficients {
                beta1: b1 as f32,
                beta2: b2 as f32,
                one_minus_beta1: (1.0 - b1) as f32,
                one_minus_beta2: (1.0 - b2) as f32,
                eps: eps as f32,
                c1: c1 as f32,
                c2: c2 as f32,
                lr: lr as f32,
                weight_decay: weight_decay as f32,
            };
            let hyper = (b1, b2, eps, lr, weight_decay);
            if p.master.is_some() {
                Self::step_master(p, master_grad_scale, coef, (c1, c2, hyper), self.fused_cpu)?;
                continue;
            }
            let g = p.tensor.grad();
            if !g.defined() {
                continue;
            }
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
                        coef,
                    });
                    grads.push(g);
                    continue;
                }
            }
            let g = g.f_to_kind(Kind::Float)?;
            let w = p.tensor.f_to_kind(Kind::Float)?;
            let new = adamw_tensor_ops(&w, &g, &mut p.m, &mut p.v, (c1, c2), hyper)?;
            p.tensor.f_copy_(&new.f_to_kind(p.tensor.kind())?)?;
        }
        // SAFETY: parameters, moments and the gradients in `grads` are live, distinct tensors
        // (the moments are made per parameter, a gradient is its parameter's own), and nothing
        // else runs on them until this returns
        unsafe { fused_cpu::adamw(fused) };
        drop(grads);
        Ok(())
    }

    /// One update of a master-weight parameter: its f32 gradient (times the clipping factor)
    /// moves the master, fused on the CPU, and the model's weights become the master rounded.
    /// `tensor_ops` = (c₁, c₂, hyper-parameters) for the tensor-op path.
    fn step_master(
        p: &mut Param,
        grad_scale: f64,
        coef: AdamWCoefficients,
        tensor_ops: (f64, f64, Hyper),
        fused: bool,
    ) -> Result<()> {
        let Some(grad) = Self::master_grad(p)? else {
            return Ok(());
        };
        let Some(master) = p.master.as_ref().map(Tensor::shallow_clone) else {
            return Ok(());
        };
        let flat = |t: &Tensor| t.f_reshape([-1]);
        let (master, m, v, model) = (flat(&master)?, flat(&p.m)?, flat(&p.v)?, flat(&p.tensor)?);
        let n = master.size()[0];
        // chunk by chunk, so the f32 copy of a bf16 gradient never exceeds CHUNK values
        let mut start = 0;
        while start < n {
            let len = CHUNK.min(n - start);
            let part = |t: &Tensor| t.f_narrow(0, start, len);
            let mut g = part(&grad)?.f_to_kind(Kind::Float)?;
            if grad_scale != 1.0 {
                g = g.f_mul_scalar(grad_scale)?;
            }
            let chunk = MasterChunk {
                name: &p.name,
                master: part(&master)?,
                grad: g.f_contiguous()?,
                m: part(&m)?,
                v: part(&v)?,
            };
            chunk.update(coef, tensor_ops, fused)?;
            part(&model)?.f_copy_(&chunk.master)?;
            start += len;
        }
        Ok(())
    }
}

/// One contiguous stretch of a master-weight parameter: views of its master and moments, and
/// its f32 gradient.
struct MasterChunk<'a> {
    name: &'a str,
    master: Tensor,
    grad: Tensor,
    m: Tensor,
    v: Tensor,
}

impl MasterChunk<'_> {
    /// AdamW on the chunk, in place: fused on contiguous f32 CPU memory, else libtorch ops.
    fn update(
        &self,
        coef: AdamWCoefficients,
        tensor_ops: (f64, f64, Hyper),
        fused: bool,
    ) -> Result<()> {
        let raw = (
            RawF32::of(&self.master),
            RawF32::of(&self.grad),
            RawF32::of(&self.m),
            RawF32::of(&self.v),
        );
        match raw {
            (Some(param), Some(grad), Some(m), Some(v)) if fused => {
                let n = param.len();
                if grad.len() != n || m.len() != n || v.len() != n {
                    return Err(TrainError::Input(format!(
                        "parameter `{}` has {n} values but its gradient / moments have {} / {} / {}",
                        self.name,
                        grad.len(),
                        m.len(),
                        v.len()
                    )));
                }
                // one piece per core: a chunk is one tensor, and the kernel shares out items
                let cores = tch::get_num_threads().max(1) as usize;
                let items = param
                    .split(cores)
                    .into_iter()
                    .zip(grad.split(cores))
                    .zip(m.split(cores).into_iter().zip(v.split(cores)))
                    .map(|((param, grad), (m, v))| AdamWItem {
                        param,
                        grad,
                        m,
                        v,
                        coef,
                    })
                    .collect();
                // SAFETY: master, gradient and moments are live, distinct (non-overlapping)
                // tensors held by `self` until the call returns, split into disjoint pieces
                unsafe { fused_cpu::adamw(items) };
            }
            _ => {
                let (c1, c2, hyper) = tensor_ops;
                let (mut m, mut v) = (self.m.shallow_clone(), self.v.shallow_clone());
                let new =
                    adamw_tensor_ops(&self.master, &self.grad, &mut m, &mut v, (c1, c2), hyper)?;
                // the moments were replaced by new tensors: write them back into the views
                self.m.shallow_clone().f_copy_(&m)?;
                self.v.shallow_clone().f_copy_(&v)?;
                self.master.shallow_clone().f_copy_(&new)?;
            }
        }
        Ok(())
    }
}

impl AdamW {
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

/// `t`'s gradient; when backward gave it none, a zero one is made first (a backward of 0·Σt).
pub fn defined_grad(t: &Tensor) -> Result<Tensor> {
    let g = t.grad();
    if g.defined() {
        return Ok(g);
    }
    t.f_sum(t.kind())?.f_mul_scalar(0.0)?.f_backward()?;
    Ok(t.grad())
}

/// Values per chunk where a large tensor is processed piecewise (16 Mi: 64 MiB of f32).
const CHUNK: i64 = 1 << 24;

/// AdamW's hyper-parameters for one parameter: (β₁, β₂, ε, lr, λ).
type Hyper = (f64, f64, f64, f64, f64);

/// AdamW as libtorch ops on f32 weights `w` and gradient `g` with bias corrections
/// `(c₁, c₂)`, updating the moments; returns the new weights.
fn adamw_tensor_ops(
    w: &Tensor,
    g: &Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    (c1, c2): (f64, f64),
    (b1, b2, eps, lr, weight_decay): Hyper,
) -> Result<Tensor> {
    *m = m.f_mul_scalar(b1)?.f_add(&g.f_mul_scalar(1.0 - b1)?)?;
    *v = v
        .f_mul_scalar(b2)?
        .f_add(&g.f_square()?.f_mul_scalar(1.0 - b2)?)?;
    let mut update = m
        .f_div_scalar(c1)?
        .f_div(&v.f_div_scalar(c2)?.f_sqrt()?.f_add_scalar(eps)?)?;
    if weight_decay > 0.0 {
        update = update.f_add(&w.f_mul_scalar(weight_decay)?)?;
    }
    Ok(w.f_sub(&update.f_mul_scalar(lr)?)?)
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
