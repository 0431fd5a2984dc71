//! The whole DualCoT policy on the tiny transformers-made checkpoints: which parameters train,
//! the sequence layout and what each query can see, overfitting one batch, determinism, and the
//! inference paths (parallel CoT, CoT decoding, AR-CoT).

use models::nn::causal_padding_mask;
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::action_head::DitConfig;
use policy::linguistic_cot::{AuxDecoder, LinguisticCotHead};
use policy::sequence::PromptTokens;
use policy::visual_cot::{PooledProjectionTeacher, Teacher};
use policy::{CotMode, DualCotPolicy, ImageInput, Observation, PolicyConfig, Rng, Targets};
use std::path::PathBuf;
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

/// libtorch's RNG is process-wide: tests that seed it must not interleave their draws.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    RNG.lock().unwrap_or_else(|e| e.into_inner())
}

const HORIZON: i64 = 8;
const ACTION_DIM: i64 = 7;
const STATE_DIM: i64 = 8;

fn teacher() -> PooledProjectionTeacher {
    PooledProjectionTeacher::new(4, 3, 16, 7).unwrap()
}

fn config(cot: CotMode) -> PolicyConfig {
    let t = teacher().dims();
    let mut cfg = PolicyConfig::libero(DitConfig::preset("tiny").unwrap(), t, 64);
    cfg.cot = cot;
    cfg.visual_cot_heads = 2;
    cfg.horizon = HORIZON;
    cfg.state_dim = Some(STATE_DIM);
    cfg.cameras = 1;
    cfg
}

fn build(cot: CotMode, seed: i64) -> DualCotPolicy {
    let dir = fixtures().join("qwen3vl_tiny");
    let vlm_cfg = Qwen3VlConfig::from_file(&dir.join("config.json")).unwrap();
    let tokens =
        PromptTokens::from_tokenizer(&Tokenizer::from_file(&dir.join("tokenizer.json")).unwrap())
            .unwrap();
    tch::manual_seed(seed);
    let policy = DualCotPolicy::new(&vlm_cfg, tokens, config(cot), Device::Cpu).unwrap();
    policy.load_vlm(&dir).unwrap();
    policy
}

fn aux() -> AuxDecoder {
    AuxDecoder::from_pretrained(&fixtures().join("qwen3_tiny"), Device::Cpu, Kind::Float).unwrap()
}

fn tokenizer() -> Tokenizer {
    Tokenizer::from_file(&fixtures().join("qwen3vl_tiny/tokenizer.json")).unwrap()
}

/// A 64×64 synthetic scene (its pixels from `seed`), as the policy's image input and as the
/// teacher's `[3, H, W]` input.
fn scene(seed: u64) -> (ImageInput, Tensor) {
    let mut img = image::RgbImage::new(64, 64);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let v = |k: u64| ((x as u64 * 7 + y as u64 * 13 + seed * 31 + k * 101) % 255) as u8;
        *p = image::Rgb([v(0), v(1), v(2)]);
    }
    let processor =
        ImageProcessor::from_file(fixtures().join("qwen3vl_tiny/preprocessor_config.json"))
            .unwrap();
    let processed = processor.preprocess(&img).unwrap();
    let raw = Tensor::from_slice(img.as_raw())
        .view([64, 64, 3])
        .permute([2, 0, 1])
        .to_kind(Kind::Float)
        / 255.0;
    (
        ImageInput {
            pixel_values: processed.pixel_values,
            grid: processed.grid_thw,
        },
        raw,
    )
}

struct Batch {
    obs: Vec<Observation>,
    targets: Targets,
}

fn batch(instructions: &[&str], cots: &[&str]) -> Batch {
    let tok = tokenizer();
    let t = teacher();
    let mut obs = Vec::new();
    let mut features = Vec::new();
    for (i, text) in instructions.iter().enumerate() {
        let (image, raw) = scene(i as u64);
        features.push(t.features(&raw).unwrap());
        obs.push(Observation {
            images: vec![image],
            instruction_ids: tok.encode(text).unwrap(),
            state: Some(Tensor::randn([STATE_DIM], (Kind::Float, Device::Cpu))),
        });
    }
    // CoT ids, right-padded, with the end-of-turn token so decoding can stop
    let cot: Vec<Vec<i64>> = cots
        .iter()
        .map(|c| {
            let mut ids = tok.encode(c).unwrap();
            ids.push(502);
            ids
        })
        .collect();
    let t_max = cot.iter().map(Vec::len).max().unwrap();
    let mut ids = vec![0i64; cot.len() * t_max];
    let mut mask = vec![0i64; cot.len() * t_max];
    for (r, row) in cot.iter().enumerate() {
        ids[r * t_max..r * t_max + row.len()].copy_from_slice(row);
        mask[r * t_max..r * t_max + row.len()]
            .iter_mut()
            .for_each(|m| *m = 1);
    }
    let b = instructions.len() as i64;
    let action_mask = Tensor::ones([b, HORIZON], (Kind::Int64, Device::Cpu));
    // the second sample's chunk runs past its episode end
    if b > 1 {
        let _ = action_mask.get(1).narrow(0, HORIZON - 2, 2).fill_(0);
    }
    Batch {
        obs,
        targets: Targets {
            actions: Tensor::rand([b, HORIZON, ACTION_DIM], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
            action_mask,
            cot_ids: Tensor::from_slice(&ids).view([b, t_max as i64]),
            cot_mask: Tensor::from_slice(&mask).view([b, t_max as i64]),
            teacher_features: Some(Tensor::stack(&features, 0)),
        },
    }
}

fn two_samples() -> Batch {
    batch(
        &["pick up the red block", "put the bowl on the plate and then open the drawer"],
        &["<think>the gripper is open; the red block is left of the bowl; move to the block</think>", "<think>the bowl is in front; grasp it</think>"],
    )
}

fn grad_norm(t: &Tensor) -> f64 {
    let g = t.grad();
    if g.defined() {
        g.norm().double_value(&[])
    } else {
        0.0
    }
}

#[test]
fn gradients_reach_exactly_the_trainable_parts() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let b = two_samples();
    let policy = build(CotMode::Both, 1);
    let aux = aux();
    let losses = policy
        .loss(&b.obs, &b.targets, Some(&aux), &mut Rng::new(0))
        .unwrap();
    losses.total.backward();
    let vars = policy.vs.variables();
    let norm = |prefix: &str| -> f64 {
        vars.iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, t)| grad_norm(t).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    for name in [
        "cot.q_vis",
        "cot.q_lin",
        "cot.linguistic.p_lin.weight",
        "cot.visual.q_spatial",
    ] {
        assert!(norm(name) > 0.0, "{name} has no gradient");
    }
    for part in ["k_proj", "v_proj", "o_proj"] {
        assert!(
            norm(&format!("cot.visual.{part}.")) > 0.0,
            "visual CoT {part}"
        );
    }
    for layer in 0..3 {
        let p = format!("vlm.model.language_model.layers.{layer}.");
        assert!(norm(&p) > 0.0, "{p} has no gradient");
    }
    assert!(
        norm("vlm.model.visual.blocks.") > 0.0,
        "vision tower has no gradient"
    );
    for block in 0..policy.config.dit.layers {
        let p = format!("action_head.model.transformer_blocks.{block}.");
        assert!(
            vars.keys().any(|n| n.starts_with(&p)),
            "no parameters for DiT block {block}"
        );
        assert!(norm(&p) > 0.0, "DiT block {block} has no gradient");
    }
    for part in [
        "action_encoder.",
        "action_decoder.",
        "state_encoder.",
        "future_tokens",
        "position_embedding",
    ] {
        assert!(
            norm(&format!("action_head.{part}")) > 0.0,
            "action head {part} has no gradient"
        );
    }
    for (name, t) in aux.vs.variables() {
        assert!(
            !t.grad().defined() || t.grad().abs().max().double_value(&[]) == 0.0,
            "aux LM {name} got a gradient"
        );
        assert!(!t.requires_grad(), "aux LM {name} is trainable");
    }
    println!(
        "losses: total {:.4}, action {:.4}, visual {:?}, linguistic {:?}",
        losses.total.double_value(&[]),
        losses.action,
        losses.visual,
        losses.linguistic
    );
}

#[test]
fn no_cot_has_no_query_parameters_and_frozen_tower_gets_no_gradient() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let b = two_samples();
    let policy = build(CotMode::None, 1);
    assert!(
        policy.vs.variables().keys().all(|n| !n.starts_with("cot.")),
        "cot = none must not create query parameters"
    );
    let enc = policy.encode(&b.obs).unwrap();
    assert!(enc.h_vis.is_none() && enc.h_lin.is_none());
    assert!(enc
        .sequence
        .layouts
        .iter()
        .all(|l| l.q_vis.is_empty() && l.q_lin.is_empty()));
    let losses = policy
        .loss(&b.obs, &b.targets, None, &mut Rng::new(0))
        .unwrap();
    assert!(losses.visual.is_none() && losses.linguistic.is_none());

    let dir = fixtures().join("qwen3vl_tiny");
    let vlm_cfg = Qwen3VlConfig::from_file(&dir.join("config.json")).unwrap();
    let tokens = PromptTokens::from_tokenizer(&tokenizer()).unwrap();
    let mut cfg = config(CotMode::Both);
    cfg.freeze_vision_tower = true;
    let frozen = DualCotPolicy::new(&vlm_cfg, tokens, cfg, Device::Cpu).unwrap();
    let aux = aux();
    frozen
        .loss(&b.obs, &b.targets, Some(&aux), &mut Rng::new(0))
        .unwrap()
        .total
        .backward();
    for (name, t) in frozen.vs.variables() {
        if name.starts_with("vlm.model.visual.") {
            assert_eq!(grad_norm(&t), 0.0, "frozen {name} got a gradient");
        }
    }
    assert!(
        grad_norm(&frozen.vs.variables()["vlm.model.language_model.layers.0.mlp.up_proj.weight"])
            > 0.0
    );
}

#[test]
fn sequence_layout_and_what_each_query_sees() {
    let _rng = rng_lock();
    let b = two_samples();
    let policy = build(CotMode::Both, 1);
    let enc = policy.encode(&b.obs).unwrap();
    let seq = &enc.sequence;
    let (l0, l1) = (&seq.layouts[0], &seq.layouts[1]);
    for l in [l0, l1] {
        // [V_obs, Q_vis, L_instr, Q_lin] in this order, with the sizes configured
        assert!(l.images.end <= l.q_vis.start && l.q_vis.end <= l.instruction.start);
        assert!(l.instruction.end < l.q_lin.start);
        assert_eq!((l.q_vis.len(), l.q_lin.len()), (16, 4));
        assert_eq!(
            l.images.len(),
            1 + 4 + 1,
            "vision_start + 4 merged tokens + vision_end"
        );
    }
    assert_ne!(
        l0.instruction.len(),
        l1.instruction.len(),
        "instructions differ in length"
    );
    assert_eq!(
        l0.q_vis, l1.q_vis,
        "Q_vis sits right after the images in both rows"
    );
    assert_ne!(
        l0.q_lin, l1.q_lin,
        "Q_lin follows each row's own instruction"
    );
    let lin_index: Vec<i64> = seq.q_lin_index.get(1).try_into().unwrap();
    assert_eq!(
        lin_index,
        l1.q_lin.clone().map(|j| j as i64).collect::<Vec<_>>()
    );
    println!(
        "row 0: images {:?}, Q_vis {:?}, instruction {:?}, Q_lin {:?}",
        l0.images, l0.q_vis, l0.instruction, l0.q_lin
    );
    println!(
        "row 1: images {:?}, Q_vis {:?}, instruction {:?}, Q_lin {:?}",
        l1.images, l1.q_vis, l1.instruction, l1.q_lin
    );

    // the mask the VLM uses: causal + padding
    let (bsz, len) = (seq.input_ids.size()[0], seq.input_ids.size()[1]);
    let mask = causal_padding_mask(bsz, len, 0, Some(&seq.attention_mask), Device::Cpu).unwrap();
    let sees = |row: usize, q: usize, k: usize| {
        mask.int64_value(&[row as i64, 0, q as i64, k as i64]) != 0
    };
    for (row, l) in [(0, l0), (1, l1)] {
        for q in l.q_lin.clone() {
            assert!(
                l.instruction.clone().all(|k| sees(row, q, k)),
                "Q_lin must see the instruction"
            );
            assert!(
                l.images.clone().all(|k| sees(row, q, k)),
                "Q_lin must see the image"
            );
        }
        for q in l.q_vis.clone() {
            assert!(
                l.images.clone().all(|k| sees(row, q, k)),
                "Q_vis must see the image"
            );
            assert!(
                l.instruction.clone().all(|k| !sees(row, q, k)),
                "Q_vis must not see the instruction"
            );
        }
    }
    // row 0 is shorter: its padding is masked out for every real query
    let pad = l0.ids.len();
    assert!((pad as i64) < len);
    assert!(!sees(0, l0.q_lin.end - 1, pad));
}

#[test]
fn tiny_policy_overfits_one_batch() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let b = two_samples();
    let dir = fixtures().join("qwen3vl_tiny");
    let vlm_cfg = Qwen3VlConfig::from_file(&dir.join("config.json")).unwrap();
    let tokens = PromptTokens::from_tokenizer(&tokenizer()).unwrap();
    let mut cfg = config(CotMode::Both);
    // several noise/time draws per batch (starVLA's "repeated diffusion steps") steady the
    // flow-matching estimate
    cfg.repeated_diffusion_steps = 8;
    // no DiT dropout: overfitting one batch measures capacity, not regularisation
    cfg.dit.dropout = 0.0;
    tch::manual_seed(3);
    let policy = DualCotPolicy::new(&vlm_cfg, tokens, cfg, Device::Cpu).unwrap();
    policy.load_vlm(&dir).unwrap();
    let aux = aux();
    // per-group learning rates, as training uses them: the pretrained VLM moves slowly
    let mut opt = tch::nn::AdamW::default().build(&policy.vs, 2e-3).unwrap();
    opt.set_lr_group(policy::policy::GROUP_VLM, 2e-4);
    let steps = 300;
    let start = std::time::Instant::now();
    let mut history = Vec::with_capacity(steps);
    let mut rng = Rng::new(3);
    for _ in 0..steps {
        let l = policy
            .loss(&b.obs, &b.targets, Some(&aux), &mut rng)
            .unwrap();
        history.push([
            l.total.double_value(&[]),
            l.action,
            l.visual.unwrap(),
            l.linguistic.unwrap(),
        ]);
        opt.backward_step(&l.total);
    }
    // first step vs the mean of the last 20 (the flow-matching term is a noisy estimate)
    let f = history[0];
    let mut l = [0.0; 4];
    for h in &history[steps - 20..] {
        for (acc, v) in l.iter_mut().zip(h) {
            *acc += v / 20.0;
        }
    }
    println!(
        "{steps} steps in {:.1} s: total {:.4} -> {:.4} ({:.1}% lower), action {:.4} -> {:.4}, visual {:.4} -> {:.5}, linguistic {:.4} -> {:.4}",
        start.elapsed().as_secs_f64(),
        f[0],
        l[0],
        100.0 * (1.0 - l[0] / f[0]),
        f[1],
        l[1],
        f[2],
        l[2],
        f[3],
        l[3]
    );
    assert!(
        l[0] <= 0.1 * f[0],
        "joint loss fell only from {} to {}",
        f[0],
        l[0]
    );
    assert!(
        l[1] < f[1] && l[2] < f[2] && l[3] < f[3],
        "every term must fall: {f:?} -> {l:?}"
    );

    let predicted = policy.predict(&b.obs, &mut Rng::new(11)).unwrap();
    let mask = b.targets.action_mask.to_kind(Kind::Float).unsqueeze(-1);
    let err = ((&predicted - &b.targets.actions).abs() * &mask)
        .max()
        .double_value(&[]);
    let mean = ((&predicted - &b.targets.actions).abs() * &mask)
        .sum(Kind::Float)
        .double_value(&[])
        / (mask.sum(Kind::Float).double_value(&[]) * ACTION_DIM as f64);
    println!("predicted chunk after 4 Euler steps: max |err| {err:.4}, mean |err| {mean:.4} (targets in [-1, 1])");
    assert!(mean < 0.1, "mean abs error {mean}");
    assert!(err < 0.5, "max abs error {err}");
}

#[test]
fn same_seed_gives_same_weights_and_losses() {
    let _rng = rng_lock();
    let b = two_samples();
    let aux = aux();
    let run = || {
        let policy = build(CotMode::Both, 5);
        let mut opt = tch::nn::AdamW::default().build(&policy.vs, 1e-3).unwrap();
        let mut rng = Rng::new(9);
        let losses: Vec<f64> = (0..3)
            .map(|_| {
                let l = policy
                    .loss(&b.obs, &b.targets, Some(&aux), &mut rng)
                    .unwrap();
                opt.backward_step(&l.total);
                l.total.double_value(&[])
            })
            .collect();
        (policy, losses)
    };
    let (p1, l1) = run();
    let (p2, l2) = run();
    assert_eq!(l1, l2, "loss sequences differ");
    let (v1, v2) = (p1.vs.variables(), p2.vs.variables());
    assert_eq!(v1.len(), v2.len());
    for (name, t) in &v1 {
        assert!(t.equal(&v2[name]), "{name} differs");
    }
}

#[test]
fn inference_paths_run() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let b = two_samples();
    let policy = build(CotMode::Both, 1);
    let rng = &mut Rng::new(0);
    let actions = policy.predict(&b.obs, rng).unwrap();
    assert_eq!(actions.size(), [2, HORIZON, ACTION_DIM]);
    let aux = aux();
    let ids = policy
        .decode_linguistic_cot(&b.obs[0], &aux, 12, Some(502))
        .unwrap();
    assert!(!ids.is_empty() && ids.len() <= 12);
    let (ar_actions, generated) = policy.predict_ar_cot(&b.obs[0], 6, rng).unwrap();
    assert_eq!(ar_actions.size(), [1, HORIZON, ACTION_DIM]);
    assert_eq!(generated.len(), 6);
    // bad input is an error, not a panic
    let mut obs = two_samples().obs;
    obs[0].state = None;
    assert!(policy.predict(&obs, rng).is_err());
    // a second camera for a policy trained on one is refused, not encoded
    let mut obs = two_samples().obs;
    obs[1].images.push(scene(9).0);
    let err = policy.predict(&obs, rng).unwrap_err().to_string();
    assert!(
        err.contains("observation 1 has 2 image(s); the policy was trained on 1 camera(s)"),
        "{err}"
    );
    let err = policy
        .predict_ar_cot(&obs[1], 2, rng)
        .unwrap_err()
        .to_string();
    assert!(err.contains("trained on 1 camera(s)"), "{err}");
    // initial noise of another shape is refused
    let enc = tch::no_grad(|| policy.encode(&b.obs).unwrap());
    let wrong = Tensor::zeros([2, HORIZON + 1, ACTION_DIM], (Kind::Float, Device::Cpu));
    let err = policy
        .act(&enc.h_vlm, Some(&enc.mask), &b.obs, &wrong)
        .unwrap_err()
        .to_string();
    assert!(err.contains("initial noise has shape"), "{err}");
}

/// The two inference stages `bench latency` times on their own compose to exactly what
/// `predict` and `predict_ar_cot` return (same noise from the same seed).
#[test]
fn inference_stages_compose_to_predict() {
    let _rng = rng_lock();
    let b = two_samples();
    for cot in [CotMode::None, CotMode::Both] {
        let policy = build(cot, 2);
        let whole = policy.predict(&b.obs, &mut Rng::new(11)).unwrap();
        let noise = policy.noise(&mut Rng::new(11), 2).unwrap();
        let enc = tch::no_grad(|| policy.encode(&b.obs).unwrap());
        let staged = policy
            .act(&enc.h_vlm, Some(&enc.mask), &b.obs, &noise)
            .unwrap();
        assert!(whole.equal(&staged), "{cot:?}: staged chunk differs");
        // another seed gives other noise, so the equality above is not vacuous
        let other = policy.predict(&b.obs, &mut Rng::new(12)).unwrap();
        assert!(!whole.equal(&other), "{cot:?}: the chunk ignores the noise");
    }
    let policy = build(CotMode::None, 2);
    let (whole, ids) = policy
        .predict_ar_cot(&b.obs[1], 5, &mut Rng::new(13))
        .unwrap();
    let (hidden, staged_ids) = policy.generate_cot(&b.obs[1], 5).unwrap();
    let prompt = b.obs[1].instruction_ids.len() as i64;
    assert!(
        hidden.size()[1] > prompt + 5,
        "prompt + generated hidden states"
    );
    let noise = policy.noise(&mut Rng::new(13), 1).unwrap();
    let staged = policy
        .act(&hidden, None, std::slice::from_ref(&b.obs[1]), &noise)
        .unwrap();
    assert_eq!(ids, staged_ids);
    assert!(whole.equal(&staged), "AR-CoT: staged chunk differs");
}

/// Batched inference (what `sim eval --batch` and a serving batch do) reads each sample as if it
/// were alone: the shorter instruction's row is right-padded, and neither the padding nor the
/// other sample may reach its hidden states, its queries or its action chunk.
#[test]
fn a_sample_in_a_batch_is_read_as_if_alone() {
    let _rng = rng_lock();
    let b = two_samples();
    let short = &b.obs[..1];
    assert!(b.obs[0].instruction_ids.len() < b.obs[1].instruction_ids.len());
    let policy = build(CotMode::Both, 3);
    let (pair, alone) = tch::no_grad(|| {
        (
            policy.encode(&b.obs).unwrap(),
            policy.encode(short).unwrap(),
        )
    });
    let len = alone.h_vlm.size()[1];
    assert!(
        pair.h_vlm.size()[1] > len,
        "the pair's rows are padded to the longer one"
    );
    let diff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]);
    let h = pair.h_vlm.get(0).narrow(0, 0, len);
    assert!(
        diff(&h, &alone.h_vlm.get(0)) < 1e-4,
        "H_vlm of the short sample moved"
    );
    for (name, p, a) in [
        ("H_vis", &pair.h_vis, &alone.h_vis),
        ("H_lin", &pair.h_lin, &alone.h_lin),
    ] {
        let (p, a) = (p.as_ref().unwrap(), a.as_ref().unwrap());
        assert!(
            diff(&p.get(0), &a.get(0)) < 1e-4,
            "{name} of the short sample moved"
        );
    }
    // the action head with the same noise: the pair's context vs the sample's own
    let noise = Tensor::randn([1, HORIZON, ACTION_DIM], (Kind::Float, Device::Cpu));
    let t = Tensor::full([1], 0.3, (Kind::Float, Device::Cpu));
    let state = b.obs[0].state.as_ref().unwrap().unsqueeze(0);
    let velocity = |enc: &policy::policy::Encoded, masked: bool| {
        let h = enc.h_vlm.narrow(0, 0, 1);
        let m = enc.mask.narrow(0, 0, 1);
        tch::no_grad(|| {
            policy
                .action_head()
                .velocity_uncached(&h, masked.then_some(&m), &noise, &t, Some(&state))
                .unwrap()
        })
    };
    let err = diff(&velocity(&pair, true), &velocity(&alone, true));
    assert!(err < 1e-4, "the short sample's velocity moved by {err}");
    // not vacuous: the pad rows hold hidden states that would move it without the mask
    let unmasked = diff(&velocity(&pair, false), &velocity(&alone, true));
    assert!(
        unmasked > 1e-3,
        "unmasked padding moved the velocity by only {unmasked}"
    );
}

#[test]
fn depth_patch_teacher_tiles_the_depth_map() {
    use policy::visual_cot::DepthPatchTeacher;
    let t = DepthPatchTeacher::new(4, 6, 2).unwrap();
    assert_eq!(t.dims(), (6, 4));
    let depth = Tensor::arange(24, (Kind::Float, Device::Cpu)).view([1, 4, 6]);
    let f = t.features(&depth).unwrap();
    assert_eq!(f.size(), [6, 4]);
    // tile 0 is rows 0-1, cols 0-1; tile 1 is rows 0-1, cols 2-3
    let row = |i: i64| Vec::<f32>::try_from(f.get(i)).unwrap();
    assert_eq!(row(0), [0.0, 1.0, 6.0, 7.0]);
    assert_eq!(row(1), [2.0, 3.0, 8.0, 9.0]);
    assert_eq!(row(3), [12.0, 13.0, 18.0, 19.0]);
    assert!(DepthPatchTeacher::new(4, 6, 4).is_err());
    assert!(t
        .features(&Tensor::zeros([1, 5, 6], (Kind::Float, Device::Cpu)))
        .is_err());
}

#[test]
fn teacher_forced_cot_agrees_with_the_loss_and_with_greedy_decoding() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let b = batch(
        &["pick up the red block"],
        &["<think>the gripper is open; move to the block</think>"],
    );
    let policy = build(CotMode::Both, 3);
    let aux = aux();
    let ids: Vec<i64> = Vec::try_from(b.targets.cot_ids.get(0)).unwrap();
    let (argmax, ce) = policy.teacher_forced_cot(&b.obs[0], &aux, &ids).unwrap();
    assert_eq!(argmax.len(), ids.len());
    // one sample with a full mask: the mean CE is that sample's L_lin
    let l_lin = policy
        .loss(&b.obs, &b.targets, Some(&aux), &mut Rng::new(0))
        .unwrap()
        .linguistic
        .unwrap();
    assert!(
        (ce - l_lin).abs() < 1e-5,
        "teacher-forced CE {ce} vs L_lin {l_lin}"
    );
    // greedy decoding's first token is the teacher-forced prediction at position 0, and
    // teacher forcing on greedy's own tokens predicts exactly those tokens (KV-cache decoding
    // and the full forward agree)
    let greedy = policy
        .decode_linguistic_cot(&b.obs[0], &aux, 6, None)
        .unwrap();
    assert_eq!(greedy[0], argmax[0]);
    let (again, _) = policy.teacher_forced_cot(&b.obs[0], &aux, &greedy).unwrap();
    assert_eq!(again, greedy);
    // decoding after a given first token: greedy's own first token changes nothing; another
    // one continues with what teacher forcing predicts after it
    let after = |lead: &[i64]| {
        policy
            .decode_linguistic_cot_after(&b.obs[0], &aux, lead, 6, None)
            .unwrap()
    };
    assert_eq!(after(&greedy[..1]), greedy);
    let other = (greedy[0] + 1) % 500;
    let cont = after(&[other]);
    assert_eq!(cont.len(), 6);
    assert_eq!(cont[0], other);
    let (forced, _) = policy
        .teacher_forced_cot(&b.obs[0], &aux, &[other, 0])
        .unwrap();
    assert_eq!(cont[1], forced[1]);
    assert!(policy.teacher_forced_cot(&b.obs[0], &aux, &[]).is_err());
}

#[test]
fn p_lin_starts_out_writing_the_aux_lm_start_token() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let aux = aux();
    let start = tokenizer().token_id("<|im_start|>").unwrap();
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let head = LinguisticCotHead::new(vs.root(), 64, aux.width()).unwrap();
    let h_lin = Tensor::randn([2, 4, 64], (Kind::Float, Device::Cpu));
    let embedding = aux
        .lm
        .embed(&Tensor::from_slice(&[start]))
        .unwrap()
        .view([1, 1, -1]);
    let gap = |head: &LinguisticCotHead| {
        let prefix = head.prefix(&h_lin).unwrap();
        let scale = embedding.abs().max().double_value(&[]);
        (prefix - &embedding).abs().max().double_value(&[]) / scale
    };
    let before = gap(&head);
    head.start_at(&aux, start).unwrap();
    let after = gap(&head);
    assert!(
        after < 0.05 && before > 1.0,
        "prefix vs the start embedding (relative max gap): {before} before, {after} after"
    );
    // it still depends on H_lin, so L_lin's gradient reaches the VLM from the first step
    let other = head
        .prefix(&Tensor::randn([2, 4, 64], (Kind::Float, Device::Cpu)))
        .unwrap();
    assert!(!head.prefix(&h_lin).unwrap().equal(&other));
    // a head of another width is refused, naming both widths
    let narrow = LinguisticCotHead::new(vs.root() / "narrow", 64, 8).unwrap();
    let err = narrow.start_at(&aux, start).unwrap_err().to_string();
    assert!(err.contains("width"), "{err}");
}

/// Every parameter's gradient, by name (zeros where none reached it).
fn gradients(policy: &DualCotPolicy) -> Vec<(String, Tensor)> {
    let mut out: Vec<(String, Tensor)> = policy
        .vs
        .variables()
        .into_iter()
        .map(|(n, t)| {
            let g = t.grad();
            let g = if g.defined() {
                g.copy()
            } else {
                t.zeros_like()
            };
            (n, g)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn activation_checkpointing_gives_the_same_gradients() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let b = two_samples();
    let mut policy = build(CotMode::Both, 1);
    let mut aux = aux();
    let draws = policy.flow_draws(&b.targets, &mut Rng::new(0)).unwrap();
    assert!(draws.dropout.is_some(), "the tiny DiT draws dropout masks");
    let run = |policy: &mut DualCotPolicy, aux: &mut AuxDecoder, on: bool| {
        policy.set_activation_checkpointing(on);
        aux.set_activation_checkpointing(on);
        for (_, t) in policy.vs.variables() {
            let mut g = t.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let l = policy
            .loss_drawn(&b.obs, &b.targets, Some(aux), &draws)
            .unwrap();
        l.total.backward();
        (l.total.double_value(&[]), gradients(policy))
    };
    let (plain_loss, plain) = run(&mut policy, &mut aux, false);
    let before = recompute::segments_recorded();
    let (ck_loss, ck) = run(&mut policy, &mut aux, true);
    // every vision block, text layer, DiT block and aux-LM layer was one recomputed segment
    let vlm = &policy.vlm.config;
    let expected = vlm.vision_config.depth
        + vlm.text_config.num_hidden_layers
        + policy.action_head().config().layers
        + aux.lm.config().num_hidden_layers;
    assert_eq!(recompute::segments_recorded() - before, expected as u64);
    assert_eq!(plain_loss, ck_loss);
    let mut reached = 0;
    for ((name, a), (_, p)) in ck.iter().zip(&plain) {
        let scale = p.abs().max().double_value(&[]);
        if scale > 0.0 {
            reached += 1;
        }
        let d = (a - p).abs().max().double_value(&[]) / scale.max(1e-30);
        assert!(
            d <= 1e-6,
            "{name}: max relative |Δ| {d:.3e} with checkpointing"
        );
    }
    assert!(reached > 50, "only {reached} parameters got a gradient");
}
