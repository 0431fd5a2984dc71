//! Line charts: several series of (x, y) points over shared axes, y linear or log10, with grid
//! lines at round values, tick labels, a title and a legend.

use crate::canvas::{draw_line, fill};
use crate::font::{draw_text, text_width};
use image::{Rgb, RgbImage};

pub struct Series {
    pub label: String,
    pub color: [u8; 3],
    /// Non-finite values (and values ≤ 0 on a log axis) are left out and break the line.
    pub points: Vec<(f64, f64)>,
}

pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub log_y: bool,
    /// Fixed y range (in data units); `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
    pub width: u32,
    pub height: u32,
}

const SCALE: u32 = 2;
const INK: [u8; 3] = [20, 20, 20];
const GRID: [u8; 3] = [225, 225, 225];
const AXIS: [u8; 3] = [60, 60, 60];
const TOP: i64 = 54;
const BOTTOM_MARGIN: i64 = 44;
const RIGHT_MARGIN: i64 = 16;

/// Where the data land: the plot rectangle in pixels and the axis ranges it spans (y in log10
/// units on a log axis).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub left: i64,
    pub right: i64,
    pub top: i64,
    pub bottom: i64,
    pub x: (f64, f64),
    pub y: (f64, f64),
    pub log_y: bool,
    y_ticks: Vec<f64>,
    x_ticks: Vec<f64>,
}

impl Frame {
    /// The pixel of a data point, or `None` when it cannot be drawn (non-finite, ≤ 0 on log).
    pub fn to_pixel(&self, x: f64, y: f64) -> Option<(i64, i64)> {
        let ty = self.axis_y(y)?;
        x.is_finite().then(|| (self.x_pixel(x), self.y_pixel(ty)))
    }

    fn x_pixel(&self, x: f64) -> i64 {
        let f = (x - self.x.0) / (self.x.1 - self.x.0);
        (self.left as f64 + f * (self.right - self.left) as f64).round() as i64
    }

    /// The row of a value in axis units (log10 on a log axis).
    fn y_pixel(&self, t: f64) -> i64 {
        let f = (t - self.y.0) / (self.y.1 - self.y.0);
        (self.bottom as f64 - f * (self.bottom - self.top) as f64).round() as i64
    }

    fn axis_y(&self, y: f64) -> Option<f64> {
        let t = if self.log_y {
            (y > 0.0).then(|| y.log10())?
        } else {
            y
        };
        t.is_finite().then_some(t)
    }
}

impl LineChart {
    fn valid(&self, y: f64) -> bool {
        y.is_finite() && (!self.log_y || y > 0.0)
    }

    /// Axis ranges, ticks and the plot rectangle for this chart's data and size.
    pub fn frame(&self) -> Frame {
        let points = || {
            self.series
                .iter()
                .flat_map(|s| s.points.iter())
                .filter(|(x, y)| x.is_finite() && self.valid(*y))
        };
        let to_axis = |y: f64| if self.log_y { y.log10() } else { y };
        let x = padded(min_max(points().map(|p| p.0)), 0.0, 1.0);
        let y = match self.y_range {
            Some((lo, hi)) if self.valid(lo) && self.valid(hi) && hi > lo => {
                (to_axis(lo), to_axis(hi))
            }
            _ => padded(min_max(points().map(|p| to_axis(p.1))), 0.05, 0.5),
        };
        let y_ticks = if self.log_y {
            log_ticks(y)
        } else {
            linear_ticks(y)
        };
        let label_w = y_ticks
            .iter()
            .map(|&t| {
                text_width(
                    &tick_label(if self.log_y { 10f64.powf(t) } else { t }),
                    SCALE,
                )
            })
            .max()
            .unwrap_or(0) as i64;
        Frame {
            left: label_w + 14,
            right: self.width as i64 - RIGHT_MARGIN,
            top: TOP,
            bottom: self.height as i64 - BOTTOM_MARGIN,
            x_ticks: linear_ticks(x),
            x,
            y,
            log_y: self.log_y,
            y_ticks,
        }
    }

    pub fn render(&self) -> RgbImage {
        let mut img = RgbImage::from_pixel(self.width, self.height, Rgb([255, 255, 255]));
        let f = self.frame();
        draw_text(&mut img, f.left, 8, &self.title, SCALE, INK);
        // legend under the title
        let mut lx = f.left;
        for s in &self.series {
            fill(&mut img, lx, 32, 10, 10, s.color);
            draw_text(&mut img, lx + 14, 32, &s.label, SCALE, INK);
            lx += 14 + text_width(&s.label, SCALE) as i64 + 18;
        }
        for &t in &f.y_ticks {
            let py = f.y_pixel(t);
            fill(&mut img, f.left, py, f.right - f.left + 1, 1, GRID);
            let label = tick_label(if f.log_y { 10f64.powf(t) } else { t });
            let w = text_width(&label, SCALE) as i64;
            draw_text(&mut img, f.left - 8 - w, py - 5, &label, SCALE, INK);
        }
        for &t in &f.x_ticks {
            let px = f.x_pixel(t);
            fill(&mut img, px, f.top, 1, f.bottom - f.top, GRID);
            let label = tick_label(t);
            let w = text_width(&label, SCALE) as i64;
            draw_text(&mut img, px - w / 2, f.bottom + 8, &label, SCALE, INK);
        }
        fill(&mut img, f.left, f.top, 1, f.bottom - f.top + 1, AXIS);
        fill(&mut img, f.left, f.bottom, f.right - f.left + 1, 1, AXIS);
        let xw = text_width(&self.x_label, SCALE) as i64;
        let xl = (f.left + f.right - xw) / 2;
        draw_text(&mut img, xl, f.bottom + 24, &self.x_label, SCALE, INK);
        let mut any = false;
        for s in &self.series {
            let mut prev: Option<(i64, i64)> = None;
            for &(x, y) in &s.points {
                let p = f
                    .to_pixel(x, y)
                    .map(|(px, py)| (px, py.clamp(f.top, f.bottom)));
                match (prev, p) {
                    (Some(a), Some(b)) => draw_line(&mut img, a, b, 2, s.color),
                    (None, Some(b)) => fill(&mut img, b.0 - 1, b.1 - 1, 3, 3, s.color),
                    _ => {}
                }
                any |= p.is_some();
                prev = p;
            }
        }
        if !any {
            let w = text_width("NO DATA", SCALE) as i64;
            let y = (f.top + f.bottom) / 2;
            draw_text(
                &mut img,
                (f.left + f.right - w) / 2,
                y,
                "NO DATA",
                SCALE,
                INK,
            );
        }
        img
    }
}

fn min_max(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values.fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// The range widened by `pad` of its span on each side; a single value gets ±`flat`; no data
/// gives [0, 1].
fn padded(range: Option<(f64, f64)>, pad: f64, flat: f64) -> (f64, f64) {
    match range {
        None => (0.0, 1.0),
        Some((lo, hi)) if hi - lo <= f64::EPSILON * hi.abs().max(1.0) => {
            let d = if flat > 0.0 { flat } else { 0.5 };
            (lo - d, hi + d)
        }
        Some((lo, hi)) => {
            let d = (hi - lo) * pad;
            (lo - d, hi + d)
        }
    }
}

/// Multiples of a 1-2-5 step inside the range, about five of them.
fn linear_ticks((lo, hi): (f64, f64)) -> Vec<f64> {
    let raw = (hi - lo) / 5.0;
    if !raw.is_finite() || raw <= 0.0 {
        return vec![];
    }
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// Ticks of a log10 axis given in log10 units: whole decades (thinned to at most eight), or
/// 1-2-5 values within a decade or two, or linear ticks when the range is narrower still.
fn log_ticks((lo, hi): (f64, f64)) -> Vec<f64> {
    let decades: Vec<f64> = ((lo.ceil() as i64)..=(hi.floor() as i64))
        .map(|d| d as f64)
        .collect();
    if decades.len() >= 3 {
        let every = decades.len().div_ceil(8);
        return decades.into_iter().step_by(every).collect();
    }
    let mut ticks = Vec::new();
    for d in (lo.floor() as i64)..=(hi.ceil() as i64) {
        for m in [1.0f64, 2.0, 5.0] {
            let t = (m * 10f64.powi(d as i32)).log10();
            if t >= lo && t <= hi {
                ticks.push(t);
            }
        }
    }
    if ticks.len() >= 2 {
        return ticks;
    }
    linear_ticks((10f64.powf(lo), 10f64.powf(hi)))
        .into_iter()
        .filter(|v| *v > 0.0)
        .map(f64::log10)
        .collect()
}

/// A short label for a tick value: plain decimals for ordinary magnitudes, `2.5E-5` otherwise.
fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a < 1e-12 {
        return "0".into();
    }
    let trim = |s: String| -> String {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    };
    if (1e-2..1e5).contains(&a) {
        return trim(format!("{v:.4}"));
    }
    let s = format!("{v:.2e}");
    let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
    format!("{}E{exp}", trim(mantissa.to_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(y: f64, log_y: bool) -> LineChart {
        LineChart {
            title: "LOSS".into(),
            x_label: "STEP".into(),
            log_y,
            y_range: Some((1.0, 100.0)),
            series: vec![Series {
                label: "A".into(),
                color: [200, 0, 0],
                points: (0..=10).map(|k| (k as f64, y)).collect(),
            }],
            width: 320,
            height: 240,
        }
    }

    #[test]
    fn a_flat_series_is_drawn_on_its_row() {
        let chart = flat(10.0, true);
        let img = chart.render();
        assert_eq!((img.width(), img.height()), (320, 240));
        let f = chart.frame();
        // 10 is half way up a 1..100 log axis
        let (px, py) = f.to_pixel(5.0, 10.0).unwrap();
        assert_eq!(py, f.bottom - (f.bottom - f.top) / 2);
        assert_eq!(img.get_pixel(px as u32, py as u32).0, [200, 0, 0]);
        let far = (py - 20) as u32;
        assert_ne!(img.get_pixel(px as u32, far).0, [200, 0, 0]);
        // on a linear axis the same value sits near the bottom instead
        let lin = flat(10.0, false);
        let (_, ly) = lin.frame().to_pixel(5.0, 10.0).unwrap();
        assert!(ly > py + 30, "linear row {ly} vs log row {py}");
        // different data, different pixels
        assert_ne!(flat(30.0, true).render(), img);
    }

    #[test]
    fn unplottable_points_are_skipped() {
        let mut chart = flat(10.0, true);
        chart.series[0].points[3].1 = f64::NAN;
        chart.series[0].points[4].1 = -1.0;
        let f = chart.frame();
        assert!(f.to_pixel(3.0, -1.0).is_none() && f.to_pixel(3.0, f64::NAN).is_none());
        let img = chart.render();
        let (px, py) = f.to_pixel(3.5, 10.0).unwrap();
        assert_ne!(img.get_pixel(px as u32, py as u32).0, [200, 0, 0], "gap");
        // no points at all still renders a frame
        chart.series[0].points.clear();
        chart.y_range = None;
        assert_eq!(chart.render().dimensions(), (320, 240));
    }

    #[test]
    fn ticks_and_labels() {
        assert_eq!(linear_ticks((0.0, 10.0)), [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(log_ticks((-3.2, 1.1)), [-3.0, -2.0, -1.0, 0.0, 1.0]);
        assert_eq!(log_ticks((0.0, 1.0)).len(), 4, "1, 2, 5, 10");
        assert_eq!(tick_label(0.05), "0.05");
        assert_eq!(tick_label(2500.0), "2500");
        assert_eq!(tick_label(2.5e-5), "2.5E-5");
        assert_eq!(tick_label(1e-4), "1E-4");
        assert_eq!(tick_label(0.0), "0");
    }
}
