//! A served policy (`dualcot serve`, or any openpi-protocol server) as a policy of the embedded
//! benchmark's evaluator: each query sends the agent and wrist RGB frames, the 8-D proprio and
//! the instruction as openpi's LIBERO observation and executes the returned chunk.

use crate::sim_policy::to_sim_actions;
use anyhow::{Context, Result};
use serve::{Client, Image, Observation as WireObservation, ObservationSchema};
use sim::render::RgbImage as SimRgb;
use sim::{Observation, Policy, SimError};
use std::time::Duration;

pub struct ServerPolicy {
    client: Client,
    schema: ObservationSchema,
    instruction: String,
}

impl ServerPolicy {
    pub fn connect(url: &str, api_key: Option<&str>, timeout: Duration) -> Result<Self> {
        let client = Client::connect(url, api_key, timeout)
            .with_context(|| format!("connecting to the policy server {url}"))?;
        Ok(Self {
            client,
            // the server resizes frames itself: send the renderer's size as it is
            schema: ObservationSchema {
                image_size: None,
                ..ObservationSchema::libero()
            },
            instruction: String::new(),
        })
    }
}

fn policy_error(message: String) -> SimError {
    SimError::Policy {
        policy: "server".into(),
        message,
    }
}

fn wire_image(name: &str, img: &Option<SimRgb>) -> Result<Image, SimError> {
    let img = img
        .as_ref()
        .ok_or_else(|| policy_error("the served policy needs camera images".into()))?;
    Ok(Image {
        name: name.into(),
        height: img.height as usize,
        width: img.width as usize,
        rgb: img.data.clone(),
    })
}

impl Policy for ServerPolicy {
    fn name(&self) -> &str {
        "server"
    }

    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        self.instruction = instruction.to_owned();
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<sim::world::Action>, SimError> {
        let wire = WireObservation {
            images: vec![
                wire_image("observation/image", &obs.agent_rgb)?,
                wire_image("observation/wrist_image", &obs.wrist_rgb)?,
            ],
            state: Some(obs.state.to_vec()),
            prompt: self.instruction.clone(),
        };
        let request = self.schema.to_openpi(&wire).map_err(policy_error)?;
        let reply = self
            .client
            .infer(&request)
            .map_err(|e| policy_error(e.to_string()))?;
        let chunk = self
            .client
            .actions(&reply)
            .map_err(|e| policy_error(e.to_string()))?;
        Ok(to_sim_actions(chunk.rows()))
    }
}
