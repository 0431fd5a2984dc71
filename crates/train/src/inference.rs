//! A trained checkpoint ready to act: weights, policy config, normalisation stats and the VLM's
//! tokenizer/processor, all read from the checkpoint directory; raw camera frames, instruction
//! and state in, an unnormalised action chunk out. The simulator evaluator and the policy server
//! both drive it.

use crate::checkpoint::POLICY_WEIGHTS;
use crate::run::NORMALIZATION_FILE;
use crate::{Result, TrainError};
use data::normalize::{NormalizationStats, Normalizer};
use models::checkpoint::Weights;
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::sequence::PromptTokens;
use policy::{DualCotPolicy, ImageInput, Observation, PolicyConfig};
use std::path::Path;
use tch::{Device, Tensor};

/// Files a checkpoint carries so it can act on its own.
pub const VLM_CONFIG: &str = "vlm_config.json";
pub const TOKENIZER: &str = "tokenizer.json";
pub const PREPROCESSOR: &str = "preprocessor_config.json";

/// One observation for [`LoadedPolicy::act_batch`]: raw camera frames (any size), the
/// instruction, and the proprio state in the dataset's units.
pub struct ActInput<'a> {
    pub images: &'a [image::RgbImage],
    pub instruction: &'a str,
    pub state: Option<&'a [f32]>,
}

pub struct LoadedPolicy {
    pub policy: DualCotPolicy,
    processor: ImageProcessor,
    tokenizer: Tokenizer,
    state: Option<Normalizer>,
    action: Normalizer,
}

impl LoadedPolicy {
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let read = |name: &str| -> Result<String> {
            let p = dir.join(name);
            std::fs::read_to_string(&p).map_err(|e| TrainError::io(&p, e))
        };
        let config: serde_json::Value =
            serde_json::from_str(&read(crate::checkpoint::POLICY_CONFIG)?).map_err(|e| {
                TrainError::Checkpoint {
                    path: dir.to_owned(),
                    message: e.to_string(),
                }
            })?;
        let pc: PolicyConfig = serde_json::from_value(config["policy"].clone()).map_err(|e| {
            TrainError::Checkpoint {
                path: dir.to_owned(),
                message: format!("policy config: {e}"),
            }
        })?;
        let action_key = config["train"]["data"]["action"]
            .as_str()
            .unwrap_or("action")
            .to_owned();
        let state_key = config["train"]["data"]["state"].as_str().map(str::to_owned);
        let vlm_cfg = Qwen3VlConfig::from_file(&dir.join(VLM_CONFIG))?;
        let tokenizer = Tokenizer::from_file(&dir.join(TOKENIZER))?;
        let processor = ImageProcessor::from_file(dir.join(PREPROCESSOR))?;
        let policy = DualCotPolicy::new(
            &vlm_cfg,
            PromptTokens::from_tokenizer(&tokenizer)?,
            pc,
            device,
        )?;
        Weights::open(&dir.join(POLICY_WEIGHTS))?.load_into(&policy.vs, "", |_| vec![])?;
        let stats = NormalizationStats::load(dir.join(NORMALIZATION_FILE))
            .map_err(|e| TrainError::Input(e.to_string()))?;
        let action = stats
            .normalizer(&action_key)
            .map_err(|e| TrainError::Input(e.to_string()))?;
        let state = match state_key {
            Some(k) => Some(
                stats
                    .normalizer(&k)
                    .map_err(|e| TrainError::Input(e.to_string()))?,
            ),
            None => None,
        };
        Ok(Self {
            policy,
            processor,
            tokenizer,
            state,
            action,
        })
    }

    /// An action chunk (H steps of `action_dim`, in the dataset's units) for one observation.
    pub fn act(
        &self,
        images: &[image::RgbImage],
        instruction: &str,
        state: Option<&[f32]>,
    ) -> Result<Vec<Vec<f32>>> {
        let mut chunks = self.act_batch(&[ActInput {
            images,
            instruction,
            state,
        }])?;
        chunks
            .pop()
            .ok_or_else(|| TrainError::Input("the policy returned no chunk".into()))
    }

    /// One chunk per input from a single batched forward pass (what the policy server runs
    /// for concurrent clients). Noise is drawn for the whole batch at once, so a chunk depends
    /// on its batch-mates' count, as sampling from any batched flow-matching policy does.
    pub fn act_batch(&self, batch: &[ActInput<'_>]) -> Result<Vec<Vec<Vec<f32>>>> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let obs = batch
            .iter()
            .map(|input| self.observation(input))
            .collect::<Result<Vec<_>>>()?;
        let chunk = self.policy.predict(&obs)?; // [B, H, A]
        let (h, a) = (chunk.size()[1] as usize, chunk.size()[2] as usize);
        let flat: Vec<f32> = Vec::<f32>::try_from(chunk.f_flatten(0, -1)?)?;
        flat.chunks(h * a)
            .map(|sample| {
                sample
                    .chunks(a)
                    .map(|step| {
                        self.action
                            .unnormalize(step)
                            .map_err(|e| TrainError::Input(e.to_string()))
                    })
                    .collect()
            })
            .collect()
    }

    /// The policy's input for one observation: frames through the processor, the instruction
    /// through the tokenizer, the state normalised.
    pub fn observation(&self, input: &ActInput<'_>) -> Result<Observation> {
        let images = input
            .images
            .iter()
            .map(|img| {
                let p = self.processor.preprocess(img)?;
                Ok(ImageInput {
                    pixel_values: p.pixel_values,
                    grid: p.grid_thw,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let state = match (&self.state, input.state) {
            (Some(n), Some(s)) => Some(Tensor::f_from_slice(
                &n.normalize(s)
                    .map_err(|e| TrainError::Input(e.to_string()))?,
            )?),
            _ => None,
        };
        Ok(Observation {
            images,
            instruction_ids: self.tokenizer.encode(input.instruction)?,
            state,
        })
    }
}
