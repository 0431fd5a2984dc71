//! A c10d process group: the TCPStore its ranks met through and a Gloo or NCCL backend, with
//! the collectives training uses. Every call blocks until its collective is done on this rank,
//! and every failure (a peer gone, a timeout, a shape the backend refuses) is an error naming
//! this rank and the operation.

use crate::error::{DistError, Result};
use crate::ffi::{self, ERR_LEN};
use std::ffi::{c_char, c_void, CString};
use std::time::Duration;
use tch::Tensor;
use torch_sys::C_tensor;

/// Which c10d backend carries the collectives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// CPU tensors.
    Gloo,
    /// CUDA tensors (one GPU per rank).
    Nccl,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Gloo => "gloo",
            Backend::Nccl => "nccl",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReduceOp {
    Sum,
    Avg,
    Max,
    Min,
}

impl ReduceOp {
    fn code(self) -> i32 {
        match self {
            ReduceOp::Sum => 0,
            ReduceOp::Avg => 1,
            ReduceOp::Max => 2,
            ReduceOp::Min => 3,
        }
    }
}

/// A TCPStore connection.
pub struct Store {
    raw: *mut c_void,
}

impl Store {
    /// Connects to the store at `host:port` (hosting it when `serve`), shared by `world` ranks.
    pub fn connect(
        host: &str,
        port: u16,
        serve: bool,
        world: usize,
        timeout: Duration,
    ) -> Result<Self> {
        let host_c = CString::new(host)
            .map_err(|_| DistError::Launch(format!("MASTER_ADDR {host:?} contains a NUL byte")))?;
        let mut err = [0u8; ERR_LEN];
        let raw = unsafe {
            ffi::dc_store_connect(
                host_c.as_ptr(),
                port,
                serve,
                world as i32,
                millis(timeout),
                err.as_mut_ptr() as *mut c_char,
                ERR_LEN,
            )
        };
        if raw.is_null() {
            return Err(DistError::Store(format!(
                "{} the TCPStore at {host}:{port}: {}",
                if serve { "hosting" } else { "connecting to" },
                ffi::message(&err)
            )));
        }
        Ok(Self { raw })
    }

    pub fn set(&self, key: &str, value: &[u8]) -> Result<()> {
        let k = key_c(key)?;
        let mut err = [0u8; ERR_LEN];
        let rc = unsafe {
            ffi::dc_store_set(
                self.raw,
                k.as_ptr(),
                value.as_ptr(),
                value.len(),
                err.as_mut_ptr() as *mut c_char,
                ERR_LEN,
            )
        };
        store_result(rc, "set", key, &err)
    }

    /// The value of `key` (at most 4 KiB of it), `None` when it is not set; never waits.
    pub fn get(&self, key: &str) -> Result<Option<Vec<u8>>> {
        let k = key_c(key)?;
        let mut out = vec![0u8; 4096];
        let mut len = 0usize;
        let mut err = [0u8; ERR_LEN];
        let rc = unsafe {
            ffi::dc_store_get(
                self.raw,
                k.as_ptr(),
                out.as_mut_ptr(),
                out.len(),
                &mut len,
                err.as_mut_ptr() as *mut c_char,
                ERR_LEN,
            )
        };
        store_result(rc, "get", key, &err)?;
        if len == usize::MAX {
            return Ok(None);
        }
        out.truncate(len);
        Ok(Some(out))
    }
}

// The store's client serialises its own calls (c10d's TCPStore locks per operation).
unsafe impl Send for Store {}
unsafe impl Sync for Store {}

impl Drop for Store {
    fn drop(&mut self) {
        unsafe { ffi::dc_store_free(self.raw) }
    }
}

fn key_c(key: &str) -> Result<CString> {
    CString::new(key)
        .map_err(|_| DistError::Store(format!("store key {key:?} contains a NUL byte")))
}

fn store_result(rc: i32, op: &str, key: &str, err: &[u8]) -> Result<()> {
    if rc == 0 {
        Ok(())
    } else {
        Err(DistError::Store(format!(
            "{op} {key:?}: {}",
            ffi::message(err)
        )))
    }
}

fn millis(d: Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128) as i64
}

/// One rank's process group.
pub struct ProcessGroup {
    raw: *mut c_void,
    rank: usize,
    world: usize,
    backend: Backend,
    /// Where this rank's tensors for the backend live (CPU for Gloo, its GPU for NCCL).
    device: tch::Device,
}

impl ProcessGroup {
    /// Rank `rank` of `world` on `backend` with tensors on `device`, meeting the others under
    /// `prefix` in `store`.
    pub fn new(
        store: &Store,
        prefix: &str,
        (rank, world): (usize, usize),
        backend: Backend,
        device: tch::Device,
        timeout: Duration,
    ) -> Result<Self> {
        let prefix_c = key_c(prefix)?;
        let mut err = [0u8; ERR_LEN];
        let e = err.as_mut_ptr() as *mut c_char;
        let (r, w, t) = (rank as i32, world as i32, millis(timeout));
        let raw = match backend {
            Backend::Gloo => unsafe {
                ffi::dc_gloo_new(store.raw, prefix_c.as_ptr(), r, w, t, e, ERR_LEN)
            },
            #[cfg(dualcot_nccl)]
            Backend::Nccl => unsafe {
                ffi::dc_nccl_new(store.raw, prefix_c.as_ptr(), r, w, t, e, ERR_LEN)
            },
            #[cfg(not(dualcot_nccl))]
            Backend::Nccl => {
                return Err(DistError::Collective {
                    rank,
                    world,
                    op: "init nccl",
                    message: "this build has no NCCL: its libtorch has no CUDA, or the CUDA \
                              headers (pip nvidia-cuda-crt, nvidia-cuda-cccl) were missing \
                              when it was built"
                        .into(),
                })
            }
        };
        if raw.is_null() {
            return Err(DistError::Collective {
                rank,
                world,
                op: match backend {
                    Backend::Gloo => "init gloo",
                    Backend::Nccl => "init nccl",
                },
                message: ffi::message(&err),
            });
        }
        Ok(Self {
            raw,
            rank,
            world,
            backend,
            device,
        })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world(&self) -> usize {
        self.world
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn device(&self) -> tch::Device {
        self.device
    }

    fn call(&self, op: &'static str, f: impl FnOnce(*mut c_char, usize) -> i32) -> Result<()> {
        let mut err = [0u8; ERR_LEN];
        if f(err.as_mut_ptr() as *mut c_char, ERR_LEN) == 0 {
            return Ok(());
        }
        Err(DistError::Collective {
            rank: self.rank,
            world: self.world,
            op,
            message: ffi::message(&err),
        })
    }

    /// Reduces `tensors` in place over the ranks; several (of one dtype) go as one coalesced
    /// collective.
    pub fn all_reduce(&self, tensors: &[Tensor], op: ReduceOp) -> Result<()> {
        if tensors.is_empty() {
            return Ok(());
        }
        let ptrs = pointers(tensors);
        self.call("all_reduce", |e, n| unsafe {
            ffi::dc_all_reduce(self.raw, ptrs.as_ptr(), ptrs.len(), op.code(), e, n)
        })
    }

    /// All-reduces `tensors` in buckets of at most `bucket_bytes` (see [`crate::buckets`]).
    pub fn all_reduce_bucketed(
        &self,
        tensors: &[Tensor],
        op: ReduceOp,
        bucket_bytes: usize,
    ) -> Result<()> {
        for bucket in crate::buckets::plan(tensors, bucket_bytes) {
            let ts: Vec<Tensor> = bucket.iter().map(|&i| tensors[i].shallow_clone()).collect();
            self.all_reduce(&ts, op)?;
        }
        Ok(())
    }

    /// As [`Self::broadcast`], with the tensors flattened into buckets of at most
    /// `bucket_bytes`, one collective per bucket (see [`crate::buckets`]).
    pub fn broadcast_bucketed(
        &self,
        tensors: &[Tensor],
        root: usize,
        bucket_bytes: usize,
    ) -> Result<()> {
        for bucket in crate::buckets::plan(tensors, bucket_bytes) {
            let ts: Vec<&Tensor> = bucket.iter().map(|&i| &tensors[i]).collect();
            let flat = self.flatten("broadcast", &ts)?;
            self.broadcast(std::slice::from_ref(&flat), root)?;
            if self.rank != root {
                self.unflatten("broadcast", &flat, &ts)?;
            }
        }
        Ok(())
    }

    /// Reduces `tensors` into rank `root`'s copies, in buckets of at most `bucket_bytes` (other
    /// ranks' copies are left as they were).
    pub fn reduce_bucketed(
        &self,
        tensors: &[Tensor],
        root: usize,
        op: ReduceOp,
        bucket_bytes: usize,
    ) -> Result<()> {
        for bucket in crate::buckets::plan(tensors, bucket_bytes) {
            let ts: Vec<&Tensor> = bucket.iter().map(|&i| &tensors[i]).collect();
            let flat = self.flatten("reduce", &ts)?;
            self.reduce(&flat, root, op)?;
            if self.rank == root {
                self.unflatten("reduce", &flat, &ts)?;
            }
        }
        Ok(())
    }

    /// One contiguous 1-D tensor of `ts`' values (the tensor itself when there is one and it
    /// is contiguous: the collective then works in place).
    fn flatten(&self, op: &'static str, ts: &[&Tensor]) -> Result<Tensor> {
        let on = |e: tch::TchError| self.tensor_error(op, e);
        if let [t] = ts {
            if t.is_contiguous() {
                return t.f_view([-1]).map_err(on);
            }
        }
        let flat: Vec<Tensor> = ts
            .iter()
            .map(|t| t.f_reshape([-1]))
            .collect::<std::result::Result<_, _>>()
            .map_err(on)?;
        Tensor::f_cat(&flat, 0).map_err(on)
    }

    /// Copies `flat` back into `ts` (a no-op when `flatten` returned a view of the one tensor).
    fn unflatten(&self, op: &'static str, flat: &Tensor, ts: &[&Tensor]) -> Result<()> {
        let on = |e: tch::TchError| self.tensor_error(op, e);
        if let [t] = ts {
            if t.is_contiguous() {
                return Ok(());
            }
        }
        let _guard = tch::no_grad_guard();
        let mut offset = 0i64;
        for t in ts {
            let n = t.numel() as i64;
            let part = flat
                .f_narrow(0, offset, n)
                .map_err(on)?
                .f_view_as(t)
                .map_err(on)?;
            t.shallow_clone().f_copy_(&part).map_err(on)?;
            offset += n;
        }
        Ok(())
    }

    /// Overwrites every rank's `tensors` with rank `root`'s.
    pub fn broadcast(&self, tensors: &[Tensor], root: usize) -> Result<()> {
        let ptrs = pointers(tensors);
        self.call("broadcast", |e, n| unsafe {
            ffi::dc_broadcast(self.raw, ptrs.as_ptr(), ptrs.len(), root as i32, e, n)
        })
    }

    /// Reduces `tensor` over the ranks into rank `root`'s copy; the others' copies are left
    /// unspecified.
    pub fn reduce(&self, tensor: &Tensor, root: usize, op: ReduceOp) -> Result<()> {
        self.call("reduce", |e, n| unsafe {
            ffi::dc_reduce(
                self.raw,
                tensor.as_ptr() as *mut C_tensor,
                root as i32,
                op.code(),
                e,
                n,
            )
        })
    }

    /// `outputs[r]` = rank r's `input`, for every r (`outputs` holds one tensor per rank).
    pub fn all_gather(&self, outputs: &[Tensor], input: &Tensor) -> Result<()> {
        self.expect_per_rank("all_gather", outputs.len())?;
        let ptrs = pointers(outputs);
        self.call("all_gather", |e, n| unsafe {
            ffi::dc_all_gather(
                self.raw,
                ptrs.as_ptr(),
                ptrs.len(),
                input.as_ptr() as *mut C_tensor,
                e,
                n,
            )
        })
    }

    /// `output` = the reduction over ranks of each rank's `inputs[self.rank()]`.
    pub fn reduce_scatter(&self, output: &Tensor, inputs: &[Tensor], op: ReduceOp) -> Result<()> {
        self.expect_per_rank("reduce_scatter", inputs.len())?;
        let ptrs = pointers(inputs);
        self.call("reduce_scatter", |e, n| unsafe {
            ffi::dc_reduce_scatter(
                self.raw,
                output.as_ptr() as *mut C_tensor,
                ptrs.as_ptr(),
                ptrs.len(),
                op.code(),
                e,
                n,
            )
        })
    }

    pub fn barrier(&self) -> Result<()> {
        let cuda = match self.device {
            tch::Device::Cuda(i) => i as i32,
            _ => -1,
        };
        self.call("barrier", |e, n| unsafe {
            ffi::dc_barrier(self.raw, cuda, e, n)
        })
    }

    /// Every rank's `value`, in rank order (an all-gather of one i64 per rank).
    pub fn gather_values(&self, value: i64) -> Result<Vec<i64>> {
        let on = |e: tch::TchError| self.tensor_error("gather_values", e);
        let input = Tensor::from_slice(&[value])
            .f_to_device(self.device)
            .map_err(on)?;
        let outputs = (0..self.world)
            .map(|_| Tensor::f_zeros([1], (tch::Kind::Int64, self.device)))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(on)?;
        self.all_gather(&outputs, &input)?;
        outputs
            .iter()
            .map(|t| t.f_int64_value(&[0]).map_err(on))
            .collect()
    }

    fn tensor_error(&self, op: &'static str, e: tch::TchError) -> DistError {
        DistError::Collective {
            rank: self.rank,
            world: self.world,
            op,
            message: e.to_string(),
        }
    }

    fn expect_per_rank(&self, op: &'static str, n: usize) -> Result<()> {
        if n == self.world {
            return Ok(());
        }
        Err(DistError::Collective {
            rank: self.rank,
            world: self.world,
            op,
            message: format!("given {n} tensors, one per rank needs {}", self.world),
        })
    }
}

// c10d backends take collectives from any thread; what they need is that every rank issues the
// same collectives in the same order, which the one training thread that calls them does.
unsafe impl Send for ProcessGroup {}
unsafe impl Sync for ProcessGroup {}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        unsafe { ffi::dc_group_free(self.raw) }
    }
}

fn pointers(tensors: &[Tensor]) -> Vec<*mut C_tensor> {
    tensors
        .iter()
        .map(|t| t.as_ptr() as *mut C_tensor)
        .collect()
}
