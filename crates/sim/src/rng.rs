//! The simulator's deterministic RNG: [`numeric::splitmix::SplitMix64`] with the draws the
//! simulator makes (uniform, range, approximately normal, index below n). Defined in this
//! workspace, so results never change with a dependency's version.

use numeric::splitmix::SplitMix64;

#[derive(Clone, Debug)]
pub struct Rng {
    inner: SplitMix64,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self {
            inner: SplitMix64::new(seed ^ SplitMix64::GAMMA),
        }
    }

    /// A seed derived from several integers (suite, task, init index, ...).
    pub fn from_parts(parts: &[u64]) -> Self {
        let mut r = Rng::new(0x0005_EED0_FD0A_1C07);
        for &p in parts {
            r.inner.state ^= p.wrapping_mul(0xD134_2543_DE82_EF95);
            r.next_u64();
        }
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.inner.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }

    /// Approximately standard normal (sum of four uniforms, rescaled).
    pub fn normal(&mut self) -> f32 {
        let s: f32 = (0..4).map(|_| self.f32()).sum::<f32>() - 2.0;
        s * 1.732_050_8
    }

    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }
}
