//! The checkpointed node gives the gradients of an ordinary forward, replays randomness, and
//! turns a failing segment into an error.

use recompute::{checkpoint, Shared};
use tch::{Device, Kind, Tensor};

/// libtorch's generator is process-wide and the tests seed and draw from it: one at a time.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    RNG.lock().unwrap_or_else(|e| e.into_inner())
}

struct Block {
    w1: Tensor,
    w2: Tensor,
}

impl Block {
    fn new() -> Self {
        let w = |r, c| Tensor::randn([r, c], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        Self {
            w1: w(8, 16),
            w2: w(16, 8),
        }
    }

    fn forward(&self, x: &Tensor, dropout: bool) -> Tensor {
        let h = x.matmul(&self.w1).gelu("none");
        let h = if dropout { h.dropout(0.5, true) } else { h };
        x + h.matmul(&self.w2).tanh()
    }
}

fn blocks(n: usize) -> Vec<Shared<Block>> {
    tch::manual_seed(7);
    (0..n).map(|_| Shared::new(Block::new())).collect()
}

/// The loss of three blocks in a chain, each checkpointed or not, and the gradients of the
/// input and of every weight.
fn grads(stack: &[Shared<Block>], checkpointed: bool, dropout: bool) -> (f64, Vec<Tensor>) {
    for b in stack {
        for w in [&b.w1, &b.w2] {
            let mut g = w.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }
    tch::manual_seed(11);
    let x = Tensor::randn([4, 8], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let mut h = x.shallow_clone();
    for b in stack {
        h = if checkpointed {
            let b = b.clone();
            checkpoint(&[&h], 1, move |xs| Ok(vec![b.forward(&xs[0], dropout)]))
                .unwrap()
                .remove(0)
        } else {
            b.forward(&h, dropout)
        };
    }
    let loss = h.square().sum(Kind::Float);
    loss.backward();
    let mut out = vec![x.grad()];
    for b in stack {
        out.push(b.w1.grad().copy());
        out.push(b.w2.grad().copy());
    }
    (loss.double_value(&[]), out)
}

fn max_rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = b.abs().max().double_value(&[]).max(1e-30);
    (a - b).abs().max().double_value(&[]) / scale
}

#[test]
fn gradients_equal_the_ordinary_backward() {
    let _rng = rng_lock();
    let stack = blocks(3);
    let (plain_loss, plain) = grads(&stack, false, false);
    let (ck_loss, ck) = grads(&stack, true, false);
    assert_eq!(plain_loss, ck_loss);
    for (i, (a, b)) in ck.iter().zip(&plain).enumerate() {
        let d = max_rel_diff(a, b);
        assert!(d <= 1e-6, "gradient {i}: max relative difference {d}");
    }
}

#[test]
fn randomness_inside_a_segment_is_replayed() {
    let _rng = rng_lock();
    let stack = blocks(3);
    let (plain_loss, plain) = grads(&stack, false, true);
    let (ck_loss, ck) = grads(&stack, true, true);
    assert_eq!(plain_loss, ck_loss);
    for (i, (a, b)) in ck.iter().zip(&plain).enumerate() {
        let d = max_rel_diff(a, b);
        assert!(
            d <= 1e-6,
            "gradient {i} with dropout: max relative difference {d}"
        );
    }
    // the recompute did not advance the generator: what comes next is what comes next
    // without checkpointing
    tch::manual_seed(3);
    let _ = grads(&stack, false, true);
    let after_plain = Tensor::randn([4], (Kind::Float, Device::Cpu));
    tch::manual_seed(3);
    let _ = grads(&stack, true, true);
    let after_ck = Tensor::randn([4], (Kind::Float, Device::Cpu));
    assert_eq!(max_rel_diff(&after_ck, &after_plain), 0.0);
}

#[test]
fn weights_get_gradients_when_no_input_requires_one() {
    let _rng = rng_lock();
    let stack = blocks(1);
    let x = Tensor::randn([4, 8], (Kind::Float, Device::Cpu));
    let b = stack[0].clone();
    let y = checkpoint(&[&x], 1, move |xs| Ok(vec![b.forward(&xs[0], false)])).unwrap();
    y[0].sum(Kind::Float).backward();
    let g = stack[0].w1.grad();
    assert!(g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0);
}

#[test]
fn several_inputs_and_outputs_route_their_gradients() {
    let _rng = rng_lock();
    let a = Tensor::randn([3, 5], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let b = Tensor::randn([3, 5], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let f = |xs: &[Tensor]| vec![(&xs[0] * &xs[1]).sin(), xs[0].exp() + &xs[1]];
    let run = |ck: bool| {
        for t in [&a, &b] {
            let mut g = t.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let outs = if ck {
            checkpoint(&[&a, &b], 2, move |xs| Ok(f(xs))).unwrap()
        } else {
            f(&[a.shallow_clone(), b.shallow_clone()])
        };
        // only the first output is used: the second's gradient is zero
        (outs[0].sum(Kind::Float) * 2.0).backward();
        (a.grad().copy(), b.grad().copy())
    };
    let (pa, pb) = run(false);
    let (ca, cb) = run(true);
    assert!(max_rel_diff(&ca, &pa) <= 1e-6 && max_rel_diff(&cb, &pb) <= 1e-6);
}

#[test]
fn a_failing_segment_is_an_error_naming_it() {
    let _rng = rng_lock();
    let x = Tensor::ones([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let e = checkpoint(&[&x], 1, |_| Err("layer 3: bad shape".to_string())).unwrap_err();
    assert!(e.to_string().contains("layer 3: bad shape"), "{e}");
    let e = checkpoint(&[&x], 1, |_| panic!("boom in segment")).unwrap_err();
    assert!(e.to_string().contains("boom in segment"), "{e}");
    let e = checkpoint(&[&x], 2, |xs| Ok(vec![xs[0].shallow_clone()])).unwrap_err();
    assert!(e.to_string().contains("expects 2"), "{e}");
}

#[test]
fn without_autograd_it_is_the_plain_function() {
    let _rng = rng_lock();
    let _guard = tch::no_grad_guard();
    let x = Tensor::ones([2], (Kind::Float, Device::Cpu));
    let y = checkpoint(&[&x], 1, |xs| Ok(vec![&xs[0] * 3.0])).unwrap();
    assert_eq!(y[0].double_value(&[0]), 3.0);
    assert!(!y[0].requires_grad());
}
