//! PyTorch's distributed engine, c10d, for dualcot — the same TCPStore rendezvous and Gloo /
//! NCCL process groups DDP and FSDP run on, reached through one small C++ file
//! (`csrc/c10d.cpp`, plus `csrc/nccl.cpp` when the libtorch has CUDA), not a collective layer
//! of our own.
//!
//! [`Dist::from_env`] reads the launcher's environment ([`launch`]: torchrun or SLURM); a
//! process no launcher started is world size 1, with no store, no process group and no
//! collective cost. Under a launcher every rank hosts or joins the TCPStore at
//! `MASTER_ADDR:MASTER_PORT` (torchrun's agent hosts it), opens a Gloo group for CPU tensors or
//! an NCCL group for CUDA ones, and keeps a heartbeat in the store, so that when a collective
//! fails the error can name the ranks that stopped responding.

mod buckets;
mod error;
mod ffi;
mod group;
mod heartbeat;
pub mod launch;

pub use buckets::DEFAULT_BUCKET_BYTES;
pub use error::{DistError, Result};
pub use group::{Backend, ProcessGroup, ReduceOp, Store};
pub use launch::{Launch, Launcher};

use std::time::Duration;
use tch::Device;

/// Whether this build has the NCCL backend (it needs a libtorch with CUDA at build time).
pub fn nccl_built() -> bool {
    cfg!(dualcot_nccl)
}

/// This process's place among the ranks of a job, and its process group when there are others.
pub struct Dist {
    launch: Option<Launch>,
    group: Option<ProcessGroup>,
    heartbeat: Option<heartbeat::Heartbeat>,
    // dropped last: the group and the heartbeat use it
    store: Option<Store>,
}

impl Dist {
    /// A process on its own: rank 0 of 1.
    pub fn single() -> Self {
        Self {
            launch: None,
            group: None,
            heartbeat: None,
            store: None,
        }
    }

    /// The job this process was launched into (torchrun or SLURM environment), with a process
    /// group for tensors on `device`: Gloo on CPU, NCCL on CUDA (this rank's `LOCAL_RANK`
    /// device). Collectives that wait longer than `timeout` for a peer fail. Without a
    /// launcher, or with a world of one, [`Dist::single`].
    pub fn from_env(device: Device, timeout: Duration) -> Result<Self> {
        match Launch::from_env()? {
            None => Ok(Self::single()),
            Some(l) if l.world == 1 => Ok(Self {
                launch: Some(l),
                ..Self::single()
            }),
            Some(l) => Self::join(l, device, timeout),
        }
    }

    fn join(l: Launch, device: Device, timeout: Duration) -> Result<Self> {
        let serve = !l.agent_store && l.rank == 0;
        let store = Store::connect(&l.master_addr, l.master_port, serve, l.world, timeout)?;
        let prefix = format!("dualcot/{}/", l.restart);
        let backend = if device.is_cuda() {
            Backend::Nccl
        } else {
            Backend::Gloo
        };
        let group =
            ProcessGroup::new(&store, &prefix, (l.rank, l.world), backend, device, timeout)?;
        let heartbeat = heartbeat::Heartbeat::start(&l, &prefix, timeout)?;
        Ok(Self {
            launch: Some(l),
            group: Some(group),
            heartbeat: Some(heartbeat),
            store: Some(store),
        })
    }

    pub fn rank(&self) -> usize {
        self.launch.as_ref().map_or(0, |l| l.rank)
    }

    pub fn world(&self) -> usize {
        self.launch.as_ref().map_or(1, |l| l.world)
    }

    pub fn local_rank(&self) -> usize {
        self.launch.as_ref().map_or(0, |l| l.local_rank)
    }

    /// Rank 0: the one that writes checkpoints, metrics and the progress bar.
    pub fn is_main(&self) -> bool {
        self.rank() == 0
    }

    pub fn launch(&self) -> Option<&Launch> {
        self.launch.as_ref()
    }

    /// The process group, when there are other ranks.
    pub fn group(&self) -> Option<&ProcessGroup> {
        self.group.as_ref()
    }

    /// The store the ranks met through, when there are other ranks.
    pub fn store(&self) -> Option<&Store> {
        self.store.as_ref()
    }

    /// `e` with what the heartbeats say about the other ranks appended: which stopped
    /// responding, or that the store itself is unreachable. Takes up to two heartbeat periods.
    pub fn explain(&self, e: DistError) -> DistError {
        let Some(h) = &self.heartbeat else { return e };
        match e {
            DistError::Collective {
                rank,
                world,
                op,
                message,
            } => DistError::Collective {
                rank,
                world,
                op,
                message: format!("{message}; {}", h.diagnose()),
            },
            other => other,
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn nccl_is_built_wherever_libtorch_has_cuda() {
        let lib = std::path::Path::new(env!("DUALCOT_LIBTORCH_LIB"));
        let cuda = lib.join("libtorch_cuda.so").exists();
        assert_eq!(
            super::nccl_built(),
            cuda,
            "libtorch at {} {} CUDA; `./x` installs the headers NCCL needs",
            lib.display(),
            if cuda { "has" } else { "has no" }
        );
    }
}
