//! The evaluation report: markdown table, JSON, a PNG bar chart of success per suite, and a
//! PNG strip of rollouts. Labels and charts come from the `plot` crate (a 3x5 bitmap font, no
//! system fonts).

use crate::eval::EvalReport;
use crate::render::save_rgb;
use crate::SimError;
use image::{Rgb, RgbImage};
use plot::{draw_text, fill, Bar, BarChart};
use std::path::{Path, PathBuf};

const BAR_COLORS: [[u8; 3]; 4] = [[66, 133, 244], [52, 168, 83], [251, 188, 5], [234, 67, 53]];

/// A bar chart of success rate per suite (plus the overall mean).
pub fn success_chart(report: &EvalReport) -> RgbImage {
    let mut rates: Vec<(String, f32)> = report
        .suites
        .iter()
        .map(|s| (s.suite.name().to_string(), s.success_rate))
        .collect();
    rates.push(("overall".into(), report.overall));
    let bars = rates
        .into_iter()
        .enumerate()
        .map(|(i, (label, rate))| Bar {
            label,
            value: rate,
            value_label: format!("{:.1}%", 100.0 * rate),
            color: BAR_COLORS.get(i).copied().unwrap_or([110, 110, 110]),
        })
        .collect();
    BarChart {
        title: format!("SUCCESS RATE - {}", report.policy),
        bars,
        grid: [(0.0, "0"), (0.5, "50"), (1.0, "100")]
            .map(|(f, l)| (f, l.to_owned()))
            .to_vec(),
    }
    .render()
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
    write_report_against(report, None, dir)
}

/// [`write_report`] with report.md's uncertainty section also testing the policy against
/// `baseline`, a report of another policy on the same episodes.
pub fn write_report_against(
    report: &EvalReport,
    baseline: Option<&EvalReport>,
    dir: &Path,
) -> Result<Vec<PathBuf>, SimError> {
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
    md += "\n";
    md += &report.uncertainty_section(baseline);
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
