//! Timing the two stages of each variant. A run reads the clock, runs the VLM stage,
//! synchronises the device, reads the clock, runs the action head, synchronises, reads the clock:
//! on CUDA the times cover the kernels, not their launch. Variants are interleaved run by run so
//! a shared machine's load drift falls on all of them alike.

use anyhow::Result;
use models::bench::Timings;
use policy::{DualCotPolicy, Observation, Rng};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// One row of Table 3: which policy runs and how its VLM stage runs.
pub struct Variant<'a> {
    /// JSON key: `non_cot`, `ar_cot`, `parallel_cot`.
    pub key: &'static str,
    pub label: String,
    pub policy: &'a DualCotPolicy,
    /// AR-CoT: tokens generated before the head.
    pub ar_tokens: Option<usize>,
}

/// What the VLM stage hands the head: final-layer hidden states and their mask.
pub struct Features {
    pub hidden: Tensor,
    pub mask: Option<Tensor>,
}

impl<'a> Variant<'a> {
    pub fn new(
        key: &'static str,
        label: String,
        policy: &'a DualCotPolicy,
        ar_tokens: Option<usize>,
    ) -> Self {
        Self {
            key,
            label,
            policy,
            ar_tokens,
        }
    }

    /// The VLM stage: one forward over the sequence (with this policy's queries), or for
    /// AR-CoT the generation of L tokens with a KV cache.
    pub fn vlm(&self, obs: &[Observation]) -> Result<Features> {
        Ok(match self.ar_tokens {
            Some(tokens) => {
                let (hidden, _ids) = self.policy.generate_cot(&obs[0], tokens)?;
                Features { hidden, mask: None }
            }
            None => {
                let enc = self.policy.encode(obs)?;
                Features {
                    hidden: enc.h_vlm,
                    mask: Some(enc.mask),
                }
            }
        })
    }

    /// The action head: the initial noise from `rng`, K/V of the VLM features once, then K
    /// Euler steps.
    pub fn head(&self, features: &Features, obs: &[Observation], rng: &mut Rng) -> Result<Tensor> {
        let obs = match self.ar_tokens {
            Some(_) => &obs[..1],
            None => obs,
        };
        let noise = self.policy.noise(rng, obs.len() as i64)?;
        Ok(self
            .policy
            .act(&features.hidden, features.mask.as_ref(), obs, &noise)?)
    }

    /// The policy's own entry point for this variant (`predict` / `predict_ar_cot`).
    pub fn predict(&self, obs: &[Observation], rng: &mut Rng) -> Result<Tensor> {
        Ok(match self.ar_tokens {
            Some(tokens) => self.policy.predict_ar_cot(&obs[0], tokens, rng)?.0,
            None => self.policy.predict(obs, rng)?,
        })
    }
}

/// Per-run samples of one variant, in ms.
#[derive(Default)]
pub struct Samples {
    pub vlm: Vec<f64>,
    pub head: Vec<f64>,
    pub total: Vec<f64>,
}

pub struct Measured {
    pub vlm: Timings,
    pub head: Timings,
    pub total: Timings,
    /// max |staged − predict| of the chunk for one seed: 0 when the benchmark times the
    /// policy's real inference.
    pub max_abs_diff_vs_predict: f64,
    pub context_len: i64,
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// One timed run: (VLM ms, head ms, total ms).
fn run_once(v: &Variant, obs: &[Observation], device: Device) -> Result<(f64, f64, f64)> {
    sync(device);
    let start = Instant::now();
    let features = v.vlm(obs)?;
    sync(device);
    let mid = Instant::now();
    // the noise's value does not matter here, only the work of drawing it
    let chunk = v.head(&features, obs, &mut Rng::new(0))?;
    sync(device);
    let end = Instant::now();
    drop((chunk, features));
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    Ok((ms(start, mid), ms(mid, end), ms(start, end)))
}

/// One round: warm-up, then `runs` interleaved timed runs of every variant, appended to
/// `samples` (one entry per variant).
pub fn round(
    variants: &[Variant],
    obs: &[Observation],
    device: Device,
    warmup: usize,
    runs: usize,
    samples: &mut [Samples],
) -> Result<()> {
    for _ in 0..warmup {
        for v in variants {
            run_once(v, obs, device)?;
        }
    }
    for _ in 0..runs {
        for (v, s) in variants.iter().zip(samples.iter_mut()) {
            let (vlm, head, total) = run_once(v, obs, device)?;
            s.vlm.push(vlm);
            s.head.push(head);
            s.total.push(total);
        }
    }
    Ok(())
}

/// Medians of the pooled samples, and the check that the timed stages give the chunk
/// `predict` gives.
pub fn summarise(
    variants: &[Variant],
    obs: &[Observation],
    samples: Vec<Samples>,
) -> Result<Vec<Measured>> {
    variants
        .iter()
        .zip(samples)
        .map(|(v, s)| {
            let (max_abs_diff_vs_predict, context_len) = staged_vs_predict(v, obs)?;
            Ok(Measured {
                vlm: Timings::from_samples(s.vlm),
                head: Timings::from_samples(s.head),
                total: Timings::from_samples(s.total),
                max_abs_diff_vs_predict,
                context_len,
            })
        })
        .collect()
}

/// The chunk of the timed stages and of the policy's `predict` from the same seed: max |Δ|,
/// and the sequence length the head cross-attended to.
pub fn staged_vs_predict(v: &Variant, obs: &[Observation]) -> Result<(f64, i64)> {
    const SEED: u64 = 1234;
    let features = v.vlm(obs)?;
    let staged = v.head(&features, obs, &mut Rng::new(SEED))?;
    let whole = v.predict(obs, &mut Rng::new(SEED))?;
    let diff = staged
        .f_to_kind(Kind::Float)?
        .f_sub(&whole.f_to_kind(Kind::Float)?)?
        .f_abs()?
        .f_max()?
        .f_double_value(&[])?;
    Ok((diff, features.hidden.size()[1]))
}
