//! Job: raster charts (line, bar) as PNG, without system fonts.
//!
//! Small raster charts for reports and training runs, drawn pixel by pixel so they need no
//! system fonts: a 3x5 bitmap font ([`font`]), filled rectangles and lines ([`canvas`]), line
//! charts with linear or log y ([`line`]) and bar charts ([`bar`]).

pub mod bar;
pub mod canvas;
pub mod font;
pub mod line;

pub use bar::{Bar, BarChart};
pub use canvas::{draw_line, fill};
pub use font::{draw_text, text_width};
pub use line::{Frame, LineChart, Series};

/// The image as PNG bytes (to write atomically, or to embed).
pub fn encode_png(img: &image::RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)?;
    Ok(bytes.into_inner())
}
