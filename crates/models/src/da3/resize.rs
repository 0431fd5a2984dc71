//! The two OpenCV resizes DA3's input processor uses on 8-bit RGB (`cv2.resize`):
//!
//! - `INTER_AREA` (every downscale): OpenCV's own code, reproduced step for step — the integer-
//!   scale block average (`resizeAreaFast`) and the general area table with f32 accumulation in
//!   OpenCV's order (`computeResizeAreaTab`, `ResizeArea_Invoker`). Bit-exact.
//! - `INTER_CUBIC` (every upscale): on x86-64 the PyPI OpenCV wheels hand this to Intel IPP,
//!   whose arithmetic is not published. We compute the same kernel (Keys, A = -0.75, source
//!   coordinate `(d + 0.5)·scale - 0.5`, replicated border) in f64 and round once; that agrees
//!   with IPP's output except for values within ~1e-3 of a rounding tie (±1 on about 0.03 % of
//!   values in our tests). OpenCV without IPP uses an 11-bit fixed-point kernel that differs from
//!   both by ±1 on a few percent of values.

use image::RgbImage;

/// OpenCV's `saturate_cast<uchar>(float)`: round half to even, then clamp.
fn saturate_u8(v: f64) -> u8 {
    v.round_ties_even().clamp(0.0, 255.0) as u8
}

/// OpenCV's scale pair for one axis: `inv = dst / src`, `scale = 1 / inv` (not `src / dst`,
/// which can differ in the last bit and decides whether the integer fast path runs).
fn scales(src: u32, dst: u32) -> (f64, f64) {
    let inv = dst as f64 / src as f64;
    (inv, 1.0 / inv)
}

/// `cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)` for `width <= img.width()`
/// and `height <= img.height()` (the only way DA3 calls it).
pub fn resize_area(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = img.dimensions();
    debug_assert!(width <= sw && height <= sh && width > 0 && height > 0);
    let (_, scale_x) = scales(sw, width);
    let (_, scale_y) = scales(sh, height);
    let (ix, iy) = (scale_x.round(), scale_y.round());
    if (scale_x - ix).abs() < f64::EPSILON && (scale_y - iy).abs() < f64::EPSILON {
        return area_fast(img, width, height, ix as u32, iy as u32);
    }
    let xtab = area_table(sw, width, scale_x);
    let ytab = area_table(sh, height, scale_y);
    let src = img.as_raw();
    let row_len = sw as usize * 3;
    let out_len = width as usize * 3;
    let mut out = vec![0u8; out_len * height as usize];
    let mut buf = vec![0f32; out_len];
    let mut sum = vec![0f32; out_len];
    let mut current: Option<usize> = None;
    for y in &ytab {
        buf.iter_mut().for_each(|b| *b = 0.0);
        let row = &src[y.src * row_len..(y.src + 1) * row_len];
        for x in &xtab {
            for c in 0..3 {
                let (d, s) = (x.dst * 3 + c, x.src * 3 + c);
                buf[d] += f32::from(row[s]) * x.alpha;
            }
        }
        if current == Some(y.dst) {
            sum.iter_mut()
                .zip(&buf)
                .for_each(|(s, b)| *s += y.alpha * b);
        } else {
            if let Some(prev) = current {
                write_row(&mut out[prev * out_len..(prev + 1) * out_len], &sum);
            }
            sum.iter_mut().zip(&buf).for_each(|(s, b)| *s = y.alpha * b);
            current = Some(y.dst);
        }
    }
    if let Some(prev) = current {
        write_row(&mut out[prev * out_len..(prev + 1) * out_len], &sum);
    }
    RgbImage::from_raw(width, height, out).unwrap_or_default()
}

fn write_row(dst: &mut [u8], sum: &[f32]) {
    dst.iter_mut()
        .zip(sum)
        .for_each(|(d, &s)| *d = saturate_u8(f64::from(s)));
}

/// One weight of the area table: destination index, source index, weight.
struct AreaTap {
    dst: usize,
    src: usize,
    alpha: f32,
}

/// `computeResizeAreaTab`: the source cells covering each destination cell, with the partial
/// cells at both ends weighted by their covered fraction.
fn area_table(src_size: u32, dst_size: u32, scale: f64) -> Vec<AreaTap> {
    let ssize = src_size as f64;
    let mut tab = Vec::new();
    for dx in 0..dst_size as usize {
        let fsx1 = dx as f64 * scale;
        let fsx2 = fsx1 + scale;
        let cell = scale.min(ssize - fsx1);
        let mut sx1 = fsx1.ceil() as i64;
        let sx2 = (fsx2.floor() as i64).min(src_size as i64 - 1);
        sx1 = sx1.min(sx2);
        if sx1 as f64 - fsx1 > 1e-3 {
            tab.push(AreaTap {
                dst: dx,
                src: (sx1 - 1) as usize,
                alpha: ((sx1 as f64 - fsx1) / cell) as f32,
            });
        }
        for sx in sx1..sx2 {
            tab.push(AreaTap {
                dst: dx,
                src: sx as usize,
                alpha: (1.0 / cell) as f32,
            });
        }
        if fsx2 - sx2 as f64 > 1e-3 {
            tab.push(AreaTap {
                dst: dx,
                src: sx2 as usize,
                alpha: ((fsx2 - sx2 as f64).min(1.0).min(cell) / cell) as f32,
            });
        }
    }
    tab
}

/// `resizeAreaFast`: the mean of each `kx × ky` block as `sum · (1/area)` in f32, rounded half to
/// even, except 2×2 blocks, `(sum + 2) >> 2`; a block cut by the border averages what it has.
fn area_fast(img: &RgbImage, width: u32, height: u32, kx: u32, ky: u32) -> RgbImage {
    let (sw, sh) = img.dimensions();
    let inv_area = 1.0f32 / (kx * ky) as f32;
    RgbImage::from_fn(width, height, |dx, dy| {
        let mut px = [0u8; 3];
        for (c, out) in px.iter_mut().enumerate() {
            let (mut sum, mut count) = (0i32, 0i32);
            for y in dy * ky..((dy + 1) * ky).min(sh) {
                for x in dx * kx..((dx + 1) * kx).min(sw) {
                    sum += i32::from(img.get_pixel(x, y)[c]);
                    count += 1;
                }
            }
            let v = if (kx, ky) == (2, 2) && count == 4 {
                // OpenCV's 2x2 kernel rounds half up in integers
                *out = ((sum + 2) >> 2) as u8;
                continue;
            } else if count == (kx * ky) as i32 {
                sum as f32 * inv_area
            } else {
                sum as f32 / count.max(1) as f32
            };
            *out = saturate_u8(f64::from(v));
        }
        image::Rgb(px)
    })
}

/// Keys' cubic weights at fraction `x` (A = -0.75), as OpenCV's `interpolateCubic` writes them.
fn cubic_weights(x: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let c0 = ((A * (x + 1.0) - 5.0 * A) * (x + 1.0) + 8.0 * A) * (x + 1.0) - 4.0 * A;
    let c1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = ((A + 2.0) * (1.0 - x) - (A + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
    [c0, c1, c2, 1.0 - c0 - c1 - c2]
}

/// For each destination index: the four clamped source indices and their weights.
fn cubic_table(src_size: u32, dst_size: u32) -> Vec<([usize; 4], [f64; 4])> {
    let (_, scale) = scales(src_size, dst_size);
    let last = src_size as i64 - 1;
    (0..dst_size)
        .map(|d| {
            let f = (d as f64 + 0.5) * scale - 0.5;
            let base = f.floor();
            let w = cubic_weights(f - base);
            let idx = std::array::from_fn(|j| (base as i64 - 1 + j as i64).clamp(0, last) as usize);
            (idx, w)
        })
        .collect()
}

/// `cv2.resize(img, (width, height), interpolation=cv2.INTER_CUBIC)` (see the module docs for
/// how exact it is).
pub fn resize_cubic(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = img.dimensions();
    let xt = cubic_table(sw, width);
    let yt = cubic_table(sh, height);
    let src = img.as_raw();
    let (w, sw3) = (width as usize, sw as usize * 3);
    // horizontal pass over every source row, in f64
    let mut rows = vec![0f64; sh as usize * w * 3];
    for y in 0..sh as usize {
        let row = &src[y * sw3..(y + 1) * sw3];
        for (dx, (idx, wt)) in xt.iter().enumerate() {
            for c in 0..3 {
                rows[(y * w + dx) * 3 + c] =
                    (0..4).map(|j| f64::from(row[idx[j] * 3 + c]) * wt[j]).sum();
            }
        }
    }
    let mut out = vec![0u8; height as usize * w * 3];
    for (dy, (idx, wt)) in yt.iter().enumerate() {
        for i in 0..w * 3 {
            let v: f64 = (0..4).map(|k| rows[idx[k] * w * 3 + i] * wt[k]).sum();
            out[dy * w * 3 + i] = saturate_u8(v);
        }
    }
    RgbImage::from_raw(width, height, out).unwrap_or_default()
}
