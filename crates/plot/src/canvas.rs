//! Drawing primitives on an RGB image; everything is clipped to the image.

use image::{Rgb, RgbImage};

/// Fills the `w × h` rectangle with its top-left corner at (x, y).
pub fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, color: [u8; 3]) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for yy in y.max(0)..(y + h).min(ih) {
        for xx in x.max(0)..(x + w).min(iw) {
            img.put_pixel(xx as u32, yy as u32, Rgb(color));
        }
    }
}

/// A line from `a` to `b` (Bresenham), drawn with square `width × width` dots.
pub fn draw_line(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), width: i64, color: [u8; 3]) {
    let (mut x, mut y) = a;
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = ((b.0 - a.0).signum(), (b.1 - a.1).signum());
    let mut err = dx + dy;
    let half = (width - 1) / 2;
    loop {
        fill(img, x - half, y - half, width, width, color);
        if (x, y) == b {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}
