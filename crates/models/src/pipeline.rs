//! A loaded Qwen3-VL checkpoint directory with everything needed to go from an image and a
//! prompt to hidden states: config.json + safetensors, tokenizer.json, preprocessor_config.json.

use crate::processor::{ImageProcessor, ProcessedImage};
use crate::prompt::{expand_image_pads, single_image_prompt, Tokenizer, IMAGE_PAD};
use crate::qwen3_vl::{Qwen3Vl, VlInputs, VlOutput};
use crate::{ModelError, Result};
use image::RgbImage;
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

pub struct VlmPipeline {
    pub vs: VarStore,
    pub model: Qwen3Vl,
    pub processor: ImageProcessor,
    pub tokenizer: Tokenizer,
    pub device: Device,
}

/// A prompt ready for the model, with what the processor produced.
pub struct PreparedPrompt {
    pub inputs: VlInputs,
    pub image: ProcessedImage,
}

impl VlmPipeline {
    /// Loads `dir` (a Hugging Face Qwen3-VL checkpoint directory) on `device` in `kind`.
    pub fn load(dir: &Path, device: Device, kind: Kind) -> Result<Self> {
        if !dir.is_dir() {
            return Err(ModelError::Io {
                path: dir.to_owned(),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "checkpoint directory not found",
                ),
            });
        }
        let (vs, model) = Qwen3Vl::from_pretrained(dir, device, kind)?;
        let processor = ImageProcessor::from_file(dir.join("preprocessor_config.json"))?;
        let tokenizer = Tokenizer::from_file(&dir.join("tokenizer.json"))?;
        let image_pad = tokenizer.token_id(IMAGE_PAD)?;
        if image_pad != model.config.image_token_id {
            return Err(ModelError::Config {
                path: dir.join("config.json"),
                field: "image_token_id".into(),
                message: format!(
                    "{} but tokenizer.json maps {IMAGE_PAD} to {image_pad}",
                    model.config.image_token_id
                ),
            });
        }
        Ok(Self {
            vs,
            model,
            processor,
            tokenizer,
            device,
        })
    }

    /// The single-turn chat prompt of one image followed by `text`, tokenised with the image
    /// placeholder expanded to the image's merged tokens, and the preprocessed image.
    pub fn prepare(&self, image: &RgbImage, text: &str) -> Result<PreparedPrompt> {
        let processed = self.processor.preprocess(image)?;
        let ids = self.tokenizer.encode(&single_image_prompt(text))?;
        let n = self.processor.num_merged_tokens(processed.grid_thw);
        let ids = expand_image_pads(&ids, self.model.config.image_token_id, &[n])?;
        let input_ids = Tensor::f_from_slice(&ids)?
            .f_unsqueeze(0)?
            .f_to_device(self.device)?;
        let pixel_values = processed.pixel_values.f_to_device(self.device)?;
        Ok(PreparedPrompt {
            inputs: VlInputs {
                input_ids,
                attention_mask: None,
                pixel_values: Some(pixel_values),
                image_grid_thw: vec![processed.grid_thw],
            },
            image: processed,
        })
    }

    pub fn forward(&self, prompt: &PreparedPrompt) -> Result<VlOutput> {
        let _guard = tch::no_grad_guard();
        self.model.forward(&prompt.inputs)
    }
}

/// `cpu`, `cuda` or `cuda:N`; CUDA must be available in the linked libtorch.
pub fn parse_device(name: &str) -> Result<Device> {
    let device = match name {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        other => match other.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(i) => Device::Cuda(i),
            None => {
                return Err(ModelError::input(format!(
                    "unknown device `{name}` (cpu, cuda, cuda:N)"
                )))
            }
        },
    };
    if let Device::Cuda(i) = device {
        let count = tch::Cuda::device_count();
        if i as i64 >= count {
            return Err(ModelError::input(format!(
                "device `{name}` requested but libtorch sees {count} CUDA device(s)"
            )));
        }
    }
    Ok(device)
}

/// `f32`, `bf16` or `f16`.
pub fn parse_dtype(name: &str) -> Result<Kind> {
    match name {
        "f32" | "float32" => Ok(Kind::Float),
        "bf16" | "bfloat16" => Ok(Kind::BFloat16),
        "f16" | "float16" => Ok(Kind::Half),
        other => Err(ModelError::input(format!(
            "unknown dtype `{other}` (f32, bf16, f16)"
        ))),
    }
}
