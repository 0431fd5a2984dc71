//! `dualcot serve --checkpoint DIR`: a trained checkpoint behind the openpi websocket protocol
//! (and starVLA's envelope), so LIBERO / robot clients use it unchanged. The request layout
//! comes from the checkpoint: one image key per camera it was trained on, its state key. Each
//! connection samples from a generator of its own, so a client's chunks depend on its own
//! requests and the server's seed only.

use anyhow::{bail, Result};
use policy::Rng;
use runtime::loaded::{ActInput, LoadedPolicy};
use runtime::schema::{client_key, InputSchema};
use serve::{
    ActionChunk, Observation, ObservationSchema, PolicyBackend, ServerConfig, SessionState,
};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

#[derive(clap::Args)]
pub struct ServeArgs {
    /// A checkpoint directory, or a training output directory (its newest checkpoint is used).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Require `Authorization: Api-Key <key>`.
    #[arg(long)]
    api_key: Option<String>,
    /// Requests batched together at most.
    #[arg(long, default_value_t = 4)]
    max_batch: usize,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Weights and compute dtype: f32 or bf16 (mixed-precision inference; the checkpoint's
    /// weights are f32 whatever trained them).
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// Seed every connection's sampling generator (the flow-matching noise): a connection's
    /// k-th request gets the same noise whatever other clients send, and a client gets the
    /// chunks `sim eval --policy DIR --seed S --batch 1` computes in-process (exactly, unless
    /// its requests are batched with other clients', whose padding can move the last float
    /// bits). Without it each connection's generator is seeded at random.
    #[arg(long)]
    seed: Option<u64>,
    /// Serve the trained camera DATASET_KEY under the request key CLIENT_KEY (repeatable).
    /// Default: `observation.images.X` is served as `observation/X` (openpi's LIBERO names),
    /// any other key with its dots turned into slashes.
    #[arg(long = "image-key", value_name = "DATASET_KEY=CLIENT_KEY")]
    image_keys: Vec<String>,
}

/// The loaded policy as the server's backend: the server's worker hands it up to `max_batch`
/// observations from concurrent clients, run as one batched forward pass, each observation's
/// initial noise drawn from its own connection's generator.
pub struct CheckpointBackend {
    policy: Mutex<LoadedPolicy>,
    schema: ObservationSchema,
    horizon: usize,
    action_dim: usize,
    max_batch: usize,
    /// What every connection's generator is seeded with; `None`: each at random.
    seed: Option<u64>,
}

impl CheckpointBackend {
    pub fn new(
        loaded: LoadedPolicy,
        schema: ObservationSchema,
        max_batch: usize,
        seed: Option<u64>,
    ) -> Self {
        Self {
            horizon: loaded.policy.config.horizon as usize,
            action_dim: loaded.policy.config.action_dim as usize,
            policy: Mutex::new(loaded),
            schema,
            max_batch,
            seed,
        }
    }
}

impl PolicyBackend for CheckpointBackend {
    fn metadata(&self) -> serde_json::Value {
        let state: Vec<&String> = self.schema.state_key.iter().collect();
        serde_json::json!({
            "model": "dualcot",
            "action_chunk_size": self.horizon,
            "action_dim": self.action_dim,
            "action_keys": ["actions"],
            "state_keys": state,
            "state_dim": self.schema.state_dim,
            "image_keys": self.schema.image_keys,
        })
    }

    fn max_batch(&self) -> usize {
        self.max_batch
    }

    fn open_session(&self) -> SessionState {
        SessionState::new(match self.seed {
            Some(seed) => Rng::new(seed),
            None => Rng::from_entropy(),
        })
    }

    fn infer(
        &self,
        batch: &[Observation],
        sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        let policy = self
            .policy
            .lock()
            .map_err(|_| "policy lock poisoned".to_owned())?;
        if sessions.len() != batch.len() {
            return Err(format!(
                "{} observations came with {} connection states",
                batch.len(),
                sessions.len()
            ));
        }
        // every row's noise from its own connection's generator, drawn before anything else
        // can fail: a connection's k-th observation always gets its generator's k-th draw
        let rows = sessions
            .iter()
            .map(|s| {
                s.with(|rng: &mut Rng| policy.noise(rng, 1))?
                    .map_err(|e| e.to_string())
            })
            .collect::<Result<Vec<_>, String>>()?;
        let noise = tch::Tensor::f_cat(&rows, 0).map_err(|e| e.to_string())?;
        let images = batch
            .iter()
            .map(|obs| {
                obs.images
                    .iter()
                    .map(|img| {
                        image::RgbImage::from_raw(
                            img.width as u32,
                            img.height as u32,
                            img.rgb.clone(),
                        )
                        .ok_or_else(|| {
                            format!("image `{}` has the wrong number of bytes", img.name)
                        })
                    })
                    .collect::<Result<Vec<_>, String>>()
            })
            .collect::<Result<Vec<_>, String>>()?;
        let inputs: Vec<ActInput> = batch
            .iter()
            .zip(&images)
            .map(|(obs, images)| ActInput {
                images,
                instruction: &obs.prompt,
                state: obs.state.as_deref(),
            })
            .collect();
        let chunks = policy
            .act_batch_from(&inputs, &noise)
            .map_err(|e| e.to_string())?;
        chunks
            .into_iter()
            .map(|chunk| {
                let flat: Vec<f32> = chunk.into_iter().flatten().collect();
                ActionChunk::new(flat, self.horizon, self.action_dim)
            })
            .collect()
    }
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let device = models::pipeline::parse_device(&args.device)?;
    let dir = runtime::checkpoint::resolve(&args.checkpoint)?;
    let kind = models::pipeline::parse_dtype(&args.dtype)?;
    let loaded = LoadedPolicy::load_as(&dir, device, kind)?;
    let (horizon, action_dim) = (
        loaded.policy.config.horizon as usize,
        loaded.policy.config.action_dim as usize,
    );
    let cfg = ServerConfig {
        host: args.host.clone(),
        port: args.port,
        api_key: args.api_key.clone(),
        max_batch: args.max_batch,
        ..server_config(&loaded.inputs, &args.image_keys)?
    };
    println!(
        "serving {} on ws://{}:{} (images {}; state {}; horizon {horizon}, action dim {action_dim})",
        dir.display(),
        args.host,
        args.port,
        cfg.schema.image_keys.join(", "),
        cfg.schema.state_key.as_deref().unwrap_or("none"),
    );
    let backend = CheckpointBackend::new(loaded, cfg.schema.clone(), args.max_batch, args.seed);
    serve::run(cfg, Arc::new(backend))?;
    Ok(())
}

/// The server settings a checkpoint implies: one request key per trained camera, in its order
/// (renamed by `overrides`, `DATASET_KEY=CLIENT_KEY`), raw frames of any size (the VLM's
/// processor resizes them), the checkpoint's state key and size.
pub fn server_config(inputs: &InputSchema, overrides: &[String]) -> Result<ServerConfig> {
    let mut renamed = std::collections::BTreeMap::new();
    for o in overrides {
        let Some((dataset, client)) = o
            .split_once('=')
            .filter(|(d, c)| !d.is_empty() && !c.is_empty())
        else {
            bail!("--image-key `{o}`: expected DATASET_KEY=CLIENT_KEY");
        };
        if !inputs.cameras.iter().any(|c| c == dataset) {
            bail!(
                "--image-key `{o}`: the checkpoint has no camera `{dataset}` (it was trained on {})",
                inputs.cameras.join(", ")
            );
        }
        if renamed
            .insert(dataset.to_owned(), client.to_owned())
            .is_some()
        {
            bail!("--image-key renames `{dataset}` twice");
        }
    }
    let image_keys: Vec<String> = inputs
        .cameras
        .iter()
        .map(|c| renamed.get(c).cloned().unwrap_or_else(|| client_key(c)))
        .collect();
    if let Some(dup) = image_keys
        .iter()
        .enumerate()
        .find_map(|(i, k)| image_keys[..i].contains(k).then_some(k))
    {
        bail!(
            "two cameras would be served under the same key `{dup}`; rename one with --image-key"
        );
    }
    Ok(ServerConfig {
        schema: ObservationSchema {
            image_keys,
            state_key: inputs.state.as_ref().map(|s| client_key(&s.key)),
            state_dim: inputs.state.as_ref().map(|s| s.dim as usize),
            require_state: inputs.state.is_some(),
            image_size: None,
            ..ObservationSchema::libero()
        },
        ..ServerConfig::default()
    })
}
