//! Flow matching for the action head (GR00T N1.5 / π0 conventions, t = 0 noise, t = 1 data).
//!
//! - Path: `a_t = t·A + (1 − t)·a_0`, `a_0 ~ N(0, I)`; target velocity `u = A − a_0`.
//! - Training time: `t = (s − X)/s`, `X ~ Beta(1.5, 1)`, `s = 0.999`, which favours small t (the
//!   noisy end); clamped to [0, 1].
//! - Loss: `‖v_θ(a_t, t) − u‖²` averaged over the real (unmasked) steps and action dims.
//! - Sampling: K Euler steps from `a_0`: `a ← a + v_θ(a, t_k)/K`, `t_k = k/K`.
//!
//! All randomness comes from the caller's [`Rng`] (see [`crate::rng`]), drawn on the CPU and
//! moved to the head's device. Training draws it up front ([`FlowDraws`]: noise, then times,
//! then the head's dropout masks) so that micro-batches computed on several threads at once
//! still get the numbers a sequential run would have drawn.

use crate::action_head::{ActionHead, DitContext, DropoutMasks};
use crate::rng::Rng;
use crate::{PolicyError, Result};
use tch::{Device, Kind, Tensor};

/// GR00T's `noise_s`: keeps t away from exactly 1.
const NOISE_S: f64 = 0.999;
const BETA_ALPHA: f64 = 1.5;

/// `batch` training times `[B]` (f32) in [0, 1] on `device`: `(0.999 − X)/0.999`,
/// `X ~ Beta(1.5, 1)`, from `batch` uniforms of `rng`.
pub fn sample_time(rng: &mut Rng, batch: i64, device: Device) -> Result<Tensor> {
    if batch < 1 {
        return Err(PolicyError::input(format!(
            "time batch must be at least 1, got {batch}"
        )));
    }
    // Beta(α, 1) has CDF x^α, so U^(1/α) samples it by inversion.
    let x = rng
        .uniform(&[batch])?
        .f_to_device(device)?
        .f_pow_tensor_scalar(1.0 / BETA_ALPHA)?;
    Ok(x.f_neg()?
        .f_add_scalar(NOISE_S)?
        .f_div_scalar(NOISE_S)?
        .f_clamp(0.0, 1.0)?)
}

/// The random numbers of one flow-matching loss: noise a_0 `[B·r, H, A]`, times t `[B·r]` and
/// the head's dropout masks (`None` without dropout) for a batch of B chunks with r noise repeats.
#[derive(Debug)]
pub struct FlowDraws {
    pub noise: Tensor,
    pub t: Tensor,
    pub dropout: Option<DropoutMasks>,
}

impl FlowDraws {
    /// Draws from `rng`, placed on the head's device: the noise first, then the times, then
    /// the dropout masks.
    pub fn draw(
        head: &ActionHead,
        batch: i64,
        horizon: i64,
        repeats: i64,
        rng: &mut Rng,
    ) -> Result<Self> {
        if repeats < 1 {
            return Err(PolicyError::input(format!(
                "noise repeats must be at least 1, got {repeats}"
            )));
        }
        let rows = batch * repeats;
        let device = head.device();
        let noise = rng
            .normal(&[rows, horizon, head.action_dim()])?
            .f_to_device(device)?;
        let t = sample_time(rng, rows, device)?;
        let dropout = head.draw_dropout(rows, horizon, rng)?;
        Ok(Self { noise, t, dropout })
    }

    /// The same draws on `device` (a CPU/CUDA comparison feeds both the same numbers).
    pub fn to_device(&self, device: Device) -> Result<Self> {
        Ok(Self {
            noise: self.noise.f_to_device(device)?,
            t: self.t.f_to_device(device)?,
            dropout: self
                .dropout
                .as_ref()
                .map(|d| d.to_device(device))
                .transpose()?,
        })
    }
}

/// Flow-matching loss (scalar, f32) of `head` on action chunks `actions: [B, H, A]` with
/// `action_mask: [B, H]` (nonzero = real step, 0 = past the episode end), drawing its noise and
/// times here from `rng`.
///
/// `repeats = r ≥ 1` draws r independent (t, noise) pairs per sample, reusing the context tiled
/// along the batch. Padded steps are zeroed before noising so their content cannot reach the real
/// steps through self-attention; an all-padding batch gives a zero loss that still has a graph.
pub fn flow_matching_loss(
    head: &ActionHead,
    ctx: &DitContext,
    actions: &Tensor,
    action_mask: &Tensor,
    state: Option<&Tensor>,
    repeats: i64,
    rng: &mut Rng,
) -> Result<Tensor> {
    check_inputs(head, ctx, actions, action_mask, repeats)?;
    let s = actions.size();
    let draws = FlowDraws::draw(head, s[0], s[1], repeats, rng)?;
    flow_matching_loss_drawn(head, ctx, actions, action_mask, state, repeats, &draws)
}

/// As [`flow_matching_loss`], with the noise and times given (drawn for `repeats`, so their
/// batch is B·r).
pub fn flow_matching_loss_drawn(
    head: &ActionHead,
    ctx: &DitContext,
    actions: &Tensor,
    action_mask: &Tensor,
    state: Option<&Tensor>,
    repeats: i64,
    draws: &FlowDraws,
) -> Result<Tensor> {
    check_inputs(head, ctx, actions, action_mask, repeats)?;
    let s = actions.size();
    let drawn = s[0] * repeats;
    if draws.noise.size() != [drawn, s[1], s[2]] || draws.t.size() != [drawn] {
        return Err(PolicyError::input(format!(
            "flow-matching draws have noise {:?} and times {:?}; {repeats} repeats of chunks {s:?} need noise [{drawn}, {}, {}] and times [{drawn}]",
            draws.noise.size(),
            draws.t.size(),
            s[1],
            s[2]
        )));
    }
    let device = head.device();
    let mask = action_mask
        .f_to_device(device)?
        .f_ne(0)?
        .f_to_kind(Kind::Float)?;
    let actions = actions
        .f_to_device(device)?
        .f_to_kind(Kind::Float)?
        .f_mul(&mask.f_unsqueeze(-1)?)?;

    let (ctx_r, actions, mask, state) = if repeats == 1 {
        (None, actions, mask, state.map(Tensor::shallow_clone))
    } else {
        let state = match state {
            Some(x) => Some(x.f_repeat([repeats, 1])?),
            None => None,
        };
        (
            Some(ctx.repeat(repeats)?),
            actions.f_repeat([repeats, 1, 1])?,
            mask.f_repeat([repeats, 1])?,
            state,
        )
    };
    let ctx = ctx_r.as_ref().unwrap_or(ctx);
    let batch = ctx.batch();

    let noise = draws.noise.f_to_device(device)?;
    let t = draws.t.f_to_device(device)?;
    let tb = t.f_view([batch, 1, 1])?;
    let noisy = tb
        .f_mul(&actions)?
        .f_add(&tb.f_neg()?.f_add_scalar(1.0)?.f_mul(&noise)?)?;
    let target = actions.f_sub(&noise)?;

    let pred = head
        .velocity_train(ctx, &noisy, &t, state.as_ref(), draws.dropout.as_ref())?
        .f_to_kind(Kind::Float)?;
    let err = pred
        .f_sub(&target)?
        .f_square()?
        .f_mul(&mask.f_unsqueeze(-1)?)?
        .f_sum(Kind::Float)?;
    // Mean over real steps × action dims; with no real step the numerator is 0 (clamp avoids 0/0).
    let count = mask
        .f_sum(Kind::Float)?
        .f_mul_scalar(head.action_dim() as f64)?
        .f_clamp_min(1.0)?;
    Ok(err.f_div(&count)?)
}

/// The shapes [`flow_matching_loss`] takes, and at least one noise repeat.
fn check_inputs(
    head: &ActionHead,
    ctx: &DitContext,
    actions: &Tensor,
    action_mask: &Tensor,
    repeats: i64,
) -> Result<()> {
    if repeats < 1 {
        return Err(PolicyError::input(format!(
            "noise repeats must be at least 1, got {repeats}"
        )));
    }
    let s = actions.size();
    if s.len() != 3 || s[0] != ctx.batch() || s[2] != head.action_dim() {
        return Err(PolicyError::input(format!(
            "actions have shape {s:?}, expected [{}, horizon, {}] (batch, action_dim)",
            ctx.batch(),
            head.action_dim()
        )));
    }
    if action_mask.size() != [s[0], s[1]] {
        return Err(PolicyError::input(format!(
            "action mask has shape {:?}, expected [{}, {}]",
            action_mask.size(),
            s[0],
            s[1]
        )));
    }
    Ok(())
}

/// Generic Euler integrator: `steps` updates `a ← a + v(a, t_k)/K`, `t_k = k/K`, from `a0`.
pub fn euler(
    a0: &Tensor,
    steps: i64,
    mut velocity: impl FnMut(&Tensor, f64) -> Result<Tensor>,
) -> Result<Tensor> {
    if steps < 1 {
        return Err(PolicyError::input(format!(
            "Euler needs at least 1 step, got {steps}"
        )));
    }
    let dt = 1.0 / steps as f64;
    let mut a = a0.shallow_clone();
    for k in 0..steps {
        let v = velocity(&a, k as f64 / steps as f64)?;
        if v.size() != a.size() {
            return Err(PolicyError::input(format!(
                "velocity has shape {:?}, the state has {:?}",
                v.size(),
                a.size()
            )));
        }
        a = a.f_add(&v.f_mul_scalar(dt)?)?;
    }
    Ok(a)
}

/// Samples action chunks `[B, horizon, action_dim]` with `steps` Euler steps (GR00T uses 4),
/// reusing `ctx`'s keys/values at every step. Noise: [`initial_noise`] of `rng` for the B rows.
/// Runs without autograd. The inputs are validated once and the terms that depend on t only
/// are computed for all steps in one batch ([`ActionHead::euler_plan`]); the result equals the
/// per-step [`ActionHead::velocity`] loop up to float rounding.
pub fn sample_actions(
    head: &ActionHead,
    ctx: &DitContext,
    state: Option<&Tensor>,
    horizon: i64,
    steps: i64,
    rng: &mut Rng,
) -> Result<Tensor> {
    if steps < 1 {
        return Err(PolicyError::input(format!(
            "Euler needs at least 1 step, got {steps}"
        )));
    }
    let a0 = initial_noise(head, rng, ctx.batch(), horizon)?;
    sample_actions_from(head, ctx, state, &a0, steps)
}

/// The initial noise of sampling `rows` chunks of `horizon`: f32 standard normals
/// `[rows, horizon, action_dim]` on the CPU, drawn row after row from `rng` (so `rows` chunks
/// drawn at once equal `rows` draws of one).
pub fn initial_noise(head: &ActionHead, rng: &mut Rng, rows: i64, horizon: i64) -> Result<Tensor> {
    let max = head.config().max_horizon;
    if horizon < 1 || horizon > max {
        return Err(PolicyError::input(format!(
            "horizon {horizon} out of range: must be in 1..={max} (max_horizon)"
        )));
    }
    if rows < 1 {
        return Err(PolicyError::input(format!(
            "noise for {rows} rows: at least one is needed"
        )));
    }
    rng.normal(&[rows, horizon, head.action_dim()])
}

/// [`sample_actions`] from the given initial noise `a0: [B, horizon, action_dim]`.
pub fn sample_actions_from(
    head: &ActionHead,
    ctx: &DitContext,
    state: Option<&Tensor>,
    a0: &Tensor,
    steps: i64,
) -> Result<Tensor> {
    let _guard = tch::no_grad_guard();
    let s = a0.size();
    if s.len() != 3 || s[0] != ctx.batch() || s[2] != head.action_dim() {
        return Err(PolicyError::input(format!(
            "initial noise has shape {s:?}, expected [{}, horizon, {}]",
            ctx.batch(),
            head.action_dim()
        )));
    }
    let plan = head.euler_plan(ctx, state, s[1], steps)?;
    let a0 = a0.f_to_device(head.device())?.f_to_kind(head.kind())?;
    let mut step = 0;
    euler(&a0, steps, |a, _t| {
        let v = head.planned_velocity(ctx, &plan, a, step);
        step += 1;
        v
    })
}
