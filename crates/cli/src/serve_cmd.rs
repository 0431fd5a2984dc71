//! `dualcot serve --checkpoint DIR`: a trained checkpoint behind the openpi websocket protocol
//! (and starVLA's envelope), so LIBERO / robot clients use it unchanged.

use anyhow::Result;
use serve::{ActionChunk, Observation, PolicyBackend, ServerConfig};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use train::inference::LoadedPolicy;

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
}

/// The loaded policy as the server's backend; one inference at a time on the server's worker.
struct CheckpointBackend {
    policy: Mutex<LoadedPolicy>,
    horizon: usize,
    action_dim: usize,
    max_batch: usize,
}

impl PolicyBackend for CheckpointBackend {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({
            "model": "dualcot",
            "action_chunk_size": self.horizon,
            "action_dim": self.action_dim,
            "action_keys": ["actions"],
            "state_keys": ["observation/state"],
            "image_keys": ["observation/image", "observation/wrist_image"],
        })
    }

    fn max_batch(&self) -> usize {
        self.max_batch
    }

    fn infer(&self, batch: &[Observation]) -> Result<Vec<ActionChunk>, String> {
        let policy = self
            .policy
            .lock()
            .map_err(|_| "policy lock poisoned".to_owned())?;
        batch
            .iter()
            .map(|obs| {
                let images = obs
                    .images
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
                    .collect::<Result<Vec<_>, String>>()?;
                let chunk = policy
                    .act(&images, &obs.prompt, obs.state.as_deref())
                    .map_err(|e| e.to_string())?;
                let flat: Vec<f32> = chunk.into_iter().flatten().collect();
                ActionChunk::new(flat, self.horizon, self.action_dim)
            })
            .collect()
    }
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let device = models::pipeline::parse_device(&args.device)?;
    let dir = train::checkpoint::resolve(&args.checkpoint)?;
    let loaded = LoadedPolicy::load(&dir, device)?;
    let (horizon, action_dim) = (
        loaded.policy.config.horizon as usize,
        loaded.policy.config.action_dim as usize,
    );
    let state_dim = loaded.policy.config.state_dim.map(|d| d as usize);
    let mut cfg = ServerConfig {
        host: args.host.clone(),
        port: args.port,
        api_key: args.api_key.clone(),
        max_batch: args.max_batch,
        ..ServerConfig::default()
    };
    // raw frames of any size: the VLM's processor resizes them
    cfg.schema.image_size = None;
    cfg.schema.state_dim = state_dim;
    println!(
        "serving {} on ws://{}:{} (horizon {horizon}, action dim {action_dim})",
        dir.display(),
        args.host,
        args.port
    );
    let backend = CheckpointBackend {
        policy: Mutex::new(loaded),
        horizon,
        action_dim,
        max_batch: args.max_batch,
    };
    serve::run(cfg, Arc::new(backend))?;
    Ok(())
}
