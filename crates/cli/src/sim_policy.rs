//! A trained checkpoint as a policy of the embedded benchmark's evaluator: camera frames and
//! proprio of the simulator in, the unnormalised action chunk out. Its sampling noise comes from
//! one generator of its own, seeded by the evaluation's seed and drawn query after query (row
//! after row in a batch), as a policy server's connection draws it for its client.

use anyhow::Result;
use policy::Rng;
use runtime::loaded::{ActInput, LoadedPolicy};
use sim::render::RgbImage as SimRgb;
use sim::{Observation, Policy, SimError};
use std::path::Path;

pub struct CheckpointPolicy {
    loaded: LoadedPolicy,
    /// The simulator's camera for each of the checkpoint's cameras, in order.
    cameras: Vec<SimCamera>,
    /// Where every query's initial noise comes from.
    rng: Rng,
}

impl CheckpointPolicy {
    /// The checkpoint `dir` on `device`, computing in `kind`, sampling from the generator of
    /// `seed` (what `serve --seed` gives each connection).
    pub fn load(dir: &Path, device: tch::Device, kind: tch::Kind, seed: u64) -> Result<Self> {
        let ckpt = runtime::checkpoint::resolve(dir)?;
        let loaded = LoadedPolicy::load_as(&ckpt, device, kind)?;
        let cameras = loaded
            .inputs
            .cameras
            .iter()
            .map(|key| SimCamera::of_dataset_key(key))
            .collect::<Result<_>>()?;
        Ok(Self {
            loaded,
            cameras,
            rng: Rng::new(seed),
        })
    }
}

/// The embedded benchmark's two cameras. `sim record` writes them as the dataset features
/// `observation.images.image` (agent view) and `observation.images.wrist_image`; a client sends
/// them under those keys' openpi names (`runtime::schema::client_key`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimCamera {
    Agent,
    Wrist,
}

impl SimCamera {
    const KEYS: [(&'static str, SimCamera); 2] = [
        ("observation.images.image", SimCamera::Agent),
        ("observation.images.wrist_image", SimCamera::Wrist),
    ];

    pub fn of_dataset_key(key: &str) -> Result<Self> {
        Self::find(key, |k| k.to_owned())
    }

    pub fn of_client_key(key: &str) -> Result<Self> {
        Self::find(key, runtime::schema::client_key)
    }

    fn find(key: &str, name: impl Fn(&str) -> String) -> Result<Self> {
        Self::KEYS
            .iter()
            .find(|(k, _)| name(k) == key)
            .map(|&(_, c)| c)
            .ok_or_else(|| {
                let known: Vec<String> = Self::KEYS.iter().map(|(k, _)| name(k)).collect();
                anyhow::anyhow!(
                    "camera `{key}` is not one of the simulator's ({})",
                    known.join(", ")
                )
            })
    }

    pub fn frame(self, obs: &Observation) -> &Option<SimRgb> {
        match self {
            SimCamera::Agent => &obs.agent_rgb,
            SimCamera::Wrist => &obs.wrist_rgb,
        }
    }
}

fn policy_error(message: &str) -> SimError {
    SimError::Policy {
        policy: "checkpoint".into(),
        message: message.into(),
    }
}

pub fn to_image(img: &Option<SimRgb>) -> Result<image::RgbImage, SimError> {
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
            .map(|o| self.cameras.iter().map(|c| to_image(c.frame(o))).collect())
            .collect::<Result<Vec<Vec<_>>, SimError>>()?;
        let with_state = self.loaded.inputs.state.is_some();
        let inputs: Vec<ActInput> = images
            .iter()
            .zip(obs)
            .map(|(images, o)| ActInput {
                images,
                instruction: &o.instruction,
                state: with_state.then_some(&o.state[..]),
            })
            .collect();
        let chunks = self
            .loaded
            .act_batch(&inputs, &mut self.rng)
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
