//! Data parallelism across processes: the ranks of a `torchrun` or `srun` job, on PyTorch's
//! c10d (Gloo for CPU tensors, NCCL for CUDA ones; [`dist`]).
//!
//! Every rank holds the whole policy. At the start rank 0's weights are broadcast; each loader
//! batch (the single-process sampler's, in its order) is split into one contiguous shard per
//! rank, which splits its shard into `optim.data_parallel` micro-batches. Micro-batch k of a
//! step draws its noise from a generator seeded by (seed, step, k), and every micro-batch's
//! loss is divided by the step's total count, so the summed gradients are exactly those of one
//! process accumulating the same micro-batches.
//!
//! With `optim.zero = 0` the gradients are all-reduced in ~25 MB buckets after the backward
//! (tch has no autograd hooks to start a bucket while the backward still runs) and every rank
//! takes the same optimizer step. With `optim.zero = 1` (ZeRO-1, partitioned by parameter as
//! torch's `ZeroRedundancyOptimizer` does) each parameter has one owner rank, which alone keeps
//! its f32 master weights, AdamW moments and EMA: gradients are reduced to their owners, the
//! gradient norm is summed over the ranks' shares, each owner updates its parameters and
//! broadcasts them. A checkpoint gathers the owners' state on rank 0, so it is the same file a
//! single process writes, and resumes with any number of ranks.

use crate::{Result, TrainError};
use dist::{Dist, ProcessGroup, ReduceOp, DEFAULT_BUCKET_BYTES};
use std::collections::HashMap;
use std::sync::Arc;
use tch::{Kind, Tensor};

pub struct Ranks {
    dist: Arc<Dist>,
    /// ZeRO-1: the optimizer state is sharded by parameter.
    zero: bool,
    /// Micro-batches each rank splits its shard of a loader batch into.
    split: usize,
    /// The owner rank of each trainable parameter, by name (ZeRO-1).
    owners: HashMap<String, usize>,
}

impl Ranks {
    /// The ranks of `dist` (which has a process group) over the trainable parameters `params`
    /// (name, tensor): with `zero`, each is given an owner, the largest first, to the rank
    /// owning the fewest values so far.
    pub fn new(
        dist: Arc<Dist>,
        zero: bool,
        split: usize,
        params: &[(String, Tensor)],
    ) -> Result<Self> {
        if dist.group().is_none() {
            return Err(TrainError::input(
                "data-parallel ranks need a process group",
            ));
        }
        let mut by_size: Vec<(&String, i64)> =
            params.iter().map(|(n, t)| (n, t.numel() as i64)).collect();
        by_size.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
        let mut load = vec![0i64; dist.world()];
        let mut owners = HashMap::new();
        for (name, numel) in by_size {
            let r = (0..load.len()).min_by_key(|&r| (load[r], r)).unwrap_or(0);
            load[r] += numel;
            owners.insert(name.clone(), r);
        }
        Ok(Self {
            dist,
            zero,
            split: split.max(1),
            owners,
        })
    }

    pub fn rank(&self) -> usize {
        self.dist.rank()
    }

    pub fn world(&self) -> usize {
        self.dist.world()
    }

    pub fn zero(&self) -> bool {
        self.zero
    }

    fn group(&self) -> &ProcessGroup {
        self.dist.group().expect("checked in Ranks::new")
    }

    /// `e` with what the heartbeats say about the other ranks.
    fn explain(&self, e: dist::DistError) -> TrainError {
        TrainError::Dist(self.dist.explain(e))
    }

    /// Whether this rank owns (updates, keeps the optimizer state of) parameter `name`: every
    /// rank owns every parameter without ZeRO.
    pub fn owns(&self, name: &str) -> bool {
        !self.zero || self.owner(name) == Some(self.rank())
    }

    pub fn owner(&self, name: &str) -> Option<usize> {
        self.owners.get(name).copied()
    }

    /// The step-wide index of this rank's `i`-th micro-batch of a step: loader batch a's shard
    /// on rank r, split j, is (a·world + r)·split + j — the index one process splitting each
    /// loader batch into world·split micro-batches gives it.
    pub fn micro_batch_id(&self, i: usize) -> u64 {
        let (a, j) = (i / self.split, i % self.split);
        ((a * self.world() + self.rank()) * self.split + j) as u64
    }

    /// Overwrites every rank's `tensors` with rank 0's.
    pub fn broadcast_from_main(&self, tensors: &[Tensor]) -> Result<()> {
        self.group()
            .broadcast_bucketed(tensors, 0, DEFAULT_BUCKET_BYTES)
            .map_err(|e| self.explain(e))
    }

    /// Sums `values` over the ranks.
    pub fn sum(&self, values: &[f64]) -> Result<Vec<f64>> {
        let g = self.group();
        let t = Tensor::from_slice(values).f_to_device(g.device())?;
        g.all_reduce(std::slice::from_ref(&t), ReduceOp::Sum)
            .map_err(|e| self.explain(e))?;
        Ok(Vec::<f64>::try_from(t.f_to_device(tch::Device::Cpu)?)?)
    }

    /// Sums the gradients `grads` (name, gradient; every rank lists the same, in the same
    /// order) over the ranks: into every rank's copy, or with ZeRO-1 into the owner's only.
    pub fn reduce_gradients(&self, grads: &[(String, Tensor)]) -> Result<()> {
        let g = self.group();
        if !self.zero {
            let ts: Vec<Tensor> = grads.iter().map(|(_, t)| t.shallow_clone()).collect();
            return g
                .all_reduce_bucketed(&ts, ReduceOp::Sum, DEFAULT_BUCKET_BYTES)
                .map_err(|e| self.explain(e));
        }
        for owner in 0..self.world() {
            let ts = self.owned_by(owner, grads);
            g.reduce_bucketed(&ts, owner, ReduceOp::Sum, DEFAULT_BUCKET_BYTES)
                .map_err(|e| self.explain(e))?;
        }
        Ok(())
    }

    /// ZeRO-1: every rank's copy of `weights` (name, the model's tensor) set to its owner's.
    pub fn share_updated(&self, weights: &[(String, Tensor)]) -> Result<()> {
        if !self.zero {
            return Ok(());
        }
        for owner in 0..self.world() {
            let ts = self.owned_by(owner, weights);
            self.group()
                .broadcast_bucketed(&ts, owner, DEFAULT_BUCKET_BYTES)
                .map_err(|e| self.explain(e))?;
        }
        Ok(())
    }

    fn owned_by(&self, owner: usize, named: &[(String, Tensor)]) -> Vec<Tensor> {
        named
            .iter()
            .filter(|(n, _)| self.owner(n) == Some(owner))
            .map(|(_, t)| t.shallow_clone())
            .collect()
    }

    /// ZeRO-1: the owners' f32 tensors gathered onto rank 0's host memory, one parameter at a
    /// time (the full optimizer state would not fit beside the model on one GPU).
    /// `names` lists every parameter (all ranks the same); `local(name)` is this rank's tensor
    /// for a parameter it owns, `like(name)` its shape for one it does not. Rank 0 gets every
    /// tensor by name, the other ranks an empty map.
    pub fn gather_on_main(
        &self,
        names: &[String],
        local: impl Fn(&str) -> Option<Tensor>,
        like: impl Fn(&str) -> Option<Vec<i64>>,
    ) -> Result<HashMap<String, Tensor>> {
        let g = self.group();
        let mut out = HashMap::new();
        for name in names {
            let owner = self.owner(name).ok_or_else(|| {
                TrainError::input(format!("parameter `{name}` has no owner rank"))
            })?;
            let buf = if owner == self.rank() {
                let t = local(name).ok_or_else(|| {
                    TrainError::input(format!(
                        "rank {owner} owns `{name}` but has no state for it"
                    ))
                })?;
                t.f_to_kind(Kind::Float)?.f_contiguous()?
            } else {
                let shape = like(name)
                    .ok_or_else(|| TrainError::input(format!("no shape for `{name}`")))?;
                Tensor::f_zeros(shape, (Kind::Float, g.device()))?
            };
            g.broadcast(std::slice::from_ref(&buf), owner)
                .map_err(|e| self.explain(e))?;
            if self.rank() == 0 {
                out.insert(name.clone(), buf.f_to_device(tch::Device::Cpu)?);
            }
        }
        Ok(out)
    }
}

/// FNV-1a: a hash that is the same in every process and build (std's is not promised to be).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}
