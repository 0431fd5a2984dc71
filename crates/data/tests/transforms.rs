//! Image transforms: resize-with-pad geometry, rotation, tensors, config serde, errors.

use data::transforms::{
    depth_to_tensor, resize, resize_with_pad, rotate_180, to_chw_tensor, ImageTransform,
};
use image::{ImageBuffer, Luma, Rgb, RgbImage};
use tch::Kind;

/// A non-black test pattern: every channel in [40, 250].
fn pattern(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            (40 + (x * 7 + y * 3) % 200) as u8,
            (60 + (x * 11) % 180) as u8,
            (50 + (y * 13) % 190) as u8,
        ])
    })
}

/// Checks that `out` is `content` pasted at (x0, y0) on black.
fn assert_pasted(out: &RgbImage, content: &RgbImage, x0: u32, y0: u32) {
    let (cw, ch) = content.dimensions();
    for (x, y, p) in out.enumerate_pixels() {
        let inside = x >= x0 && x < x0 + cw && y >= y0 && y < y0 + ch;
        if inside {
            assert_eq!(
                p,
                content.get_pixel(x - x0, y - y0),
                "content at ({x}, {y})"
            );
            assert!(
                p.0.iter().all(|&c| c > 0),
                "content pixel ({x}, {y}) is black"
            );
        } else {
            assert_eq!(p.0, [0, 0, 0], "border at ({x}, {y})");
        }
    }
}

#[test]
fn resize_with_pad_wide_100x50_to_224() {
    let img = pattern(100, 50);
    let out = resize_with_pad(&img, 224, 224).unwrap();
    assert_eq!(out.dimensions(), (224, 224));
    // ratio = 100 / 224; resized 224 x 112; pasted at (0, 56): rows 56..168 hold the image.
    let content = resize(&img, 224, 112).unwrap();
    assert_pasted(&out, &content, 0, 56);
    assert_eq!(out.get_pixel(0, 55).0, [0, 0, 0]);
    assert_ne!(out.get_pixel(0, 56).0, [0, 0, 0]);
    assert_ne!(out.get_pixel(223, 167).0, [0, 0, 0]);
    assert_eq!(out.get_pixel(223, 168).0, [0, 0, 0]);
}

#[test]
fn resize_with_pad_tall_and_odd_cases() {
    // Tall: 50 x 100 → 112 x 224 at (56, 0).
    let img = pattern(50, 100);
    let out = resize_with_pad(&img, 224, 224).unwrap();
    assert_pasted(&out, &resize(&img, 112, 224).unwrap(), 56, 0);
    // 33 x 17 → 224 x 115 (17 / (33 / 224) = 115.39 truncated) at (0, 54): one more black row
    // at the bottom (55) than at the top (54).
    let img = pattern(33, 17);
    let out = resize_with_pad(&img, 224, 224).unwrap();
    assert_pasted(&out, &resize(&img, 224, 115).unwrap(), 0, 54);
    // 640 x 480 → 224 x 168 at (0, 28).
    let img = pattern(640, 480);
    let out = resize_with_pad(&img, 224, 224).unwrap();
    assert_pasted(&out, &resize(&img, 224, 168).unwrap(), 0, 28);
    // Non-square canvas: 100 x 50 → 200 x 120: ratio 0.5, 200 x 100 at (0, 10).
    let img = pattern(100, 50);
    let out = resize_with_pad(&img, 200, 120).unwrap();
    assert_eq!(out.dimensions(), (200, 120));
    assert_pasted(&out, &resize(&img, 200, 100).unwrap(), 0, 10);
    // Upscaling: 7 x 3 → 10 x 4 at (0, 3) in 10 x 10.
    let img = pattern(7, 3);
    let out = resize_with_pad(&img, 10, 10).unwrap();
    assert_pasted(&out, &resize(&img, 10, 4).unwrap(), 0, 3);
    // Same aspect: plain resize, no border.
    let img = pattern(256, 256);
    assert_eq!(
        resize_with_pad(&img, 224, 224).unwrap(),
        resize(&img, 224, 224).unwrap()
    );
}

#[test]
fn identity_when_sizes_match() {
    let img = pattern(31, 17);
    assert_eq!(resize_with_pad(&img, 31, 17).unwrap(), img);
    assert_eq!(resize(&img, 31, 17).unwrap(), img);
    assert_eq!(ImageTransform::default().apply(&img).unwrap(), img);
    assert!(ImageTransform::default().is_identity());
}

#[test]
fn rotate_180_moves_pixels_to_the_opposite_corner() {
    let mut img = pattern(5, 3);
    img.put_pixel(0, 0, Rgb([1, 2, 3]));
    img.put_pixel(1, 0, Rgb([4, 5, 6]));
    let r = rotate_180(&img);
    assert_eq!(r.dimensions(), (5, 3));
    assert_eq!(r.get_pixel(4, 2).0, [1, 2, 3]);
    assert_eq!(r.get_pixel(3, 2).0, [4, 5, 6]);
    for (x, y, p) in img.enumerate_pixels() {
        assert_eq!(r.get_pixel(4 - x, 2 - y), p);
    }
    assert_eq!(rotate_180(&r), img);
}

#[test]
fn to_chw_tensor_layout_and_values() {
    // 2 x 2: (x, y) → distinct RGB values.
    let mut img = RgbImage::new(2, 2);
    img.put_pixel(0, 0, Rgb([0, 51, 102]));
    img.put_pixel(1, 0, Rgb([255, 0, 0]));
    img.put_pixel(0, 1, Rgb([0, 255, 0]));
    img.put_pixel(1, 1, Rgb([0, 0, 255]));
    let t = to_chw_tensor(&img).unwrap();
    assert_eq!(t.size(), vec![3, 2, 2]);
    assert_eq!(t.kind(), Kind::Float);
    let v: Vec<f32> = Vec::try_from(t.view([-1])).unwrap();
    #[rustfmt::skip]
    let expected = [
        0.0, 1.0, 0.0, 0.0, // R: row 0, row 1
        0.2, 0.0, 1.0, 0.0, // G
        0.4, 0.0, 0.0, 1.0, // B
    ];
    for (a, b) in v.iter().zip(expected) {
        assert!((a - b).abs() < 1e-6, "{v:?}");
    }
    assert_eq!(t.double_value(&[0, 0, 1]), 1.0); // R at x = 1, y = 0
}

#[test]
fn depth_to_tensor_in_metres() {
    let depth: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(3, 2, vec![0, 1000, 2500, 65535, 1, 10]).unwrap();
    let t = depth_to_tensor(&depth, 0.001).unwrap();
    assert_eq!(t.size(), vec![1, 2, 3]);
    assert_eq!(t.kind(), Kind::Float);
    let v: Vec<f32> = Vec::try_from(t.view([-1])).unwrap();
    let expected = [0.0, 1.0, 2.5, 65.535, 0.001, 0.01];
    for (a, b) in v.iter().zip(expected) {
        assert!((a - b).abs() < 1e-5, "{v:?}");
    }
    assert!(depth_to_tensor(&depth, 0.0).is_err());
    assert!(depth_to_tensor(&depth, f32::NAN).is_err());
}

#[test]
fn image_transform_apply_and_serde() {
    let t = ImageTransform {
        resize: Some((224, 224)),
        pad: true,
        rotate_180: true,
    };
    let json = serde_json::to_string(&t).unwrap();
    assert_eq!(json, r#"{"resize":[224,224],"pad":true,"rotate_180":true}"#);
    assert_eq!(serde_json::from_str::<ImageTransform>(&json).unwrap(), t);
    assert_eq!(
        serde_json::from_str::<ImageTransform>("{}").unwrap(),
        ImageTransform::default()
    );
    assert_eq!(
        serde_json::from_str::<ImageTransform>(r#"{"rotate_180": true}"#).unwrap(),
        ImageTransform {
            rotate_180: true,
            ..Default::default()
        }
    );
    assert!(serde_json::from_str::<ImageTransform>(r#"{"rotate": true}"#).is_err());

    // LIBERO order: rotate, then resize with pad.
    let img = pattern(100, 50);
    let out = t.apply(&img).unwrap();
    assert_eq!(out, resize_with_pad(&rotate_180(&img), 224, 224).unwrap());
    let plain = ImageTransform {
        resize: Some((64, 48)),
        ..Default::default()
    };
    assert_eq!(plain.apply(&img).unwrap(), resize(&img, 64, 48).unwrap());
}

#[test]
fn zero_sizes_are_errors() {
    let img = pattern(10, 10);
    let e = resize(&img, 0, 10).unwrap_err().to_string();
    assert!(e.contains("0x10"), "{e}");
    assert!(resize(&img, 10, 0).is_err());
    assert!(resize_with_pad(&img, 0, 224).is_err());
    assert!(resize_with_pad(&img, 224, 0).is_err());
    let empty = RgbImage::new(0, 5);
    assert!(resize_with_pad(&empty, 224, 224).is_err());
    assert!(resize(&empty, 224, 224).is_err());
    assert!(to_chw_tensor(&empty).is_err());
    // Too thin to keep a row after fitting.
    let thin = pattern(1000, 1);
    let e = resize_with_pad(&thin, 224, 224).unwrap_err().to_string();
    assert!(e.contains("too thin"), "{e}");
    let t = ImageTransform {
        resize: Some((0, 0)),
        pad: true,
        rotate_180: false,
    };
    assert!(t.apply(&img).is_err());
    let t = ImageTransform {
        resize: None,
        pad: true,
        rotate_180: false,
    };
    let e = t.apply(&img).unwrap_err().to_string();
    assert!(e.contains("pad"), "{e}");
}
