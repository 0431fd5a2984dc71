//! A trained checkpoint ready to act: weights, policy config, normalisation stats and the VLM's
//! tokenizer/processor, all read from the checkpoint directory; raw camera frames, instruction
//! and state in, an unnormalised action chunk out. The simulator evaluator and the policy server
//! both drive it, each with the generator its sampling noise comes from ([`policy::Rng`]: one per
//! evaluation, one per client connection).

use crate::checkpoint::check_head_version;
use crate::layout::{
    NORMALIZATION, POLICY_CONFIG, POLICY_WEIGHTS, PREPROCESSOR, TOKENIZER, VLM_CONFIG,
};
use crate::schema::InputSchema;
use crate::{Result, RuntimeError};
use data::normalize::{NormalizationStats, Normalizer};
use models::checkpoint::Weights;
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::sequence::PromptTokens;
use policy::{DualCotPolicy, ImageInput, Observation, PolicyConfig, Rng};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// One observation for [`LoadedPolicy::act_batch`]: raw camera frames (any size), the
/// instruction, and the proprio state in the dataset's units.
pub struct ActInput<'a> {
    pub images: &'a [image::RgbImage],
    pub instruction: &'a str,
    pub state: Option<&'a [f32]>,
}

pub struct LoadedPolicy {
    pub policy: DualCotPolicy,
    /// The cameras, state and actions the checkpoint was trained on.
    pub inputs: InputSchema,
    processor: ImageProcessor,
    tokenizer: Tokenizer,
    state: Option<Normalizer>,
    action: Normalizer,
}

impl LoadedPolicy {
    /// The checkpoint in f32 on `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        Self::load_as(dir, device, Kind::Float)
    }

    /// The checkpoint on `device` with its weights (and so its compute) in `kind`: bf16 for
    /// mixed-precision inference; checkpoints hold f32 weights whatever trained them.
    pub fn load_as(dir: &Path, device: Device, kind: Kind) -> Result<Self> {
        let read = |name: &str| -> Result<String> {
            let p = dir.join(name);
            std::fs::read_to_string(&p).map_err(|e| RuntimeError::io(&p, e))
        };
        let config: serde_json::Value =
            serde_json::from_str(&read(POLICY_CONFIG)?).map_err(|e| RuntimeError::Checkpoint {
                path: dir.to_owned(),
                message: e.to_string(),
            })?;
        check_head_version(dir)?;
        let pc: PolicyConfig = serde_json::from_value(config["policy"].clone()).map_err(|e| {
            RuntimeError::Checkpoint {
                path: dir.to_owned(),
                message: format!("policy config: {e}"),
            }
        })?;
        let bad = |message: String| RuntimeError::Checkpoint {
            path: dir.join(POLICY_CONFIG),
            message,
        };
        let inputs: InputSchema = match config.get("inputs") {
            Some(v) => {
                serde_json::from_value(v.clone()).map_err(|e| bad(format!("inputs: {e}")))?
            }
            None => {
                return Err(bad(
                    "no `inputs` (the cameras, state and actions the policy was trained on); \
                     the checkpoint predates them: retrain it"
                        .into(),
                ))
            }
        };
        inputs.check(&pc).map_err(bad)?;
        let vlm_cfg = Qwen3VlConfig::from_file(&dir.join(VLM_CONFIG))?;
        let tokenizer = Tokenizer::from_file(&dir.join(TOKENIZER))?;
        let processor = ImageProcessor::from_file(dir.join(PREPROCESSOR))?;
        // built as zeros, then overwritten: loading draws nothing from libtorch's generator
        let mut policy = {
            let _zeros = models::nn::skip_init();
            DualCotPolicy::new(
                &vlm_cfg,
                PromptTokens::from_tokenizer(&tokenizer)?,
                pc,
                device,
            )?
        };
        Weights::open(&dir.join(POLICY_WEIGHTS))?.load_into(&policy.vs, "", |_| vec![])?;
        if kind != Kind::Float {
            policy.vs.set_kind(kind);
        }
        let stats = NormalizationStats::load(dir.join(NORMALIZATION))
            .map_err(|e| RuntimeError::Input(e.to_string()))?;
        let action = stats
            .normalizer(&inputs.action.key)
            .map_err(|e| RuntimeError::Input(e.to_string()))?;
        let state = match &inputs.state {
            Some(s) => Some(
                stats
                    .normalizer(&s.key)
                    .map_err(|e| RuntimeError::Input(e.to_string()))?,
            ),
            None => None,
        };
        Ok(Self {
            policy,
            inputs,
            processor,
            tokenizer,
            state,
            action,
        })
    }

    /// An action chunk (H steps of `action_dim`, in the dataset's units) for one observation,
    /// its initial noise drawn from `rng`.
    pub fn act(
        &self,
        images: &[image::RgbImage],
        instruction: &str,
        state: Option<&[f32]>,
        rng: &mut Rng,
    ) -> Result<Vec<Vec<f32>>> {
        let input = ActInput {
            images,
            instruction,
            state,
        };
        let mut chunks = self.act_batch(&[input], rng)?;
        chunks
            .pop()
            .ok_or_else(|| RuntimeError::Input("the policy returned no chunk".into()))
    }

    /// One chunk per input from a single batched forward pass, the initial noise of input i
    /// being the i-th row drawn from `rng` ([`Self::noise`]).
    pub fn act_batch(&self, batch: &[ActInput<'_>], rng: &mut Rng) -> Result<Vec<Vec<Vec<f32>>>> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let noise = self.noise(rng, batch.len())?;
        self.act_batch_from(batch, &noise)
    }

    /// The initial noise of `rows` chunks, `[rows, H, A]`, drawn from `rng` row after row: a
    /// batch of rows from one generator equals that many single draws.
    pub fn noise(&self, rng: &mut Rng, rows: usize) -> Result<Tensor> {
        let rows = i64::try_from(rows)
            .map_err(|_| RuntimeError::Input(format!("{rows} rows of noise are too many")))?;
        Ok(self.policy.noise(rng, rows)?)
    }

    /// As [`Self::act_batch`], from the given initial noise `[B, H, A]`, row i for input i
    /// (what the policy server runs for concurrent clients, each row drawn from its own
    /// client's generator). A chunk then depends on its batch-mates only through the padding
    /// of the batch, up to float rounding.
    pub fn act_batch_from(
        &self,
        batch: &[ActInput<'_>],
        noise: &Tensor,
    ) -> Result<Vec<Vec<Vec<f32>>>> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        if let (Some(s), Some(i)) = (
            &self.inputs.state,
            batch.iter().position(|input| input.state.is_none()),
        ) {
            return Err(RuntimeError::Input(format!(
                "observation {i} has no state; the checkpoint was trained on `{}` ({} values)",
                s.key, s.dim
            )));
        }
        let obs = batch
            .iter()
            .map(|input| self.observation(input))
            .collect::<Result<Vec<_>>>()?;
        let chunk = self.policy.predict_from(&obs, noise)?; // [B, H, A]
        let (h, a) = (chunk.size()[1] as usize, chunk.size()[2] as usize);
        let flat: Vec<f32> = Vec::<f32>::try_from(chunk.f_flatten(0, -1)?)?;
        flat.chunks(h * a)
            .map(|sample| {
                sample
                    .chunks(a)
                    .map(|step| {
                        self.action
                            .unnormalize(step)
                            .map_err(|e| RuntimeError::Input(e.to_string()))
                    })
                    .collect()
            })
            .collect()
    }

    /// The policy's input for one raw observation: images through the checkpoint's processor,
    /// the instruction through its tokenizer, the state normalised. The state may be left out
    /// when only the VLM runs (inspection); acting needs it.
    pub fn observation(&self, input: &ActInput<'_>) -> Result<Observation> {
        self.check_input(input)?;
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
                    .map_err(|e| RuntimeError::Input(e.to_string()))?,
            )?),
            _ => None,
        };
        Ok(Observation {
            images,
            instruction_ids: self.tokenizer.encode(input.instruction)?,
            state,
        })
    }

    /// The observation matches what the checkpoint was trained on: one image per camera, and a
    /// state only when the policy uses one, of its size.
    fn check_input(&self, input: &ActInput<'_>) -> Result<()> {
        let cameras = &self.inputs.cameras;
        if input.images.len() != cameras.len() {
            return Err(RuntimeError::Input(format!(
                "{} image(s) given; the checkpoint was trained on {} camera(s): {}",
                input.images.len(),
                cameras.len(),
                cameras.join(", ")
            )));
        }
        match (&self.inputs.state, input.state) {
            (Some(s), Some(v)) if v.len() as i64 != s.dim => Err(RuntimeError::Input(format!(
                "state has {} values; the checkpoint was trained on `{}` with {}",
                v.len(),
                s.key,
                s.dim
            ))),
            (None, Some(v)) => Err(RuntimeError::Input(format!(
                "a state of {} values given; the checkpoint was trained without state",
                v.len()
            ))),
            _ => Ok(()),
        }
    }
}
