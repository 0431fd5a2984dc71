//! Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023, §3.3): when the
//! policy is queried again before its last chunk has run out, several chunks predict the same
//! step. Instead of executing only the newest prediction, execute their weighted mean with
//! weight `exp(−decay · age)`, `age` = steps since the chunk's query. Unlike ACT (which weighs
//! the oldest prediction most), this leans on the newest: with `decay = 1` and a new chunk every
//! 2 steps, the newest chunk carries 87 % of the weight and the one before 12 %, a light
//! smoothing that keeps the policy reactive. `decay = 0` is the plain mean.

use crate::world::Action;
use crate::SimError;

/// The chunks of one episode that still cover a future step.
#[derive(Clone, Debug)]
pub struct ChunkEnsemble {
    decay: f32,
    /// `(step of the query, its chunk)`, oldest first.
    chunks: Vec<(usize, Vec<Action>)>,
}

impl ChunkEnsemble {
    /// `decay` per step of age: finite and ≥ 0.
    pub fn new(decay: f32) -> Result<Self, SimError> {
        if !decay.is_finite() || decay < 0.0 {
            return Err(SimError::Config(format!(
                "temporal ensemble decay must be a finite number ≥ 0, got {decay}"
            )));
        }
        Ok(Self {
            decay,
            chunks: Vec::new(),
        })
    }

    /// A chunk predicted at `step` (its first action is for `step`).
    pub fn push(&mut self, step: usize, chunk: &[Action]) {
        self.chunks.retain(|(s, c)| s + c.len() > step);
        self.chunks.push((step, chunk.to_vec()));
    }

    /// The action to execute at `step`: the weighted mean of every chunk's prediction for it.
    /// `step` must be covered by the newest chunk (as when executing its first actions).
    pub fn action_at(&self, step: usize) -> Action {
        // ages relative to the newest chunk's: its weight is exactly 1, so a steep decay
        // neither underflows every weight to 0 nor rounds its actions
        let newest = self
            .chunks
            .last()
            .map_or(0, |(s, _)| step.saturating_sub(*s));
        let mut sum = Action::default();
        let mut weights = 0.0f32;
        for (start, chunk) in &self.chunks {
            let Some(age) = step.checked_sub(*start) else {
                continue;
            };
            if let Some(a) = chunk.get(age) {
                let w = (-self.decay * age.saturating_sub(newest) as f32).exp();
                for (s, x) in sum.iter_mut().zip(a) {
                    *s += w * x;
                }
                weights += w;
            }
        }
        sum.map(|s| s / weights)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(value: f32, len: usize) -> Vec<Action> {
        vec![[value; 7]; len]
    }

    #[test]
    fn weighs_overlapping_predictions_by_age() {
        let mut e = ChunkEnsemble::new(0.5).unwrap();
        e.push(0, &chunk(0.0, 8));
        // alone, a chunk is executed as predicted
        assert_eq!(e.action_at(1), [0.0; 7]);
        e.push(2, &chunk(1.0, 8));
        // step 3: the new chunk is 1 step old (weight e^-0.5), the old one 3 (e^-1.5)
        let (new, old) = ((-0.5f32).exp(), (-1.5f32).exp());
        let want = new / (new + old);
        let got = e.action_at(3);
        assert!(
            got.iter().all(|&x| (x - want).abs() < 1e-6),
            "{got:?} vs {want}"
        );
        // decay 0 is the plain mean
        let mut mean = ChunkEnsemble::new(0.0).unwrap();
        mean.push(0, &chunk(0.0, 8));
        mean.push(2, &chunk(1.0, 8));
        mean.push(4, &chunk(2.0, 8));
        assert_eq!(mean.action_at(4), [1.0; 7]);
    }

    #[test]
    fn chunks_that_ended_drop_out() {
        let mut e = ChunkEnsemble::new(0.0).unwrap();
        e.push(0, &chunk(5.0, 4));
        e.push(4, &chunk(1.0, 4));
        // the first chunk covered steps 0-3 only
        assert_eq!(e.action_at(4), [1.0; 7]);
        assert_eq!(e.chunks.len(), 1);
        // a large decay is the newest chunk alone
        let mut sharp = ChunkEnsemble::new(60.0).unwrap();
        sharp.push(0, &chunk(0.0, 8));
        sharp.push(2, &chunk(0.3, 8));
        for step in 2..10 {
            assert_eq!(sharp.action_at(step), [0.3; 7], "step {step}");
        }
    }

    #[test]
    fn rejects_a_bad_decay() {
        for bad in [-1.0, f32::NAN, f32::INFINITY] {
            let err = ChunkEnsemble::new(bad).unwrap_err().to_string();
            assert!(err.contains("decay"), "{err}");
        }
    }
}
