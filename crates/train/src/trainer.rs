//! What a training step changes, in one place: [`Trainer`] owns the policy and its
//! data-parallel replicas, the frozen aux LM, the optimizer, its schedule, the weights' EMA and
//! the step counters; [`Trainer::step`] is the one function through which a step happens —
//! forward and backward of every micro-batch (here and on the replicas), the gradients reduced
//! over the replicas, clipped, the optimizer update, the skip of a non-finite step, and the EMA
//! update. How a step computes (its precision, where its gradients are reduced) changes here
//! and in the functions it calls ([`crate::step`], [`crate::micro_batch`]), not in the loop.

use crate::checkpoint::{restore, TrainerState};
use crate::config::{OptimSection, Precision};
use crate::ema::Ema;
use crate::optim::{AdamW, AdamWConfig, GroupConfig};
use crate::params::policy_parameters;
use crate::replicas::Replicas;
use crate::schedule::Schedule;
use crate::step::{train_step, StepConfig, StepModels, StepReport};
use crate::{Result, TrainError};
use models::qwen3_vl::Qwen3VlConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::{DualCotPolicy, Observation, Targets};
use std::path::Path;
use tch::Device;

pub struct Trainer {
    pub policy: DualCotPolicy,
    /// The frozen aux LM the linguistic stream is trained against (when it is on).
    pub aux: Option<AuxDecoder>,
    /// Copies of the policy on other CPU threads (`optim.data_parallel` > 1).
    replicas: Option<Replicas>,
    pub opt: AdamW,
    /// The average of the trainable weights (`optim.ema_decay`).
    pub ema: Option<Ema>,
    pub schedule: Schedule,
    step_cfg: StepConfig,
    max_nan_steps: u64,
    /// The arithmetic of the steps (`optim.precision`), recorded in checkpoints.
    pub precision: Precision,
    /// Steps taken so far (applied or skipped).
    pub steps: u64,
    /// Steps skipped for a NaN/Inf loss or gradient.
    pub nan_steps: u64,
    /// The loss of the latest applied step (NaN before the first).
    pub last_loss: f64,
}

impl Trainer {
    /// The optimizer of `o` over `policy`'s parameters (groups VLM, CoT streams, action head),
    /// its warm-up + cosine schedule and the weights' EMA, at step 0.
    ///
    /// With `optim.precision = "bf16-mixed"` the optimizer first copies the f32 weights as its
    /// masters, then the policy and the aux LM are cast to bf16.
    pub fn new(
        mut policy: DualCotPolicy,
        mut aux: Option<AuxDecoder>,
        o: &OptimSection,
    ) -> Result<Self> {
        let group = |lr| GroupConfig {
            lr,
            weight_decay: o.weight_decay,
        };
        let opt_cfg = AdamWConfig {
            beta1: o.beta1,
            beta2: o.beta2,
            eps: 1e-8,
            groups: vec![group(o.lr_vlm), group(o.lr_cot), group(o.lr_head)],
        };
        let mut opt = AdamW::new(policy_parameters(&policy), opt_cfg)?;
        if o.precision == Precision::Bf16Mixed {
            opt.keep_f32_masters()?;
            policy.vs.set_kind(o.precision.compute_kind());
            if let Some(a) = aux.as_mut() {
                a.vs.set_kind(o.precision.compute_kind());
            }
        }
        let ema = o
            .ema_decay
            .map(|d| Ema::over(opt.trained_weights(), d))
            .transpose()?;
        Ok(Self {
            policy,
            aux,
            replicas: None,
            opt,
            ema,
            schedule: Schedule {
                warmup_steps: o.warmup_steps,
                total_steps: o.steps,
                floor: o.lr_floor,
            },
            step_cfg: StepConfig {
                seed: o.seed,
                max_grad_norm: o.max_grad_norm,
            },
            max_nan_steps: o.max_nan_steps,
            precision: o.precision,
            steps: 0,
            nan_steps: 0,
            last_loss: f64::NAN,
        })
    }

    /// Continues from the checkpoint `dir`: weights, optimizer moments, EMA, step counters.
    /// Returns the trainer state it was saved with (the loop's own extra state included).
    pub fn resume(&mut self, dir: &Path) -> Result<TrainerState> {
        runtime::checkpoint::check_head_version(dir)?;
        let state = restore(dir, &self.policy.vs, &mut self.opt, self.ema.as_mut())?;
        self.steps = state.step;
        self.nan_steps = state.extra["nan_steps"].as_u64().unwrap_or(0);
        self.opt.step = state.extra["optimizer_step"].as_u64().unwrap_or(self.steps);
        Ok(state)
    }

    /// Starts `data_parallel - 1` replicas of the policy on other CPU threads, copied from its
    /// current weights (so after a resume); none for 0 or 1.
    pub fn spawn_replicas(
        &mut self,
        data_parallel: usize,
        vlm_config: &Qwen3VlConfig,
        device: Device,
    ) -> Result<()> {
        self.replicas = match data_parallel {
            0 | 1 => None,
            _ if device != Device::Cpu => {
                return Err(TrainError::input(format!(
                    "optim.data_parallel = {data_parallel} splits batches over CPU threads; on \
                     {device:?} use 1"
                )))
            }
            n => Some(Replicas::spawn(
                n - 1,
                &self.policy,
                vlm_config,
                self.aux.as_ref(),
            )?),
        };
        Ok(())
    }

    /// One step over `micro_batches` (their gradients averaged): forward, backward, gradient
    /// reduction and clipping, the optimizer update (none when the loss or a gradient is
    /// NaN/Inf), then the EMA update. Errs once more than `optim.max_nan_steps` steps were
    /// skipped.
    pub fn step(&mut self, micro_batches: &[(Vec<Observation>, Targets)]) -> Result<StepReport> {
        let micro: Vec<(&[Observation], &Targets)> =
            micro_batches.iter().map(|(ob, t)| (&ob[..], t)).collect();
        let models = StepModels {
            policy: &self.policy,
            aux: self.aux.as_ref(),
            replicas: self.replicas.as_ref(),
        };
        let report = train_step(
            &models,
            &mut self.opt,
            &self.schedule,
            &self.step_cfg,
            self.steps,
            &micro,
        )?;
        self.steps += 1;
        if report.skipped {
            self.nan_steps += 1;
            eprintln!(
                "step {}: non-finite loss or gradient, step skipped ({} so far)",
                report.step, self.nan_steps
            );
            if self.nan_steps > self.max_nan_steps {
                return Err(TrainError::input(format!(
                    "aborting: {} steps had NaN/Inf losses (limit {})",
                    self.nan_steps, self.max_nan_steps
                )));
            }
        } else {
            self.last_loss = report.loss;
            if let Some(e) = self.ema.as_mut() {
                e.update()?;
            }
        }
        Ok(report)
    }

    /// The trainer state a checkpoint saves: the step, and what the loop needs to continue
    /// exactly (NaN count, optimizer step, the planned total of `optim.minutes`, EMA updates).
    pub fn state(&self, budget_total: Option<u64>) -> TrainerState {
        TrainerState {
            step: self.steps,
            extra: serde_json::json!({
                "nan_steps": self.nan_steps,
                "optimizer_step": self.opt.step,
                "budget_total_steps": budget_total,
                "ema_updates": self.ema.as_ref().map_or(0, |e| e.updates),
                "precision": self.precision.name(),
            }),
        }
    }
}
