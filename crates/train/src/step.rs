//! One optimizer step of the policy: gradient accumulation over micro-batches, a NaN/Inf guard,
//! global grad-norm clipping, the scheduled learning rate. Each step seeds libtorch's RNG from
//! (seed, step), so the noise and flow-matching times of step k are the same whether or not the
//! run was interrupted before it — which is what makes a resumed run equal an uninterrupted one.

use crate::optim::AdamW;
use crate::schedule::Schedule;
use crate::Result;
use policy::linguistic_cot::AuxDecoder;
use policy::{DualCotPolicy, Observation, Targets};

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepConfig {
    pub seed: u64,
    pub max_grad_norm: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StepReport {
    pub step: u64,
    /// Mean over micro-batches.
    pub loss: f64,
    pub action: f64,
    pub visual: Option<f64>,
    pub linguistic: Option<f64>,
    pub grad_norm: f64,
    pub lr_factor: f64,
    /// The loss or a gradient was NaN/Inf: no update was made.
    pub skipped: bool,
}

/// Runs step `step` over `micro_batches` (their gradients are averaged).
pub fn train_step(
    policy: &DualCotPolicy,
    opt: &mut AdamW,
    schedule: &Schedule,
    cfg: &StepConfig,
    step: u64,
    micro_batches: &[(&[Observation], &Targets)],
    aux: Option<&AuxDecoder>,
) -> Result<StepReport> {
    tch::manual_seed((cfg.seed.wrapping_mul(1_000_003).wrapping_add(step)) as i64 & i64::MAX);
    opt.zero_grad();
    let n = micro_batches.len().max(1) as f64;
    let (mut loss, mut action, mut visual, mut linguistic) = (0.0, 0.0, None::<f64>, None::<f64>);
    let mut finite = true;
    for (obs, targets) in micro_batches {
        let l = policy.loss(obs, targets, aux)?;
        let value = l.total.double_value(&[]);
        if !value.is_finite() {
            finite = false;
            break;
        }
        l.total.f_div_scalar(n)?.backward();
        loss += value / n;
        action += l.action / n;
        if let Some(v) = l.visual {
            *visual.get_or_insert(0.0) += v / n;
        }
        if let Some(v) = l.linguistic {
            *linguistic.get_or_insert(0.0) += v / n;
        }
    }
    let grad_norm = if finite {
        opt.clip_grad_norm(cfg.max_grad_norm)?
    } else {
        f64::NAN
    };
    let skipped = !finite || !grad_norm.is_finite();
    let lr_factor = schedule.factor(opt.step);
    if skipped {
        opt.zero_grad();
    } else {
        opt.step(lr_factor)?;
    }
    Ok(StepReport {
        step,
        loss: if finite { loss } else { f64::NAN },
        action,
        visual,
        linguistic,
        grad_norm,
        lr_factor,
        skipped,
    })
}

/// The policy's trainable parameters with their optimizer groups.
pub fn policy_parameters(policy: &DualCotPolicy) -> Vec<(String, tch::Tensor, usize)> {
    let mut params: Vec<(String, tch::Tensor, usize)> = policy
        .vs
        .variables()
        .into_iter()
        .map(|(name, t)| {
            let group = DualCotPolicy::group_of(&name);
            (name, t, group)
        })
        .collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    params
}
