//! Activation checkpointing for tch (which has no `torch.utils.checkpoint`): [`checkpoint`] runs
//! a segment of a network — a closure from input tensors to output tensors — as one libtorch
//! autograd node that keeps only the inputs. The backward reruns the closure with autograd on
//! (random generators set back to their forward state) and backpropagates through that graph,
//! so the weights the closure reads get the gradients an ordinary forward would give them.
//!
//! Trade: a segment's intermediate activations are not kept between forward and backward, at
//! the cost of a second forward of the segment during backward. The node lives in
//! `csrc/checkpoint.cpp` (a `torch::autograd::Function`), because a Rust-side replay cannot hook
//! into libtorch's backward order.

use std::ffi::{c_char, c_void, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};
use tch::{TchError, Tensor};
use torch_sys::C_tensor;

/// A segment: its input tensors in, its output tensors out. It is called once in the forward
/// and once more during backward, possibly on one of libtorch's autograd threads (CUDA), so it
/// must compute the same function both times and own what it reads.
pub type Segment = dyn Fn(&[Tensor]) -> Result<Vec<Tensor>, String> + Send + 'static;

type RunFn = unsafe extern "C" fn(
    closure: *mut c_void,
    inputs: *mut *mut C_tensor,
    n: usize,
    outputs: *mut c_void,
    err: *mut c_char,
    err_len: usize,
) -> i32;
type DropFn = unsafe extern "C" fn(closure: *mut c_void);

extern "C" {
    fn dc_outputs_push(outputs: *mut c_void, t: *const C_tensor);
    fn dc_grad_enabled() -> bool;
    #[allow(clippy::too_many_arguments)]
    fn dc_checkpoint(
        closure: *mut c_void,
        run: RunFn,
        drop: DropFn,
        inputs: *const *const C_tensor,
        n_in: usize,
        outputs: *mut *mut C_tensor,
        n_out: usize,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
}

static RECORDED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many checkpointed segments this process has recorded into autograd graphs so far (a
/// count for tests and reports: which modules really were checkpointed).
pub fn segments_recorded() -> u64 {
    RECORDED.load(std::sync::atomic::Ordering::Relaxed)
}

/// Whether autograd records operations on this thread now.
pub fn grad_enabled() -> bool {
    // SAFETY: reads a thread-local flag
    unsafe { dc_grad_enabled() }
}

/// `f(inputs)`, with `f`'s activations recomputed during backward instead of kept. `n_outputs`
/// is how many tensors `f` returns. Without autograd (inference, `no_grad`) it is just `f`.
///
/// Every tensor `f` reads besides `inputs` (its weights, captured) must be unchanged between
/// the forward and the backward, as with any autograd graph. Gradients reach the weights even
/// when no input requires one: a zero-size anchor that does is passed along.
pub fn checkpoint<F>(inputs: &[&Tensor], n_outputs: usize, f: F) -> Result<Vec<Tensor>, TchError>
where
    F: Fn(&[Tensor]) -> Result<Vec<Tensor>, String> + Send + 'static,
{
    if !grad_enabled() {
        let owned: Vec<Tensor> = inputs.iter().map(|t| t.shallow_clone()).collect();
        return f(&owned).map_err(TchError::Torch);
    }
    let anchor =
        Tensor::f_zeros([0], (tch::Kind::Float, tch::Device::Cpu))?.set_requires_grad(true);
    let real = inputs.len();
    // the anchor goes last and is not shown to `f`
    let wrapped = move |xs: &[Tensor]| f(&xs[..real]);
    let boxed: Box<Box<Segment>> = Box::new(Box::new(wrapped));
    let closure = Box::into_raw(boxed) as *mut c_void;
    let mut ptrs: Vec<*const C_tensor> = inputs.iter().map(|t| t.as_ptr()).collect();
    ptrs.push(anchor.as_ptr());
    let mut outs: Vec<*mut C_tensor> = vec![std::ptr::null_mut(); n_outputs];
    let mut err = vec![0 as c_char; 4096];
    // SAFETY: `closure` is a leaked Box<Box<Segment>> that `drop_segment` frees exactly once
    // (the node owns it from here); the input pointers are live tch tensors for the call;
    // `outs` has room for `n_outputs` pointers, each of which the shim fills with a new heap
    // tensor that `from_ptr` takes ownership of
    let rc = unsafe {
        dc_checkpoint(
            closure,
            run_segment,
            drop_segment,
            ptrs.as_ptr(),
            ptrs.len(),
            outs.as_mut_ptr(),
            n_outputs,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    if rc != 0 {
        // SAFETY: the shim wrote a NUL-terminated message into `err`
        let msg = unsafe { CStr::from_ptr(err.as_ptr()) };
        return Err(TchError::Torch(msg.to_string_lossy().into_owned()));
    }
    RECORDED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    // SAFETY: on success every slot holds a new heap tensor owned by us
    Ok(outs
        .into_iter()
        .map(|p| unsafe { Tensor::from_ptr(p) })
        .collect())
}

unsafe extern "C" fn run_segment(
    closure: *mut c_void,
    inputs: *mut *mut C_tensor,
    n: usize,
    outputs: *mut c_void,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    // SAFETY: the shim passes `n` new heap tensors that we now own
    let owned: Vec<Tensor> = (0..n)
        .map(|i| unsafe { Tensor::from_ptr(*inputs.add(i)) })
        .collect();
    // SAFETY: `closure` is the Box<Box<Segment>> made in `checkpoint`, alive until drop_segment
    let f = unsafe { &*(closure as *const Box<Segment>) };
    let result = match catch_unwind(AssertUnwindSafe(|| f(&owned))) {
        Ok(r) => r,
        Err(panic) => Err(panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the segment panicked".into())),
    };
    match result {
        Ok(outs) => {
            for t in &outs {
                // SAFETY: `outputs` is the shim's vector; it copies the tensor handle
                unsafe { dc_outputs_push(outputs, t.as_ptr()) };
            }
            0
        }
        Err(msg) => {
            let bytes = msg.as_bytes();
            let n = bytes.len().min(err_len.saturating_sub(1));
            // SAFETY: `err` has room for `err_len` bytes
            unsafe {
                std::ptr::copy_nonoverlapping(bytes.as_ptr() as *const c_char, err, n);
                *err.add(n) = 0;
            }
            1
        }
    }
}

unsafe extern "C" fn drop_segment(closure: *mut c_void) {
    // SAFETY: called once, by the node's destructor, on the pointer `checkpoint` leaked
    drop(unsafe { Box::from_raw(closure as *mut Box<Segment>) });
}

/// Shares a value that holds tensors with a segment that may run on another thread.
///
/// tch leaves `Tensor` `!Sync` because in-place ops through shared references would race. A
/// segment only reads its weights (updates happen between steps, never during a backward), and
/// libtorch's reads are thread-safe, so an `Arc` of the module is safe to hand to the autograd
/// thread that recomputes it.
pub struct Shared<T>(pub std::sync::Arc<T>);

// SAFETY: see the type's documentation: the value is only read while shared
unsafe impl<T: Send> Send for Shared<T> {}
unsafe impl<T: Send> Sync for Shared<T> {}

impl<T: Send> Shared<T> {
    /// `value` behind an `Arc`, to be shared with the segments that read it.
    #[allow(clippy::arc_with_non_send_sync)] // `Shared` itself is Send + Sync, see above
    pub fn new(value: T) -> Self {
        Self(std::sync::Arc::new(value))
    }
}

impl<T> Clone for Shared<T> {
    fn clone(&self) -> Self {
        Self(self.0.clone())
    }
}

impl<T> std::ops::Deref for Shared<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

impl<T: std::fmt::Debug> std::fmt::Debug for Shared<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}
