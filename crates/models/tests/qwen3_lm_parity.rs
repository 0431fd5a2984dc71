//! Qwen3 causal LM parity against transformers on the tiny golden checkpoints (written by
//! transformers 4.57.6 and by 5.27.1, whose `rope_parameters` layout differs): logits from
//! prefix vectors + token embeddings, teacher-forced cross-entropy, gradients through the frozen
//! weights into the prefix, greedy generation with a KV cache.

mod common;

use common::{fixtures, layouts, max_abs_diff_masked, rel_diff, Golden, TOL};
use models::qwen3::Qwen3Lm;
use std::path::Path;
use tch::{Device, Kind, Reduction, Tensor};

fn model_in(root: &Path) -> (tch::nn::VarStore, Qwen3Lm) {
    let (mut vs, lm) =
        Qwen3Lm::from_pretrained(&root.join("qwen3_tiny"), Device::Cpu, Kind::Float).unwrap();
    vs.freeze();
    (vs, lm)
}

fn model() -> (tch::nn::VarStore, Qwen3Lm) {
    model_in(&fixtures())
}

#[test]
fn prefix_logits_loss_and_gradient() {
    for (layout, root) in layouts() {
        check_prefix_logits(&root, layout);
    }
}

fn check_prefix_logits(root: &Path, layout: &str) {
    let (vs, lm) = model_in(root);
    let g = Golden::load_in(root, "lm_logits");
    let prefix = g.get("prefix_embeds").set_requires_grad(true);
    let tokens = lm.embed(&g.get("input_ids")).unwrap();
    let embeds = Tensor::cat(&[&prefix, &tokens], 1);
    let mask = g.get("attention_mask");
    let hidden = lm.forward_embeds(&embeds, Some(&mask), None).unwrap();
    let logits = lm.logits(&hidden).unwrap();
    let d_logits = max_abs_diff_masked(&logits, &g.get("logits"), Some(&mask));

    let labels = g.get("labels");
    let l = logits.size()[1];
    let v = logits.size()[2];
    let loss = logits
        .narrow(1, 0, l - 1)
        .reshape([-1, v])
        .cross_entropy_loss::<Tensor>(
            &labels.narrow(1, 1, l - 1).reshape([-1]),
            None,
            Reduction::Mean,
            -100,
            0.0,
        );
    let d_loss = (loss.double_value(&[]) - g.get("loss").double_value(&[0])).abs();
    loss.backward();
    let r_grad = rel_diff(&prefix.grad(), &g.get("grad_prefix_embeds"));
    println!(
        "lm_logits ({layout}): logits {d_logits:.2e}, loss {d_loss:.2e}, grad prefix rel {r_grad:.2e}"
    );
    assert!(d_logits <= TOL, "{layout}: logits max|Δ| {d_logits:e}");
    assert!(d_loss <= TOL, "{layout}: loss |Δ| {d_loss:e}");
    assert!(r_grad <= TOL, "{layout}: grad prefix relative {r_grad:e}");
    // frozen weights collect no gradient
    for (name, t) in vs.variables() {
        assert!(!t.grad().defined(), "frozen weight {name} got a gradient");
    }
}

#[test]
fn greedy_generation_matches() {
    for (layout, root) in layouts() {
        let (_vs, lm) = model_in(&root);
        let g = Golden::load_in(&root, "lm_generate");
        let ids = g.get("input_ids");
        let prompt_len = ids.size()[1] as usize;
        let expected = g.i64_rows("generated_ids").remove(0);
        let embeds = lm.embed(&ids).unwrap();
        let new = lm
            .generate_greedy(&embeds, expected.len() - prompt_len, None)
            .unwrap();
        assert_eq!(new, expected[prompt_len..], "{layout}: greedy ids differ");
    }
}

#[test]
fn kv_cache_chunks_equal_one_pass_and_reset_reuses_it() {
    let (_vs, lm) = model();
    let _guard = tch::no_grad_guard();
    let g = Golden::load("lm_generate");
    let embeds = lm.embed(&g.get("input_ids")).unwrap();
    let full = lm.forward_embeds(&embeds, None, None).unwrap();
    let n = embeds.size()[1];
    let split = n / 2;
    let mut cache = models::qwen3::KvCache::new(lm.model.num_layers());
    for _round in 0..2 {
        let _prefix = lm
            .forward_embeds(&embeds.narrow(1, 0, split), None, Some(&mut cache))
            .unwrap();
        assert_eq!(cache.seq_len(), split);
        let rest = lm
            .forward_embeds(&embeds.narrow(1, split, n - split), None, Some(&mut cache))
            .unwrap();
        assert_eq!(cache.seq_len(), n);
        let d = common::max_abs_diff(&rest, &full.narrow(1, split, n - split));
        assert!(d <= 1e-5, "cached chunk vs one pass max|Δ| {d:e}");
        cache.reset();
        assert_eq!(cache.seq_len(), 0);
    }
}
