//! Depth Anything 3 encoder parity against `depth-anything-3==0.1.1` on the tiny random
//! checkpoints of `python/goldens/make_da3_goldens.py`: dense features of every output layer for
//! square (native grid), non-square, upsampled, batched, two- and three-view inputs and the
//! monocular layout; the input processor's resizes; and image file -> features end to end.

mod common;

use common::{fixtures, max_abs_diff, TOL};
use models::checkpoint::read_safetensors;
use models::da3::{Da3Config, Da3Encoder, Da3Preprocessor, RefViewStrategy, ResizeMethod};
use std::collections::HashMap;
use tch::{Device, Kind, Tensor};

fn encoder(name: &str) -> Da3Encoder {
    Da3Encoder::from_pretrained(&fixtures().join(name), Device::Cpu, Kind::Float)
        .unwrap_or_else(|e| panic!("load {name}: {e}"))
        .1
}

fn goldens(file: &str) -> HashMap<String, Tensor> {
    read_safetensors(&fixtures().join("goldens").join(file)).unwrap()
}

/// Runs one encoder case and returns the largest difference over its layers.
fn encoder_case(model: &Da3Encoder, g: &HashMap<String, Tensor>, case: &str) -> f64 {
    let _guard = tch::no_grad_guard();
    let pixels = g[&format!("{case}.pixels")].to_kind(Kind::Float);
    let layers = model.config.out_layers.clone();
    let outs = model
        .forward_layers(&pixels, &layers, RefViewStrategy::default())
        .unwrap();
    let mut worst = 0f64;
    for (layer, out) in layers.iter().zip(&outs) {
        let want = &g[&format!("{case}.layer{layer}")];
        assert_eq!(out.size(), want.size(), "{case} layer {layer} shape");
        worst = worst.max(max_abs_diff(out, want));
    }
    println!("{case}: max|Δ| {worst:.2e} over layers {layers:?}");
    worst
}

#[test]
fn dense_features_match_the_package() {
    let g = goldens("da3_encoder.safetensors");
    let tiny = encoder("da3_tiny");
    for case in [
        "square_native",
        "nonsquare",
        "upsampled",
        "batch2",
        "two_views",
        "three_views",
    ] {
        let d = encoder_case(&tiny, &g, case);
        assert!(d <= TOL, "{case}: max|Δ| {d:e} > {TOL:e}");
    }
    let mono = encoder("da3_tiny_mono");
    let d = encoder_case(&mono, &g, "mono_nonsquare");
    assert!(d <= TOL, "mono_nonsquare: max|Δ| {d:e}");
}

#[test]
fn three_views_depend_on_the_reference_view() {
    // the package chose view 2 for the second sample: keeping view 0 as reference must differ
    let _guard = tch::no_grad_guard();
    let g = goldens("da3_encoder.safetensors");
    let chosen: Vec<i64> = g["three_views.ref_view"]
        .shallow_clone()
        .try_into()
        .unwrap();
    assert_eq!(chosen, vec![0, 2], "the fixture exercises both cases");
    let tiny = encoder("da3_tiny");
    let pixels = g["three_views.pixels"].to_kind(Kind::Float);
    let last = *tiny.config.out_layers.last().unwrap();
    let out = tiny
        .forward_layers(&pixels, &[last], RefViewStrategy::First)
        .unwrap();
    let want = &g[&format!("three_views.layer{last}")];
    let same = max_abs_diff(&out[0].get(0), &want.get(0));
    let other = max_abs_diff(&out[0].get(1), &want.get(1));
    assert!(
        same <= TOL,
        "sample 0 had view 0 as reference anyway: {same:e}"
    );
    assert!(
        other > 1e-2,
        "sample 1 must change without the chosen reference: {other:e}"
    );
}

#[test]
fn layers_come_back_in_the_order_asked() {
    let _guard = tch::no_grad_guard();
    let g = goldens("da3_encoder.safetensors");
    let tiny = encoder("da3_tiny");
    let pixels = g["nonsquare.pixels"].to_kind(Kind::Float);
    let outs = tiny
        .forward_layers(&pixels, &[4, 1], RefViewStrategy::default())
        .unwrap();
    assert!(max_abs_diff(&outs[0], &g["nonsquare.layer4"]) <= TOL);
    assert!(max_abs_diff(&outs[1], &g["nonsquare.layer1"]) <= TOL);
}

fn to_rgb(t: &Tensor) -> image::RgbImage {
    let s = t.size();
    let bytes: Vec<u8> = t.flatten(0, -1).try_into().unwrap();
    image::RgbImage::from_raw(s[1] as u32, s[0] as u32, bytes).unwrap()
}

fn preprocessor(g: &HashMap<String, Tensor>, case: &str) -> Da3Preprocessor {
    let params: Vec<i64> = g[&format!("{case}.params")]
        .shallow_clone()
        .try_into()
        .unwrap();
    Da3Preprocessor {
        process_res: params[0] as u32,
        method: ResizeMethod::ALL[params[1] as usize],
        patch_size: 14,
    }
}

#[test]
fn preprocessing_matches_the_input_processor() {
    let g = goldens("da3_preprocess.safetensors");
    // every case but these two runs only INTER_AREA and crops: bit-exact
    let cubic = ["cubic_up", "area_round"];
    let cases = [
        "end_to_end",
        "area_fast3",
        "area_fast2",
        "cubic_up",
        "area_round",
        "lower_crop",
        "lower_resize",
        "upper_crop",
        "native",
    ];
    for case in cases {
        let img = to_rgb(&g[&format!("{case}.image")]);
        let want = &g[&format!("{case}.resized")];
        let pre = preprocessor(&g, case);
        let ours = pre.resize(&img).unwrap();
        let (w, h) = pre.output_size(img.width(), img.height()).unwrap();
        assert_eq!(
            [h as i64, w as i64, 3],
            want.size()[..],
            "{case}: output size"
        );
        let ours = Tensor::from_slice(ours.as_raw()).view([h as i64, w as i64, 3]);
        let diff = (ours.to_kind(Kind::Int) - want.to_kind(Kind::Int)).abs();
        let max = diff.max().int64_value(&[]);
        let off = diff.ne(0).sum(Kind::Int64).int64_value(&[]) as f64 / diff.numel() as f64;
        println!(
            "{case}: max |Δ| {max} levels, {:.3} % of values differ",
            off * 100.0
        );
        if cubic.contains(&case) {
            assert!(max <= 1 && off <= 1e-3, "{case}: cubic within ±1 on ≤0.1 %");
        } else {
            assert_eq!(max, 0, "{case}: area/crop path must be exact");
        }
    }
}

#[test]
fn image_to_features_end_to_end() {
    let _guard = tch::no_grad_guard();
    let g = goldens("da3_preprocess.safetensors");
    let img = to_rgb(&g["end_to_end.image"]);
    let pixels = preprocessor(&g, "end_to_end")
        .preprocess(&img, Device::Cpu)
        .unwrap();
    let dp = max_abs_diff(&pixels, &g["end_to_end.pixels"]);
    assert!(dp <= 1e-6, "normalised pixels max|Δ| {dp:e}");
    let tiny = encoder("da3_tiny");
    let layers = tiny.config.out_layers.clone();
    let outs = tiny
        .forward_layers(
            &pixels.unsqueeze(0).unsqueeze(0),
            &layers,
            RefViewStrategy::default(),
        )
        .unwrap();
    for (l, out) in layers.iter().zip(&outs) {
        let d = max_abs_diff(out, &g[&format!("end_to_end.layer{l}")]);
        println!("end_to_end layer {l}: max|Δ| {d:.2e}");
        assert!(d <= TOL, "layer {l}: {d:e}");
    }
}

#[test]
fn official_config_names_give_the_package_shapes() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("da3-config-names");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, dim, depth, alt, feat) in [
        ("da3-small", 384, 12, 4, 768),
        ("da3-base", 768, 12, 4, 1536),
        ("da3-large", 1024, 24, 8, 2048),
        ("da3-giant", 1536, 40, 13, 3072),
        ("da3mono-large", 1024, 24, -1, 1024),
    ] {
        std::fs::write(
            dir.join("config.json"),
            format!(r#"{{"model_name": "{name}"}}"#),
        )
        .unwrap();
        let cfg = Da3Config::from_checkpoint_dir(&dir).unwrap();
        assert_eq!(
            (cfg.embed_dim, cfg.depth, cfg.alt_start, cfg.feature_dim()),
            (dim, depth, alt, feat),
            "{name}"
        );
        assert_eq!(cfg.pos_grid(), 37, "{name}: 518 / 14");
    }
    // the giant's SwiGLU hidden width, as SwiGLUFFNFused rounds it
    assert_eq!(Da3Config::preset("da3-giant").unwrap().ffn_hidden(), 4096);
    std::fs::write(dir.join("config.json"), r#"{"model_name": "da4-huge"}"#).unwrap();
    let e = Da3Config::from_checkpoint_dir(&dir)
        .unwrap_err()
        .to_string();
    assert!(e.contains("model_name") && e.contains("da4-huge"), "{e}");
}

#[test]
fn views_of_different_shapes_are_cropped_like_the_package() {
    let g = goldens("da3_preprocess.safetensors");
    let views = [to_rgb(&g["views.image0"]), to_rgb(&g["views.image1"])];
    let pre = Da3Preprocessor {
        process_res: 42,
        ..Default::default()
    };
    let ours = pre.preprocess_views(&views, Device::Cpu).unwrap();
    let want = &g["views.pixels"];
    assert_eq!(ours.size(), want.size());
    let d = max_abs_diff(&ours, want);
    assert!(d <= 1e-6, "views max|Δ| {d:e}");
}

#[test]
fn bf16_weights_run_and_stay_close_to_f32() {
    // dtype plumbing (position embedding resize in f32 and back, rotary tables in the model
    // dtype): bf16 has ~3 significant digits, so only closeness is asked
    let _guard = tch::no_grad_guard();
    let g = goldens("da3_encoder.safetensors");
    let (_vs, m) =
        Da3Encoder::from_pretrained(&fixtures().join("da3_tiny"), Device::Cpu, Kind::BFloat16)
            .unwrap();
    let out = m
        .forward_layers(&g["nonsquare.pixels"], &[4], RefViewStrategy::default())
        .unwrap();
    assert_eq!(out[0].kind(), Kind::BFloat16);
    let want = &g["nonsquare.layer4"];
    let scale = want.abs().max().double_value(&[]);
    let rel = max_abs_diff(&out[0], want) / scale;
    println!("bf16 vs f32: max|Δ| / max|ref| = {rel:.3e}");
    assert!(rel < 0.05, "{rel}");
}
