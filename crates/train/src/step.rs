//! One optimizer step of the policy: gradient accumulation over micro-batches, a NaN/Inf guard,
//! global grad-norm clipping, the scheduled learning rate. Micro-batch k of step s draws its
//! noise, flow-matching times and dropout masks from a generator of its own seeded by
//! (seed, s, k) ([`policy::rng::Rng`]), so they are the same whether or not the run was
//! interrupted before the step (a resumed run equals an uninterrupted one), whichever thread or
//! rank computes the micro-batch, and whatever else runs in the process.

use crate::micro_batch::{micro_batch_backward, MicroBatchLosses};
use crate::optim::AdamW;
use crate::ranks::Ranks;
use crate::replicas::Replicas;
use crate::schedule::Schedule;
use crate::{Result, TrainError};
use policy::flow_matching::FlowDraws;
use policy::linguistic_cot::AuxDecoder;
use policy::{DualCotPolicy, Observation, Rng, Targets};
use tch::Tensor;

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
    /// Of `optimizer_ms`, the collectives with the other ranks (losses, gradients, norm,
    /// updated weights); 0 in one process. They run after the backward, not during it.
    pub communication_ms: f64,
}

/// What computes a step: the policy being trained, the frozen aux LM (when the linguistic
/// stream is on), the policy's data-parallel replicas on other threads, and the other ranks of
/// a multi-process job, if any.
#[derive(Clone, Copy)]
pub struct StepModels<'a> {
    pub policy: &'a DualCotPolicy,
    pub aux: Option<&'a AuxDecoder>,
    pub replicas: Option<&'a Replicas>,
    /// The ranks, with every trainable parameter (name, the model's tensor) in the same order
    /// on each.
    pub ranks: Option<(&'a Ranks, &'a [(String, Tensor)])>,
}

/// The generator seed of micro-batch `id` of step `step`.
fn micro_batch_seed(seed: u64, step: u64, id: u64) -> u64 {
    let base = seed.wrapping_mul(1_000_003).wrapping_add(step);
    base ^ id.wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Runs step `step` over `micro_batches` (their gradients are averaged, over every rank's when
/// there are ranks). Without replicas they run here one after another; with R replicas they go
/// out in rounds of 1 + R computed at once, the first of a round on this thread, the others on
/// replicas 1..R. Either way each micro-batch's randomness is drawn first from its own seed,
/// so both give the same numbers.
pub fn train_step(
    models: &StepModels,
    opt: &mut AdamW,
    schedule: &Schedule,
    cfg: &StepConfig,
    step: u64,
    micro_batches: &[(&[Observation], &Targets)],
) -> Result<StepReport> {
    let replicas = models.replicas;
    let ranks = models.ranks.map(|(r, _)| r);
    let world = ranks.map_or(1, Ranks::world);
    opt.zero_grad();
    if let Some((_, trainable)) = models.ranks.filter(|(r, _)| r.zero()) {
        // under ZeRO-1 the optimizer zeroes only the parameters this rank owns
        for (_, t) in trainable {
            let mut g = t.grad();
            if g.defined() {
                let _ = g.f_zero_()?;
            }
        }
    }
    let n = (micro_batches.len() * world).max(1) as f64;
    let mut draws = Vec::with_capacity(micro_batches.len());
    for (i, (_, targets)) in micro_batches.iter().enumerate() {
        let id = ranks.map_or(i as u64, |r| r.micro_batch_id(i));
        let mut rng = Rng::new(micro_batch_seed(cfg.seed, step, id));
        draws.push(models.policy.flow_draws(targets, &mut rng)?);
    }
    let per_round = 1 + replicas.map_or(0, Replicas::len);
    // bf16 gradients of several micro-batches are summed in the optimizer's f32 buffers; under
    // ZeRO-1 only an owner has them, and every rank must reduce the same tensors: in bf16
    let zero = ranks.is_some_and(Ranks::zero);
    let accumulate_in_f32 = opt.has_masters() && micro_batches.len() > 1 && !zero;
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
    let mut finite =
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
    let mut communication = std::time::Duration::ZERO;
    if let Some(r) = ranks {
        let start = std::time::Instant::now();
        // the step's losses over every rank's micro-batches, and whether all were finite
        let local = [
            if finite { 1.0 } else { 0.0 },
            loss,
            action,
            visual.unwrap_or(0.0),
            linguistic.unwrap_or(0.0),
        ];
        let all = r.sum(&local)?;
        finite = all[0] == world as f64;
        (loss, action) = (all[1], all[2]);
        visual = visual.map(|_| all[3]);
        linguistic = linguistic.map(|_| all[4]);
        communication += start.elapsed();
    }
    let grad_norm = match models.ranks {
        _ if !finite => f64::NAN,
        None => opt.clip_grad_norm(cfg.max_grad_norm)?,
        Some((r, trainable)) => {
            reduce_and_clip(r, trainable, opt, cfg.max_grad_norm, &mut communication)?
        }
    };
    let skipped = !finite || !grad_norm.is_finite();
    let lr_factor = schedule.factor(opt.step);
    if skipped {
        opt.zero_grad();
    } else {
        opt.step(lr_factor)?;
        if let Some((r, trainable)) = models.ranks {
            let start = std::time::Instant::now();
            r.share_updated(trainable)?;
            communication += start.elapsed();
        }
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
        communication_ms: communication.as_secs_f64() * 1e3,
    })
}

/// The gradients summed over the ranks (every rank's, or under ZeRO-1 each owner's), then
/// clipped to `max` by their global norm, which it returns; the collectives' time is added to
/// `communication`.
fn reduce_and_clip(
    ranks: &Ranks,
    trainable: &[(String, Tensor)],
    opt: &mut AdamW,
    max: Option<f64>,
    communication: &mut std::time::Duration,
) -> Result<f64> {
    if !ranks.zero() {
        // the optimizer holds every parameter: its gradients (f32 sums where it keeps them)
        let grads = opt.gradients()?;
        let start = std::time::Instant::now();
        ranks.reduce_gradients(&grads)?;
        *communication += start.elapsed();
        return opt.clip_grad_norm(max);
    }
    let grads = trainable
        .iter()
        .map(|(name, t)| Ok((name.clone(), crate::optim::defined_grad(t)?)))
        .collect::<Result<Vec<_>>>()?;
    let start = std::time::Instant::now();
    ranks.reduce_gradients(&grads)?;
    *communication += start.elapsed();
    // this rank's optimizer holds the parameters it owns: their squares summed over the ranks
    let local = opt.grad_sq_sum()?;
    let start = std::time::Instant::now();
    let sq = ranks.sum(&[local])?[0];
    *communication += start.elapsed();
    let norm = sq.sqrt();
    opt.clip_to(norm, max)?;
    Ok(norm)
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
