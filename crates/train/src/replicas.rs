//! Data parallelism across the CPU cores of one process (`optim.data_parallel`).
//!
//! On CPU libtorch splits every op of a small model over its threads, which meet at a barrier
//! after each op; on 2 cores the demo's step spent about a fifth of its time spinning there. A
//! replica gives a thread whole micro-batches instead: worker k owns a copy of the policy (and
//! of the frozen aux LM) and runs forward + backward of the micro-batch it is handed with one
//! libtorch thread, while the main thread does the same for its own. The workers' gradients are
//! then added to the main policy's, the optimizer steps the main policy, and its weights are
//! copied back into every replica. That is gradient accumulation over the same micro-batches,
//! run concurrently: [`crate::step::train_step`] draws each micro-batch's noise before handing
//! it out, so which thread computes it does not change the numbers.

use crate::micro_batch::{micro_batch_backward, MicroBatchLosses};
use crate::params::policy_parameters;
use crate::{Result, TrainError};
use policy::flow_matching::FlowDraws;
use policy::linguistic_cot::AuxDecoder;
use policy::{DualCotPolicy, ImageInput, Observation, Targets};
use std::sync::mpsc;
use std::thread;
use tch::Tensor;

/// The worker threads and their copies of the policy. Dropping it stops the threads and puts
/// libtorch's thread count back.
pub struct Replicas {
    workers: Vec<Worker>,
    threads_before: i32,
}

struct Worker {
    jobs: Option<mpsc::Sender<Job>>,
    results: mpsc::Receiver<Result<MicroBatchLosses>>,
    /// (name, the main policy's tensor, this replica's) for every trainable parameter.
    params: Vec<(String, Tensor, Tensor)>,
    thread: Option<thread::JoinHandle<()>>,
}

struct Job {
    obs: Vec<Observation>,
    targets: Targets,
    draws: FlowDraws,
    divisor: f64,
}

impl Replicas {
    /// `count` workers, each with a copy of `main` (and of `aux`) made now, so the copies start
    /// from `main`'s current weights. Sets libtorch to one thread per computing thread.
    pub fn spawn(
        count: usize,
        main: &DualCotPolicy,
        vlm_config: &models::qwen3_vl::Qwen3VlConfig,
        aux: Option<&AuxDecoder>,
    ) -> Result<Self> {
        let threads_before = tch::get_num_threads();
        tch::set_num_threads(1);
        let mut replicas = Self {
            workers: Vec::with_capacity(count),
            threads_before,
        };
        let main_params = trainable(main);
        for k in 0..count {
            let policy = main.replica(vlm_config)?;
            let aux = aux.map(AuxDecoder::replica).transpose()?;
            let replica_params = trainable(&policy);
            if replica_params.len() != main_params.len() {
                return Err(TrainError::Input(format!(
                    "replica {k} has {} trainable parameters, the policy {}",
                    replica_params.len(),
                    main_params.len()
                )));
            }
            let params = main_params
                .iter()
                .zip(replica_params)
                .map(|((name, m), (_, r))| (name.clone(), m.shallow_clone(), r))
                .collect();
            let (job_tx, job_rx) = mpsc::channel::<Job>();
            let (result_tx, result_rx) = mpsc::channel();
            let thread = thread::Builder::new()
                .name(format!("dualcot-replica-{}", k + 1))
                .spawn(move || {
                    for job in job_rx {
                        let r = micro_batch_backward(
                            &policy,
                            &job.obs,
                            &job.targets,
                            aux.as_ref(),
                            &job.draws,
                            job.divisor,
                        );
                        if result_tx.send(r).is_err() {
                            break;
                        }
                    }
                })
                .map_err(|e| TrainError::Input(format!("starting replica thread {k}: {e}")))?;
            replicas.workers.push(Worker {
                jobs: Some(job_tx),
                results: result_rx,
                params,
                thread: Some(thread),
            });
        }
        Ok(replicas)
    }

    /// Number of worker threads (replicas besides the main policy).
    pub fn len(&self) -> usize {
        self.workers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.workers.is_empty()
    }

    /// Hands worker `k` a micro-batch: its backward pass accumulates into the replica's
    /// gradients, its loss divided by `divisor` as the main thread's is.
    pub fn start(
        &self,
        k: usize,
        obs: &[Observation],
        targets: &Targets,
        draws: FlowDraws,
        divisor: f64,
    ) -> Result<()> {
        let job = Job {
            obs: obs.iter().map(shallow_observation).collect(),
            targets: shallow_targets(targets),
            draws,
            divisor,
        };
        self.worker(k)?
            .jobs
            .as_ref()
            .and_then(|tx| tx.send(job).ok())
            .ok_or_else(|| stopped(k))
    }

    /// Waits for worker `k`'s micro-batch to finish.
    pub fn finish(&self, k: usize) -> Result<MicroBatchLosses> {
        self.worker(k)?.results.recv().map_err(|_| stopped(k))?
    }

    /// Adds every replica's gradients to the main policy's (call when all workers are idle).
    pub fn add_gradients_to_main(&self) -> Result<()> {
        let _guard = tch::no_grad_guard();
        for (k, w) in self.workers.iter().enumerate() {
            for (name, main, replica) in &w.params {
                let g = replica.grad();
                if !g.defined() {
                    continue;
                }
                let mut target = main.grad();
                if !target.defined() {
                    return Err(TrainError::Input(format!(
                        "parameter `{name}` got a gradient from replica {} but none on the main thread",
                        k + 1
                    )));
                }
                let _ = target.f_add_(&g)?;
            }
        }
        Ok(())
    }

    /// Copies the main policy's weights into every replica and clears the replicas' gradients:
    /// after each optimizer step (or skipped step), before the next micro-batches.
    pub fn sync(&self) -> Result<()> {
        let _guard = tch::no_grad_guard();
        for w in &self.workers {
            for (_, main, replica) in &w.params {
                replica.shallow_clone().f_copy_(main)?;
                let mut g = replica.grad();
                if g.defined() {
                    let _ = g.f_zero_()?;
                }
            }
        }
        Ok(())
    }

    fn worker(&self, k: usize) -> Result<&Worker> {
        self.workers
            .get(k)
            .ok_or_else(|| TrainError::Input(format!("there is no replica {}", k + 1)))
    }
}

impl Drop for Replicas {
    fn drop(&mut self) {
        for w in &mut self.workers {
            // closing the channel ends the worker's loop
            w.jobs.take();
            if let Some(t) = w.thread.take() {
                let _ = t.join();
            }
        }
        tch::set_num_threads(self.threads_before);
    }
}

fn trainable(policy: &DualCotPolicy) -> Vec<(String, Tensor)> {
    policy_parameters(policy)
        .into_iter()
        .filter(|(_, t, _)| t.requires_grad())
        .map(|(name, t, _)| (name, t))
        .collect()
}

fn stopped(k: usize) -> TrainError {
    TrainError::Input(format!("replica thread {} stopped", k + 1))
}

/// The same observation sharing its tensors (the worker only reads them).
fn shallow_observation(o: &Observation) -> Observation {
    Observation {
        images: o
            .images
            .iter()
            .map(|i| ImageInput {
                pixel_values: i.pixel_values.shallow_clone(),
                grid: i.grid,
            })
            .collect(),
        instruction_ids: o.instruction_ids.clone(),
        state: o.state.as_ref().map(Tensor::shallow_clone),
    }
}

fn shallow_targets(t: &Targets) -> Targets {
    Targets {
        actions: t.actions.shallow_clone(),
        action_mask: t.action_mask.shallow_clone(),
        cot_ids: t.cot_ids.shallow_clone(),
        cot_mask: t.cot_mask.shallow_clone(),
        teacher_features: t.teacher_features.as_ref().map(Tensor::shallow_clone),
    }
}
