//! One optimizer step of the policy: gradient accumulation over micro-batches, a NaN/Inf guard,
//! global grad-norm clipping, the scheduled learning rate. Each step seeds libtorch's RNG from
//! (seed, step), so the noise and flow-matching times of step k are the same whether or not the
//! run was interrupted before it — which is what makes a resumed run equal an uninterrupted one.

use crate::micro_batch::{micro_batch_backward, MicroBatchLosses};
use crate::optim::AdamW;
use crate::replicas::Replicas;
use crate::schedule::Schedule;
use crate::{Result, TrainError};
use policy::flow_matching::FlowDraws;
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
    /// Where this thread's time went: forward and backward of its micro-batches (the
    /// replicas' run alongside), then the gradient reduction, clipping and the update.
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
}

/// What computes a step: the policy being trained, the frozen aux LM (when the linguistic
/// stream is on) and the policy's data-parallel replicas on other threads, if any.
#[derive(Clone, Copy)]
pub struct StepModels<'a> {
    pub policy: &'a DualCotPolicy,
    pub aux: Option<&'a AuxDecoder>,
    pub replicas: Option<&'a Replicas>,
}

/// Runs step `step` over `micro_batches` (their gradients are averaged). Without replicas they
/// run here one after another; with R replicas they go out in rounds of 1 + R computed at once,
/// the first of a round on this thread, the others on replicas 1..R. Either way the step's
/// randomness is drawn first, in micro-batch order, so both give the same numbers.
pub fn train_step(
    models: &StepModels,
    opt: &mut AdamW,
    schedule: &Schedule,
    cfg: &StepConfig,
    step: u64,
    micro_batches: &[(&[Observation], &Targets)],
) -> Result<StepReport> {
    let replicas = models.replicas;
    tch::manual_seed((cfg.seed.wrapping_mul(1_000_003).wrapping_add(step)) as i64 & i64::MAX);
    opt.zero_grad();
    let n = micro_batches.len().max(1) as f64;
    let mut draws = Vec::with_capacity(micro_batches.len());
    for (_, targets) in micro_batches {
        draws.push(models.policy.flow_draws(targets)?);
    }
    let per_round = 1 + replicas.map_or(0, Replicas::len);
    // bf16 gradients of several micro-batches are summed in the optimizer's f32 buffers
    let accumulate_in_f32 = opt.has_masters() && micro_batches.len() > 1;
    let mut results: Vec<MicroBatchLosses> = Vec::with_capacity(micro_batches.len());
    let mut draws = draws.into_iter();
    for round in micro_batches.chunks(per_round) {
        let round_draws: Vec<FlowDraws> = draws.by_ref().take(round.len()).collect();
        results.extend(run_round(models, round, round_draws, n)?);
        if accumulate_in_f32 {
            opt.accumulate_micro_batch()?;
        }
        if results.iter().any(|r| !r.total.is_finite()) {
            break;
        }
    }
    let finite =
        results.len() == micro_batches.len() && results.iter().all(|r| r.total.is_finite());
    let (mut loss, mut action, mut visual, mut linguistic) = (0.0, 0.0, None::<f64>, None::<f64>);
    for r in results.iter().filter(|r| r.total.is_finite()) {
        loss += r.total / n;
        action += r.action / n;
        if let Some(v) = r.visual {
            *visual.get_or_insert(0.0) += v / n;
        }
        if let Some(v) = r.linguistic {
            *linguistic.get_or_insert(0.0) += v / n;
        }
    }
    let update_start = std::time::Instant::now();
    if finite {
        if let Some(r) = replicas {
            r.add_gradients_to_main()?;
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
    if let Some(r) = replicas {
        r.sync()?;
    }
    let optimizer_ms = update_start.elapsed().as_secs_f64() * 1e3;
    let per_round = per_round.max(1);
    // this thread computed every `per_round`-th micro-batch, starting with the first
    let mine = results.iter().step_by(per_round);
    let (forward_ms, backward_ms) = mine.fold((0.0, 0.0), |(f, b), r| {
        (f + r.forward_s * 1e3, b + r.backward_s * 1e3)
    });
    Ok(StepReport {
        step,
        loss: if finite { loss } else { f64::NAN },
        action,
        visual,
        linguistic,
        grad_norm,
        lr_factor,
        skipped,
        forward_ms,
        backward_ms,
        optimizer_ms,
    })
}

/// One round: `round[0]` on this thread while replica k computes `round[k + 1]`.
fn run_round(
    models: &StepModels,
    round: &[(&[Observation], &Targets)],
    draws: Vec<FlowDraws>,
    divisor: f64,
) -> Result<Vec<MicroBatchLosses>> {
    let mut draws = draws.into_iter();
    let here = draws
        .next()
        .ok_or_else(|| TrainError::Input("a round without micro-batches".into()))?;
    let mut started = 0;
    let mut failed_start = None;
    if let Some(r) = models.replicas {
        for ((obs, targets), d) in round[1..].iter().zip(draws) {
            if let Err(e) = r.start(started, obs, targets, d, divisor) {
                failed_start = Some(e);
                break;
            }
            started += 1;
        }
    }
    let (obs, targets) = round[0];
    let mine = match failed_start {
        None => micro_batch_backward(models.policy, obs, targets, models.aux, &here, divisor),
        Some(e) => Err(e),
    };
    // every started replica is waited for before an error returns: none may still be writing
    // its gradients when the caller goes on
    let theirs: Vec<Result<MicroBatchLosses>> = match models.replicas {
        Some(r) => (0..started).map(|k| r.finish(k)).collect(),
        None => Vec::new(),
    };
    let mut out = vec![mine?];
    for t in theirs {
        out.push(t?);
    }
    Ok(out)
}
