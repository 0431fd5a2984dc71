//! The whole image + prompt path against transformers: tokenizer, chat template, placeholder
//! expansion, processor and model, for an image that needs no resize (exact) and one that does.

mod common;

use common::{fixtures, layouts, max_abs_diff, Golden, TOL};
use models::pipeline::VlmPipeline;
use models::processor::load_image;
use std::path::Path;
use tch::{Device, Kind};

/// Worst (pixel, hidden) max|Δ| of a case over both layouts (each a checkpoint directory with
/// its own config.json, preprocessor_config.json and tokenizer files).
fn check(case: &str, image: &str) -> (f64, f64) {
    let mut worst = (0.0f64, 0.0f64);
    for (layout, root) in layouts() {
        let (d_pix, d_h) = check_in(&root, &format!("{case} ({layout})"), case, image);
        worst = (worst.0.max(d_pix), worst.1.max(d_h));
    }
    worst
}

fn check_in(root: &Path, case: &str, golden: &str, image: &str) -> (f64, f64) {
    let g = Golden::load_in(root, golden);
    let p = VlmPipeline::load(&root.join("qwen3vl_tiny"), Device::Cpu, Kind::Float).unwrap();
    let img = load_image(fixtures().join("images").join(image)).unwrap();
    let prompt = p
        .prepare(&img, "pick up the red block and place it in the bowl")
        .unwrap();
    assert_eq!(
        g.i64_rows("input_ids"),
        vec![Vec::<i64>::try_from(prompt.inputs.input_ids.flatten(0, -1)).unwrap()],
        "{case}: input_ids differ"
    );
    assert_eq!(
        g.i64_rows("image_grid_thw")[0],
        prompt.image.grid_thw.to_vec(),
        "{case}: grid"
    );
    let d_pix = max_abs_diff(&prompt.image.pixel_values, &g.get("pixel_values"));
    let out = p.forward(&prompt).unwrap();
    let d_h = max_abs_diff(&out.last_hidden_state, &g.get("last_hidden_state"));
    println!("{case}: pixel_values max|Δ| {d_pix:.2e}, last_hidden_state max|Δ| {d_h:.2e}");
    (d_pix, d_h)
}

#[test]
fn image_without_resize_matches_exactly() {
    let (d_pix, d_h) = check("vlm_forward_exact", "forward_64x96.png");
    assert_eq!(d_pix, 0.0);
    assert!(d_h <= TOL, "hidden max|Δ| {d_h:e}");
}

#[test]
fn resized_image_matches_pil_bicubic() {
    let (d_pix, d_h) = check("vlm_forward_resized", "forward_75x50.png");
    // within one uint8 step after (x/255 - 0.5)/0.5
    assert!(d_pix <= 2.0 / 255.0 + 1e-6, "pixel max|Δ| {d_pix:e}");
    assert!(d_h <= TOL, "hidden max|Δ| {d_h:e}");
}
