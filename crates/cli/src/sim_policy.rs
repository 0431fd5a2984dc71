//! A trained checkpoint as a policy of the embedded benchmark's evaluator: camera frames and
//! proprio of the simulator in, the unnormalised action chunk out.

use anyhow::Result;
use sim::render::RgbImage as SimRgb;
use sim::{Observation, Policy, SimError};
use std::path::Path;
use train::inference::{ActInput, LoadedPolicy};

pub struct CheckpointPolicy {
    loaded: LoadedPolicy,
}

impl CheckpointPolicy {
    pub fn load(dir: &Path) -> Result<Self> {
        let ckpt = train::checkpoint::resolve(dir)?;
        Ok(Self {
            loaded: LoadedPolicy::load(&ckpt, tch::Device::Cpu)?,
        })
    }
}

fn policy_error(message: &str) -> SimError {
    SimError::Policy {
        policy: "checkpoint".into(),
        message: message.into(),
    }
}

fn to_image(img: &Option<SimRgb>) -> Result<image::RgbImage, SimError> {
    let img = img
        .as_ref()
        .ok_or_else(|| policy_error("the checkpoint policy needs camera images"))?;
    image::RgbImage::from_raw(img.width, img.height, img.data.clone())
        .ok_or_else(|| policy_error("camera image has the wrong size"))
}

impl Policy for CheckpointPolicy {
    fn name(&self) -> &str {
        "checkpoint"
    }

    /// Stateless: every observation carries its instruction.
    fn reset(&mut self, _instruction: &str) -> Result<(), SimError> {
        Ok(())
    }

    /// A batch of one (what `LoadedPolicy::act` runs too).
    fn act(&mut self, obs: &Observation) -> Result<Vec<sim::world::Action>, SimError> {
        self.act_batch(std::slice::from_ref(obs))?
            .pop()
            .ok_or_else(|| policy_error("the policy returned no chunk"))
    }

    fn max_batch(&self) -> usize {
        usize::MAX
    }

    fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Vec<sim::world::Action>>, SimError> {
        let images = obs
            .iter()
            .map(|o| Ok([to_image(&o.agent_rgb)?, to_image(&o.wrist_rgb)?]))
            .collect::<Result<Vec<_>, SimError>>()?;
        let inputs: Vec<ActInput> = images
            .iter()
            .zip(obs)
            .map(|(images, o)| ActInput {
                images,
                instruction: &o.instruction,
                state: Some(&o.state),
            })
            .collect();
        let chunks = self
            .loaded
            .act_batch(&inputs)
            .map_err(|e| policy_error(&e.to_string()))?;
        Ok(chunks
            .iter()
            .map(|chunk| to_sim_actions(chunk.iter().map(Vec::as_slice)))
            .collect())
    }
}

/// A chunk's rows as the simulator's 7-D actions: the first 7 values of each row (missing
/// ones 0). In-process and served policies both go through here, so they act identically.
pub fn to_sim_actions<'a>(rows: impl Iterator<Item = &'a [f32]>) -> Vec<sim::world::Action> {
    rows.map(|step| {
        let mut a = [0.0f32; 7];
        for (dst, src) in a.iter_mut().zip(step) {
            *dst = *src;
        }
        a
    })
    .collect()
}
