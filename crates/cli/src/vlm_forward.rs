//! `dualcot vlm-forward`: one image + prompt through a Qwen3-VL checkpoint, tensors to a file.

use anyhow::{Context, Result};
use models::checkpoint::save_safetensors;
use models::pipeline::{parse_device, parse_dtype, VlmPipeline};
use models::processor::load_image;
use std::path::PathBuf;
use std::time::Instant;
use tch::{Kind, Tensor};

#[derive(clap::Args)]
pub struct Args {
    /// Hugging Face Qwen3-VL checkpoint directory (config.json, safetensors, tokenizer.json,
    /// preprocessor_config.json).
    #[arg(long)]
    pub model: PathBuf,
    /// PNG or JPEG image.
    #[arg(long)]
    pub image: PathBuf,
    /// User text after the image.
    #[arg(long)]
    pub prompt: String,
    /// Output safetensors file: input_ids, pixel_values, image_grid_thw, last_hidden_state.
    #[arg(long)]
    pub out: PathBuf,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Parameter dtype: f32, bf16 or f16 (the saved hidden state is always f32).
    #[arg(long, default_value = "f32")]
    pub dtype: String,
}

pub fn run(args: &Args) -> Result<()> {
    let device = parse_device(&args.device)?;
    let kind = parse_dtype(&args.dtype)?;
    let start = Instant::now();
    let pipeline = VlmPipeline::load(&args.model, device, kind)
        .with_context(|| format!("loading checkpoint {}", args.model.display()))?;
    let loaded = start.elapsed();
    let image = load_image(&args.image)?;
    let prompt = pipeline.prepare(&image, &args.prompt)?;
    let start = Instant::now();
    let out = pipeline.forward(&prompt)?;
    let forward = start.elapsed();
    let hidden = out.last_hidden_state.to_kind(Kind::Float);
    let grid = Tensor::from_slice(&prompt.image.grid_thw).unsqueeze(0);
    save_safetensors(
        &args.out,
        &[
            ("input_ids", &prompt.inputs.input_ids),
            ("pixel_values", &prompt.image.pixel_values),
            ("image_grid_thw", &grid),
            ("last_hidden_state", &hidden),
        ],
        None,
    )?;
    let [t, h, w] = prompt.image.grid_thw;
    println!(
        "{}: image {}x{} -> resized {}x{} (grid {t}x{h}x{w}), {} tokens, hidden {:?}; load {:.0} ms, forward {:.1} ms",
        args.out.display(),
        image.height(),
        image.width(),
        prompt.image.resized.height(),
        prompt.image.resized.width(),
        prompt.inputs.input_ids.size()[1],
        hidden.size(),
        loaded.as_secs_f64() * 1e3,
        forward.as_secs_f64() * 1e3,
    );
    Ok(())
}
