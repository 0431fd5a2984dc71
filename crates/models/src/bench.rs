//! Inputs and timing for forward-pass benchmarks (`dualcot bench vlm`): the same prompt layout
//! as `python/goldens/bench_transformers.py`, so both sides time the same shapes.

use crate::qwen3_vl::{Qwen3VlConfig, VlInputs};
use crate::Result;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// `<|im_start|>user\n<|vision_start|>` + image tokens + `<|vision_end|>` + `text_tokens`
/// random ids + `<|im_end|>\n<|im_start|>assistant\n`, with random pixels for one image of
/// `grid` patches. The skeleton ids are the real Qwen3 ones when the vocabulary is Qwen's, else
/// the tiny tokenizer's.
pub fn synthetic_prompt(
    cfg: &Qwen3VlConfig,
    grid: [i64; 3],
    text_tokens: i64,
    device: Device,
) -> Result<VlInputs> {
    let real_vocab = cfg.text_config.vocab_size > 150_000;
    let (im_start, im_end, user, assistant, newline, regular) = if real_vocab {
        (151644, 151645, 872, 77091, 198, 151643)
    } else {
        (501, 502, 291, 347, 198, 500.min(cfg.text_config.vocab_size))
    };
    let merge = cfg.vision_config.spatial_merge_size;
    let image_tokens = grid[0] * grid[1] * grid[2] / (merge * merge);
    let text = Tensor::f_randint(regular, [text_tokens], (Kind::Int64, Device::Cpu))?;
    let text: Vec<i64> = Vec::<i64>::try_from(&text).unwrap_or_default();
    let mut ids = vec![im_start, user, newline, cfg.vision_start_token_id];
    ids.extend(std::iter::repeat_n(
        cfg.image_token_id,
        image_tokens as usize,
    ));
    ids.push(cfg.vision_end_token_id);
    ids.extend(text);
    ids.extend([im_end, newline, im_start, assistant, newline]);
    let patches = grid[0] * grid[1] * grid[2];
    Ok(VlInputs {
        input_ids: Tensor::f_from_slice(&ids)?
            .f_unsqueeze(0)?
            .f_to_device(device)?,
        attention_mask: None,
        pixel_values: Some(Tensor::f_randn(
            [patches, cfg.vision_config.patch_dim()],
            (Kind::Float, device),
        )?),
        image_grid_thw: vec![grid],
    })
}

/// Median and spread of repeated timings, in milliseconds: the 0.5, 0.1 and 0.9 quantiles of
/// [`numeric::quantile`] (linear interpolation between the closest ranks, as numpy's default).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Timings {
    pub median_ms: f64,
    pub p10_ms: f64,
    pub p90_ms: f64,
    pub runs: usize,
}

impl Timings {
    pub fn from_samples(mut ms: Vec<f64>) -> Self {
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| numeric::quantile::quantile_sorted(&ms, q);
        Self {
            median_ms: at(0.5),
            p10_ms: at(0.1),
            p90_ms: at(0.9),
            runs: ms.len(),
        }
    }
}

/// Runs `f` `warmup` times, then `runs` times timed; on CUDA each run ends with a device
/// synchronisation so the time covers the kernels, not just their launch.
pub fn time_runs<E>(
    device: Device,
    warmup: usize,
    runs: usize,
    mut f: impl FnMut() -> std::result::Result<(), E>,
) -> std::result::Result<Timings, E> {
    let sync = || {
        if let Device::Cuda(i) = device {
            tch::Cuda::synchronize(i as i64);
        }
    };
    for _ in 0..warmup {
        f()?;
    }
    sync();
    let mut samples = Vec::with_capacity(runs);
    for _ in 0..runs {
        let start = Instant::now();
        f()?;
        sync();
        samples.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Timings::from_samples(samples))
}

#[cfg(test)]
mod tests {
    use super::Timings;

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let t = Timings::from_samples(vec![5.0, 1.0, 3.0, 2.0, 4.0]);
        assert_eq!(t.median_ms, 3.0);
        assert!((t.p10_ms - 1.4).abs() < 1e-12);
        assert!((t.p90_ms - 4.6).abs() < 1e-12);
        assert_eq!(t.runs, 5);
    }
}
