//! `dualcot bench device-parity --device cuda`: the policy's training forward and backward on
//! a device against the same on the CPU — the tiny transformers-made checkpoints in fixtures/,
//! the same weights, batch and flow-matching draws, in f32 and in bf16 — so a GPU machine shows
//! in seconds that its kernels compute what the CPU (and so the parity goldens) compute.

use anyhow::{Context, Result};
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::action_head::DitConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::sequence::PromptTokens;
use policy::{CotMode, DualCotPolicy, ImageInput, Observation, PolicyConfig, Targets};
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

#[derive(clap::Args)]
pub struct DeviceParityArgs {
    /// The device compared with the CPU: cuda, cuda:N (cpu compares the CPU with itself).
    #[arg(long, default_value = "cuda")]
    device: String,
    /// Directory of the tiny checkpoints (`qwen3vl_tiny`, `qwen3_tiny`).
    #[arg(long, default_value = "fixtures")]
    fixtures: PathBuf,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

/// One dtype's comparison.
#[derive(Debug, serde::Serialize)]
struct Parity {
    dtype: &'static str,
    loss_cpu: f64,
    loss_device: f64,
    loss_rel_diff: f64,
    /// max over parameters of max|g_dev − g_cpu| / max|g_cpu|
    grad_max_rel_diff: f64,
    worst_parameter: String,
    parameters_compared: usize,
}

fn policy(fixtures: &Path, device: Device, kind: Kind) -> Result<(DualCotPolicy, AuxDecoder)> {
    let dir = fixtures.join("qwen3vl_tiny");
    let vlm = Qwen3VlConfig::from_file(&dir.join("config.json"))?;
    let tok = Tokenizer::from_file(&dir.join("tokenizer.json"))?;
    let mut pc = PolicyConfig::libero(DitConfig::preset("tiny")?, (16, 16), 64);
    pc.cot = CotMode::Both;
    pc.visual_cot_heads = 2;
    pc.horizon = 4;
    pc.cameras = 1;
    let mut p = {
        let _rng = policy::rng::seed_global(0);
        DualCotPolicy::new(&vlm, PromptTokens::from_tokenizer(&tok)?, pc, device)?
    };
    p.load_vlm(&dir)?;
    p.vs.set_kind(kind);
    let aux = AuxDecoder::from_pretrained(&fixtures.join("qwen3_tiny"), device, kind)?;
    Ok((p, aux))
}

/// Two observations of synthetic frames and their targets (on the CPU; the policy moves them).
fn batch(fixtures: &Path) -> Result<(Vec<Observation>, Targets)> {
    let dir = fixtures.join("qwen3vl_tiny");
    let tok = Tokenizer::from_file(&dir.join("tokenizer.json"))?;
    let processor = ImageProcessor::from_file(dir.join("preprocessor_config.json"))?;
    let mut obs = Vec::new();
    for i in 0..2u8 {
        let img = image::RgbImage::from_fn(64, 64, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 3) as u8, 60 * i])
        });
        let p = processor.preprocess(&img)?;
        obs.push(Observation {
            images: vec![ImageInput {
                pixel_values: p.pixel_values,
                grid: p.grid_thw,
            }],
            instruction_ids: tok.encode(["pick up the block", "open the drawer"][i as usize])?,
            state: Some(Tensor::from_slice(&[0.1f32 * f32::from(i); 8])),
        });
    }
    let cot = tok.encode("<think>grasp it</think>")?;
    let t = cot.len() as i64;
    let cpu = (Kind::Float, Device::Cpu);
    let targets = Targets {
        actions: (Tensor::f_arange(2 * 4 * 7, cpu)?.f_view([2, 4, 7])? / 56.0),
        action_mask: Tensor::f_ones([2, 4], (Kind::Int64, Device::Cpu))?,
        cot_ids: Tensor::f_from_slice(&[cot.clone(), cot].concat())?.f_view([2, t])?,
        cot_mask: Tensor::f_ones([2, t], (Kind::Int64, Device::Cpu))?,
        teacher_features: Some(
            Tensor::f_arange(2 * 16 * 16, cpu)?
                .f_view([2, 16, 16])?
                .f_sin()?,
        ),
    };
    Ok((obs, targets))
}

/// Loss and every parameter's gradient (moved to the CPU, f32).
fn loss_and_grads(
    p: &DualCotPolicy,
    aux: &AuxDecoder,
    obs: &[Observation],
    targets: &Targets,
    draws: &policy::flow_matching::FlowDraws,
) -> Result<(f64, Vec<(String, Tensor)>)> {
    let l = p.loss_drawn(obs, targets, Some(aux), draws)?;
    l.total.f_backward()?;
    let mut grads: Vec<(String, Tensor)> =
        p.vs.variables()
            .into_iter()
            .filter_map(|(n, t)| {
                let g = t.grad();
                g.defined()
                    .then(|| (n, g.to_device(Device::Cpu).to_kind(Kind::Float)))
            })
            .collect();
    grads.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((l.total.f_double_value(&[])?, grads))
}

fn compare(fixtures: &Path, device: Device, kind: Kind) -> Result<Parity> {
    let (obs, targets) = batch(fixtures)?;
    let (cpu, cpu_aux) = policy(fixtures, Device::Cpu, kind)?;
    let (mut dev, dev_aux) = policy(fixtures, device, kind)?;
    dev.vs
        .copy(&cpu.vs)
        .context("copying the weights to the device")?;
    let draws = cpu.flow_draws(&targets, &mut policy::Rng::new(1))?;
    let (loss_cpu, g_cpu) = loss_and_grads(&cpu, &cpu_aux, &obs, &targets, &draws)?;
    let (loss_dev, g_dev) =
        loss_and_grads(&dev, &dev_aux, &obs, &targets, &draws.to_device(device)?)?;
    let (mut worst, mut worst_name) = (0.0f64, String::new());
    for ((name, a), (_, b)) in g_cpu.iter().zip(&g_dev) {
        let scale = a.f_abs()?.f_max()?.f_double_value(&[])?;
        if scale == 0.0 {
            continue;
        }
        let d = (b - a).f_abs()?.f_max()?.f_double_value(&[])? / scale;
        if d > worst || worst_name.is_empty() {
            (worst, worst_name) = (d, name.clone());
        }
    }
    Ok(Parity {
        dtype: if kind == Kind::Float { "f32" } else { "bf16" },
        loss_cpu,
        loss_device: loss_dev,
        loss_rel_diff: (loss_dev - loss_cpu).abs() / loss_cpu.abs().max(1e-30),
        grad_max_rel_diff: worst,
        worst_parameter: worst_name,
        parameters_compared: g_cpu.len(),
    })
}

pub fn run(args: &DeviceParityArgs) -> Result<()> {
    let device = models::pipeline::parse_device(&args.device)?;
    let mut rows = Vec::new();
    for kind in [Kind::Float, Kind::BFloat16] {
        let r = compare(&args.fixtures, device, kind)?;
        println!(
            "{device:?} vs CPU, {}: loss {:.6} / {:.6} (rel. diff {:.2e}); gradients of {} parameters: max rel. diff {:.2e} ({})",
            r.dtype,
            r.loss_device,
            r.loss_cpu,
            r.loss_rel_diff,
            r.parameters_compared,
            r.grad_max_rel_diff,
            r.worst_parameter
        );
        rows.push(r);
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({ "device": format!("{device:?}"), "parity": rows })
        );
    }
    Ok(())
}
