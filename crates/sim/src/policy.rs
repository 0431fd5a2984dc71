//! The policy interface the evaluator drives (object-safe and `Send`, so a websocket client
//! can implement it too), and the built-in policies: expert, random, noop.

use crate::expert::Expert;
use crate::render::{DepthImage, RgbImage};
use crate::rng::Rng;
use crate::task::find_task;
use crate::world::{Action, World};
use crate::SimError;

/// What a policy sees at a query.
#[derive(Clone, Debug)]
pub struct Observation {
    pub instruction: String,
    /// Steps taken in this episode so far.
    pub step: usize,
    /// LIBERO-like 8-D proprio: eef xyz, axis-angle (3), finger positions (2).
    pub state: [f32; 8],
    /// Camera images; `None` when the policy said it does not need them.
    pub agent_rgb: Option<RgbImage>,
    pub wrist_rgb: Option<RgbImage>,
    pub agent_depth: Option<DepthImage>,
    pub wrist_depth: Option<DepthImage>,
    /// Privileged simulator state, for scripted policies only (a learned policy or a remote
    /// client must not read it). Success never depends on what a policy reports.
    pub world: World,
}

pub trait Policy: Send {
    fn name(&self) -> &str;
    /// Start an episode.
    fn reset(&mut self, instruction: &str) -> Result<(), SimError>;
    /// An action chunk (at least one action).
    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError>;
    /// How many episodes' observations `act_batch` takes at once. 1 (the default) for
    /// policies that keep per-episode state between `reset`s (an expert's noise, a trace, a
    /// server connection); a stateless learned policy can batch any number.
    fn max_batch(&self) -> usize {
        1
    }
    /// One chunk per observation, from episodes running in lockstep — possibly of different
    /// tasks, so a batching policy reads each one's `instruction` from its observation
    /// (`reset` was called for each at its start). The default queries them one by one.
    fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, SimError> {
        obs.iter().map(|o| self.act(o)).collect()
    }
    /// Whether observations must carry rendered images (false skips rendering).
    fn needs_images(&self) -> bool {
        true
    }
}

/// The scripted expert as a policy (reads the privileged state). Chunk length 1.
pub struct ExpertPolicy {
    noise: f32,
    seed: u64,
    episodes: u64,
    expert: Option<Expert>,
    /// The CoT of the last action.
    pub last_cot: String,
}

impl ExpertPolicy {
    pub fn new(noise: f32, seed: u64) -> Self {
        Self {
            noise,
            seed,
            episodes: 0,
            expert: None,
            last_cot: String::new(),
        }
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> &str {
        "expert"
    }
    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        let task = find_task(instruction)
            .ok_or_else(|| SimError::UnknownInstruction(instruction.into()))?;
        self.episodes += 1;
        self.expert = Some(Expert::new(
            task,
            self.noise,
            self.seed ^ self.episodes.wrapping_mul(0x9E37),
        ));
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
        let e = self.expert.as_mut().ok_or_else(|| SimError::Policy {
            policy: "expert".into(),
            message: "act called before reset".into(),
        })?;
        let (a, cot) = e.act(&obs.world);
        self.last_cot = cot;
        Ok(vec![a])
    }
    fn needs_images(&self) -> bool {
        false
    }
}

/// Uniform random actions in [-1, 1] (gripper ±1), chunks of `chunk`.
pub struct RandomPolicy {
    rng: Rng,
    chunk: usize,
}

impl RandomPolicy {
    pub fn new(seed: u64, chunk: usize) -> Self {
        Self {
            rng: Rng::new(seed),
            chunk: chunk.max(1),
        }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }
    fn reset(&mut self, _instruction: &str) -> Result<(), SimError> {
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Vec<Action>, SimError> {
        Ok((0..self.chunk)
            .map(|_| {
                let mut a = [0.0f32; 7];
                for v in a.iter_mut().take(6) {
                    *v = self.rng.range(-1.0, 1.0);
                }
                a[6] = if self.rng.f32() < 0.5 { -1.0 } else { 1.0 };
                a
            })
            .collect())
    }
    fn needs_images(&self) -> bool {
        false
    }
}

/// Does nothing (all zeros: no motion, gripper kept as is).
pub struct NoopPolicy;

impl Policy for NoopPolicy {
    fn name(&self) -> &str {
        "noop"
    }
    fn reset(&mut self, _instruction: &str) -> Result<(), SimError> {
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Vec<Action>, SimError> {
        Ok(vec![[0.0; 7]])
    }
    fn needs_images(&self) -> bool {
        false
    }
}

/// A built-in policy by name: "expert", "random", "noop".
pub fn make_policy(name: &str, seed: u64) -> Result<Box<dyn Policy>, SimError> {
    match name.trim().to_ascii_lowercase().as_str() {
        "expert" => Ok(Box::new(ExpertPolicy::new(0.0, seed))),
        "random" => Ok(Box::new(RandomPolicy::new(seed, 8))),
        "noop" => Ok(Box::new(NoopPolicy)),
        _ => Err(SimError::UnknownPolicy(name.to_string())),
    }
}
