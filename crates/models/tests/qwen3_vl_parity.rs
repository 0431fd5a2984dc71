//! Qwen3-VL parity against transformers on the tiny golden checkpoints
//! (`python/goldens/make_goldens.py`), one written by transformers 4.57.6 (`rope_theta` +
//! `rope_scaling`) and one by 5.27.1 (`rope_parameters`, vision θ 20000): positions, vision
//! tower, DeepStack, hidden states, logits, gradients, greedy generation — all in f32 on the CPU.

mod common;

use common::{fixtures, layouts, max_abs_diff, max_abs_diff_masked, rel_diff, Golden, TOL};
use models::qwen3_vl::{GridThw, Qwen3Vl, VlInputs};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// The tiny checkpoint, loaded per test (tch tensors are not `Sync`, and loading takes ms).
fn model_in(root: &Path) -> Qwen3Vl {
    Qwen3Vl::from_pretrained(&root.join("qwen3vl_tiny"), Device::Cpu, Kind::Float)
        .expect("load tiny Qwen3-VL")
        .1
}

fn model() -> Qwen3Vl {
    model_in(&fixtures())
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

/// Positions, vision features, DeepStack features, hidden states and logits of one case, in
/// both layouts.
fn check_forward(case: &str) {
    for (layout, root) in layouts() {
        check_forward_in(&root, &format!("{case} ({layout})"), case);
    }
}

fn check_forward_in(root: &Path, case: &str, golden: &str) {
    let _guard = tch::no_grad_guard();
    let g = Golden::load_in(root, golden);
    let m = model_in(root);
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
    // Positions only matter at real tokens (transformers 4.57 writes 1 at pads, 5.27 writes 0).
    let golden_pos = g.get("position_ids");
    let (ours, theirs) = match &mask {
        Some(m) => {
            let keep = m.ne(0).unsqueeze(0).expand_as(&golden_pos);
            (
                out.position_ids.masked_select(&keep),
                golden_pos.masked_select(&keep),
            )
        }
        None => (out.position_ids.flatten(0, -1), golden_pos.flatten(0, -1)),
    };
    assert_eq!(
        Vec::<i64>::try_from(ours).unwrap(),
        Vec::<i64>::try_from(theirs).unwrap(),
        "{case}: position_ids differ"
    );
    // rope_deltas = next position - sequence length. 4.57 takes the padded length L, 5.27 the
    // sample's own length n (its decode step adds n, not L); ours follow 4.57.
    let deltas: Vec<i64> = g.get("rope_deltas").flatten(0, -1).try_into().unwrap();
    let padding: Vec<i64> = match &mask {
        Some(m) if root.ends_with("tf5") => {
            let l = m.size()[1];
            let n: Vec<i64> = m
                .ne(0)
                .sum_dim_intlist(1, false, tch::Kind::Int64)
                .try_into()
                .unwrap();
            n.iter().map(|&n| l - n).collect()
        }
        _ => vec![0; deltas.len()],
    };
    let ours: Vec<i64> = out
        .rope_deltas
        .iter()
        .zip(&padding)
        .map(|(d, p)| d + p)
        .collect();
    assert_eq!(ours, deltas, "{case}: rope deltas");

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
    for (layout, root) in layouts() {
        check_gradients(&root, layout);
    }
}

fn check_gradients(root: &Path, layout: &str) {
    let g = Golden::load_in(root, "vl_grad");
    let m = model_in(root);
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
        "vl_grad ({layout}): loss |Δ| {d_loss:.2e}, grad embeds rel {r_emb:.2e}, grad pixels rel {r_pix:.2e}"
    );
    assert!(
        d_loss <= 1e-3 * g.get("loss").abs().double_value(&[0]).max(1.0),
        "{layout}: loss |Δ| {d_loss:e}"
    );
    assert!(
        r_emb <= TOL,
        "{layout}: grad_inputs_embeds relative {r_emb:e}"
    );
    assert!(
        r_pix <= TOL,
        "{layout}: grad_pixel_values relative {r_pix:e}"
    );
}

#[test]
fn greedy_generation_matches() {
    for (layout, root) in layouts() {
        let g = Golden::load_in(&root, "vl_generate");
        let m = model_in(&root);
        let inp = inputs(&g);
        let prompt_len = inp.input_ids.size()[1] as usize;
        let expected = g.i64_rows("generated_ids").remove(0);
        let new = m
            .generate_greedy(&inp, expected.len() - prompt_len, None)
            .unwrap();
        assert_eq!(new, expected[prompt_len..], "{layout}: greedy ids differ");
    }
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

/// The 5.27 goldens tell a loader that reads `rope_parameters` from one that does not: with the
/// vision θ or the text θ of the file replaced by the values a 4.x-only reader would take
/// (10000 for vision, Qwen3's 10000 for text), the hidden states miss the goldens by far.
#[test]
fn transformers5_goldens_depend_on_the_rope_parameters() {
    let _guard = tch::no_grad_guard();
    let root = fixtures().join("tf5");
    let g = Golden::load_in(&root, "vl_single");
    let edits: [(&str, &str); 2] = [("vision_config", "vision θ"), ("text_config", "text θ")];
    for (section, what) in edits {
        let dir =
            std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("tf5-{section}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        for entry in std::fs::read_dir(root.join("qwen3vl_tiny")).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), dir.join(entry.file_name())).unwrap();
        }
        let path = dir.join("config.json");
        let mut cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        cfg[section]["rope_parameters"]["rope_theta"] = serde_json::json!(10000.0);
        std::fs::write(&path, cfg.to_string()).unwrap();
        let m = Qwen3Vl::from_pretrained(&dir, Device::Cpu, Kind::Float)
            .unwrap()
            .1;
        let out = m.forward(&inputs(&g)).unwrap();
        let d = max_abs_diff(&out.last_hidden_state, &g.get("last_hidden_state"));
        println!("{what} 10000 instead of the file's: hidden max|Δ| {d:.2e}");
        assert!(
            d > 100.0 * TOL,
            "{what}: the goldens do not depend on it (max|Δ| {d:e})"
        );
    }
}
