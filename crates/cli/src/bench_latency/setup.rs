//! The policies and the observation `bench latency` times: random weights of a preset, or a
//! checkpoint's. Non-CoT and parallel CoT share every weight they have in common (the non-CoT
//! policy is the parallel one without its query tokens), so the rows differ only in the
//! architecture.

use super::args::Args;
use super::timing::Variant;
use anyhow::{anyhow, bail, Context, Result};
use models::bench::synthetic_prompt;
use models::presets;
use policy::action_head::DitConfig;
use policy::sequence::PromptTokens;
use policy::{CotMode, DualCotPolicy, ImageInput, Observation, PolicyConfig};
use runtime::layout::VLM_CONFIG;
use runtime::loaded::{ActInput, LoadedPolicy};
use tch::{Device, Kind, Tensor};

/// Tokens of the instruction in the random-weights observation.
const INSTRUCTION_TOKENS: i64 = 20;
/// The instruction given to a checkpoint (a LIBERO-spatial one).
const INSTRUCTION: &str =
    "pick up the black bowl between the plate and the ramekin and place it on the plate";
/// Side of the synthetic camera frames.
const FRAME: u32 = 224;

pub struct Setup {
    pub parallel: DualCotPolicy,
    pub non_cot: DualCotPolicy,
    pub obs: Vec<Observation>,
    /// `random` or the checkpoint directory.
    pub weights: String,
    /// The VLM's `config.json` text (what the reference builds its model from).
    pub vlm_json: String,
    /// The preset name, or the checkpoint VLM's shape.
    pub vlm_name: String,
    pub dit_name: String,
    /// Variables of the parallel policy the checkpoint did not have (random), when it has any.
    pub fresh_parallel: Vec<String>,
}

impl Setup {
    pub fn build(args: &Args, device: Device, kind: Kind) -> Result<Self> {
        let (parallel, obs, weights, vlm_json, vlm_name, dit_name, fresh) = match &args.checkpoint {
            None => {
                let preset = args.preset.as_deref().unwrap_or("tiny");
                let dit = args
                    .dit
                    .clone()
                    .unwrap_or_else(|| default_dit(preset).into());
                let (policy, obs) = random_policy(preset, &dit, args.images, device, kind)?;
                let json = presets::qwen3_vl_json(preset)?;
                (
                    policy,
                    obs,
                    "random".into(),
                    json,
                    preset.into(),
                    dit,
                    vec![],
                )
            }
            Some(dir) => {
                let dir = runtime::checkpoint::resolve(dir)?;
                let loaded = LoadedPolicy::load_as(&dir, device, kind)
                    .with_context(|| format!("loading the checkpoint {}", dir.display()))?;
                let obs = checkpoint_observation(&loaded, args.images)?;
                let json = std::fs::read_to_string(dir.join(VLM_CONFIG))
                    .with_context(|| format!("reading {}", dir.join(VLM_CONFIG).display()))?;
                let dit = dit_label(&loaded.policy.config.dit);
                let base = loaded.policy;
                // A non-CoT checkpoint has no queries: its parallel row gets random ones.
                let (policy, fresh) = if base.config.cot == CotMode::None {
                    derive(&base, CotMode::Both, kind)?
                } else {
                    (base, vec![])
                };
                let text = &policy.vlm.config.text_config;
                let name = format!(
                    "of the checkpoint ({} x {} layers)",
                    text.hidden_size, text.num_hidden_layers
                );
                (
                    policy,
                    obs,
                    dir.display().to_string(),
                    json,
                    name,
                    dit,
                    fresh,
                )
            }
        };
        let (non_cot, _) = derive(&parallel, CotMode::None, kind)?;
        Ok(Self {
            parallel,
            non_cot,
            obs,
            weights,
            vlm_json,
            vlm_name,
            dit_name,
            fresh_parallel: fresh,
        })
    }

    /// The three rows of Table 3, in the paper's order.
    pub fn variants(&self, cot_tokens: usize) -> Vec<Variant<'_>> {
        let (m, n) = self.parallel.config.query_counts();
        vec![
            Variant::new("non_cot", "non-CoT".into(), &self.non_cot, None),
            Variant::new(
                "ar_cot",
                format!("AR-CoT (L = {cot_tokens})"),
                &self.non_cot,
                Some(cot_tokens),
            ),
            Variant::new(
                "parallel_cot",
                format!("parallel CoT (M = {m}, N = {n})"),
                &self.parallel,
                None,
            ),
        ]
    }
}

fn default_dit(preset: &str) -> &'static str {
    match preset {
        "tiny" | "demo" => "tiny",
        _ => "dit-b",
    }
}

/// The preset name of a checkpoint's DiT, or its shape when it is none of them.
fn dit_label(cfg: &DitConfig) -> String {
    DitConfig::PRESETS
        .iter()
        .find(|p| DitConfig::preset(p).ok().as_ref() == Some(cfg))
        .map(|p| p.to_string())
        .unwrap_or_else(|| format!("{} x {}x{}", cfg.layers, cfg.heads, cfg.head_dim))
}

/// A parallel-CoT policy (both streams, the paper's LIBERO setting) with random weights, and
/// one observation of `images` 224x224-sized random images, a 20-token instruction and an 8-D
/// state.
fn random_policy(
    preset: &str,
    dit: &str,
    images: usize,
    device: Device,
    kind: Kind,
) -> Result<(DualCotPolicy, Vec<Observation>)> {
    let cfg = presets::qwen3_vl(preset)?;
    let probe = synthetic_prompt(&cfg, [1, 14, 14], 0, device)?;
    let ids: Vec<i64> = Vec::<i64>::try_from(probe.input_ids.f_flatten(0, -1)?)?;
    // the synthetic prompt's skeleton: <|im_start|> user \n ... <|im_end|> \n <|im_start|> assistant \n
    let tokens = PromptTokens {
        user_prefix: ids[..3].to_vec(),
        assistant_prefix: ids[ids.len() - 5..].to_vec(),
        vision_start: cfg.vision_start_token_id,
        vision_end: cfg.vision_end_token_id,
        image_pad: cfg.image_token_id,
        placeholder: ids[1],
    };
    let d = cfg.text_config.hidden_size;
    // the visual CoT head's teacher shape and the aux width only size parameters that
    // inference never runs
    let mut pc = PolicyConfig::libero(DitConfig::preset(dit)?, (256, 64), d);
    pc.cameras = images as i64;
    let policy = {
        let _rng = policy::rng::seed_global(0);
        DualCotPolicy::new_in(&cfg, tokens, pc, device, kind)?
    };
    let pixels = probe
        .pixel_values
        .ok_or_else(|| anyhow!("synthetic prompt without pixels"))?;
    let vocab = cfg.text_config.vocab_size;
    let obs = Observation {
        images: (0..images)
            .map(|_| ImageInput {
                pixel_values: pixels.shallow_clone(),
                grid: [1, 14, 14],
            })
            .collect(),
        instruction_ids: (0..INSTRUCTION_TOKENS).map(|i| (100 + i) % vocab).collect(),
        state: Some(Tensor::f_zeros([8], (Kind::Float, device))?),
    };
    Ok((policy, vec![obs]))
}

/// One observation through the checkpoint's own processor and tokenizer: `images` 224x224
/// frames with a fixed pattern, a LIBERO instruction, a zero state.
fn checkpoint_observation(loaded: &LoadedPolicy, images: usize) -> Result<Vec<Observation>> {
    let frames: Vec<image::RgbImage> = (0..images as u32)
        .map(|k| {
            image::RgbImage::from_fn(FRAME, FRAME, |x, y| {
                image::Rgb([(x * 7 + k * 50) as u8, (y * 5) as u8, ((x + y) * 3) as u8])
            })
        })
        .collect();
    let state = loaded
        .policy
        .config
        .state_dim
        .map(|d| vec![0.0f32; d as usize]);
    let obs = loaded.observation(&ActInput {
        images: &frames,
        instruction: INSTRUCTION,
        state: state.as_deref(),
    })?;
    Ok(vec![obs])
}

/// The same policy with another CoT mode: every variable both have is copied from `base`; the
/// names of those `base` lacks (left at their random init) are returned.
fn derive(base: &DualCotPolicy, cot: CotMode, kind: Kind) -> Result<(DualCotPolicy, Vec<String>)> {
    let mut config = base.config.clone();
    config.cot = cot;
    // without queries every variable comes from `base`: skip the random init
    let skip = (cot == CotMode::None).then(models::nn::skip_init);
    let policy = {
        // the queries' init continues libtorch's seeded stream, no other thread's draws between
        let _rng = policy::rng::lock_global();
        DualCotPolicy::new_in(
            &base.vlm.config,
            base.tokens.clone(),
            config,
            base.device(),
            kind,
        )?
    };
    drop(skip);
    let source = base.vs.variables();
    let mut fresh = Vec::new();
    let _guard = tch::no_grad_guard();
    for (name, mut var) in policy.vs.variables() {
        match source.get(&name) {
            Some(src) if src.size() == var.size() => {
                var.f_copy_(src)?;
            }
            Some(src) => bail!(
                "{name}: {:?} in the base policy, {:?} in its {cot:?} variant",
                src.size(),
                var.size()
            ),
            None => fresh.push(name),
        }
    }
    fresh.sort();
    Ok((policy, fresh))
}

/// Parameter count of the variables whose names start with `prefix`.
pub fn parameters(policy: &DualCotPolicy, prefix: &str) -> i64 {
    policy
        .vs
        .variables()
        .iter()
        .filter(|(name, _)| name.starts_with(prefix))
        .map(|(_, t)| t.numel() as i64)
        .sum()
}
