//! Parity of `models::processor` with transformers' PIL-backed Qwen2-VL image processor
//! (4.57.6 `Qwen2VLImageProcessor`, 5.27.1 `Qwen2VLImageProcessorPil`, each with the
//! `preprocessor_config.json` its version writes; goldens made by
//! `python/goldens/make_goldens.py`), plus its error paths.

use std::path::PathBuf;

use image::RgbImage;
use models::processor::{load_image, smart_resize, ImageProcessor, ImageProcessorConfig};
use models::ModelError;
use safetensors::{Dtype, SafeTensors};

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures");
const NAMES: [&str; 5] = ["64x96", "75x50", "33x200", "300x220", "20x20"];

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(FIXTURES).join(rel)
}

fn tiny_processor() -> ImageProcessor {
    ImageProcessor::from_file(fixture("qwen3vl_tiny/preprocessor_config.json")).unwrap()
}

/// The fixture roots of the two layouts: (label, prefix under fixtures/).
const LAYOUTS: [(&str, &str); 2] = [("transformers 4.57.6", ""), ("transformers 5.27.1", "tf5/")];

fn read(rel: &str) -> Vec<u8> {
    let path = fixture(rel);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A golden tensor as (shape, raw little-endian bytes), checking its dtype.
fn tensor<'a>(st: &'a SafeTensors, key: &str, dtype: Dtype) -> (Vec<usize>, &'a [u8]) {
    let t = st
        .tensor(key)
        .unwrap_or_else(|e| panic!("golden `{key}`: {e}"));
    assert_eq!(t.dtype(), dtype, "golden `{key}` dtype");
    (t.shape().to_vec(), t.data())
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn i64s(bytes: &[u8]) -> Vec<i64> {
    bytes
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn tensor_f32(t: &tch::Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.f_view([-1]).unwrap()).unwrap()
}

/// Compares one processed image with its goldens; returns (differing resized values, max
/// resized diff, max pixel_values diff).
fn compare(
    proc: &ImageProcessor,
    st: &SafeTensors,
    image: &str,
    pv_key: &str,
    grid_key: &str,
    resized_key: &str,
) -> (usize, i32, f32) {
    let img = load_image(fixture(image)).unwrap();
    let out = proc.preprocess(&img).unwrap();

    let (gshape, gbytes) = tensor(st, grid_key, Dtype::I64);
    assert_eq!(gshape, vec![1, 3]);
    assert_eq!(i64s(gbytes), out.grid_thw.to_vec(), "{grid_key}");

    let (rshape, rbytes) = tensor(st, resized_key, Dtype::U8);
    let (w, h) = out.resized.dimensions();
    assert_eq!(
        rshape,
        vec![h as usize, w as usize, 3],
        "{resized_key} shape"
    );
    let diffs: Vec<i32> = out
        .resized
        .as_raw()
        .iter()
        .zip(rbytes)
        .map(|(&a, &b)| (a as i32 - b as i32).abs())
        .collect();
    let n_diff = diffs.iter().filter(|&&d| d != 0).count();
    let max_diff = diffs.iter().copied().max().unwrap_or(0);

    let (pshape, pbytes) = tensor(st, pv_key, Dtype::F32);
    assert_eq!(
        pshape.iter().map(|&d| d as i64).collect::<Vec<_>>(),
        out.pixel_values.size(),
        "{pv_key} shape"
    );
    let want = f32s(pbytes);
    let got = tensor_f32(&out.pixel_values);
    let max_pv = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    (n_diff, max_diff, max_pv)
}

#[test]
fn processor_goldens() {
    for (layout, root) in LAYOUTS {
        let proc = ImageProcessor::from_file(fixture(&format!(
            "{root}qwen3vl_tiny/preprocessor_config.json"
        )))
        .unwrap();
        let bytes = read(&format!("{root}goldens/processor.safetensors"));
        let st = SafeTensors::deserialize(&bytes).unwrap();
        println!("{layout}:");
        check_processor_goldens(&proc, &st);
    }
}

/// transformers 5 writes the pixel budget only as `size` (4.x also as `min_pixels`/`max_pixels`):
/// both files give the same settings.
#[test]
fn both_layouts_give_the_same_processor_settings() {
    let v5 =
        ImageProcessor::from_file(fixture("tf5/qwen3vl_tiny/preprocessor_config.json")).unwrap();
    let text =
        std::fs::read_to_string(fixture("tf5/qwen3vl_tiny/preprocessor_config.json")).unwrap();
    assert!(
        !text.contains("min_pixels") && text.contains("shortest_edge"),
        "{text}"
    );
    assert_eq!(v5.config(), tiny_processor().config());
}

fn check_processor_goldens(proc: &ImageProcessor, st: &SafeTensors) {
    let tol = 2.0 / 255.0 + 1e-6;
    for name in NAMES {
        let (n_diff, max_diff, max_pv) = compare(
            proc,
            st,
            &format!("images/proc_{name}.png"),
            &format!("pixel_values_{name}"),
            &format!("image_grid_thw_{name}"),
            &format!("resized_u8_{name}"),
        );
        println!(
            "{name}: resized values differing from PIL: {n_diff} (max {max_diff}), pixel_values max |diff| {max_pv:e}"
        );
        assert!(
            max_diff <= 1,
            "{name}: resized differs from PIL by {max_diff}"
        );
        assert!(max_pv <= tol, "{name}: pixel_values differ by {max_pv}");
    }
}

#[test]
fn vlm_forward_goldens_pixel_values() {
    for (file, image) in [
        (
            "goldens/vlm_forward_exact.safetensors",
            "images/forward_64x96.png",
        ),
        (
            "goldens/vlm_forward_resized.safetensors",
            "images/forward_75x50.png",
        ),
    ] {
        let bytes = read(file);
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let (n_diff, max_diff, max_pv) = compare(
            &tiny_processor(),
            &st,
            image,
            "pixel_values",
            "image_grid_thw",
            "resized_u8",
        );
        println!("{file}: resized differing {n_diff} (max {max_diff}), pixel_values max |diff| {max_pv:e}");
        assert!(
            max_diff <= 1,
            "{file}: resized differs from PIL by {max_diff}"
        );
        assert!(
            max_pv <= 2.0 / 255.0 + 1e-6,
            "{file}: pixel_values differ by {max_pv}"
        );
    }
}

#[test]
fn smart_resize_table() {
    let bytes = read("goldens/processor.safetensors");
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (shape, data) = tensor(&st, "smart_resize_table", Dtype::I64);
    assert_eq!(shape[1], 4);
    let c = tiny_processor().config().clone();
    assert_eq!((c.factor(), c.min_pixels, c.max_pixels), (32, 4096, 65536));
    for row in i64s(data).chunks_exact(4) {
        let (h, w) = (row[0] as usize, row[1] as usize);
        let got = smart_resize(h, w, 32, 4096, 65536).unwrap();
        assert_eq!(
            got,
            (row[2] as usize, row[3] as usize),
            "smart_resize({h}, {w})"
        );
    }
}

#[test]
fn tiny_config_is_read() {
    let c = tiny_processor().config().clone();
    assert_eq!(c.patch_size, 16);
    assert_eq!(c.temporal_patch_size, 2);
    assert_eq!(c.merge_size, 2);
    assert_eq!(c.image_mean, [0.5; 3]);
    assert_eq!(c.image_std, [0.5; 3]);
    assert_eq!(c.rescale_factor, 1.0 / 255.0);
}

#[test]
fn preprocess_many_concatenates_in_order() {
    let proc = tiny_processor();
    let images: Vec<RgbImage> = [
        "images/proc_64x96.png",
        "images/proc_33x200.png",
        "images/proc_20x20.png",
    ]
    .iter()
    .map(|p| load_image(fixture(p)).unwrap())
    .collect();
    let (pv, grids) = proc.preprocess_many(&images).unwrap();
    let mut want = Vec::new();
    for (img, grid) in images.iter().zip(&grids) {
        let one = proc.preprocess(img).unwrap();
        assert_eq!(one.grid_thw, *grid);
        want.extend(tensor_f32(&one.pixel_values));
    }
    assert_eq!(grids, vec![[1, 4, 6], [1, 2, 12], [1, 4, 4]]);
    assert_eq!(pv.size(), vec![24 + 24 + 16, 1536]);
    assert_eq!(tensor_f32(&pv), want);
    let tokens: Vec<i64> = grids.iter().map(|&g| proc.num_merged_tokens(g)).collect();
    assert_eq!(tokens, vec![6, 6, 4]);

    let (empty, no_grids) = proc.preprocess_many(&[]).unwrap();
    assert_eq!(empty.size(), vec![0, 1536]);
    assert!(no_grids.is_empty());

    let bad = [images[0].clone(), RgbImage::new(0, 0)];
    let e = proc.preprocess_many(&bad).unwrap_err().to_string();
    assert!(e.contains("image 1"), "{e}");
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "dualcot-processor-test-{}-{name}",
        std::process::id()
    ))
}

#[test]
fn load_image_errors_name_the_file() {
    let missing = fixture("images/does_not_exist.png");
    match load_image(&missing) {
        Err(e @ ModelError::Io { .. }) => {
            assert!(e.to_string().contains("does_not_exist.png"), "{e}")
        }
        other => panic!("expected an Io error, got {other:?}"),
    }

    let garbage = temp_path("garbage.png");
    std::fs::write(&garbage, b"this is not an image at all").unwrap();
    let r = load_image(&garbage);
    std::fs::remove_file(&garbage).ok();
    match r {
        Err(e @ ModelError::Image { .. }) => assert!(e.to_string().contains("garbage.png"), "{e}"),
        other => panic!("expected an Image error, got {other:?}"),
    }

    // A valid PNG header with the rest cut off.
    let png = std::fs::read(fixture("images/proc_64x96.png")).unwrap();
    let truncated = temp_path("truncated.png");
    std::fs::write(&truncated, &png[..png.len() / 2]).unwrap();
    let r = load_image(&truncated);
    std::fs::remove_file(&truncated).ok();
    match r {
        Err(e @ ModelError::Image { .. }) => {
            assert!(e.to_string().contains("truncated.png"), "{e}")
        }
        other => panic!("expected an Image error, got {other:?}"),
    }
}

#[test]
fn load_image_drops_alpha_and_replicates_gray_like_pil() {
    let rgba = image::RgbaImage::from_fn(5, 3, |x, y| {
        image::Rgba([x as u8 * 40, y as u8 * 80, 7, (x * 60) as u8])
    });
    let path = temp_path("rgba.png");
    rgba.save(&path).unwrap();
    let got = load_image(&path);
    std::fs::remove_file(&path).ok();
    let got = got.unwrap();
    for (x, y, p) in got.enumerate_pixels() {
        let q = rgba.get_pixel(x, y).0;
        assert_eq!(
            p.0,
            [q[0], q[1], q[2]],
            "alpha must be dropped, not composited"
        );
    }

    let gray = image::GrayImage::from_fn(4, 4, |x, y| image::Luma([(x * 16 + y) as u8]));
    let path = temp_path("gray.png");
    gray.save(&path).unwrap();
    let got = load_image(&path);
    std::fs::remove_file(&path).ok();
    for (x, y, p) in got.unwrap().enumerate_pixels() {
        let v = gray.get_pixel(x, y).0[0];
        assert_eq!(p.0, [v, v, v]);
    }
}

#[test]
fn preprocess_rejects_degenerate_images() {
    let proc = tiny_processor();
    let e = proc.preprocess(&RgbImage::new(0, 0)).unwrap_err();
    assert!(matches!(e, ModelError::Input(_)), "{e}");
    let e = proc
        .preprocess(&RgbImage::new(1000, 4))
        .unwrap_err()
        .to_string();
    assert!(e.contains("aspect ratio must be smaller than 200"), "{e}");
    // Exactly 200 is still accepted.
    assert!(proc.preprocess(&RgbImage::new(800, 4)).is_ok());
}

#[test]
fn config_file_errors() {
    let missing = fixture("qwen3vl_tiny/nope.json");
    assert!(matches!(
        ImageProcessorConfig::from_file(&missing),
        Err(ModelError::Io { .. })
    ));
    let bad = temp_path("preprocessor_config.json");
    std::fs::write(&bad, r#"{"patch_size": 16, "resample": 5}"#).unwrap();
    let r = ImageProcessorConfig::from_file(&bad);
    std::fs::remove_file(&bad).ok();
    match r {
        Err(ModelError::Config {
            path,
            field,
            message,
        }) => {
            assert_eq!(path, bad);
            assert_eq!(field, "resample");
            assert!(message.contains('5'), "{message}");
        }
        other => panic!("expected a Config error, got {other:?}"),
    }
}
