//! Qwen3-VL parity against transformers 4.57.6 on the tiny golden checkpoint
//! (`python/goldens/make_goldens.py`): positions, vision tower, DeepStack, hidden states,
//! logits, gradients, greedy generation — all in f32 on the CPU.

mod common;

use common::{fixtures, max_abs_diff, max_abs_diff_masked, rel_diff, Golden, TOL};
use models::qwen3_vl::{GridThw, Qwen3Vl, VlInputs};
use tch::{Device, Kind, Tensor};

/// The tiny checkpoint, loaded per test (tch tensors are not `Sync`, and loading takes ms).
fn model() -> Qwen3Vl {
    Qwen3Vl::from_pretrained(&fixtures().join("qwen3vl_tiny"), Device::Cpu, Kind::Float)
        .expect("load tiny Qwen3-VL")
        .1
}

fn inputs(g: &Golden) -> VlInputs {
    let grids: Vec<GridThw> = g
        .i64_rows("image_grid_thw")
        .into_iter()
        .map(|r| [r[0], r[1], r[2]])
        .collect();
    VlInputs {
        input_ids: g.get("input_ids"),
        attention_mask: g.has("attention_mask").then(|| g.get("attention_mask")),
        pixel_values: Some(g.get("pixel_values")),
        image_grid_thw: grids,
    }
}

/// Positions, vision features, DeepStack features, hidden states and logits of one case.
fn check_forward(case: &str) {
    let _guard = tch::no_grad_guard();
    let g = Golden::load(case);
    let m = model();
    let inp = inputs(&g);
    let mask = inp.attention_mask.as_ref().map(|t| t.shallow_clone());

    let vision = m
        .visual
        .forward(inp.pixel_values.as_ref().unwrap(), &inp.image_grid_thw)
        .unwrap();
    let d_img = max_abs_diff(&vision.image_embeds, &g.get("image_embeds"));
    assert!(d_img <= TOL, "{case}: image_embeds max|Δ| {d_img:e}");
    for (i, ds) in vision.deepstack.iter().enumerate() {
        let d = max_abs_diff(ds, &g.get(&format!("deepstack_{i}")));
        assert!(d <= TOL, "{case}: deepstack_{i} max|Δ| {d:e}");
    }

    let out = m.forward(&inp).unwrap();
    // positions only matter at real tokens; pads get 1 on both sides anyway
    assert_eq!(
        Vec::<i64>::try_from(out.position_ids.flatten(0, -1)).unwrap(),
        Vec::<i64>::try_from(g.get("position_ids").flatten(0, -1)).unwrap(),
        "{case}: position_ids differ"
    );
    let deltas: Vec<i64> = g.get("rope_deltas").flatten(0, -1).try_into().unwrap();
    assert_eq!(out.rope_deltas, deltas, "{case}: rope deltas");

    let d_h = max_abs_diff_masked(
        &out.last_hidden_state,
        &g.get("last_hidden_state"),
        mask.as_ref(),
    );
    let logits = m.logits(&out.last_hidden_state).unwrap();
    let d_l = max_abs_diff_masked(&logits, &g.get("logits"), mask.as_ref());
    println!("{case}: image_embeds {d_img:.2e}, hidden {d_h:.2e}, logits {d_l:.2e}");
    assert!(d_h <= TOL, "{case}: last_hidden_state max|Δ| {d_h:e}");
    assert!(d_l <= TOL, "{case}: logits max|Δ| {d_l:e}");
}

#[test]
fn one_image_and_text() {
    check_forward("vl_single");
}

#[test]
fn batch_of_two_with_padding_and_different_image_sizes() {
    check_forward("vl_batch_pad");
}

#[test]
fn non_square_image() {
    check_forward("vl_nonsquare");
}

#[test]
fn two_images_in_one_prompt() {
    check_forward("vl_two_images");
}

#[test]
fn gradients_reach_input_embeddings_and_pixels() {
    let g = Golden::load("vl_grad");
    let m = model();
    let inp = inputs(&g);
    let embeds = m
        .embed_tokens(&inp.input_ids)
        .unwrap()
        .detach()
        .set_requires_grad(true);
    let pixels = g.get("pixel_values").set_requires_grad(true);
    let vision = m.visual.forward(&pixels, &inp.image_grid_thw).unwrap();
    let (positions, _) = m
        .position_ids(
            &inp.input_ids,
            inp.attention_mask.as_ref(),
            &inp.image_grid_thw,
        )
        .unwrap();
    let image_mask = inp.input_ids.eq(m.config.image_token_id);
    let hidden = m
        .forward_embeds(
            &embeds,
            Some((&image_mask, &vision)),
            &positions,
            inp.attention_mask.as_ref(),
            None,
        )
        .unwrap();
    let loss = (&hidden * g.get("loss_weight")).sum(Kind::Float);
    let d_loss = (loss.double_value(&[]) - g.get("loss").double_value(&[0])).abs();
    loss.backward();
    let r_emb = rel_diff(&embeds.grad(), &g.get("grad_inputs_embeds"));
    let r_pix = rel_diff(&pixels.grad(), &g.get("grad_pixel_values"));
    println!(
        "vl_grad: loss |Δ| {d_loss:.2e}, grad embeds rel {r_emb:.2e}, grad pixels rel {r_pix:.2e}"
    );
    assert!(d_loss <= 1e-3 * g.get("loss").abs().double_value(&[0]).max(1.0));
    assert!(r_emb <= TOL, "grad_inputs_embeds relative {r_emb:e}");
    assert!(r_pix <= TOL, "grad_pixel_values relative {r_pix:e}");
}

#[test]
fn greedy_generation_matches() {
    let g = Golden::load("vl_generate");
    let m = model();
    let inp = inputs(&g);
    let prompt_len = inp.input_ids.size()[1] as usize;
    let expected = g.i64_rows("generated_ids").remove(0);
    let new = m
        .generate_greedy(&inp, expected.len() - prompt_len, None)
        .unwrap();
    assert_eq!(new, expected[prompt_len..], "greedy ids differ");
}

#[test]
fn text_only_forward_uses_plain_positions() {
    let _guard = tch::no_grad_guard();
    let m = model();
    let ids = Tensor::from_slice(&[501i64, 10, 20, 30, 502]).unsqueeze(0);
    let inp = VlInputs {
        input_ids: ids,
        attention_mask: None,
        pixel_values: None,
        image_grid_thw: vec![],
    };
    let out = m.forward(&inp).unwrap();
    let pos: Vec<i64> = out.position_ids.flatten(0, -1).try_into().unwrap();
    assert_eq!(pos, [0, 1, 2, 3, 4].repeat(3));
    assert_eq!(out.rope_deltas, vec![0]);
}

#[test]
fn same_size_images_are_batched_like_separate_runs() {
    // several equal-size images take the batched attention path; it must equal one-by-one
    let _guard = tch::no_grad_guard();
    let g = Golden::load("vl_single");
    let m = model();
    let a = g.get("pixel_values");
    let b = &a * 0.5 - 0.1;
    let grid = [1, 4, 4];
    let both = m
        .visual
        .forward(&Tensor::cat(&[&a, &b], 0), &[grid, grid])
        .unwrap();
    let one = m.visual.forward(&a, &[grid]).unwrap();
    let two = m.visual.forward(&b, &[grid]).unwrap();
    let separate = Tensor::cat(&[&one.image_embeds, &two.image_embeds], 0);
    let d = max_abs_diff(&both.image_embeds, &separate);
    assert!(d <= 1e-5, "batched vs separate max|Δ| {d:e}");
    for (level, ds) in both.deepstack.iter().enumerate() {
        let sep = Tensor::cat(&[&one.deepstack[level], &two.deepstack[level]], 0);
        assert!(max_abs_diff(ds, &sep) <= 1e-5, "deepstack level {level}");
    }
}

#[test]
fn half_precision_checkpoints_load_and_stay_close() {
    let _guard = tch::no_grad_guard();
    let g = Golden::load("vl_single");
    let reference = g.get("last_hidden_state");
    let scale = reference.abs().max().double_value(&[]);
    for (kind, tol) in [(Kind::BFloat16, 0.05), (Kind::Half, 0.01)] {
        let (vs, m) =
            Qwen3Vl::from_pretrained(&fixtures().join("qwen3vl_tiny"), Device::Cpu, kind).unwrap();
        assert!(vs.variables().values().all(|t| t.kind() == kind));
        let mut inp = inputs(&g);
        inp.pixel_values = inp.pixel_values.map(|p| p.to_kind(kind));
        let out = m.forward(&inp).unwrap();
        assert_eq!(out.last_hidden_state.kind(), kind);
        let rel = max_abs_diff(&out.last_hidden_state, &reference) / scale;
        println!("{kind:?}: hidden max|Δ| / max|ref| = {rel:.2e}");
        assert!(rel <= tol, "{kind:?} relative error {rel:e}");
    }
}
