//! A served policy (`dualcot serve`, or any openpi-protocol server) as a policy of the embedded
//! benchmark's evaluator: each query sends the cameras and state the server's metadata asks for
//! (`image_keys`, `state_keys`; openpi's LIBERO layout when it names none) and the instruction,
//! and executes the returned chunk.

use crate::sim_policy::{to_sim_actions, SimCamera};
use anyhow::{bail, Context, Result};
use serve::msgpack::Value;
use serve::{Client, Image, Observation as WireObservation, ObservationSchema};
use sim::render::RgbImage as SimRgb;
use sim::{Observation, Policy, SimError};
use std::time::Duration;

pub struct ServerPolicy {
    client: Client,
    schema: ObservationSchema,
    /// The simulator camera behind each of `schema.image_keys`.
    cameras: Vec<SimCamera>,
    instruction: String,
}

impl ServerPolicy {
    pub fn connect(url: &str, api_key: Option<&str>, timeout: Duration) -> Result<Self> {
        let client = Client::connect(url, api_key, timeout)
            .with_context(|| format!("connecting to the policy server {url}"))?;
        let schema = schema_of(client.metadata())?;
        let cameras = schema
            .image_keys
            .iter()
            .map(|k| {
                SimCamera::of_client_key(k)
                    .with_context(|| format!("the server at {url} asks for it"))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            client,
            schema,
            cameras,
            instruction: String::new(),
        })
    }
}

/// The request layout a server's metadata announces. The server resizes frames itself, so the
/// renderer's size is sent as it is.
fn schema_of(meta: &Value) -> Result<ObservationSchema> {
    let libero = ObservationSchema::libero();
    let strings = |key: &str| -> Result<Option<Vec<String>>> {
        match meta.get(key) {
            None | Some(Value::Nil) => Ok(None),
            Some(Value::Array(items)) => items
                .iter()
                .map(|v| {
                    v.as_str().map(str::to_owned).with_context(|| {
                        format!("server metadata `{key}` holds a {}, not a string", v.kind())
                    })
                })
                .collect::<Result<Vec<_>>>()
                .map(Some),
            Some(v) => bail!(
                "server metadata `{key}` is a {}, not a list of strings",
                v.kind()
            ),
        }
    };
    let image_keys = match strings("image_keys")? {
        Some(keys) => keys,
        None => {
            println!(
                "the server's metadata names no image_keys: sending openpi's LIBERO layout ({}, {})",
                libero.image_keys.join(", "),
                libero.state_key.as_deref().unwrap_or("no state")
            );
            return Ok(ObservationSchema {
                image_size: None,
                state_dim: None,
                ..libero
            });
        }
    };
    let state_key = match strings("state_keys")?.as_deref() {
        None | Some([]) => None,
        Some([one]) => Some(one.clone()),
        Some(many) => bail!(
            "server metadata asks for {} state keys ({}); the simulator has one state",
            many.len(),
            many.join(", ")
        ),
    };
    Ok(ObservationSchema {
        image_keys,
        require_state: state_key.is_some(),
        state_key,
        prompt_key: libero.prompt_key,
        image_size: None,
        state_dim: None,
    })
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
        let images = self
            .schema
            .image_keys
            .iter()
            .zip(&self.cameras)
            .map(|(key, camera)| wire_image(key, camera.frame(obs)))
            .collect::<Result<_, _>>()?;
        let wire = WireObservation {
            images,
            state: self.schema.state_key.is_some().then(|| obs.state.to_vec()),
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
