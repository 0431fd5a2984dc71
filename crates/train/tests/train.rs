//! The training machinery: our AdamW against libtorch's, parameter groups and freezing, grad
//! clipping, checkpoints (atomic, keep-last-K) and an interrupted-then-resumed run that equals
//! the uninterrupted one, step for step.

use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::action_head::DitConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::sequence::PromptTokens;
use policy::{DualCotPolicy, ImageInput, Observation, PolicyConfig, Targets};
use runtime::layout::{POLICY_WEIGHTS, TRAIN_WEIGHTS};
use std::path::PathBuf;
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};
use train::checkpoint::{restore, Checkpointer, TrainerState};
use train::ema::Ema;
use train::optim::{AdamW, AdamWConfig, GroupConfig};
use train::params::policy_parameters;
use train::replicas::Replicas;
use train::schedule::Schedule;
use train::step::{train_step, StepConfig, StepModels};

static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// AdamW with betas (0.9, 0.95), ε 1e-8 and one group per `(lr, weight_decay)`.
fn adamw_config(groups: &[(f64, f64)]) -> AdamWConfig {
    AdamWConfig {
        beta1: 0.9,
        beta2: 0.95,
        eps: 1e-8,
        groups: groups
            .iter()
            .map(|&(lr, weight_decay)| GroupConfig { lr, weight_decay })
            .collect(),
    }
}

#[test]
fn adamw_matches_libtorch() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(0);
    let init = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
    let target = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
    let ours_p = init.copy().set_requires_grad(true);
    let mut ours = AdamW::new(
        vec![("w".into(), ours_p.shallow_clone(), 0)],
        adamw_config(&[(0.01, 0.1)]),
    )
    .unwrap();
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let theirs_p = vs.root().var_copy("w", &init);
    let mut theirs = tch::nn::AdamW {
        beta1: 0.9,
        beta2: 0.95,
        wd: 0.1,
        eps: 1e-8,
        amsgrad: false,
    }
    .build(&vs, 0.01)
    .unwrap();
    for _ in 0..6 {
        ours.zero_grad();
        (&ours_p - &target).square().sum(Kind::Float).backward();
        ours.step(1.0).unwrap();
        theirs.backward_step(&(&theirs_p - &target).square().sum(Kind::Float));
    }
    let d = (&ours_p - &theirs_p).abs().max().double_value(&[]);
    println!("ours vs libtorch AdamW after 6 steps: max |Δ| {d:e}");
    assert!(d < 1e-6, "max |Δ| {d}");
}

/// The fused CPU loops (the default) against the same update written as libtorch ops: several
/// groups, a 1-D parameter (no weight decay), clipping, and a parameter big enough that the
/// loops run on several threads.
#[test]
fn fused_and_tensor_adamw_agree() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(3);
    let shapes: [&[i64]; 4] = [&[700, 1024], &[33, 7], &[64], &[5, 5]];
    let inits: Vec<Tensor> = shapes
        .iter()
        .map(|s| Tensor::randn(*s, (Kind::Float, Device::Cpu)))
        .collect();
    let cfg = adamw_config(&[(1e-3, 0.01), (5e-2, 0.1)]);
    let make = |fused: bool| {
        let params: Vec<Tensor> = inits
            .iter()
            .map(|t| t.copy().set_requires_grad(true))
            .collect();
        let named = params
            .iter()
            .enumerate()
            .map(|(i, t)| (format!("p{i}"), t.shallow_clone(), i % 2))
            .collect();
        let mut opt = AdamW::new(named, cfg.clone()).unwrap();
        opt.set_fused_cpu(fused);
        (params, opt)
    };
    let (fused_params, mut fused) = make(true);
    let (tensor_params, mut tensor) = make(false);
    let mut norms = Vec::new();
    for step in 0..5 {
        for (params, opt) in [(&fused_params, &mut fused), (&tensor_params, &mut tensor)] {
            opt.zero_grad();
            let loss = params
                .iter()
                .map(|p| (p * (step as f64 + 1.0)).sin().sum(Kind::Float))
                .fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| a + b);
            loss.backward();
            norms.push(opt.clip_grad_norm(Some(10.0)).unwrap());
            opt.step(0.5).unwrap();
        }
        let (a, b) = (norms[norms.len() - 2], norms[norms.len() - 1]);
        assert!(
            (a - b).abs() <= 1e-9 * b,
            "step {step}: grad norms {a} vs {b}"
        );
        assert!(a > 10.0, "the clip is exercised (norm {a})");
    }
    for (i, (f, t)) in fused_params.iter().zip(&tensor_params).enumerate() {
        let d = (f - t).abs().max().double_value(&[]);
        let moved = (f - &inits[i]).abs().max().double_value(&[]);
        let size = t.abs().max().double_value(&[]);
        println!("parameter {i}: fused vs tensor ops max |Δ| {d:e}, moved {moved:e}");
        // a few f32 roundings of the largest weight; the update itself is 100x that at least
        assert!(
            d <= 4.0 * f32::EPSILON as f64 * size,
            "parameter {i}: max |Δ| {d}"
        );
        assert!(
            moved > 100.0 * d.max(f32::EPSILON as f64),
            "parameter {i} moved {moved}"
        );
    }
    for ((name, a), (_, b)) in fused.state().iter().zip(tensor.state().iter()) {
        let d = (a - b).abs().max().double_value(&[]);
        assert!(d <= 1e-6, "optimizer state {name}: max |Δ| {d}");
    }
}

#[test]
fn groups_frozen_parameters_and_clipping() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let a = Tensor::ones([3, 3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let b = Tensor::ones([3, 3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let frozen = Tensor::ones([3, 3], (Kind::Float, Device::Cpu));
    let cfg = adamw_config(&[(0.0, 0.0), (0.1, 0.0)]);
    let mut opt = AdamW::new(
        vec![
            ("a".into(), a.shallow_clone(), 0),
            ("b".into(), b.shallow_clone(), 1),
            ("frozen".into(), frozen, 1),
        ],
        cfg.clone(),
    )
    .unwrap();
    assert_eq!(
        opt.names().collect::<Vec<_>>(),
        ["a", "b"],
        "frozen parameters are not optimised"
    );
    (&a * 3.0 + &b * 4.0).sum(Kind::Float).backward();
    let norm = opt.clip_grad_norm(Some(1.0)).unwrap();
    assert!(
        (norm - 15.0).abs() < 1e-9,
        "norm before clipping: sqrt(9·9 + 9·16) = 15, got {norm}"
    );
    assert!(
        (opt.clip_grad_norm(None).unwrap() - 1.0).abs() < 1e-5,
        "clipped to 1"
    );
    opt.step(1.0).unwrap();
    assert!(
        a.equal(&Tensor::ones([3, 3], (Kind::Float, Device::Cpu))),
        "group 0 has lr 0"
    );
    assert!(b.double_value(&[0, 0]) < 1.0, "group 1 moved");
    let bad = AdamW::new(
        vec![(
            "c".into(),
            Tensor::ones([1], (Kind::Float, Device::Cpu)).set_requires_grad(true),
            5,
        )],
        cfg,
    );
    assert!(bad.err().unwrap().to_string().contains("group 5"));
}

struct Setup {
    policy: DualCotPolicy,
    aux: AuxDecoder,
    obs: Vec<Observation>,
    targets: Targets,
}

fn setup(seed: i64) -> Setup {
    let dir = fixtures().join("qwen3vl_tiny");
    let vlm_cfg = Qwen3VlConfig::from_file(&dir.join("config.json")).unwrap();
    let tok = Tokenizer::from_file(&dir.join("tokenizer.json")).unwrap();
    let mut cfg = PolicyConfig::libero(DitConfig::preset("tiny").unwrap(), (16, 16), 64);
    cfg.visual_cot_heads = 2;
    cfg.horizon = 4;
    cfg.cameras = 1;
    tch::manual_seed(seed);
    let policy = DualCotPolicy::new(
        &vlm_cfg,
        PromptTokens::from_tokenizer(&tok).unwrap(),
        cfg,
        Device::Cpu,
    )
    .unwrap();
    policy.load_vlm(&dir).unwrap();
    let aux = AuxDecoder::from_pretrained(&fixtures().join("qwen3_tiny"), Device::Cpu, Kind::Float)
        .unwrap();
    let processor = ImageProcessor::from_file(dir.join("preprocessor_config.json")).unwrap();
    // data does not depend on the seed above
    let obs: Vec<Observation> = (0..2u8)
        .map(|i| {
            let img = image::RgbImage::from_fn(64, 64, |x, y| {
                image::Rgb([x as u8 * 3, y as u8 * 3, 50 * i])
            });
            let p = processor.preprocess(&img).unwrap();
            Observation {
                images: vec![ImageInput {
                    pixel_values: p.pixel_values,
                    grid: p.grid_thw,
                }],
                instruction_ids: tok
                    .encode(if i == 0 {
                        "pick up the block"
                    } else {
                        "open the drawer now"
                    })
                    .unwrap(),
                state: Some(Tensor::from_slice(&[0.1f32 * f32::from(i); 8])),
            }
        })
        .collect();
    let cot: Vec<i64> = tok.encode("<think>grasp it</think>").unwrap();
    let t = cot.len() as i64;
    let targets = Targets {
        actions: Tensor::arange(2 * 4 * 7, (Kind::Float, Device::Cpu)).view([2, 4, 7]) / 56.0,
        action_mask: Tensor::ones([2, 4], (Kind::Int64, Device::Cpu)),
        cot_ids: Tensor::from_slice(&[cot.clone(), cot].concat()).view([2, t]),
        cot_mask: Tensor::ones([2, t], (Kind::Int64, Device::Cpu)),
        teacher_features: Some(
            Tensor::arange(2 * 16 * 16, (Kind::Float, Device::Cpu))
                .view([2, 16, 16])
                .sin(),
        ),
    };
    Setup {
        policy,
        aux,
        obs,
        targets,
    }
}

/// The setup's policy and aux LM, without replicas.
fn alone(s: &Setup) -> StepModels<'_> {
    StepModels {
        policy: &s.policy,
        aux: Some(&s.aux),
        replicas: None,
        ranks: None,
    }
}

fn optimizer(policy: &DualCotPolicy) -> AdamW {
    AdamW::new(policy_parameters(policy), AdamWConfig::uniform(1e-3, 3)).unwrap()
}

const SCHEDULE: Schedule = Schedule {
    warmup_steps: 2,
    total_steps: 8,
    floor: 0.1,
};
const STEP: StepConfig = StepConfig {
    seed: 7,
    max_grad_norm: Some(1.0),
};

fn run(s: &Setup, opt: &mut AdamW, steps: std::ops::Range<u64>) -> Vec<f64> {
    steps
        .map(|k| {
            let r = train_step(
                &alone(s),
                opt,
                &SCHEDULE,
                &STEP,
                k,
                &[(&s.obs[..], &s.targets)],
            )
            .unwrap();
            assert!(!r.skipped);
            r.loss
        })
        .collect()
}

/// Row `i` of every target tensor: one sample's micro-batch.
fn target_row(t: &Targets, i: i64) -> Targets {
    Targets {
        actions: t.actions.narrow(0, i, 1),
        action_mask: t.action_mask.narrow(0, i, 1),
        cot_ids: t.cot_ids.narrow(0, i, 1),
        cot_mask: t.cot_mask.narrow(0, i, 1),
        teacher_features: t.teacher_features.as_ref().map(|f| f.narrow(0, i, 1)),
    }
}

#[test]
fn data_parallel_replicas_take_the_step_sequential_micro_batches_take() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let vlm_cfg = Qwen3VlConfig::from_file(&fixtures().join("qwen3vl_tiny/config.json")).unwrap();
    let (seq, par, init) = (setup(5), setup(5), setup(5));
    // one sample per micro-batch, so the two threads of the parallel run each take one
    let rows = [target_row(&seq.targets, 0), target_row(&seq.targets, 1)];
    let micro = [(&seq.obs[0..1], &rows[0]), (&seq.obs[1..2], &rows[1])];
    let (mut opt_seq, mut opt_par) = (optimizer(&seq.policy), optimizer(&par.policy));
    let threads = tch::get_num_threads();
    let replicas = Replicas::spawn(1, &par.policy, &vlm_cfg, Some(&par.aux)).unwrap();
    assert_eq!(tch::get_num_threads(), 1, "one libtorch thread per replica");
    for k in 0..3 {
        let a = train_step(&alone(&seq), &mut opt_seq, &SCHEDULE, &STEP, k, &micro).unwrap();
        let b = train_step(
            &StepModels {
                policy: &par.policy,
                aux: Some(&par.aux),
                replicas: Some(&replicas),
                ranks: None,
            },
            &mut opt_par,
            &SCHEDULE,
            &STEP,
            k,
            &micro,
        )
        .unwrap();
        println!(
            "step {k}: loss {} / {}, grad norm {} / {}",
            a.loss, b.loss, a.grad_norm, b.grad_norm
        );
        assert!(!a.skipped && !b.skipped);
        assert!((a.loss - b.loss).abs() <= 1e-5 * a.loss.abs(), "step {k}");
        assert!(
            (a.grad_norm - b.grad_norm).abs() <= 1e-4 * a.grad_norm,
            "step {k}: the replica's gradient was added"
        );
        assert!((a.action - b.action).abs() <= 1e-5 * a.action.abs());
    }
    drop(replicas);
    assert_eq!(tch::get_num_threads(), threads, "thread count put back");
    let params = |s: &Setup| policy_parameters(&s.policy).into_iter();
    let (mut diff, mut moved) = (0f64, 0f64);
    for (((name, a, _), (_, b, _)), (_, c, _)) in params(&seq).zip(params(&par)).zip(params(&init))
    {
        diff = diff.max((&a - &b).abs().max().double_value(&[]));
        moved = moved.max((&a - &c).abs().max().double_value(&[]));
        assert_eq!(a.size(), b.size(), "{name}");
    }
    println!("after 3 steps: max |sequential − parallel| {diff:e}, max |Δ from init| {moved:e}");
    assert!(diff < 1e-5, "max |Δ| {diff}");
    assert!(moved > 1e-3, "training moved the weights ({moved})");
}

#[test]
fn resumed_run_equals_uninterrupted_run() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let out = scratch("resume");
    let ckpt = Checkpointer::new(&out, 2);
    // uninterrupted: 6 steps
    let a = setup(1);
    let mut opt_a = optimizer(&a.policy);
    let full = run(&a, &mut opt_a, 0..6);
    // interrupted after 3 steps, checkpointed ...
    let b = setup(1);
    let mut opt_b = optimizer(&b.policy);
    let first = run(&b, &mut opt_b, 0..3);
    assert_eq!(first, full[..3]);
    let config = serde_json::to_value(&b.policy.config).unwrap();
    ckpt.save(
        &b.policy.vs,
        &config,
        &opt_b,
        &TrainerState {
            step: 3,
            extra: serde_json::json!({}),
        },
    )
    .unwrap();
    drop(b);
    // ... and resumed into a policy built from a different seed: everything comes from disk
    let c = setup(99);
    let mut opt_c = optimizer(&c.policy);
    let state = restore(
        &ckpt.latest().unwrap().unwrap(),
        &c.policy.vs,
        &mut opt_c,
        None,
    )
    .unwrap();
    assert_eq!(state.step, 3);
    let rest = run(&c, &mut opt_c, state.step..6);
    println!("uninterrupted {full:?}\nresumed tail  {rest:?}");
    assert_eq!(
        rest,
        full[3..],
        "the resumed run must repeat the uninterrupted losses exactly"
    );
}

/// Steps `range` as [`run`] does, folding every step into `ema`.
fn run_with_ema(
    s: &Setup,
    opt: &mut AdamW,
    ema: &mut Ema,
    steps: std::ops::Range<u64>,
) -> Vec<f64> {
    steps
        .map(|k| {
            let loss = run(s, opt, k..k + 1)[0];
            ema.update().unwrap();
            loss
        })
        .collect()
}

fn averages(ema: &Ema) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = ema
        .averages()
        .into_iter()
        .map(|(k, t)| (k.to_string(), t.copy()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn ema_follows_its_recursion_and_resumes_exactly() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let out = scratch("ema");
    let ckpt = Checkpointer::new(&out, 2);
    let decay = 0.6;
    // uninterrupted: 6 steps, the average of one parameter recomputed by hand alongside
    let a = setup(4);
    let mut opt_a = optimizer(&a.policy);
    let params = policy_parameters(&a.policy);
    let mut ema_a = Ema::new(&params, decay).unwrap();
    let (name, live) = params
        .iter()
        .find(|(n, _, _)| n.starts_with("action_head."))
        .map(|(n, t, _)| (n.clone(), t.shallow_clone()))
        .unwrap();
    let mut expected = live.detach().copy();
    let mut full = Vec::new();
    for k in 0..6u64 {
        let d = ema_a.current_decay();
        assert_eq!(d, decay.min((1.0 + k as f64) / (10.0 + k as f64)));
        full.extend(run_with_ema(&a, &mut opt_a, &mut ema_a, k..k + 1));
        expected = &expected * d + live.detach() * (1.0 - d);
    }
    let avg = ema_a.averages()[name.as_str()].copy();
    let err = (&avg - &expected).abs().max().double_value(&[]);
    assert!(err < 1e-6, "{name}: EMA off its recursion by {err}");
    assert!(
        (&avg - live.detach()).abs().max().double_value(&[]) > 1e-4,
        "the average must lag the live weights"
    );

    // interrupted after 3 steps with the EMA in the checkpoint ...
    let b = setup(4);
    let mut opt_b = optimizer(&b.policy);
    let mut ema_b = Ema::new(&policy_parameters(&b.policy), decay).unwrap();
    assert_eq!(run_with_ema(&b, &mut opt_b, &mut ema_b, 0..3), full[..3]);
    let config = serde_json::to_value(&b.policy.config).unwrap();
    let dir = ckpt
        .save_with(
            &b.policy.vs,
            &config,
            &opt_b,
            Some(&ema_b),
            &TrainerState {
                step: 3,
                extra: serde_json::json!({"ema_updates": ema_b.updates}),
            },
            &[],
        )
        .unwrap();
    // policy.safetensors holds the average (what inference loads), train_weights the iterate
    let acting = models::checkpoint::read_safetensors(&dir.join(POLICY_WEIGHTS)).unwrap();
    let raw = models::checkpoint::read_safetensors(&dir.join(TRAIN_WEIGHTS)).unwrap();
    let b_avg = ema_b.averages()[name.as_str()].copy();
    assert!(acting[&name].equal(&b_avg));
    assert!(raw[&name].equal(&b.policy.vs.variables()[&name]));
    assert!(!raw[&name].equal(&b_avg));
    drop(b);
    // ... resumed into a policy from another seed: weights, moments and average from disk
    let c = setup(98);
    let mut opt_c = optimizer(&c.policy);
    let mut ema_c = Ema::new(&policy_parameters(&c.policy), decay).unwrap();
    let state = restore(&dir, &c.policy.vs, &mut opt_c, Some(&mut ema_c)).unwrap();
    assert_eq!((state.step, ema_c.updates), (3, 3));
    let rest = run_with_ema(&c, &mut opt_c, &mut ema_c, 3..6);
    assert_eq!(
        rest,
        full[3..],
        "resumed losses must repeat the uninterrupted ones"
    );
    for ((ka, ta), (kc, tc)) in averages(&ema_a).iter().zip(&averages(&ema_c)) {
        assert_eq!(ka, kc);
        assert!(
            ta.equal(tc),
            "{ka}: resumed EMA differs from the uninterrupted one"
        );
    }
    assert!(Ema::new(&policy_parameters(&c.policy), 1.0).is_err());
}

#[test]
fn checkpoints_are_atomic_and_pruned() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let out = scratch("ckpt");
    let s = setup(2);
    let opt = optimizer(&s.policy);
    let ckpt = Checkpointer::new(&out, 2);
    let config = serde_json::json!({"note": "test"});
    // an interrupted write leaves only a .tmp directory, which is never taken for a checkpoint
    std::fs::create_dir_all(out.join("checkpoints/step-00000009.tmp")).unwrap();
    for step in [1, 2, 3] {
        ckpt.save(
            &s.policy.vs,
            &config,
            &opt,
            &TrainerState {
                step,
                extra: serde_json::json!({}),
            },
        )
        .unwrap();
    }
    let steps: Vec<u64> = ckpt.list().unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, [2, 3], "keep the last 2");
    assert!(
        !out.join("checkpoints/step-00000009.tmp").exists(),
        "leftovers removed"
    );
    let latest = ckpt.latest().unwrap().unwrap();
    for f in [
        "policy.safetensors",
        "optimizer.safetensors",
        "policy_config.json",
        "trainer_state.json",
    ] {
        assert!(latest.join(f).is_file(), "{f}");
    }
    // the checkpoint holds the policy's own weights only (no aux LM / teacher)
    let keys = models::checkpoint::read_safetensors(&latest.join("policy.safetensors")).unwrap();
    assert!(keys
        .keys()
        .all(|k| k.starts_with("vlm.") || k.starts_with("cot.") || k.starts_with("action_head.")));
    assert_eq!(keys.len(), s.policy.vs.variables().len());
}

#[test]
fn nan_loss_skips_the_step_and_keeps_the_weights() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut s = setup(3);
    let mut opt = optimizer(&s.policy);
    s.targets.actions = Tensor::full([2, 4, 7], f64::NAN, (Kind::Float, Device::Cpu));
    let before: Vec<Tensor> = policy_parameters(&s.policy)
        .into_iter()
        .map(|(_, t, _)| t.copy())
        .collect();
    let r = train_step(
        &alone(&s),
        &mut opt,
        &SCHEDULE,
        &STEP,
        0,
        &[(&s.obs[..], &s.targets)],
    )
    .unwrap();
    assert!(r.skipped && r.loss.is_nan());
    assert_eq!(opt.step, 0, "no update counted");
    for ((name, t, _), b) in policy_parameters(&s.policy).into_iter().zip(before) {
        assert!(t.equal(&b), "{name} changed on a skipped step");
    }
}

#[test]
fn aux_lm_pretraining_learns_the_cot_corpus_and_round_trips() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    use train::aux_pretrain::{pretrain_aux_lm, save_aux_lm, PretrainConfig};
    let tok_path = fixtures().join("qwen3_tiny/tokenizer.json");
    let tok = Tokenizer::from_file(&tok_path).unwrap();
    let texts: Vec<String> = (0..6)
        .map(|i| format!("<think>State: sub-task 1/1, gripper open. Location: block {i} left of the bowl. Action: move to block {i}.</think>"))
        .collect();
    let cfg = models::presets::qwen3_lm("tiny").unwrap();
    let pc = PretrainConfig {
        steps: 150,
        batch_size: 6,
        lr: 3e-3,
        max_tokens: 64,
        prefix_len: 4,
        seed: 0,
    };
    let start = tok.token_id("<|im_start|>").unwrap();
    let (aux, losses) =
        pretrain_aux_lm(&cfg, &tok, &texts, (start, 502), &pc, Device::Cpu).unwrap();
    let (first, last) = (losses[0], losses[losses.len() - 1]);
    println!(
        "aux LM pretraining: CE {first:.3} -> {last:.3} in {} steps",
        losses.len()
    );
    assert!(last < 0.25 * first, "CE fell only from {first} to {last}");
    assert!(
        aux.vs.variables().values().all(|t| !t.requires_grad()),
        "frozen after pretraining"
    );
    // The CoT's first token is a target too: after the start tokens (where the policy's prefix
    // will stand) the LM predicts `<think>`.
    let think = tok.token_id("<think>").unwrap();
    let first_token = aux
        .lm
        .generate_greedy(
            &aux.lm
                .embed(&Tensor::from_slice(&[start; 4]).unsqueeze(0))
                .unwrap(),
            1,
            None,
        )
        .unwrap();
    assert_eq!(first_token, vec![think], "first CoT token after the start");
    let dir = scratch("aux-lm");
    save_aux_lm(&aux, &cfg, &tok_path, &dir).unwrap();
    let reloaded = AuxDecoder::from_pretrained(&dir, Device::Cpu, Kind::Float).unwrap();
    let ids = Tensor::from_slice(&tok.encode(&texts[0]).unwrap()).unsqueeze(0);
    let a = aux
        .lm
        .logits(
            &aux.lm
                .forward_embeds(&aux.lm.embed(&ids).unwrap(), None, None)
                .unwrap(),
        )
        .unwrap();
    let b = reloaded
        .lm
        .logits(
            &reloaded
                .lm
                .forward_embeds(&reloaded.lm.embed(&ids).unwrap(), None, None)
                .unwrap(),
        )
        .unwrap();
    assert!(
        a.allclose(&b, 1e-6, 1e-6, false),
        "saved checkpoint reproduces the model"
    );
}

#[test]
fn plots_show_the_logged_curves() {
    use train::plots::{loss_chart, lr_chart, write_plots, LOSS_PLOT, LR_PLOT};
    let records = |action: f64| -> Vec<serde_json::Value> {
        (0..20)
            .map(|k| {
                serde_json::json!({"step": k, "loss": 1.0, "action": action, "visual": 0.01,
                    "linguistic": null, "lr_vlm": 1e-4, "lr_cot": 5e-4, "lr_head": 1e-3})
            })
            .collect()
    };
    let out = scratch("plots");
    assert!(
        write_plots(&[], &out).unwrap().is_empty(),
        "nothing to plot yet"
    );
    let written = write_plots(&records(0.1), &out).unwrap();
    assert_eq!(written, [out.join(LOSS_PLOT), out.join(LR_PLOT)]);
    let loss = image::open(out.join(LOSS_PLOT)).unwrap().to_rgb8();
    assert_eq!(loss.dimensions(), (720, 420));
    // each curve lies on the row of its value (log axis), in its colour; no linguistic curve
    let chart = loss_chart(&records(0.1));
    assert_eq!(chart.series.len(), 3);
    let frame = chart.frame();
    for (series, value) in chart.series.iter().zip([1.0, 0.1, 0.01]) {
        let (x, y) = frame.to_pixel(10.0, value).unwrap();
        assert_eq!(
            loss.get_pixel(x as u32, y as u32).0,
            series.color,
            "{} at {value}",
            series.label
        );
    }
    let lr = image::open(out.join(LR_PLOT)).unwrap().to_rgb8();
    let chart = lr_chart(&records(0.1));
    let (x, y) = chart.frame().to_pixel(10.0, 1e-3).unwrap();
    assert_eq!(lr.get_pixel(x as u32, y as u32).0, chart.series[2].color);
    // other data, other picture
    write_plots(&records(0.3), &out).unwrap();
    let moved = image::open(out.join(LOSS_PLOT)).unwrap().to_rgb8();
    assert_ne!(moved, loss);
}

/// The setup's policy and aux LM in bf16, with `opt` keeping the f32 masters (what
/// `optim.precision = "bf16-mixed"` does).
fn to_bf16_mixed(s: &mut Setup, opt: &mut AdamW) {
    opt.keep_f32_masters().unwrap();
    s.policy.vs.set_kind(Kind::BFloat16);
    s.aux.vs.set_kind(Kind::BFloat16);
}

#[test]
fn bf16_mixed_trains_f32_masters_and_resumes_exactly() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let f32_losses = {
        let s = setup(1);
        let mut opt = optimizer(&s.policy);
        run(&s, &mut opt, 0..3)
    };
    let mut a = setup(1);
    let mut opt_a = optimizer(&a.policy);
    to_bf16_mixed(&mut a, &mut opt_a);
    let full = run(&a, &mut opt_a, 0..6);
    println!("f32 {f32_losses:?}\nbf16-mixed {full:?}");
    for (k, (b, f)) in full.iter().zip(&f32_losses).enumerate() {
        assert!(
            (b - f).abs() <= 0.03 * f.abs(),
            "step {k}: bf16-mixed loss {b} vs f32 {f}"
        );
    }
    // the model computes in bf16 (the VLM's hidden states, the DiT's velocity)
    let enc = a.policy.encode(&a.obs).unwrap();
    assert_eq!(enc.h_vlm.kind(), Kind::BFloat16);
    let ctx = a
        .policy
        .action_head()
        .context(&enc.h_vlm, Some(&enc.mask))
        .unwrap();
    let t = Tensor::full([2], 0.5, (Kind::Float, Device::Cpu));
    let noisy = Tensor::zeros([2, 4, 7], (Kind::Float, Device::Cpu));
    let states = Tensor::zeros([2, 8], (Kind::Float, Device::Cpu));
    let v = a
        .policy
        .action_head()
        .velocity(&ctx, &noisy, &t, Some(&states))
        .unwrap();
    assert_eq!(v.kind(), Kind::BFloat16);
    // the model computes in bf16; the optimizer moved f32 masters, of which it is the rounding
    let (mut finer, mut checked) = (0, 0);
    for (name, t, _) in policy_parameters(&a.policy) {
        if !t.requires_grad() {
            continue;
        }
        assert_eq!(t.kind(), Kind::BFloat16, "{name}");
        let master = opt_a.master_of(&name).unwrap();
        assert_eq!(master.kind(), Kind::Float, "{name}");
        let rounded = master.to_kind(Kind::BFloat16);
        assert!(
            rounded.equal(&t),
            "{name}: the weights are not the master rounded"
        );
        if !rounded.to_kind(Kind::Float).equal(master) {
            finer += 1;
        }
        checked += 1;
    }
    assert!(
        finer * 2 > checked,
        "only {finer} of {checked} masters hold more than bf16 precision"
    );

    // interrupted after 3 steps, checkpointed with the f32 masters, resumed exactly
    let out = scratch("resume-bf16");
    let ckpt = Checkpointer::new(&out, 2);
    let mut b = setup(1);
    let mut opt_b = optimizer(&b.policy);
    to_bf16_mixed(&mut b, &mut opt_b);
    assert_eq!(run(&b, &mut opt_b, 0..3), full[..3]);
    let config = serde_json::to_value(&b.policy.config).unwrap();
    let state = TrainerState {
        step: 3,
        extra: serde_json::json!({}),
    };
    let dir = ckpt.save(&b.policy.vs, &config, &opt_b, &state).unwrap();
    let saved = models::checkpoint::read_safetensors(&dir.join(POLICY_WEIGHTS)).unwrap();
    for (name, _) in opt_b.trained_weights() {
        let t = &saved[&name];
        assert_eq!(t.kind(), Kind::Float, "{name} saved as {:?}", t.kind());
        assert!(
            t.equal(opt_b.master_of(&name).unwrap()),
            "{name}: not the master"
        );
    }
    drop(b);
    let mut c = setup(99);
    let mut opt_c = optimizer(&c.policy);
    to_bf16_mixed(&mut c, &mut opt_c);
    let state = restore(&dir, &c.policy.vs, &mut opt_c, None).unwrap();
    let rest = run(&c, &mut opt_c, state.step..6);
    assert_eq!(
        rest,
        full[3..],
        "the resumed bf16-mixed run repeats the losses"
    );
}

#[test]
fn bf16_gradients_of_micro_batches_are_summed_in_f32() {
    // 1 + 2⁻⁹ is 1 in bf16 (8 significant bits): summed in bf16 the second micro-batch's
    // gradient would vanish
    let w = Tensor::zeros([4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let mut opt = AdamW::new(
        vec![("w".into(), w.shallow_clone(), 0)],
        adamw_config(&[(0.1, 0.0)]),
    )
    .unwrap();
    opt.keep_f32_masters().unwrap();
    let w16 = w.detach().to_kind(Kind::BFloat16).set_requires_grad(true);
    w.shallow_clone().set_data(&w16);
    assert_eq!(w.kind(), Kind::BFloat16);
    for g in [1.0, 1.0 / 512.0] {
        (&w * g).sum(Kind::Float).backward();
        opt.accumulate_micro_batch().unwrap();
        assert_eq!(w.grad().abs().sum(Kind::Float).double_value(&[]), 0.0);
    }
    let norm = opt.clip_grad_norm(None).unwrap();
    let want = 2.0 * (1.0 + 1.0 / 512.0);
    assert!((norm - want).abs() < 1e-6, "norm {norm}, want {want}");
}
