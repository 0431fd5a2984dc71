//! Reading an image file as transformers' `load_image` does.

use std::io::BufReader;
use std::path::Path;

use image::{DynamicImage, ImageDecoder, RgbImage};

use crate::error::{ModelError, Result};

/// Decodes a PNG or JPEG file as transformers' `load_image` does: EXIF orientation applied,
/// then converted to 8-bit RGB like PIL's `convert("RGB")` (see [`to_rgb_like_pil`]).
pub fn load_image(path: impl AsRef<Path>) -> Result<RgbImage> {
    let path = path.as_ref();
    let io_err = |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    };
    let img_err = |e: image::ImageError| ModelError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = std::fs::File::open(path).map_err(io_err)?;
    let reader = image::ImageReader::new(BufReader::new(file))
        .with_guessed_format()
        .map_err(io_err)?;
    if reader.format().is_none() {
        return Err(ModelError::Image {
            path: path.to_path_buf(),
            message: "not a recognized image format (PNG and JPEG are supported)".into(),
        });
    }
    let mut decoder = reader.into_decoder().map_err(img_err)?;
    // PIL's exif_transpose ignores unreadable EXIF; so do we.
    let orientation = decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img = DynamicImage::from_decoder(decoder).map_err(img_err)?;
    img.apply_orientation(orientation);
    let rgb = to_rgb_like_pil(img);
    if rgb.width() == 0 || rgb.height() == 0 {
        return Err(ModelError::Image {
            path: path.to_path_buf(),
            message: format!("image is empty ({}x{})", rgb.width(), rgb.height()),
        });
    }
    Ok(rgb)
}

/// Converts a decoded image to 8-bit RGB the way PIL's `convert("RGB")` treats the mode Pillow
/// would have opened it in: alpha is dropped (not composited), gray is replicated, 16-bit RGB(A)
/// and gray+alpha keep the high byte (Pillow unpacks them as `*;16B`), and 16-bit gray (Pillow's
/// `I;16`) saturates at 255 as Pillow's `I;16 -> RGB` conversion does.
pub fn to_rgb_like_pil(img: DynamicImage) -> RgbImage {
    let (w, h) = (img.width(), img.height());
    let from_fn =
        |f: &dyn Fn(u32, u32) -> [u8; 3]| RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
    match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        DynamicImage::ImageRgba8(ref im) => from_fn(&|x, y| {
            let p = im.get_pixel(x, y).0;
            [p[0], p[1], p[2]]
        }),
        DynamicImage::ImageLuma8(ref im) => from_fn(&|x, y| [im.get_pixel(x, y).0[0]; 3]),
        DynamicImage::ImageLumaA8(ref im) => from_fn(&|x, y| [im.get_pixel(x, y).0[0]; 3]),
        DynamicImage::ImageLuma16(ref im) => {
            from_fn(&|x, y| [im.get_pixel(x, y).0[0].min(255) as u8; 3])
        }
        DynamicImage::ImageLumaA16(ref im) => {
            from_fn(&|x, y| [(im.get_pixel(x, y).0[0] >> 8) as u8; 3])
        }
        DynamicImage::ImageRgb16(ref im) => from_fn(&|x, y| {
            let p = im.get_pixel(x, y).0;
            [(p[0] >> 8) as u8, (p[1] >> 8) as u8, (p[2] >> 8) as u8]
        }),
        DynamicImage::ImageRgba16(ref im) => from_fn(&|x, y| {
            let p = im.get_pixel(x, y).0;
            [(p[0] >> 8) as u8, (p[1] >> 8) as u8, (p[2] >> 8) as u8]
        }),
        other => other.to_rgb8(),
    }
}
