//! The DA3 teacher on the tiny checkpoint: dims follow the camera size and the chosen blocks,
//! features of a frame equal the package's (goldens of `make_da3_goldens.py`), the [0, 1] tensor
//! path equals the 8-bit path, and frames of another size are refused.

use models::checkpoint::read_safetensors;
use models::da3::{Da3Preprocessor, ResizeMethod};
use policy::da3_teacher::{Da3Teacher, Da3TeacherConfig};
use policy::visual_cot::Teacher;
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

fn teacher(layers: Vec<usize>) -> Da3Teacher {
    let mut cfg = Da3TeacherConfig::new(fixtures().join("da3_tiny"), (100, 75));
    cfg.layers = layers;
    cfg.preprocessor = Da3Preprocessor {
        process_res: 56,
        method: ResizeMethod::UpperBoundResize,
        patch_size: 14,
    };
    Da3Teacher::load(&cfg, Device::Cpu).unwrap()
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn features_of_a_frame_match_the_package() {
    let g = read_safetensors(&fixtures().join("goldens/da3_preprocess.safetensors")).unwrap();
    let img = &g["end_to_end.image"];
    let bytes: Vec<u8> = img.flatten(0, -1).try_into().unwrap();
    let frame = image::RgbImage::from_raw(100, 75, bytes).unwrap();

    let t = teacher(vec![]);
    assert_eq!(t.layers(), &[4], "default: the model's last output layer");
    assert_eq!(t.dims(), (12, 64), "56x42 -> 4x3 patches, 2 x 32 channels");
    let f = t.features_rgb(&frame).unwrap();
    let want = g["end_to_end.layer4"].get(0).get(0);
    assert!(max_abs(&f, &want) <= 1e-4, "{}", max_abs(&f, &want));

    let two = teacher(vec![1, 4]);
    assert_eq!(two.dims(), (12, 128));
    let f2 = two.features_rgb(&frame).unwrap();
    let want2 = Tensor::cat(&[g["end_to_end.layer1"].get(0).get(0), want], -1);
    assert!(max_abs(&f2, &want2) <= 1e-4);

    // the trait's [0, 1] tensor path gives the same features
    let unit = img.permute([2, 0, 1]).to_kind(Kind::Float) / 255.0;
    let f3 = t.features(&unit).unwrap();
    assert_eq!(max_abs(&f3, &f), 0.0);
}

#[test]
fn frames_of_another_size_and_bad_layers_are_refused() {
    let t = teacher(vec![]);
    let e = t
        .features_rgb(&image::RgbImage::new(64, 48))
        .unwrap_err()
        .to_string();
    assert!(e.contains("100x75") && e.contains("64x48"), "{e}");
    let e = t
        .features(&Tensor::zeros([3, 10, 10], (Kind::Float, Device::Cpu)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("[3, 75, 100]"), "{e}");
    let mut cfg = Da3TeacherConfig::new(fixtures().join("da3_tiny"), (100, 75));
    cfg.layers = vec![7];
    let e = Da3Teacher::load(&cfg, Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("block 7"), "{e}");
}
