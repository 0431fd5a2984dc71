//! The optimizer's elementwise work as single passes over the raw f32 data of CPU tensors,
//! split over the cores.
//!
//! Written as tensor ops, one AdamW update is about 15 libtorch ops per parameter, each a pass
//! over memory that allocates its result; on the demo's 214 parameter tensors (3.4 M values) that
//! took 48 ms of a 580-ms step, with the second core idle (the replicas wait for the update).
//! Here it is one loop per parameter that reads p, g, m, v once and writes p, m, v, with the
//! parameters shared out to one thread per core. The arithmetic is the tensor ops' own, in the
//! same order and in f32, so the two paths agree to rounding (`fused_and_tensor_adamw_agree`).
//! Anything that is not a contiguous f32 CPU tensor (CUDA, bf16) takes the tensor-op path.

use tch::{Device, Kind, Tensor};

/// A contiguous f32 CPU tensor's values, borrowed mutably for the length of one kernel call.
pub struct RawF32 {
    ptr: *mut f32,
    len: usize,
}

// The kernels hand each tensor to exactly one thread, and the caller keeps the tensors alive
// (and otherwise untouched) until the call returns.
unsafe impl Send for RawF32 {}

impl RawF32 {
    /// `None` unless `t` is a defined, contiguous f32 tensor on the CPU.
    pub fn of(t: &Tensor) -> Option<RawF32> {
        if !t.defined()
            || t.device() != Device::Cpu
            || t.kind() != Kind::Float
            || !t.is_contiguous()
        {
            return None;
        }
        let len = t.numel();
        let ptr = t.data_ptr() as *mut f32;
        (len == 0 || !ptr.is_null()).then_some(RawF32 { ptr, len })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    /// The same values as `parts` consecutive, non-overlapping pieces (fewer when short), so
    /// one large tensor can be shared out to several cores.
    pub fn split(self, parts: usize) -> Vec<RawF32> {
        let step = self.len.div_ceil(parts.max(1)).max(1);
        (0..self.len)
            .step_by(step)
            .map(|start| RawF32 {
                // SAFETY: `start < len`, so the offset stays inside the tensor's values
                ptr: unsafe { self.ptr.add(start) },
                len: step.min(self.len - start),
            })
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// # Safety
    /// No other reference to these values may be used while the slice lives.
    unsafe fn slice(&mut self) -> &mut [f32] {
        if self.len == 0 {
            return &mut [];
        }
        std::slice::from_raw_parts_mut(self.ptr, self.len)
    }
}

/// One parameter's AdamW inputs: the weights, their gradient and the two moments (all the same
/// length), and its group's coefficients.
pub struct AdamWItem {
    pub param: RawF32,
    pub grad: RawF32,
    pub m: RawF32,
    pub v: RawF32,
    pub coef: AdamWCoefficients,
}

/// What one update of one parameter needs besides its tensors.
#[derive(Debug, Clone, Copy)]
pub struct AdamWCoefficients {
    pub beta1: f32,
    pub beta2: f32,
    /// 1 − β₁ and 1 − β₂, computed in f64 as the tensor path's scalars are.
    pub one_minus_beta1: f32,
    pub one_minus_beta2: f32,
    pub eps: f32,
    /// Bias corrections 1 − β₁ᵗ and 1 − β₂ᵗ.
    pub c1: f32,
    pub c2: f32,
    pub lr: f32,
    /// 0 for parameters without weight decay.
    pub weight_decay: f32,
}

/// Threads to share a kernel over: the machine's cores, at most 8; one for small work, where
/// starting a thread costs more than it saves.
fn threads_for(values: usize) -> usize {
    const PER_THREAD: usize = 1 << 18;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    cores.min(8).min(values / PER_THREAD).max(1)
}

/// Splits `items` (with their sizes) into `parts` lists of about equal total size, largest
/// first (greedy), each keeping whole items.
fn share_out<T>(items: Vec<T>, size: impl Fn(&T) -> usize, parts: usize) -> Vec<Vec<T>> {
    let mut items = items;
    items.sort_by_key(|i| std::cmp::Reverse(size(i)));
    let mut shares: Vec<(usize, Vec<T>)> = (0..parts.max(1)).map(|_| (0, Vec::new())).collect();
    for item in items {
        let lightest = shares
            .iter_mut()
            .min_by_key(|(total, _)| *total)
            .expect("at least one share");
        lightest.0 += size(&item);
        lightest.1.push(item);
    }
    shares.into_iter().map(|(_, s)| s).collect()
}

/// Runs `work` over `items` shared out to the cores; returns the per-share results.
fn on_cores<T: Send, R: Send>(
    items: Vec<T>,
    size: impl Fn(&T) -> usize,
    work: impl Fn(Vec<T>) -> R + Sync,
) -> Vec<R> {
    let total: usize = items.iter().map(&size).sum();
    let threads = threads_for(total);
    if threads == 1 {
        return vec![work(items)];
    }
    let mut shares = share_out(items, size, threads).into_iter();
    let first = shares.next().unwrap_or_default();
    std::thread::scope(|scope| {
        let others: Vec<_> = shares.map(|share| scope.spawn(|| work(share))).collect();
        let mut out = vec![work(first)];
        for h in others {
            // a panic in a kernel thread is a bug here, not bad input: pass it on
            out.push(h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)));
        }
        out
    })
}

/// m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p − lr·(m/c₁ / (√(v/c₂) + ε) + λp) for every item.
///
/// # Safety
/// Every `RawF32` must point at live values that nothing else reads or writes during the
/// call, and no two of them may overlap.
pub unsafe fn adamw(items: Vec<AdamWItem>) {
    on_cores(
        items,
        |i| i.param.len(),
        |share| {
            for mut item in share {
                // SAFETY: the caller's contract; each item is on one thread only
                let (p, g, m, v) = unsafe {
                    (
                        item.param.slice(),
                        item.grad.slice(),
                        item.m.slice(),
                        item.v.slice(),
                    )
                };
                adamw_one(p, g, m, v, &item.coef);
            }
        },
    );
}

fn adamw_one(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamWCoefficients) {
    let (one_minus_b1, one_minus_b2) = (c.one_minus_beta1, c.one_minus_beta2);
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = *m * c.beta1 + g * one_minus_b1;
        *v = *v * c.beta2 + g * g * one_minus_b2;
        let mut update = (*m / c.c1) / ((*v / c.c2).sqrt() + c.eps);
        if c.weight_decay != 0.0 {
            update += *p * c.weight_decay;
        }
        *p -= update * c.lr;
    }
}

/// Σ x² over all values of all tensors, accumulated in f64.
///
/// # Safety
/// As [`adamw`]: live, unshared, non-overlapping values.
pub unsafe fn sum_of_squares(tensors: Vec<RawF32>) -> f64 {
    on_cores(tensors, RawF32::len, |share| {
        let mut total = 0.0f64;
        for mut t in share {
            // SAFETY: the caller's contract; each tensor is on one thread only
            let x = unsafe { t.slice() };
            total += x.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>();
        }
        total
    })
    .into_iter()
    .sum()
}

/// x ← f(x) for all values of all tensors.
///
/// # Safety
/// As [`adamw`]: live, unshared, non-overlapping values.
pub unsafe fn apply(tensors: Vec<RawF32>, f: impl Fn(f32) -> f32 + Sync) {
    on_cores(tensors, RawF32::len, |share| {
        for mut t in share {
            // SAFETY: the caller's contract; each tensor is on one thread only
            for x in unsafe { t.slice() } {
                *x = f(*x);
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_are_balanced_and_keep_every_item() {
        let shares = share_out(vec![5usize, 1, 4, 2, 3, 3], |&x| x, 2);
        let totals: Vec<usize> = shares.iter().map(|s| s.iter().sum()).collect();
        assert_eq!(totals.iter().sum::<usize>(), 18);
        assert_eq!(totals, [9, 9]);
        assert_eq!(share_out(vec![7usize], |&x| x, 3)[0], [7]);
    }

    #[test]
    fn raw_access_only_for_contiguous_f32_cpu_tensors() {
        let t = Tensor::ones([4, 3], (Kind::Float, Device::Cpu));
        assert_eq!(RawF32::of(&t).map(|r| r.len()), Some(12));
        assert!(RawF32::of(&t.transpose(0, 1)).is_none(), "not contiguous");
        assert!(RawF32::of(&t.to_kind(Kind::Double)).is_none(), "not f32");
        assert!(RawF32::of(&Tensor::new()).is_none(), "undefined");
    }

    #[test]
    fn sums_and_scales_split_over_threads_see_every_value() {
        // big enough for several threads on a multi-core machine
        let a = Tensor::full([1 << 19], 2.0, (Kind::Float, Device::Cpu));
        let b = Tensor::full([3, 1 << 17], -1.0, (Kind::Float, Device::Cpu));
        let raw = || vec![RawF32::of(&a).unwrap(), RawF32::of(&b).unwrap()];
        let want = 4.0 * (1 << 19) as f64 + 3.0 * (1 << 17) as f64;
        assert_eq!(unsafe { sum_of_squares(raw()) }, want);
        unsafe { apply(raw(), |x| x * 0.5) };
        assert_eq!(a.double_value(&[7]), 1.0);
        assert_eq!(b.double_value(&[2, 5]), -0.5);
        assert_eq!(unsafe { sum_of_squares(raw()) }, want / 4.0);
    }
}
