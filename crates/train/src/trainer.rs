//! What a training step changes, in one place: [`Trainer`] owns the policy and its
//! data-parallel replicas, the frozen aux LM, the optimizer, its schedule, the weights' EMA and
//! the step counters; [`Trainer::step`] is the one function through which a step happens —
//! forward and backward of every micro-batch (here and on the replicas), the gradients reduced
//! over the replicas, clipped, the optimizer update, the skip of a non-finite step, and the EMA
//! update. How a step computes (its precision, where its gradients are reduced) changes here
//! and in the functions it calls ([`crate::step`], [`crate::micro_batch`]), not in the loop.

use crate::checkpoint::{restore, SavedTensors, TrainerState};
use crate::config::{OptimSection, Precision};
use crate::ema::Ema;
use crate::optim::{AdamW, AdamWConfig, GroupConfig};
use crate::params::policy_parameters;
use crate::ranks::Ranks;
use crate::replicas::Replicas;
use crate::schedule::Schedule;
use crate::step::{train_step, StepConfig, StepModels, StepReport};
use crate::{Result, TrainError};
use models::qwen3_vl::Qwen3VlConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::{DualCotPolicy, Observation, Targets};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use tch::{Device, Tensor};

pub struct Trainer {
    pub policy: DualCotPolicy,
    /// The frozen aux LM the linguistic stream is trained against (when it is on).
    pub aux: Option<AuxDecoder>,
    /// Copies of the policy on other CPU threads (`optim.data_parallel` > 1).
    replicas: Option<Replicas>,
    /// The other processes of a `torchrun`/`srun` job, when there are any.
    ranks: Option<Ranks>,
    /// Every trainable parameter (name, the model's tensor), sorted by name: what the ranks
    /// reduce and share (the optimizer holds only this rank's share under ZeRO-1).
    trainable: Vec<(String, Tensor)>,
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
    pub fn new(policy: DualCotPolicy, aux: Option<AuxDecoder>, o: &OptimSection) -> Result<Self> {
        Self::new_on(policy, aux, o, None)
    }

    /// As [`Self::new`], as one rank of `dist` when it has other ranks: rank 0's weights are
    /// broadcast first (before any master copy), and under `optim.zero = 1` the optimizer and
    /// EMA cover this rank's share of the parameters only.
    pub fn new_on(
        mut policy: DualCotPolicy,
        mut aux: Option<AuxDecoder>,
        o: &OptimSection,
        dist: Option<Arc<dist::Dist>>,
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
        let params = policy_parameters(&policy);
        let trainable: Vec<(String, Tensor)> = params
            .iter()
            .filter(|(_, t, _)| t.requires_grad())
            .map(|(n, t, _)| (n.clone(), t.shallow_clone()))
            .collect();
        let ranks = match dist.filter(|d| d.group().is_some()) {
            Some(d) => {
                let r = Ranks::new(d, o.zero == 1, o.data_parallel, &trainable)?;
                let mut all: Vec<(String, Tensor)> = policy.vs.variables().into_iter().collect();
                all.sort_by(|a, b| a.0.cmp(&b.0));
                let tensors: Vec<Tensor> = all.into_iter().map(|(_, t)| t).collect();
                r.broadcast_from_main(&tensors)?;
                Some(r)
            }
            None => None,
        };
        let owned = params
            .into_iter()
            .filter(|(n, _, _)| ranks.as_ref().is_none_or(|r| r.owns(n)))
            .collect();
        let mut opt = AdamW::new(owned, opt_cfg)?;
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
            ranks,
            trainable,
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
    /// current weights (so after a resume); none for 0 or 1, and none on a GPU, which computes
    /// the `data_parallel` micro-batches of a batch one after another.
    pub fn spawn_replicas(
        &mut self,
        data_parallel: usize,
        vlm_config: &Qwen3VlConfig,
        device: Device,
    ) -> Result<()> {
        self.replicas = match data_parallel {
            0 | 1 => None,
            // one GPU computes the micro-batches one after another: gradient accumulation
            _ if device != Device::Cpu => None,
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
            ranks: self.ranks.as_ref().map(|r| (r, &self.trainable[..])),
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
            // every rank skips the step; rank 0 says so
            if self.ranks.as_ref().is_none_or(|r| r.rank() == 0) {
                eprintln!(
                    "step {}: non-finite loss or gradient, step skipped ({} so far)",
                    report.step, self.nan_steps
                );
            }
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

    /// What a checkpoint of the trainer holds, on rank 0 (or alone); `None` on the other ranks.
    /// Under ZeRO-1 every rank must call it: the owners' master weights, moments and EMA are
    /// gathered onto rank 0 one parameter at a time.
    pub fn saved_tensors(&self) -> Result<Option<SavedTensors>> {
        let main = self.ranks.as_ref().is_none_or(|r| r.rank() == 0);
        let Some(r) = self.ranks.as_ref().filter(|r| r.zero()) else {
            return Ok(if main {
                Some(SavedTensors::of(
                    &self.policy.vs,
                    &self.opt,
                    self.ema.as_ref(),
                )?)
            } else {
                None
            });
        };
        let names: Vec<String> = self.trainable.iter().map(|(n, _)| n.clone()).collect();
        let shapes: HashMap<&str, Vec<i64>> = self
            .trainable
            .iter()
            .map(|(n, t)| (n.as_str(), t.size()))
            .collect();
        let shape = |n: &str| shapes.get(n).cloned();
        let trained: HashMap<String, Tensor> = self.opt.trained_weights().into_iter().collect();
        let moments: HashMap<String, Tensor> = self.opt.state().into_iter().collect();
        let local =
            |map: &HashMap<String, Tensor>, key: String| map.get(&key).map(|t| t.shallow_clone());
        let weights = r.gather_on_main(&names, |n| local(&trained, n.to_string()), shape)?;
        let m = r.gather_on_main(&names, |n| local(&moments, format!("m.{n}")), shape)?;
        let v = r.gather_on_main(&names, |n| local(&moments, format!("v.{n}")), shape)?;
        let ema = match &self.ema {
            Some(e) => {
                let averages = e.averages();
                let get = |n: &str| averages.get(n).map(|t| t.shallow_clone());
                Some(r.gather_on_main(&names, get, shape)?)
            }
            None => None,
        };
        if !main {
            return Ok(None);
        }
        // frozen weights from this rank's model, trainable ones from their owners
        let mut saved = SavedTensors::of(&self.policy.vs, &self.opt, None)?;
        for (name, t) in saved.weights.iter_mut() {
            if let Some(gathered) = weights.get(name) {
                *t = gathered.shallow_clone();
            }
        }
        saved.moments = names
            .iter()
            .flat_map(|n| {
                [
                    (format!("m.{n}"), m[n].shallow_clone()),
                    (format!("v.{n}"), v[n].shallow_clone()),
                ]
            })
            .collect();
        saved.ema = ema;
        Ok(Some(saved))
    }

    /// The other ranks, when this is one rank of a multi-process job.
    pub fn ranks(&self) -> Option<&Ranks> {
        self.ranks.as_ref()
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
                // what wrote it; a checkpoint resumes with any world size and either stage
                "world_size": self.ranks.as_ref().map_or(1, Ranks::world),
                "zero": self.ranks.as_ref().is_some_and(Ranks::zero),
            }),
        }
    }
}
