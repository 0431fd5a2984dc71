//! Owned randomness. Every number the policy samples while training or acting — the
//! flow-matching noise and times, the DiT head's dropout masks, the initial noise of inference —
//! comes from an [`Rng`] its caller owns: one per training micro-batch (seeded from the run's
//! seed, the step and the micro-batch's index), one per evaluation (`sim eval --seed`), one per
//! client connection of the policy server (`serve --seed`). Two trainings, evaluations or
//! clients in one process therefore never perturb each other's numbers.
//!
//! [`Rng`] is SplitMix64 ([`numeric::splitmix`]), the same on every platform and release. Its
//! tensors are drawn on the CPU, element by element in row-major order, and moved to the
//! device by the caller, so a seed gives the same numbers on every device too:
//!
//! - uniform f32 in [0, 1): the top 24 bits of one 64-bit output, times 2⁻²⁴ (exact in f32);
//! - standard normal f32: Box–Muller in f64 from two 53-bit uniforms `u₁ ∈ (0, 1]`,
//!   `u₂ ∈ [0, 1)`, giving `√(−2 ln u₁)·cos 2πu₂` and then `√(−2 ln u₁)·sin 2πu₂` (kept for the
//!   next normal), each rounded to f32; the normals form one stream however the draws are split
//!   into tensors (`ln`, `cos` and `sin` are the platform's f64 ones);
//! - keep masks of dropout rate p: one 24-bit uniform per entry, kept when it is at least p;
//!   a mask is filled in blocks of 65,536 entries, block b from a SplitMix64 seeded by the b-th
//!   of the generator's next outputs, so large masks (a big DiT's, a gigabyte a micro-batch)
//!   fill on every core and are the same whatever the core count.
//!
//! Draw order of one training loss ([`crate::flow_matching::FlowDraws`]): the noise, then the
//! times, then the dropout masks (block by block). Inference draws its initial noise
//! `[rows, horizon, action_dim]` row after row.
//!
//! libtorch's process-wide generator is still what these use, each under [`seed_global`]
//! (manual_seed and its draws inside one process-wide lock, so that two of them on two threads
//! get exactly what each gets alone): weight initialisation through a VarStore (`dualcot init`,
//! a training's fresh policy, the aux LM pretrained on a dataset's CoT, a depth probe), the aux
//! LM pretraining's shuffle and a probe's batch order (`randperm`), and benchmarks' random
//! inputs and weights. Loading a checkpoint draws nothing (its weights are built as zeros and
//! overwritten).

use crate::{PolicyError, Result};
use numeric::splitmix::SplitMix64;
use std::marker::PhantomData;
use std::sync::{Condvar, Mutex, PoisonError};
use std::thread::ThreadId;
use tch::Tensor;

/// 2⁻²⁴ and 2⁻⁵³: the steps of the f32 and f64 uniform grids.
const F32_STEP: f32 = 1.0 / (1u32 << 24) as f32;
const F64_STEP: f64 = 1.0 / (1u64 << 53) as f64;

/// Entries of a keep mask drawn from one block generator ([`Rng::keep_mask`]).
const MASK_BLOCK: usize = 1 << 16;

/// A seeded generator of uniform and normal f32 numbers and tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Rng {
    bits: SplitMix64,
    /// The second normal of the last Box–Muller pair, when not yet used.
    spare: Option<f64>,
}

impl Rng {
    /// The generator of `seed`. The seed is mixed once before use, so nearby seeds (0, 1, 2…)
    /// start far apart in SplitMix64's sequence.
    pub fn new(seed: u64) -> Self {
        let start = SplitMix64::new(seed).next_u64();
        Self {
            bits: SplitMix64::new(start),
            spare: None,
        }
    }

    /// A generator seeded from the OS's per-process randomness and the clock: for callers
    /// that were given no seed and should not repeat themselves.
    pub fn from_entropy() -> Self {
        use std::hash::{BuildHasher, Hasher};
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        h.write_u128(now);
        Self::new(h.finish())
    }

    pub fn next_u64(&mut self) -> u64 {
        self.bits.next_u64()
    }

    /// Uniform in [0, 1) on the 2⁻²⁴ grid.
    pub fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * F32_STEP
    }

    /// Standard normal (Box–Muller, see the module doc).
    pub fn normal_f32(&mut self) -> f32 {
        if let Some(z) = self.spare.take() {
            return z as f32;
        }
        // u1 in (0, 1] keeps ln finite; u2 in [0, 1)
        let u1 = ((self.next_u64() >> 11) + 1) as f64 * F64_STEP;
        let u2 = (self.next_u64() >> 11) as f64 * F64_STEP;
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = std::f64::consts::TAU * u2;
        self.spare = Some(r * theta.sin());
        (r * theta.cos()) as f32
    }

    /// An f32 CPU tensor of `shape` filled with uniforms in [0, 1).
    pub fn uniform(&mut self, shape: &[i64]) -> Result<Tensor> {
        let n = numel(shape)?;
        let values: Vec<f32> = (0..n).map(|_| self.uniform_f32()).collect();
        Ok(Tensor::f_from_slice(&values)?.f_view(shape)?)
    }

    /// An f32 CPU tensor of `shape` filled with standard normals.
    pub fn normal(&mut self, shape: &[i64]) -> Result<Tensor> {
        let n = numel(shape)?;
        let values: Vec<f32> = (0..n).map(|_| self.normal_f32()).collect();
        Ok(Tensor::f_from_slice(&values)?.f_view(shape)?)
    }

    /// A boolean CPU tensor of `shape`: each entry kept (true) with probability `1 − p`, when
    /// its 24-bit uniform is at least `p` — dropout's keep mask. Drawn in blocks (see the
    /// module doc): this generator advances by one output per 65,536 entries.
    pub fn keep_mask(&mut self, shape: &[i64], p: f64) -> Result<Tensor> {
        if !(0.0..=1.0).contains(&p) {
            return Err(PolicyError::input(format!(
                "dropout rate must be in [0, 1], got {p}"
            )));
        }
        let n = numel(shape)?;
        // the uniform k·2⁻²⁴ is at least p exactly when k ≥ ⌈p·2²⁴⌉
        let threshold = (p * (1u64 << 24) as f64).ceil() as u64;
        let seeds: Vec<u64> = (0..n.div_ceil(MASK_BLOCK))
            .map(|_| self.next_u64())
            .collect();
        let mut keep = vec![false; n];
        fill_keep_blocks(&mut keep, &seeds, threshold);
        Ok(Tensor::f_from_slice(&keep)?.f_view(shape)?)
    }
}

/// Fills `keep` block by block (block b from `seeds[b]`), the blocks taken from a queue by this
/// thread and one helper per further core; a helper that cannot be started leaves its share to
/// the others.
fn fill_keep_blocks(keep: &mut [bool], seeds: &[u64], threshold: u64) {
    let fill = |block: &mut [bool], seed: u64| {
        let mut bits = SplitMix64::new(seed);
        for k in block {
            *k = bits.next_u64() >> 40 >= threshold;
        }
    };
    let blocks: Vec<(&mut [bool], u64)> = keep
        .chunks_mut(MASK_BLOCK)
        .zip(seeds.iter().copied())
        .collect();
    let helpers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(blocks.len())
        .saturating_sub(1);
    let queue = Mutex::new(blocks);
    let work = || loop {
        let next = queue.lock().unwrap_or_else(PoisonError::into_inner).pop();
        match next {
            Some((block, seed)) => fill(block, seed),
            None => break,
        }
    };
    std::thread::scope(|scope| {
        for _ in 0..helpers {
            let _ = std::thread::Builder::new()
                .name("keep-mask".into())
                .spawn_scoped(scope, work);
        }
        work();
    });
}

/// The number of entries of `shape`, refusing negative sizes and overflow.
fn numel(shape: &[i64]) -> Result<usize> {
    shape.iter().try_fold(1usize, |n, &d| {
        usize::try_from(d)
            .ok()
            .and_then(|d| n.checked_mul(d))
            .ok_or_else(|| PolicyError::input(format!("cannot draw a tensor of shape {shape:?}")))
    })
}

/// Which thread holds libtorch's generator, and how many times over (the lock is reentrant: a
/// seeded section may call code that seeds a section of its own).
struct Holder {
    thread: Option<ThreadId>,
    depth: usize,
}

static HOLDER: Mutex<Holder> = Mutex::new(Holder {
    thread: None,
    depth: 0,
});
static RELEASED: Condvar = Condvar::new();

/// Exclusive use of libtorch's process-wide generator by this thread while it lives. It does
/// not move to other threads: it is released where it was taken.
pub struct GlobalRngGuard {
    _not_send: PhantomData<*const ()>,
}

/// Waits until no other thread holds libtorch's generator and takes it; draws made while the
/// guard lives see no other thread's. Prefer [`seed_global`], which also seeds it.
pub fn lock_global() -> GlobalRngGuard {
    let me = std::thread::current().id();
    let mut holder = HOLDER.lock().unwrap_or_else(PoisonError::into_inner);
    while holder.thread.is_some_and(|t| t != me) {
        holder = RELEASED
            .wait(holder)
            .unwrap_or_else(PoisonError::into_inner);
    }
    holder.thread = Some(me);
    holder.depth += 1;
    GlobalRngGuard {
        _not_send: PhantomData,
    }
}

/// [`lock_global`], then `tch::manual_seed(seed)`: libtorch's draws until the guard drops are a
/// function of `seed` alone, whatever other threads do.
pub fn seed_global(seed: i64) -> GlobalRngGuard {
    let guard = lock_global();
    tch::manual_seed(seed);
    guard
}

impl Drop for GlobalRngGuard {
    fn drop(&mut self) {
        let mut holder = HOLDER.lock().unwrap_or_else(PoisonError::into_inner);
        holder.depth = holder.depth.saturating_sub(1);
        if holder.depth == 0 {
            holder.thread = None;
            RELEASED.notify_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    fn values(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
    }

    #[test]
    fn a_seed_names_one_sequence() {
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        assert_eq!(
            values(&a.normal(&[3, 5]).unwrap()),
            values(&b.normal(&[3, 5]).unwrap())
        );
        assert_eq!(
            values(&a.uniform(&[4]).unwrap()),
            values(&b.uniform(&[4]).unwrap())
        );
        assert_eq!(a, b);
    }

    #[test]
    fn different_seeds_differ() {
        let draw = |seed| values(&Rng::new(seed).uniform(&[16]).unwrap());
        assert_ne!(draw(0), draw(1));
        assert_ne!(draw(1), draw(2));
        let normal = |seed| values(&Rng::new(seed).normal(&[16]).unwrap());
        assert_ne!(normal(0), normal(1));
    }

    #[test]
    fn uniforms_lie_in_the_unit_interval() {
        let u = values(&Rng::new(3).uniform(&[100_000]).unwrap());
        assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
        let mean = u.iter().map(|&x| f64::from(x)).sum::<f64>() / u.len() as f64;
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
    }

    #[test]
    fn normals_have_mean_zero_and_unit_std() {
        let z = values(&Rng::new(11).normal(&[200_001]).unwrap());
        let n = z.len() as f64;
        let mean = z.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let var = z
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / n;
        println!("mean {mean:.4}, std {:.4}", var.sqrt());
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var.sqrt() - 1.0).abs() < 0.01, "std {}", var.sqrt());
        assert!(z.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn normals_are_one_stream_however_split() {
        let mut whole = Rng::new(5);
        let all = values(&whole.normal(&[3, 7]).unwrap());
        let mut parts = Rng::new(5);
        let mut split = Vec::new();
        for _ in 0..3 {
            split.extend(values(&parts.normal(&[1, 7]).unwrap()));
        }
        assert_eq!(all, split);
    }

    #[test]
    fn keep_masks_keep_about_one_minus_p() {
        // several blocks, so filled on several threads where there are cores
        let m = Rng::new(2).keep_mask(&[5, 60_000], 0.2).unwrap();
        assert_eq!((m.kind(), m.size()), (Kind::Bool, vec![5, 60_000]));
        let kept = m.to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
        assert!((kept - 0.8).abs() < 0.005, "kept {kept}");
        assert!(m.equal(&Rng::new(2).keep_mask(&[5, 60_000], 0.2).unwrap()));
        assert!(!m.equal(&Rng::new(3).keep_mask(&[5, 60_000], 0.2).unwrap()));
        // every block is drawn anew: the second block is not the first again
        let flat = m.flatten(0, -1);
        let first = flat.narrow(0, 0, MASK_BLOCK as i64);
        assert!(!first.equal(&flat.narrow(0, MASK_BLOCK as i64, MASK_BLOCK as i64)));
        let all = Rng::new(2).keep_mask(&[1000], 0.0).unwrap();
        assert!(bool::try_from(all.all()).unwrap(), "p = 0 keeps everything");
        let none = Rng::new(2).keep_mask(&[1000], 1.0).unwrap();
        assert!(!bool::try_from(none.any()).unwrap(), "p = 1 keeps nothing");
        assert!(Rng::new(2).keep_mask(&[2], 1.5).is_err());
        assert!(Rng::new(2).uniform(&[2, -1]).is_err());
    }

    #[test]
    fn the_global_lock_is_reentrant_and_exclusive() {
        let outer = seed_global(3);
        let inner = lock_global();
        drop(inner);
        let other = std::thread::spawn(|| {
            let _g = lock_global();
            Tensor::randn([4], (Kind::Float, tch::Device::Cpu))
        });
        // the other thread waits for `outer`: these draws are seed 3's first
        let mine = Tensor::randn([4], (Kind::Float, tch::Device::Cpu));
        drop(outer);
        let _ = other.join().unwrap();
        let again = {
            let _g = seed_global(3);
            Tensor::randn([4], (Kind::Float, tch::Device::Cpu))
        };
        assert_eq!(values(&mine), values(&again));
    }
}
