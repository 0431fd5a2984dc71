//! The flow-matching DiT action head and its sampler: Euler exactness, the K/V cache, the context
//! mask, time sampling, the masked loss and its gradients, a tiny overfit, input checks.

use policy::action_head::{ActionHead, DitConfig};
use policy::flow_matching::{euler, flow_matching_loss, sample_actions, sample_time};
use policy::{PolicyError, Rng};
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

const CPU: Device = Device::Cpu;
const F32: (Kind, Device) = (Kind::Float, Device::Cpu);

/// libtorch's generator is process-wide and the test harness runs tests on parallel threads:
/// every test holds this lock so `manual_seed` really fixes its draws.
fn rng_lock() -> MutexGuard<'static, ()> {
    static RNG: Mutex<()> = Mutex::new(());
    RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn tiny(layers: i64) -> DitConfig {
    DitConfig {
        layers,
        ..DitConfig::preset("tiny").unwrap()
    }
}

fn build(cfg: &DitConfig, vlm: i64, action: i64, state: Option<i64>) -> (nn::VarStore, ActionHead) {
    let vs = nn::VarStore::new(CPU);
    let head = ActionHead::new(vs.root() / "action_head", cfg, vlm, action, state).unwrap();
    (vs, head)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// `[B, S]` mask with `real[b]` real tokens; `left` pads at the front instead of the back.
fn padding_mask(len: i64, real: &[i64], left: &[bool]) -> Tensor {
    let rows: Vec<Tensor> = real
        .iter()
        .zip(left)
        .map(|(&n, &l)| {
            let pos = Tensor::arange(len, (Kind::Int64, CPU));
            if l {
                pos.ge(len - n)
            } else {
                pos.lt(n)
            }
        })
        .collect();
    Tensor::stack(&rows, 0).to_kind(Kind::Int64)
}

fn expect_err<T>(r: policy::Result<T>, words: &[&str]) -> String {
    let msg = match r {
        Ok(_) => panic!("expected an error mentioning {words:?}"),
        Err(e) => e.to_string(),
    };
    for w in words {
        assert!(msg.contains(w), "error `{msg}` does not mention `{w}`");
    }
    msg
}

#[test]
fn presets_and_validation() {
    let _rng = rng_lock();
    let b = DitConfig::preset("dit-b").unwrap();
    assert_eq!(
        (b.layers, b.heads, b.head_dim, b.width()),
        (16, 12, 64, 768)
    );
    assert_eq!(
        (b.future_tokens, b.max_horizon, b.output_dim),
        (32, 1024, 1024)
    );
    let l = DitConfig::preset("dit-l").unwrap();
    assert_eq!(
        (l.layers, l.heads, l.head_dim, l.width()),
        (16, 32, 48, 1536)
    );
    let t = DitConfig::preset("tiny").unwrap();
    assert_eq!((t.layers, t.width(), t.max_horizon), (2, 32, 32));
    for cfg in [&b, &l, &t] {
        cfg.validate().unwrap();
        let json = serde_json::to_string(cfg).unwrap();
        assert_eq!(&serde_json::from_str::<DitConfig>(&json).unwrap(), cfg);
    }
    let msg = expect_err(
        DitConfig::preset("dit-xl"),
        &["dit-xl", "dit-b", "dit-l", "tiny"],
    );
    println!("unknown preset: {msg}");
    let bad = DitConfig {
        heads: 0,
        ..t.clone()
    };
    expect_err(bad.validate(), &["heads"]);
    let bad = DitConfig {
        future_tokens: -1,
        ..t.clone()
    };
    expect_err(bad.validate(), &["future_tokens"]);
    let bad = DitConfig {
        max_horizon: 0,
        ..t.clone()
    };
    expect_err(bad.validate(), &["max_horizon"]);
    let bad = DitConfig {
        heads: 1,
        head_dim: 7,
        ..t
    };
    expect_err(bad.validate(), &["even"]);
}

#[test]
fn euler_is_exact_on_analytic_flows() {
    let _rng = rng_lock();
    tch::manual_seed(0);
    let a0 = Tensor::randn([2, 3, 4], F32);
    let c = Tensor::randn([2, 3, 4], F32);
    for k in [1, 2, 3, 4, 7, 10] {
        // Constant velocity: every step adds c/K, K of them.
        let out = euler(&a0, k, |_, _| Ok(c.shallow_clone())).unwrap();
        let err = max_abs_diff(&out, &(&a0 + &c));
        assert!(err <= 1e-6, "constant flow, K={k}: error {err}");
        // v = t·c: Σ_k (k/K)·c/K = c·(K−1)/(2K), the left Riemann sum of ∫ t dt.
        let mut times = Vec::new();
        let out = euler(&a0, k, |_, t| {
            times.push(t);
            Ok(&c * t)
        })
        .unwrap();
        let want = &a0 + &c * ((k - 1) as f64 / (2 * k) as f64);
        let err = max_abs_diff(&out, &want);
        assert!(err <= 1e-6, "linear flow, K={k}: error {err}");
        let expected: Vec<f64> = (0..k).map(|i| i as f64 / k as f64).collect();
        assert_eq!(times, expected);
    }
    expect_err(euler(&a0, 0, |_, _| Ok(c.shallow_clone())), &["step"]);
    let wrong = Tensor::zeros([2, 3, 5], F32);
    expect_err(
        euler(&a0, 2, |_, _| Ok(wrong.shallow_clone())),
        &["velocity has shape"],
    );
}

#[test]
fn cached_keys_values_match_recomputation() {
    let _rng = rng_lock();
    tch::manual_seed(1);
    // Four blocks: two cross-attending (two cached K/V pairs), two self-attending.
    let cfg = tiny(4);
    let (b, s, d_vlm, h, a, sd) = (3, 9, 24, 6, 7, 5);
    let (_vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let mask = padding_mask(s, &[9, 6, 4], &[false, false, true]);
    let noisy = Tensor::randn([b, h, a], F32);
    let t = Tensor::rand([b], F32);
    let state = Tensor::randn([b, sd], F32);

    let ctx = head.context(&h_vlm, Some(&mask)).unwrap();
    assert_eq!((ctx.batch(), ctx.len()), (b, s));
    let cached = head.velocity(&ctx, &noisy, &t, Some(&state)).unwrap();
    assert_eq!(cached.size(), [b, h, a]);
    let uncached = head
        .velocity_uncached(&h_vlm, Some(&mask), &noisy, &t, Some(&state))
        .unwrap();
    let err = max_abs_diff(&cached, &uncached);
    println!("velocity cached vs uncached: max |Δ| = {err:.3e}");
    assert!(err <= 1e-5, "cached and uncached velocity differ by {err}");
    assert!(cached.abs().max().double_value(&[]) > 0.0);

    // A context from other features must not give the same answer (the cache is really used).
    let other = head
        .context(&Tensor::randn([b, s, d_vlm], F32), Some(&mask))
        .unwrap();
    let v_other = head.velocity(&other, &noisy, &t, Some(&state)).unwrap();
    assert!(max_abs_diff(&cached, &v_other) > 1e-5);

    // A tiled context on tiled inputs gives the tiled velocity.
    let ctx2 = ctx.repeat(2).unwrap();
    assert_eq!(ctx2.batch(), 2 * b);
    let v2 = head
        .velocity(
            &ctx2,
            &noisy.repeat([2, 1, 1]),
            &t.repeat([2]),
            Some(&state.repeat([2, 1])),
        )
        .unwrap();
    let err = max_abs_diff(&v2, &cached.repeat([2, 1, 1]));
    assert!(err <= 1e-5, "repeated context differs by {err}");
    expect_err(ctx.repeat(0), &["repeat"]);
}

#[test]
fn sampler_with_cache_matches_uncached_sampler() {
    let _rng = rng_lock();
    tch::manual_seed(2);
    let cfg = tiny(4);
    let (b, s, d_vlm, h, a, sd, k) = (2, 7, 24, 8, 7, 5, 4);
    let (_vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let mask = padding_mask(s, &[7, 5], &[false, false]);
    let state = Tensor::randn([b, sd], F32);
    let ctx = head.context(&h_vlm, Some(&mask)).unwrap();

    let cached = sample_actions(&head, &ctx, Some(&state), h, k, &mut Rng::new(11)).unwrap();
    assert_eq!(cached.size(), [b, h, a]);

    let reference = tch::no_grad(|| {
        let a0 = Rng::new(11).normal(&[b, h, a]).unwrap();
        euler(&a0, k, |x, t| {
            let t = Tensor::full([b], t, F32);
            head.velocity_uncached(&h_vlm, Some(&mask), x, &t, Some(&state))
        })
        .unwrap()
    });
    let err = max_abs_diff(&cached, &reference);
    println!("sample_actions cached vs uncached sampler: max |Δ| = {err:.3e}");
    assert!(
        err <= 1e-5,
        "cached sampler differs from the uncached one by {err}"
    );

    // Another seed draws other noise, so the comparison above is not vacuous.
    let other = sample_actions(&head, &ctx, Some(&state), h, k, &mut Rng::new(12)).unwrap();
    assert!(max_abs_diff(&cached, &other) > 1e-3);
}

/// The sampler's plan (time terms of all K steps in one batch, prefix and position embedding
/// once per chunk) gives the velocity of the per-call path at every step, with and without
/// state and future tokens, in f32 and bf16.
#[test]
fn planned_velocity_matches_velocity_at_every_step() {
    let _rng = rng_lock();
    tch::manual_seed(4);
    let (s, d_vlm, h, a, k) = (6, 24, 5, 7, 4);
    // one sample too: its time terms are one row per step, a different matmul path
    for (cfg, sd, real, left) in [
        (tiny(3), Some(5), vec![6, 4], vec![false, true]),
        (
            DitConfig {
                future_tokens: 0,
                ..tiny(2)
            },
            None,
            vec![5],
            vec![false],
        ),
    ] {
        let b = real.len() as i64;
        let (mut vs, head) = build(&cfg, d_vlm, a, sd);
        let h_vlm = Tensor::randn([b, s, d_vlm], F32);
        let mask = padding_mask(s, &real, &left);
        let state = sd.map(|d| Tensor::randn([b, d], F32));
        for kind in [Kind::Float, Kind::BFloat16] {
            if kind == Kind::BFloat16 {
                vs.bfloat16();
            }
            let ctx = head.context(&h_vlm, Some(&mask)).unwrap();
            let plan = head.euler_plan(&ctx, state.as_ref(), h, k).unwrap();
            assert_eq!(plan.steps(), k);
            let mut worst: f64 = 0.0;
            for step in 0..k {
                let noisy = Tensor::randn([b, h, a], F32).to_kind(kind);
                let t = Tensor::full([b], step as f64 / k as f64, F32);
                let v = head.velocity(&ctx, &noisy, &t, state.as_ref()).unwrap();
                let planned = head.planned_velocity(&ctx, &plan, &noisy, step).unwrap();
                assert_eq!(planned.kind(), kind);
                let scale = v
                    .to_kind(Kind::Float)
                    .abs()
                    .max()
                    .double_value(&[])
                    .max(1.0);
                let err = max_abs_diff(&planned.to_kind(Kind::Float), &v.to_kind(Kind::Float));
                worst = worst.max(err / scale);
            }
            println!("planned vs per-call velocity (B = {b}, {kind:?}): max rel |Δ| {worst:.2e}");
            let bound = if kind == Kind::Float { 1e-5 } else { 2e-2 };
            assert!(
                worst <= bound,
                "planned velocity differs by {worst} ({kind:?})"
            );
            let noisy = Tensor::zeros([b, h, a], F32);
            expect_err(head.planned_velocity(&ctx, &plan, &noisy, k), &["step"]);
            let wrong = Tensor::zeros([b, h + 1, a], F32);
            expect_err(head.planned_velocity(&ctx, &plan, &wrong, 0), &["plan"]);
        }
        // the plan validates once what the per-call path validates every step
        let ctx = head.context(&h_vlm, None).unwrap();
        expect_err(head.euler_plan(&ctx, state.as_ref(), h, 0), &["step"]);
        expect_err(
            head.euler_plan(&ctx, state.as_ref(), cfg.max_horizon + 1, k),
            &["horizon"],
        );
        if sd.is_some() {
            expect_err(head.euler_plan(&ctx, None, h, k), &["missing state"]);
        }
    }
}

#[test]
fn context_mask_hides_padding() {
    let _rng = rng_lock();
    tch::manual_seed(3);
    let cfg = tiny(2);
    let (b, s, d_vlm, h, a) = (2, 8, 24, 5, 7);
    let (_vs, head) = build(&cfg, d_vlm, a, None);
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let mask = padding_mask(s, &[6, 3], &[false, true]);
    let pad = mask.eq(0).to_kind(Kind::Float).unsqueeze(-1);
    let noisy = Tensor::randn([b, h, a], F32);
    let t = Tensor::from_slice(&[0.3f32, 0.8]);

    let velocity = |feats: &Tensor, m: Option<&Tensor>| {
        let ctx = head.context(feats, m).unwrap();
        head.velocity(&ctx, &noisy, &t, None).unwrap()
    };
    let base = velocity(&h_vlm, Some(&mask));
    // Large changes at the pad positions only.
    let at_pads = &h_vlm + Tensor::randn([b, s, d_vlm], F32) * 10.0 * &pad;
    let err = max_abs_diff(&base, &velocity(&at_pads, Some(&mask)));
    println!("velocity change from pad positions: {err:.3e}");
    assert!(err <= 1e-6, "pad positions changed the velocity by {err}");
    let err = max_abs_diff(
        &base,
        &head
            .velocity_uncached(&at_pads, Some(&mask), &noisy, &t, None)
            .unwrap(),
    );
    assert!(
        err <= 1e-5,
        "pad positions changed the uncached velocity by {err}"
    );

    // Without the mask the same change shows: the mask is what hides it.
    let unmasked = max_abs_diff(&velocity(&h_vlm, None), &velocity(&at_pads, None));
    assert!(
        unmasked > 1e-4,
        "unmasked pad change only moved the velocity by {unmasked}"
    );

    // Changing one real token of each sample changes that sample's velocity.
    let real_pos = Tensor::zeros([b, s, 1], F32);
    let _ = real_pos.narrow(0, 0, 1).narrow(1, 2, 1).fill_(1.0);
    let _ = real_pos.narrow(0, 1, 1).narrow(1, 6, 1).fill_(1.0);
    let at_real = &h_vlm + Tensor::randn([b, s, d_vlm], F32) * &real_pos;
    let moved = velocity(&at_real, Some(&mask));
    for i in 0..b {
        let d = max_abs_diff(&base.get(i), &moved.get(i));
        println!("velocity change from a real position, sample {i}: {d:.3e}");
        assert!(
            d > 1e-4,
            "a real token of sample {i} did not change its velocity ({d})"
        );
    }
}

#[test]
fn training_time_distribution() {
    let _rng = rng_lock();
    let n = 20000;
    let t = sample_time(&mut Rng::new(4), n, CPU).unwrap();
    assert_eq!(t.size(), [n]);
    assert_eq!(t.kind(), Kind::Float);
    let (lo, hi) = (t.min().double_value(&[]), t.max().double_value(&[]));
    assert!(lo >= 0.0 && hi <= 1.0, "times span [{lo}, {hi}]");
    let mean = t.mean(Kind::Double).double_value(&[]);
    // E[(0.999 − X)/0.999] with E[X] = α/(α+β) = 0.6.
    let want = (0.999 - 0.6) / 0.999;
    println!("sample_time: {n} draws in [{lo:.4}, {hi:.4}], mean {mean:.4} (analytic {want:.4})");
    assert!((mean - want).abs() < 0.01, "mean {mean}, analytic {want}");
    // Beta(1.5, 1) leans to 1, so t leans to the noise end: P(t < 0.5) = 1 − (0.4995)^1.5 ≈ 0.647.
    let below = t
        .lt(0.5)
        .to_kind(Kind::Double)
        .mean(Kind::Double)
        .double_value(&[]);
    assert!((below - 0.647).abs() < 0.02, "P(t < 0.5) = {below}");
    assert_eq!(
        max_abs_diff(&t, &sample_time(&mut Rng::new(4), n, CPU).unwrap()),
        0.0
    );
    let other = sample_time(&mut Rng::new(5), n, CPU).unwrap();
    assert!(max_abs_diff(&t, &other) > 0.1, "another seed, other times");
    expect_err(sample_time(&mut Rng::new(4), 0, CPU), &["batch"]);
}

#[test]
fn loss_ignores_masked_steps() {
    let _rng = rng_lock();
    tch::manual_seed(5);
    let cfg = tiny(2);
    let (b, s, d_vlm, h, a, sd) = (3, 6, 24, 8, 7, 5);
    let (_vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let ctx = head
        .context(&Tensor::randn([b, s, d_vlm], F32), None)
        .unwrap();
    let state = Tensor::randn([b, sd], F32);
    let actions = Tensor::rand([b, h, a], F32) * 2.0 - 1.0;
    // Episodes end after 8, 5 and 2 steps.
    let mask = padding_mask(h, &[8, 5, 2], &[false, false, false]);
    let padf = mask.eq(0).to_kind(Kind::Float).unsqueeze(-1);

    let loss = |acts: &Tensor, seed: u64, repeats: i64| {
        let mut rng = Rng::new(seed);
        flow_matching_loss(&head, &ctx, acts, &mask, Some(&state), repeats, &mut rng)
            .unwrap()
            .double_value(&[])
    };
    for repeats in [1, 3] {
        let base = loss(&actions, 7, repeats);
        let at_pads = &actions + Tensor::randn([b, h, a], F32) * 5.0 * &padf;
        let padded = loss(&at_pads, 7, repeats);
        println!("loss (repeats {repeats}): {base:.6}, with changed padding {padded:.6}");
        assert!(
            (base - padded).abs() <= 1e-6,
            "padding changed the loss: {base} vs {padded}"
        );
        let real = &actions + Tensor::randn([b, h, a], F32) * 0.5 * (1.0 - &padf);
        let moved = loss(&real, 7, repeats);
        assert!(
            (base - moved).abs() > 1e-4,
            "real steps did not change the loss"
        );
        assert!(base.is_finite() && base > 0.0);
    }

    // Nothing real: zero, but still differentiable.
    let none = Tensor::zeros([b, h], (Kind::Int64, CPU));
    let zero = flow_matching_loss(
        &head,
        &ctx,
        &actions,
        &none,
        Some(&state),
        2,
        &mut Rng::new(0),
    )
    .unwrap();
    assert_eq!(zero.size(), Vec::<i64>::new());
    assert_eq!(zero.double_value(&[]), 0.0);
    assert!(zero.requires_grad());
    zero.backward();
}

#[test]
fn gradients_reach_every_parameter() {
    let _rng = rng_lock();
    tch::manual_seed(6);
    // with the optional norm3 affine, so that it is covered too (dropout on, as in training)
    let cfg = DitConfig {
        norm_elementwise_affine: true,
        ..tiny(4)
    };
    let (b, s, d_vlm, h, a, sd) = (3, 7, 24, 6, 7, 5);
    let (vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let ctx = head
        .context(
            &h_vlm,
            Some(&padding_mask(s, &[7, 4, 5], &[false, true, false])),
        )
        .unwrap();
    let actions = Tensor::randn([b, h, a], F32);
    let mask = padding_mask(h, &[6, 6, 3], &[false, false, false]);
    let state = Tensor::randn([b, sd], F32);
    let mut rng = Rng::new(6);
    let loss = flow_matching_loss(&head, &ctx, &actions, &mask, Some(&state), 2, &mut rng).unwrap();
    loss.backward();

    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|x, y| x.0.cmp(&y.0));
    let must_have = [
        "action_head.model.timestep_encoder.timestep_embedder.linear_1.weight",
        "action_head.model.transformer_blocks.0.attn1.to_k.weight",
        "action_head.model.transformer_blocks.1.attn1.to_q.weight",
        "action_head.model.transformer_blocks.3.ff.net.0.proj.weight",
        "action_head.model.transformer_blocks.2.norm1.linear.weight",
        "action_head.model.transformer_blocks.2.norm3.weight",
        "action_head.model.transformer_blocks.2.attn1.to_out.0.bias",
        "action_head.model.proj_out_1.weight",
        "action_head.model.proj_out_2.weight",
        "action_head.action_encoder.layer3.weight",
        "action_head.state_encoder.layer1.weight",
        "action_head.action_decoder.layer2.bias",
        "action_head.future_tokens.weight",
        "action_head.position_embedding.weight",
    ];
    let names: Vec<&str> = vars.iter().map(|(n, _)| n.as_str()).collect();
    for name in must_have {
        assert!(names.contains(&name), "no parameter `{name}` in {names:?}");
    }
    // Cross blocks read H_vlm (vlm_dim wide), self blocks read the tokens.
    assert_eq!(
        vs.variables()["action_head.model.transformer_blocks.0.attn1.to_k.weight"].size(),
        [cfg.width(), d_vlm]
    );
    assert_eq!(
        vs.variables()["action_head.model.transformer_blocks.1.attn1.to_k.weight"].size(),
        [cfg.width(), cfg.width()]
    );

    for (name, var) in &vars {
        assert!(var.requires_grad(), "{name} is not trainable");
        let grad = var.grad();
        assert!(grad.defined(), "{name} got no gradient");
        let norm = grad.norm().double_value(&[]);
        if name.ends_with("to_k.bias") {
            // q·b_k is the same for every key, and softmax ignores a per-row constant.
            assert!(
                norm < 1e-6,
                "{name}: key bias gradient should vanish, got {norm}"
            );
        } else {
            assert!(norm > 0.0, "{name} has a zero gradient");
        }
    }
    // Only the first `h` position rows are used.
    let pos = vs.variables()["action_head.position_embedding.weight"].grad();
    assert!(pos.narrow(0, 0, h).norm().double_value(&[]) > 0.0);
    assert_eq!(
        pos.narrow(0, h, cfg.max_horizon - h)
            .abs()
            .max()
            .double_value(&[]),
        0.0
    );
    println!(
        "{} parameter tensors, all reached by the gradient",
        vars.len()
    );
}

#[test]
fn tiny_head_overfits() {
    let _rng = rng_lock();
    let start = Instant::now();
    tch::manual_seed(7);
    // no dropout: overfitting one batch measures capacity, not regularisation
    let cfg = DitConfig {
        dropout: 0.0,
        ..tiny(2)
    };
    let (b, s, d_vlm, h, a, sd) = (4, 10, 24, 8, 7, 5);
    let (vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let vlm_mask = padding_mask(s, &[10, 8, 10, 6], &[false, false, true, false]);
    let actions = Tensor::rand([b, h, a], F32) * 2.0 - 1.0;
    let action_mask = Tensor::ones([b, h], (Kind::Int64, CPU));
    let state = Tensor::randn([b, sd], F32);
    let mut opt = nn::AdamW::default().build(&vs, 1e-3).unwrap();

    // 16 noise draws per sample keep the per-step loss steady enough to compare.
    let (steps, repeats) = (300, 16);
    let mut losses = Vec::with_capacity(steps);
    let mut rng = Rng::new(7);
    for _ in 0..steps {
        let ctx = head.context(&h_vlm, Some(&vlm_mask)).unwrap();
        let loss = flow_matching_loss(
            &head,
            &ctx,
            &actions,
            &action_mask,
            Some(&state),
            repeats,
            &mut rng,
        )
        .unwrap();
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    let first = losses[0];
    let last: f64 = losses[steps - 20..].iter().sum::<f64>() / 20.0;
    let train_time = start.elapsed();

    let ctx = head.context(&h_vlm, Some(&vlm_mask)).unwrap();
    let sampled = sample_actions(&head, &ctx, Some(&state), h, 4, &mut rng).unwrap();
    let err = (&sampled - &actions).abs();
    let (max_err, mean_err) = (
        err.max().double_value(&[]),
        err.mean(Kind::Float).double_value(&[]),
    );
    println!(
        "overfit: loss {first:.4} -> {last:.4} (mean of last 20, {:.1}% drop) in {steps} steps \
         (repeats {repeats}), {:.2?}; sample_actions K=4: max |err| {max_err:.4}, mean |err| \
         {mean_err:.4}; total {:.2?}",
        100.0 * (1.0 - last / first),
        train_time,
        start.elapsed()
    );
    assert!(last <= 0.1 * first, "loss only fell from {first} to {last}");
    // Seeds 1..=5 and 7 give mean 0.053..0.064 and max 0.21..0.60 (targets span [-1, 1]).
    assert!(
        mean_err < 0.12,
        "sampled actions off by {mean_err} on average"
    );
    assert!(max_err < 0.75, "sampled actions off by up to {max_err}");
}

#[test]
fn bad_inputs_are_named() {
    let _rng = rng_lock();
    tch::manual_seed(8);
    let cfg = tiny(2);
    let (b, s, d_vlm, h, a, sd) = (2, 5, 24, 4, 7, 5);
    let (_vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let (_vs2, stateless) = build(&cfg, d_vlm, a, None);
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let ctx = head.context(&h_vlm, None).unwrap();
    let noisy = Tensor::randn([b, h, a], F32);
    let t = Tensor::rand([b], F32);
    let state = Tensor::randn([b, sd], F32);

    let wrong_a = Tensor::randn([b, h, a + 1], F32);
    println!(
        "{}",
        expect_err(
            head.velocity(&ctx, &wrong_a, &t, Some(&state)),
            &["action dim", "7"]
        )
    );
    println!(
        "{}",
        expect_err(head.velocity(&ctx, &noisy, &t, None), &["missing state"])
    );
    let sctx = stateless.context(&h_vlm, None).unwrap();
    expect_err(
        stateless.velocity(&sctx, &noisy, &t, Some(&state)),
        &["unexpected state"],
    );
    expect_err(
        head.velocity(&ctx, &noisy, &t, Some(&Tensor::randn([b, sd + 1], F32))),
        &["state has shape", "state_dim 5"],
    );
    let long = Tensor::randn([b, cfg.max_horizon + 1, a], F32);
    println!(
        "{}",
        expect_err(
            head.velocity(&ctx, &long, &t, Some(&state)),
            &["horizon 33", "max_horizon"]
        )
    );
    let rng = &mut Rng::new(0);
    expect_err(
        sample_actions(&head, &ctx, Some(&state), cfg.max_horizon + 1, 4, rng),
        &["horizon", "max_horizon"],
    );
    expect_err(
        sample_actions(&head, &ctx, Some(&state), h, 0, rng),
        &["step"],
    );
    expect_err(
        head.velocity(
            &ctx,
            &Tensor::randn([b + 1, h, a], F32),
            &Tensor::rand([b + 1], F32),
            Some(&state),
        ),
        &["batch"],
    );
    expect_err(
        head.velocity(&ctx, &noisy, &Tensor::rand([b, 1], F32), Some(&state)),
        &["time has shape"],
    );
    expect_err(
        head.velocity(
            &ctx,
            &noisy,
            &Tensor::from_slice(&[0.5f32, 1.5]),
            Some(&state),
        ),
        &["[0, 1]"],
    );
    expect_err(
        head.context(&Tensor::randn([b, s, d_vlm + 1], F32), None),
        &["VLM features"],
    );
    expect_err(
        head.context(&h_vlm, Some(&Tensor::ones([b, s + 1], (Kind::Int64, CPU)))),
        &["mask has shape"],
    );
    let empty_row = padding_mask(s, &[5, 0], &[false, false]);
    expect_err(
        head.context(&h_vlm, Some(&empty_row)),
        &["no real token", "sample 1"],
    );

    let actions = Tensor::randn([b, h, a], F32);
    let amask = Tensor::ones([b, h], (Kind::Int64, CPU));
    expect_err(
        flow_matching_loss(&head, &ctx, &actions, &amask, Some(&state), 0, rng),
        &["repeats"],
    );
    expect_err(
        flow_matching_loss(
            &head,
            &ctx,
            &actions,
            &Tensor::ones([b, h + 1], F32),
            Some(&state),
            1,
            rng,
        ),
        &["action mask"],
    );
    expect_err(
        flow_matching_loss(&head, &ctx, &wrong_a, &amask, Some(&state), 1, rng),
        &["actions have shape"],
    );
    expect_err(
        flow_matching_loss(&head, &ctx, &actions, &amask, None, 1, rng),
        &["missing state"],
    );

    // Construction errors name the field.
    let vs = nn::VarStore::new(CPU);
    let r = ActionHead::new(vs.root(), &cfg, d_vlm, 0, None);
    assert!(matches!(r, Err(PolicyError::Config { ref field, .. }) if field == "action_dim"));
    let r = ActionHead::new(vs.root() / "x", &cfg, 0, a, None);
    assert!(matches!(r, Err(PolicyError::Config { ref field, .. }) if field == "vlm_dim"));
    let r = ActionHead::new(vs.root() / "y", &cfg, d_vlm, a, Some(0));
    assert!(matches!(r, Err(PolicyError::Config { ref field, .. }) if field == "state_dim"));
}

#[test]
fn follows_the_varstore_kind() {
    let _rng = rng_lock();
    tch::manual_seed(9);
    let cfg = tiny(2);
    let (b, s, d_vlm, h, a) = (2, 5, 24, 4, 7);
    let (mut vs, head) = build(&cfg, d_vlm, a, None);
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let noisy = Tensor::randn([b, h, a], F32);
    let t = Tensor::from_slice(&[0.25f32, 0.75]);
    let ctx = head.context(&h_vlm, None).unwrap();
    let v32 = head.velocity(&ctx, &noisy, &t, None).unwrap();

    vs.bfloat16();
    assert_eq!(head.kind(), Kind::BFloat16);
    // f32 inputs are cast to the parameters' kind.
    let ctx = head.context(&h_vlm, None).unwrap();
    let v16 = head.velocity(&ctx, &noisy, &t, None).unwrap();
    assert_eq!(v16.kind(), Kind::BFloat16);
    let err = max_abs_diff(&v16.to_kind(Kind::Float), &v32);
    let scale = v32.abs().max().double_value(&[]);
    println!("bf16 vs f32 velocity: max |Δ| {err:.3e} (max |v| {scale:.3})");
    assert!(err < 0.05 * scale.max(1.0), "bf16 velocity off by {err}");
    let sampled = sample_actions(&head, &ctx, None, h, 4, &mut Rng::new(9)).unwrap();
    assert_eq!(sampled.kind(), Kind::BFloat16);
}

/// Training dropout (the reference's p = 0.2 with final dropout, the presets' default): the
/// drawn keep masks keep about 1 − p, a forward with them differs from eval mode and is
/// reproducible from the seed, masks of another shape are refused, a head with p = 0 draws none.
#[test]
fn dropout_masks_are_drawn_for_training_only() {
    let _rng = rng_lock();
    tch::manual_seed(5);
    let cfg = tiny(2);
    assert_eq!((cfg.dropout, cfg.final_dropout), (0.2, true));
    let (b, s, d_vlm, h, a, sd) = (3, 6, 24, 8, 7, 5);
    let (_vs, head) = build(&cfg, d_vlm, a, Some(sd));
    let h_vlm = Tensor::randn([b, s, d_vlm], F32);
    let ctx = head.context(&h_vlm, None).unwrap();
    let noisy = Tensor::randn([b, h, a], F32);
    let t = Tensor::rand([b], F32);
    let state = Tensor::randn([b, sd], F32);

    let masks = head
        .draw_dropout(b, h, &mut Rng::new(9))
        .unwrap()
        .expect("p = 0.2 draws masks");
    let kept = masks.kept_fraction().unwrap();
    println!("dropout p = 0.2: kept {kept:.4} of the entries");
    assert!((kept - 0.8).abs() < 0.01, "kept {kept}");
    let train = head
        .velocity_train(&ctx, &noisy, &t, Some(&state), Some(&masks))
        .unwrap();
    let again = head.draw_dropout(b, h, &mut Rng::new(9)).unwrap().unwrap();
    let same = head
        .velocity_train(&ctx, &noisy, &t, Some(&state), Some(&again))
        .unwrap();
    assert!(train.equal(&same), "same seed, same masks, same velocity");
    let eval = head.velocity(&ctx, &noisy, &t, Some(&state)).unwrap();
    assert!(
        max_abs_diff(&train, &eval) > 1e-3,
        "dropout changed nothing"
    );
    let unmasked = head
        .velocity_train(&ctx, &noisy, &t, Some(&state), None)
        .unwrap();
    assert!(unmasked.equal(&eval));

    let short = head
        .draw_dropout(b, h - 2, &mut Rng::new(9))
        .unwrap()
        .unwrap();
    expect_err(
        head.velocity_train(&ctx, &noisy, &t, Some(&state), Some(&short)),
        &["dropout masks"],
    );
    let plain = DitConfig {
        dropout: 0.0,
        ..tiny(2)
    };
    let (_vs, head) = build(&plain, d_vlm, a, Some(sd));
    let mut rng = Rng::new(9);
    assert!(head.draw_dropout(b, h, &mut rng).unwrap().is_none());
    assert_eq!(rng, Rng::new(9), "no dropout, nothing drawn");
    expect_err(
        ActionHead::new(
            nn::VarStore::new(CPU).root(),
            &DitConfig {
                dropout: 1.0,
                ..tiny(2)
            },
            d_vlm,
            a,
            None,
        ),
        &["dropout", "[0, 1)"],
    );
}
