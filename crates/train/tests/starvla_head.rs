//! dualcot's action head computes starVLA's `FlowmatchingActionHead`: on the goldens that
//! `python/goldens/make_dit_goldens.py` made with starVLA's own code (interleaved and all-cross
//! DiTs, `norm3` with and without affine, with and without state; right- and left-padded VLM
//! masks; t at 0, 1 and inside), the velocity (cached and uncached), the loss and the 4-step Euler
//! sample from the same a₀ agree within 1e-5 in f32, with the weights and sizes read from the
//! starVLA run directory.

use models::checkpoint::read_safetensors;
use policy::action_head::ActionHead;
use policy::flow_matching::{flow_matching_loss_drawn, sample_actions_from, FlowDraws};
use std::collections::HashMap;
use std::path::PathBuf;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use train::starvla_head::StarVlaHead;

const CASES: [&str; 4] = [
    "interleaved",
    "interleaved_affine",
    "all_cross",
    "all_cross_affine_nostate",
];
const TOLERANCE: f64 = 1e-5;

fn case_dir(name: &str) -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../fixtures/goldens/starvla_dit"
    ))
    .join(name)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// An action head of the spec's sizes at the root of a fresh VarStore (random weights).
fn head_of(spec: &StarVlaHead) -> (VarStore, ActionHead) {
    let vs = VarStore::new(Device::Cpu);
    let head = ActionHead::new(
        vs.root(),
        &spec.dit,
        spec.vlm_dim,
        spec.action_dim,
        spec.state_dim,
    )
    .unwrap();
    (vs, head)
}

/// The error of loading the spec's checkpoint into a head of the spec's sizes.
fn load_err(spec: &StarVlaHead) -> String {
    let (vs, _head) = head_of(spec);
    spec.load_into(&vs, "").unwrap_err().to_string()
}

struct Case {
    head: ActionHead,
    _vs: VarStore,
    io: HashMap<String, Tensor>,
    steps: i64,
}

fn load(name: &str) -> Case {
    let dir = case_dir(name);
    let spec = StarVlaHead::open(&dir.join("checkpoints/steps_0_model.safetensors")).unwrap();
    let (vs, head) = head_of(&spec);
    spec.load_into(&vs, "").unwrap();
    let io = read_safetensors(&dir.join("io.safetensors")).unwrap();
    Case {
        head,
        _vs: vs,
        io,
        steps: spec.euler_steps,
    }
}

#[test]
fn the_config_yaml_gives_the_reference_sizes() {
    let spec =
        StarVlaHead::open(&case_dir("interleaved").join("checkpoints/steps_0_model.safetensors"))
            .unwrap();
    let d = &spec.dit;
    assert_eq!((d.layers, d.heads, d.head_dim, d.output_dim), (4, 2, 8, 24));
    assert_eq!(
        (d.future_tokens, d.max_horizon, d.state_hidden),
        (3, 16, 12)
    );
    assert!(d.interleave_self_attention && !d.norm_elementwise_affine && d.final_dropout);
    assert_eq!(d.dropout, 0.2);
    assert_eq!(
        (spec.vlm_dim, spec.action_dim, spec.state_dim),
        (64, 5, Some(6))
    );
    assert_eq!((spec.horizon, spec.euler_steps), (4, 4));
    let nostate = StarVlaHead::open(
        &case_dir("all_cross_affine_nostate").join("checkpoints/steps_0_model.safetensors"),
    )
    .unwrap();
    assert!(!nostate.dit.interleave_self_attention && nostate.dit.norm_elementwise_affine);
    assert_eq!(nostate.state_dim, None);
}

#[test]
fn velocity_loss_and_sampling_match_starvla() {
    let _no_grad = tch::no_grad_guard();
    for name in CASES {
        let c = load(name);
        let get = |k: &str| c.io[k].shallow_clone();
        let (h_vlm, mask) = (get("h_vlm"), get("mask"));
        let state = c.io.get("state").map(Tensor::shallow_clone);
        let (actions, noise, t) = (get("actions"), get("noise"), get("t"));
        let tb = t.view([-1, 1, 1]);
        let noisy = &tb * &actions + (1.0 - &tb) * &noise;
        let ctx = c.head.context(&h_vlm, Some(&mask)).unwrap();

        let cached = c.head.velocity(&ctx, &noisy, &t, state.as_ref()).unwrap();
        let uncached = c
            .head
            .velocity_uncached(&h_vlm, Some(&mask), &noisy, &t, state.as_ref())
            .unwrap();
        let d_cached = max_abs_diff(&cached, &get("velocity"));
        let d_uncached = max_abs_diff(&uncached, &get("velocity"));

        let ones = Tensor::ones(
            [actions.size()[0], actions.size()[1]],
            (Kind::Int64, Device::Cpu),
        );
        let draws = FlowDraws {
            noise: noise.shallow_clone(),
            t: t.shallow_clone(),
            dropout: None,
        };
        let loss =
            flow_matching_loss_drawn(&c.head, &ctx, &actions, &ones, state.as_ref(), 1, &draws)
                .unwrap();
        let d_loss = (loss.double_value(&[]) - get("loss").double_value(&[])).abs();

        let sample =
            sample_actions_from(&c.head, &ctx, state.as_ref(), &get("a0"), c.steps).unwrap();
        let d_sample = max_abs_diff(&sample, &get("sample"));
        println!(
            "{name}: max |Δ| velocity cached {d_cached:.2e} / uncached {d_uncached:.2e}, loss {d_loss:.2e}, {}-step sample {d_sample:.2e}",
            c.steps
        );
        for (what, d) in [
            ("velocity (cached)", d_cached),
            ("velocity (uncached)", d_uncached),
            ("loss", d_loss),
            ("sample", d_sample),
        ] {
            assert!(
                d <= TOLERANCE,
                "{name}: {what} differs from starVLA's by {d:.3e}"
            );
        }
    }
}

/// The comparisons can fail: a head whose checkpoint lacks what the config asks for is an error
/// naming the tensor, and training-mode dropout (the reference's p = 0.2) moves the velocity
/// away from the eval-mode golden while eval mode matches it.
#[test]
fn a_missing_tensor_is_named_and_training_dropout_changes_the_velocity() {
    let _no_grad = tch::no_grad_guard();
    let dir = case_dir("interleaved");
    let mut spec = StarVlaHead::open(&dir.join("checkpoints/steps_0_model.safetensors")).unwrap();
    spec.dit.norm_elementwise_affine = true;
    let err = load_err(&spec);
    assert!(
        err.contains("norm3"),
        "a missing norm3 tensor must be named: {err}"
    );

    let c = load("interleaved");
    let io = &c.io;
    let ctx = c.head.context(&io["h_vlm"], Some(&io["mask"])).unwrap();
    let tb = io["t"].view([-1, 1, 1]);
    let noisy = &tb * &io["actions"] + (1.0 - &tb) * &io["noise"];
    let masks = c
        .head
        .draw_dropout(3, 4, &mut policy::Rng::new(0))
        .unwrap()
        .expect("p = 0.2 draws masks");
    let train = c
        .head
        .velocity_train(&ctx, &noisy, &io["t"], Some(&io["state"]), Some(&masks))
        .unwrap();
    let eval = c
        .head
        .velocity_train(&ctx, &noisy, &io["t"], Some(&io["state"]), None)
        .unwrap();
    assert!(max_abs_diff(&eval, &io["velocity"]) <= TOLERANCE);
    assert!(max_abs_diff(&train, &io["velocity"]) > 1e-2);
}

#[test]
fn unsupported_configs_and_unplaced_tensors_are_named() {
    let scratch = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("starvla-bad");
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(scratch.join("checkpoints")).unwrap();
    let src = case_dir("interleaved");
    let yaml = std::fs::read_to_string(src.join("config.yaml")).unwrap();
    let ckpt = scratch.join("checkpoints/steps_0_model.safetensors");
    std::fs::copy(src.join("checkpoints/steps_0_model.safetensors"), &ckpt).unwrap();
    for (from, to, needle) in [
        (
            "positional_embeddings: null",
            "positional_embeddings: sinusoidal",
            "positional_embeddings",
        ),
        (
            "add_pos_embed: true",
            "add_pos_embed: false",
            "add_pos_embed",
        ),
        ("norm_type: ada_norm", "norm_type: layer_norm", "norm_type"),
        (
            "num_layers: 4",
            "num_layers: 4\n      flux_capacitor: 1",
            "flux_capacitor",
        ),
        ("num_layers: 4", "num_layers: 5", "transformer_blocks.4"),
    ] {
        assert!(yaml.contains(from), "{from}");
        std::fs::write(scratch.join("config.yaml"), yaml.replace(from, to)).unwrap();
        let err = match StarVlaHead::open(&ckpt) {
            Err(e) => e.to_string(),
            Ok(spec) => load_err(&spec),
        };
        println!("{to}: {err}");
        assert!(err.contains(needle), "`{to}`: {err}");
    }
    // fewer blocks than the checkpoint has: the extra tensors are named, not dropped
    std::fs::write(
        scratch.join("config.yaml"),
        yaml.replace("num_layers: 4", "num_layers: 3"),
    )
    .unwrap();
    let spec = StarVlaHead::open(&ckpt).unwrap();
    let err = load_err(&spec);
    assert!(
        err.contains("no place") && err.contains("action_model.model.transformer_blocks.3."),
        "{err}"
    );
}

/// A QwenGR00T run's YAML names only what it overrides: the rest comes from starVLA's
/// `QwenGR00TDefaultConfig` (interleaved DiT-B of 16 blocks, dropout 0.2, no per-block positional
/// embedding, ...), as starVLA builds it; another framework gets no such defaults, so the DiT
/// class's own (a sinusoidal per-block embedding) is refused by name.
#[test]
fn a_qwen_gr00t_yaml_takes_starvlas_framework_defaults() {
    let run = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("starvla-defaults");
    let _ = std::fs::remove_dir_all(&run);
    std::fs::create_dir_all(run.join("checkpoints")).unwrap();
    let ckpt = run.join("checkpoints/steps_10_model.safetensors");
    let yaml = |name: &str| {
        format!(
            "framework:\n  name: {name}\n  action_model:\n    action_model_type: DiT-B\n    \
             action_dim: 7\n    action_horizon: 8\n    num_inference_timesteps: 4\n    \
             diffusion_model_cfg:\n      cross_attention_dim: 2560\n"
        )
    };
    std::fs::write(run.join("config.yaml"), yaml("QwenGR00T")).unwrap();
    let spec = StarVlaHead::open(&ckpt).unwrap();
    let d = &spec.dit;
    assert_eq!(
        (d.layers, d.heads, d.head_dim, d.output_dim),
        (16, 12, 64, 1024)
    );
    assert_eq!(
        (d.future_tokens, d.max_horizon, d.state_hidden),
        (32, 1024, 1024)
    );
    assert!(d.interleave_self_attention && !d.norm_elementwise_affine && d.final_dropout);
    assert_eq!(d.dropout, 0.2);
    assert_eq!(
        (spec.vlm_dim, spec.action_dim, spec.state_dim),
        (2560, 7, Some(7))
    );
    assert_eq!(
        (
            spec.horizon,
            spec.euler_steps,
            spec.repeated_diffusion_steps
        ),
        (8, 4, 8)
    );

    std::fs::write(run.join("config.yaml"), yaml("SomeOtherFramework")).unwrap();
    let err = StarVlaHead::open(&ckpt).unwrap_err().to_string();
    assert!(err.contains("positional_embeddings"), "{err}");

    // run configs may lack cross_attention_dim (starVLA sets it from the VLM): the checkpoint's
    // first cross-attention block gives it
    let without = yaml("QwenGR00T").replace(
        "    diffusion_model_cfg:\n      cross_attention_dim: 2560\n",
        "",
    );
    assert!(!without.contains("cross_attention_dim"));
    std::fs::write(run.join("config.yaml"), &without).unwrap();
    let err = StarVlaHead::open(&ckpt).unwrap_err().to_string();
    assert!(
        err.contains("steps_10_model.safetensors"),
        "no checkpoint to read: {err}"
    );
    std::fs::copy(
        case_dir("interleaved").join("checkpoints/steps_0_model.safetensors"),
        &ckpt,
    )
    .unwrap();
    assert_eq!(StarVlaHead::open(&ckpt).unwrap().vlm_dim, 64);
}
