//! The PNG panel of `dualcot explain`: the input frames, the teacher depth (full size and
//! pooled to the probe's grid), the probe's depth on one shared colour scale with a colour bar,
//! and the decoded / expert CoT text as captions, drawn with the plot crate's bitmap font.

use crate::explain::Explanation;
use crate::frames::Frame;
use crate::{InspectError, Result};
use image::{imageops, Rgb, RgbImage};
use models::checkpoint::write_atomic;
use plot::{draw_text, fill};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use tch::Tensor;

const TILE: u32 = 192;
const GAP: u32 = 8;
const MARGIN: u32 = 12;
/// Font scale: glyphs are 3x5 cells of `SCALE` pixels, 4 cells apart.
const SCALE: u32 = 2;
const LINE: u32 = 7 * SCALE;
const INK: [u8; 3] = [20, 20, 30];
const PAPER: [u8; 3] = [255, 255, 255];
const MISS: [u8; 3] = [0, 0, 0];

/// A depth map to show: `[H, W]` metres and a `[H, W]` mask (1 = a valid depth).
pub struct DepthTile<'a> {
    pub label: &'a str,
    pub depth: &'a Tensor,
    pub valid: Option<&'a Tensor>,
}

pub struct Panel<'a> {
    pub title: String,
    pub images: Vec<(&'a str, &'a RgbImage)>,
    pub depths: Vec<DepthTile<'a>>,
    /// Depths at or beyond this are misses.
    pub max_depth: f32,
    /// (heading, text) blocks under the tiles.
    pub captions: Vec<(String, String)>,
}

/// Values of a depth tile and whether each is valid.
fn values(tile: &DepthTile, max_depth: f32) -> Result<(i64, i64, Vec<f32>, Vec<bool>)> {
    let size = tile.depth.size();
    if size.len() != 2 {
        return Err(InspectError::Input(format!(
            "depth tile `{}` must be [H, W], got {size:?}",
            tile.label
        )));
    }
    let flat = |t: &Tensor| -> Result<Vec<f32>> {
        Ok(Vec::<f32>::try_from(
            t.f_to_kind(tch::Kind::Float)?.f_flatten(0, -1)?,
        )?)
    };
    let d = flat(tile.depth)?;
    let ok = match tile.valid {
        Some(v) => flat(v)?.into_iter().map(|x| x > 0.5).collect(),
        None => d
            .iter()
            .map(|&x| x.is_finite() && x > 0.0 && x < max_depth)
            .collect(),
    };
    Ok((size[0], size[1], d, ok))
}

/// A dark-purple (far) to pale-yellow (near) ramp, `v` in [0, 1] with 1 = near.
fn ramp(v: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [10.0, 5.0, 40.0],
        [85.0, 20.0, 125.0],
        [185.0, 55.0, 120.0],
        [250.0, 140.0, 95.0],
        [252.0, 250.0, 190.0],
    ];
    let x = v.clamp(0.0, 1.0) * 4.0;
    let k = (x.floor() as usize).min(3);
    let f = x - k as f32;
    let c = |i: usize| (STOPS[k][i] + f * (STOPS[k + 1][i] - STOPS[k][i])) as u8;
    [c(0), c(1), c(2)]
}

fn fit(img: &RgbImage) -> RgbImage {
    let s = (TILE as f32 / img.width().max(img.height()) as f32).max(f32::MIN_POSITIVE);
    let (w, h) = (
        ((img.width() as f32 * s).round() as u32).clamp(1, TILE),
        ((img.height() as f32 * s).round() as u32).clamp(1, TILE),
    );
    imageops::resize(img, w, h, imageops::FilterType::Nearest)
}

/// Greedy word wrap at `width` characters (long words are split).
pub fn wrap(text: &str, width: usize) -> Vec<String> {
    let width = width.max(1);
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        let mut word = word.to_owned();
        while word.chars().count() > width {
            if !line.is_empty() {
                lines.push(std::mem::take(&mut line));
            }
            let head: String = word.chars().take(width).collect();
            word = word.chars().skip(width).collect();
            lines.push(head);
        }
        let need = line.chars().count() + usize::from(!line.is_empty()) + word.chars().count();
        if need > width && !line.is_empty() {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(&word);
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

/// Draws the panel. The depth colour scale runs over the valid values of the first depth tile
/// (the teacher's when there is one), so all tiles compare on the same scale.
pub fn render(p: &Panel) -> Result<RgbImage> {
    let tiles = (p.images.len() + p.depths.len()).max(1) as u32;
    let width = 2 * MARGIN + tiles * TILE + (tiles - 1) * GAP;
    let chars = ((width - 2 * MARGIN) / (4 * SCALE)) as usize;
    let mut caption_lines: Vec<(bool, String)> = Vec::new();
    for (heading, text) in &p.captions {
        caption_lines.push((true, heading.clone()));
        caption_lines.extend(wrap(text, chars).into_iter().map(|l| (false, l)));
        caption_lines.push((false, String::new()));
    }
    let depth_values = p
        .depths
        .iter()
        .map(|t| values(t, p.max_depth))
        .collect::<Result<Vec<_>>>()?;
    let (lo, hi) = depth_values
        .first()
        .map(|(_, _, d, ok)| {
            d.iter()
                .zip(ok)
                .filter(|(_, &ok)| ok)
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), (&x, _)| {
                    (a.min(x), b.max(x))
                })
        })
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .unwrap_or((0.0, 1.0));
    let span = (hi - lo).max(1e-6);
    let bar = !p.depths.is_empty();
    let tiles_top = MARGIN + 3 * LINE;
    let bar_top = tiles_top + TILE + GAP;
    let captions_top = bar_top + if bar { 3 * LINE } else { 0 };
    let height = captions_top + caption_lines.len() as u32 * LINE + MARGIN;
    let mut img = RgbImage::from_pixel(width, height, Rgb(PAPER));
    draw_text(&mut img, MARGIN as i64, MARGIN as i64, &p.title, SCALE, INK);
    let mut x = MARGIN;
    let place = |img: &mut RgbImage, label: &str, tile: &RgbImage, x: u32| {
        draw_text(img, x as i64, (tiles_top - LINE) as i64, label, SCALE, INK);
        imageops::replace(img, &fit(tile), x as i64, tiles_top as i64);
    };
    for (label, frame) in &p.images {
        place(&mut img, label, frame, x);
        x += TILE + GAP;
    }
    let depth_x = x;
    for (tile, (h, w, d, ok)) in p.depths.iter().zip(&depth_values) {
        let coloured = RgbImage::from_fn(*w as u32, *h as u32, |c, r| {
            let k = (r as i64 * w + c as i64) as usize;
            Rgb(if ok[k] {
                ramp(1.0 - (d[k] - lo) / span)
            } else {
                MISS
            })
        });
        place(&mut img, tile.label, &coloured, x);
        x += TILE + GAP;
    }
    if bar {
        let bar_w = x - GAP - depth_x;
        for k in 0..bar_w {
            let v = 1.0 - k as f32 / bar_w.max(2).saturating_sub(1) as f32;
            fill(
                &mut img,
                (depth_x + k) as i64,
                bar_top as i64,
                1,
                LINE as i64,
                ramp(v),
            );
        }
        let y = (bar_top + LINE + 4) as i64;
        let near = format!("{lo:.2} M (NEAR)");
        let far = format!("{hi:.2} M (FAR); BLACK = NO DEPTH");
        draw_text(&mut img, depth_x as i64, y, &near, SCALE, INK);
        let fw = plot::text_width(&far, SCALE);
        draw_text(
            &mut img,
            (depth_x + bar_w).saturating_sub(fw) as i64,
            y,
            &far,
            SCALE,
            INK,
        );
    }
    for (k, (heading, line)) in caption_lines.iter().enumerate() {
        let y = (captions_top + k as u32 * LINE) as i64;
        let color = if *heading { [150, 30, 30] } else { INK };
        draw_text(&mut img, MARGIN as i64, y, line, SCALE, color);
    }
    Ok(img)
}

/// What the page says about where a frame came from.
pub struct PageInfo<'a> {
    pub title: String,
    pub checkpoint: &'a Path,
    /// e.g. "episode 3, frame 10 of DIR" or the image paths.
    pub source: String,
    pub camera_names: &'a [String],
    pub max_depth: f32,
}

fn pct(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        100.0 * a as f64 / b as f64
    }
}

/// Writes `<dir>/<stem>.png` (the panel) and `<dir>/<stem>.md` (the panel, the decoded and the
/// expert CoT in full, and the numbers); returns both paths.
pub fn write_page(
    dir: &Path,
    stem: &str,
    info: &PageInfo,
    frame: &Frame,
    e: &Explanation,
) -> Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(dir).map_err(|err| InspectError::io(dir, err))?;
    let short = |name: &str| name.rsplit('.').next().unwrap_or(name).replace('_', " ");
    let labels: Vec<String> = info.camera_names.iter().map(|c| short(c)).collect();
    let mut depths = Vec::new();
    if let Some(d) = &frame.depth {
        depths.push(DepthTile {
            label: "TEACHER DEPTH",
            depth: d,
            valid: None,
        });
    }
    if let Some((grid, valid)) = &e.teacher_grid {
        depths.push(DepthTile {
            label: "TEACHER, PROBE GRID",
            depth: grid,
            valid: Some(valid),
        });
    }
    if let Some(p) = &e.probe_depth {
        depths.push(DepthTile {
            label: "PROBE DEPTH",
            depth: p,
            valid: None,
        });
    }
    let mut captions = vec![("INSTRUCTION".to_owned(), frame.instruction.clone())];
    if let Some(d) = &e.decoded {
        captions.push(("DECODED COT".into(), d.text.clone()));
    }
    if let Some(expert) = &frame.cot {
        captions.push(("EXPERT COT".into(), expert.clone()));
    }
    let mut numbers = Vec::new();
    if let Some(c) = &e.cot_score {
        numbers.push(format!(
            "COT TOKENS {}/{} = {:.1}% (TRAINING WINDOW), {}/{} WHOLE, TEACHER-FORCED {}/{}",
            c.window.correct,
            c.window.tokens,
            pct(c.window.correct, c.window.tokens),
            c.full.correct,
            c.full.tokens,
            c.forced.correct,
            c.forced.tokens
        ));
        if let Some(n) = c.location {
            numbers.push(format!(
                "LOCATION NUMBERS MEAN |ERROR| {:.3} M ({} OF {} WITHIN 0.01 M)",
                n.mean_abs_error(),
                n.within_step,
                n.values
            ));
        }
    }
    if let Some(s) = &e.depth_scores {
        numbers.push(format!(
            "DEPTH RMSE PROBE {:.3} M, PER-CELL MEAN {:.3} M, GLOBAL MEAN {:.3} M",
            s.probe.rmse, s.cell_mean_baseline.rmse, s.global_mean_baseline.rmse
        ));
    }
    if !numbers.is_empty() {
        captions.push(("SCORES".into(), numbers.join("; ")));
    }
    let images: Vec<(&str, &RgbImage)> = labels
        .iter()
        .map(String::as_str)
        .zip(frame.images.iter())
        .collect();
    let png = render(&Panel {
        title: info.title.clone(),
        images,
        depths,
        max_depth: info.max_depth,
        captions,
    })?;
    let png_path = dir.join(format!("{stem}.png"));
    let bytes = plot::encode_png(&png).map_err(|err| InspectError::Input(err.to_string()))?;
    write_atomic(&png_path, &bytes)?;

    let mut md = String::new();
    let _ = writeln!(md, "# {}\n\n![explain panel]({stem}.png)\n", info.title);
    let _ = writeln!(md, "- checkpoint: `{}`", info.checkpoint.display());
    let _ = writeln!(md, "- frame: {}", info.source);
    let _ = writeln!(md, "- instruction: \"{}\"\n", frame.instruction);
    let _ = writeln!(
        md,
        "## Decoded linguistic CoT\n\nGreedy decoding of the aux LM from the P_lin(H_lin) prefix:\n"
    );
    match &e.decoded {
        Some(d) => {
            let _ = writeln!(md, "```text\n{}\n```\n", d.text);
        }
        None => {
            let _ = writeln!(md, "(this checkpoint has no linguistic CoT)\n");
        }
    }
    if let Some(expert) = &frame.cot {
        let _ = writeln!(md, "## Expert CoT (dataset)\n\n```text\n{expert}\n```\n");
    }
    if let Some(c) = &e.cot_score {
        let yes = |b: bool| if b { "yes" } else { "no" };
        let (w, full) = (c.window, c.full);
        let _ = writeln!(
            md,
            "Token accuracy of greedy decoding (position-wise over the expert's tokens): {}/{} \
             ({:.1} %) of the training target (first tokens + end token), exact: {}; {}/{} \
             ({:.1} %) of the whole CoT, exact: {}. Parts equal to the expert's: State {}, \
             Location {}, Action {}. Greedy decoding continued after the expert's first token: \
             {}/{} ({:.1} %). Teacher-forced (the expert's previous tokens fed in): {}/{} \
             ({:.1} %) next tokens right, CE {:.3} nats/token.\n",
            w.correct,
            w.tokens,
            pct(w.correct, w.tokens),
            yes(w.exact),
            full.correct,
            full.tokens,
            pct(full.correct, full.tokens),
            yes(full.exact),
            yes(c.parts[0]),
            yes(c.parts[1]),
            yes(c.parts[2]),
            c.after_first.correct,
            c.after_first.tokens,
            pct(c.after_first.correct, c.after_first.tokens),
            c.forced.correct,
            c.forced.tokens,
            pct(c.forced.correct, c.forced.tokens),
            c.forced_ce
        );
        let _ = match c.location {
            Some(n) => writeln!(
                md,
                "Location numbers (metres), decoded against the expert's: mean |error| {:.3} m \
                 over {} values, {} within 0.01 m.\n",
                n.mean_abs_error(),
                n.values,
                n.within_step
            ),
            None => writeln!(
                md,
                "Location numbers: not compared (a Location part is missing, or the decoded one \
                 names other objects, relations or counts of values than the expert's).\n"
            ),
        };
    }
    if e.probe_depth.is_some() {
        let _ = writeln!(md, "## Depth probe\n");
        match &e.depth_scores {
            Some(s) => {
                let _ = writeln!(
                    md,
                    "Against the teacher depth pooled to the probe grid ({} cells): probe RMSE \
                     {:.4} m (abs-rel {:.4}); constant baselines from the probe's training frames: \
                     per-cell mean {:.4} m ({:.4}), global mean {:.4} m ({:.4}).\n",
                    s.probe.cells,
                    s.probe.rmse,
                    s.probe.abs_rel,
                    s.cell_mean_baseline.rmse,
                    s.cell_mean_baseline.abs_rel,
                    s.global_mean_baseline.rmse,
                    s.global_mean_baseline.abs_rel
                );
            }
            None => {
                let _ = writeln!(md, "(no teacher depth for this frame: probe output only)\n");
            }
        }
    }
    let md_path = dir.join(format!("{stem}.md"));
    write_atomic(&md_path, md.as_bytes())?;
    Ok((png_path, md_path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_keeps_words_and_width() {
        let lines = wrap("state: sub-task 1/1 reaching, gripper open", 12);
        assert!(lines.iter().all(|l| l.chars().count() <= 12), "{lines:?}");
        assert_eq!(
            lines.join(" "),
            "state: sub-task 1/1 reaching, gripper open"
        );
        assert_eq!(wrap("abcdefghij", 4), vec!["abcd", "efgh", "ij"]);
        assert!(wrap("", 10).is_empty());
    }

    #[test]
    fn render_places_tiles_and_shares_the_depth_scale() {
        let frame = RgbImage::from_pixel(64, 64, Rgb([200, 10, 10]));
        // a depth ramp left (near) to right (far), one miss in the corner
        let mut d: Vec<f32> = (0..64 * 64).map(|k| 0.5 + (k % 64) as f32 / 64.0).collect();
        d[0] = 10.0;
        let depth = Tensor::from_slice(&d).view([64, 64]);
        let coarse = Tensor::from_slice(&[0.5f32, 1.5]).view([1, 2]);
        let panel = Panel {
            title: "TEST".into(),
            images: vec![("AGENT", &frame)],
            depths: vec![
                DepthTile {
                    label: "TEACHER",
                    depth: &depth,
                    valid: None,
                },
                DepthTile {
                    label: "PROBE",
                    depth: &coarse,
                    valid: None,
                },
            ],
            max_depth: 10.0,
            captions: vec![("DECODED".into(), "state: reaching. ".repeat(20))],
        };
        let img = render(&panel).unwrap();
        assert_eq!(img.width(), 2 * MARGIN + 3 * TILE + 2 * GAP);
        let at = |x: u32, y: u32| img.get_pixel(x, y).0;
        let top = MARGIN + 3 * LINE;
        assert_eq!(
            at(MARGIN + 5, top + 5 + 3),
            [200, 10, 10],
            "the frame, upscaled"
        );
        let t0 = MARGIN + TILE + GAP;
        assert_eq!(at(t0, top), MISS, "the miss is black");
        // near is bright, far is dark, on the shared scale: the probe's near cell matches
        // the teacher's near column
        let near = at(t0 + 1, top + 100);
        let far = at(t0 + TILE - 2, top + 100);
        assert!(
            near.iter().map(|&c| c as u32).sum::<u32>()
                > far.iter().map(|&c| c as u32).sum::<u32>()
        );
        let t1 = t0 + TILE + GAP;
        assert_eq!(at(t1 + 3, top + 40), near);
        // the caption wrapped onto several lines below the colour bar
        assert!(img.height() > top + TILE + 3 * LINE + 4 * LINE);
    }
}
