//! Forward and backward of one micro-batch: what every thread of a step computes, the main one
//! and each data-parallel replica alike.

use crate::Result;
use policy::flow_matching::FlowDraws;
use policy::linguistic_cot::AuxDecoder;
use policy::{DualCotPolicy, Observation, Targets};

/// The loss values of one micro-batch whose backward pass has run (it is skipped when the
/// total is NaN/Inf: that step will not be applied).
#[derive(Debug, Clone, Copy)]
pub struct MicroBatchLosses {
    pub total: f64,
    pub action: f64,
    pub visual: Option<f64>,
    pub linguistic: Option<f64>,
    /// Seconds of the forward (the loss read included) and of the backward.
    pub forward_s: f64,
    pub backward_s: f64,
}

/// Forward and backward of one micro-batch, its loss divided by `divisor` (the number of
/// micro-batches of the step) so that the accumulated gradients are their mean.
pub fn micro_batch_backward(
    policy: &DualCotPolicy,
    obs: &[Observation],
    targets: &Targets,
    aux: Option<&AuxDecoder>,
    draws: &FlowDraws,
    divisor: f64,
) -> Result<MicroBatchLosses> {
    let start = std::time::Instant::now();
    let l = policy.loss_drawn(obs, targets, aux, draws)?;
    let total = l.total.double_value(&[]);
    let forward_s = start.elapsed().as_secs_f64();
    if total.is_finite() {
        l.total.f_div_scalar(divisor)?.f_backward()?;
    }
    let backward_s = start.elapsed().as_secs_f64() - forward_s;
    Ok(MicroBatchLosses {
        total,
        action: l.action,
        visual: l.visual,
        linguistic: l.linguistic,
        forward_s,
        backward_s,
    })
}
