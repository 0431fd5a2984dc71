//! The evaluation report: markdown table, JSON, a PNG bar chart of success per suite, and a
//! PNG strip of rollouts. Labels are drawn with a small hand-made 3x5 bitmap font.

use crate::eval::EvalReport;
use crate::SimError;
use image::{Rgb, RgbImage};
use std::path::{Path, PathBuf};

/// 3x5 glyphs, one row per 3 bits (MSB = left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '%' => [5, 1, 2, 4, 5],
        '-' => [0, 0, 7, 0, 0],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        ' ' => [0; 5],
        _ => return None,
    })
}

/// Width in pixels of `text` at `scale`.
pub fn text_width(text: &str, scale: u32) -> u32 {
    (text.chars().count() as u32 * 4).saturating_sub(1) * scale
}

/// Draw `text` with its top-left at (x, y); unknown characters draw as '?'-less blanks.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, color: [u8; 3]) {
    let s = scale as i64;
    for (k, c) in text.chars().enumerate() {
        let rows = glyph(c).unwrap_or([0; 5]);
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) == 0 {
                    continue;
                }
                let (x0, y0) = (x + (k as i64 * 4 + col) * s, y + r as i64 * s);
                fill(img, x0, y0, s, s, color);
            }
        }
    }
}

fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, color: [u8; 3]) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for yy in y.max(0)..(y + h).min(ih) {
        for xx in x.max(0)..(x + w).min(iw) {
            img.put_pixel(xx as u32, yy as u32, Rgb(color));
        }
    }
}

pub(crate) fn save_rgb(img: &RgbImage, path: &Path) -> Result<(), SimError> {
    img.save(path).map_err(|source| SimError::Image {
        path: path.to_path_buf(),
        source,
    })
}

const BAR_COLORS: [[u8; 3]; 4] = [[66, 133, 244], [52, 168, 83], [251, 188, 5], [234, 67, 53]];

/// A bar chart of success rate per suite (plus the overall mean).
pub fn success_chart(report: &EvalReport) -> RgbImage {
    let mut bars: Vec<(String, f32)> = report
        .suites
        .iter()
        .map(|s| (s.suite.name().to_string(), s.success_rate))
        .collect();
    bars.push(("overall".into(), report.overall));
    let (bw, gap, left, top, plot_h) = (60i64, 30i64, 40i64, 40i64, 160i64);
    let w = left + bars.len() as i64 * (bw + gap) + gap;
    let h = top + plot_h + 40;
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    let title = format!("SUCCESS RATE - {}", report.policy);
    draw_text(&mut img, left, 10, &title, 2, [20, 20, 20]);
    // axis and grid at 0, 50, 100 %
    for (frac, label) in [(0.0, "0"), (0.5, "50"), (1.0, "100")] {
        let y = top + plot_h - (frac * plot_h as f32) as i64;
        fill(&mut img, left - 4, y, w - left - 10, 1, [200, 200, 200]);
        draw_text(&mut img, 4, y - 2, label, 1, [90, 90, 90]);
    }
    fill(&mut img, left - 4, top, 1, plot_h + 1, [60, 60, 60]);
    for (i, (name, rate)) in bars.iter().enumerate() {
        let x = left + gap + i as i64 * (bw + gap);
        let bh = (rate.clamp(0.0, 1.0) * plot_h as f32).round() as i64;
        let color = if i < BAR_COLORS.len() {
            BAR_COLORS[i]
        } else {
            [110, 110, 110]
        };
        fill(&mut img, x, top + plot_h - bh, bw, bh.max(1), color);
        let pct = format!("{:.1}%", 100.0 * rate);
        let tw = text_width(&pct, 2) as i64;
        draw_text(
            &mut img,
            x + (bw - tw) / 2,
            top + plot_h - bh - 14,
            &pct,
            2,
            [20, 20, 20],
        );
        let nw = text_width(name, 2) as i64;
        draw_text(
            &mut img,
            x + (bw - nw) / 2,
            top + plot_h + 10,
            name,
            2,
            [20, 20, 20],
        );
    }
    img
}

/// Rows of rollouts: up to `per_row` frames each, evenly spaced, last frame included;
/// a green (success) or red (failure) bar on the left and a label above.
pub fn rollout_strip(report: &EvalReport, per_row: usize) -> Option<RgbImage> {
    let rolls: Vec<_> = report
        .rollouts
        .iter()
        .filter(|r| !r.frames.is_empty())
        .collect();
    let first = rolls.first()?;
    let (fw, fh) = (first.frames[0].width as i64, first.frames[0].height as i64);
    let per_row = per_row.max(2);
    let (pad, label_h, mark) = (2i64, 9i64, 6i64);
    let row_h = label_h + fh + pad;
    let w = mark + pad + per_row as i64 * (fw + pad);
    let h = rolls.len() as i64 * row_h + pad;
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    for (r, roll) in rolls.iter().enumerate() {
        let y = pad + r as i64 * row_h;
        let ok = if roll.success {
            [40, 170, 60]
        } else {
            [210, 40, 40]
        };
        let label = format!(
            "{} T{} I{} {}",
            roll.suite.name(),
            roll.task_index,
            roll.init_index,
            if roll.success { "SUCCESS" } else { "FAIL" }
        );
        draw_text(&mut img, mark + pad, y, &label, 1, ok);
        fill(&mut img, 0, y, mark, label_h + fh, ok);
        let n = roll.frames.len();
        let k = per_row.min(n);
        for j in 0..k {
            let idx = if k == 1 { n - 1 } else { j * (n - 1) / (k - 1) };
            let f = &roll.frames[idx];
            if f.width as i64 != fw || f.height as i64 != fh {
                continue;
            }
            let x0 = mark + pad + j as i64 * (fw + pad);
            for yy in 0..fh {
                for xx in 0..fw {
                    let o = ((yy * fw + xx) * 3) as usize;
                    let px = [f.data[o], f.data[o + 1], f.data[o + 2]];
                    img.put_pixel((x0 + xx) as u32, (y + label_h + yy) as u32, Rgb(px));
                }
            }
        }
    }
    Some(img)
}

/// Write `report.md`, `report.json` (full results), `summary.json`, `success.png` and
/// `rollouts.png` (when rollouts were kept) into `dir`; returns the paths written.
pub fn write_report(report: &EvalReport, dir: &Path) -> Result<Vec<PathBuf>, SimError> {
    std::fs::create_dir_all(dir).map_err(|source| SimError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let write = |name: &str, text: String| -> Result<PathBuf, SimError> {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(|source| SimError::Io {
            path: p.clone(),
            source,
        })?;
        Ok(p)
    };
    let mut out = Vec::new();
    let mut md = report.markdown();
    md += "\n![success per suite](success.png)\n";
    let strip = rollout_strip(report, 8);
    if strip.is_some() {
        md += "\n![rollouts (green: success, red: failure)](rollouts.png)\n";
    }
    out.push(write("report.md", md)?);
    out.push(write("report.json", serde_json::to_string_pretty(report)?)?);
    out.push(write(
        "summary.json",
        serde_json::to_string(&report.summary_json())?,
    )?);
    let p = dir.join("success.png");
    save_rgb(&success_chart(report), &p)?;
    out.push(p);
    if let Some(img) = strip {
        let p = dir.join("rollouts.png");
        save_rgb(&img, &p)?;
        out.push(p);
    }
    Ok(out)
}

/// Write PNGs of the first `count` initial states of a task into `dir`:
/// `{suite}_t{task}_i{init}_{agent|wrist}_{rgb|depth}.png` (depth as a colour
/// visualisation) and `..._depth_mm.png` (16-bit millimetres). Returns the paths.
pub fn write_initial_states(
    suite: crate::Suite,
    task_index: usize,
    count: usize,
    renderer: &crate::Renderer,
    dir: &Path,
) -> Result<Vec<PathBuf>, SimError> {
    let task = suite.task(task_index)?;
    std::fs::create_dir_all(dir).map_err(|source| SimError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut out = Vec::new();
    for init in 0..count.min(crate::INIT_STATES) {
        let world = task.initial_state(init)?;
        let v = renderer.render_views(&world);
        let stem = format!("{}_t{}_i{}", suite.name(), task_index, init);
        for (cam, rgb, depth) in [
            ("agent", &v.agent_rgb, &v.agent_depth),
            ("wrist", &v.wrist_rgb, &v.wrist_depth),
        ] {
            let p = dir.join(format!("{stem}_{cam}_rgb.png"));
            rgb.save_png(&p)?;
            out.push(p);
            let p = dir.join(format!("{stem}_{cam}_depth.png"));
            depth.visualize().save_png(&p)?;
            out.push(p);
            let p = dir.join(format!("{stem}_{cam}_depth_mm.png"));
            depth.save_png_mm(&p)?;
            out.push(p);
        }
    }
    Ok(out)
}
