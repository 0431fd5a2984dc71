//! Vertical bar charts on a fixed [0, 1] axis: one bar per value, its label under it and its
//! value label above it, horizontal grid lines with labels on the left.

use crate::canvas::fill;
use crate::font::{draw_text, text_width};
use image::{Rgb, RgbImage};

pub struct Bar {
    pub label: String,
    /// Height as a fraction of the axis (clamped to [0, 1]).
    pub value: f32,
    /// Drawn above the bar (e.g. "87.5%").
    pub value_label: String,
    pub color: [u8; 3],
}

pub struct BarChart {
    pub title: String,
    pub bars: Vec<Bar>,
    /// Grid lines: (fraction of the axis, label).
    pub grid: Vec<(f32, String)>,
}

// layout in pixels: bar width, gap between bars, left margin, title band, axis height
const BAR_W: i64 = 60;
const GAP: i64 = 30;
const LEFT: i64 = 40;
const TOP: i64 = 40;
const PLOT_H: i64 = 160;
const INK: [u8; 3] = [20, 20, 20];

impl BarChart {
    pub fn render(&self) -> RgbImage {
        let w = LEFT + self.bars.len() as i64 * (BAR_W + GAP) + GAP;
        let h = TOP + PLOT_H + 40;
        let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
        draw_text(&mut img, LEFT, 10, &self.title, 2, INK);
        for (frac, label) in &self.grid {
            let y = TOP + PLOT_H - (frac * PLOT_H as f32) as i64;
            fill(&mut img, LEFT - 4, y, w - LEFT - 10, 1, [200, 200, 200]);
            draw_text(&mut img, 4, y - 2, label, 1, [90, 90, 90]);
        }
        fill(&mut img, LEFT - 4, TOP, 1, PLOT_H + 1, [60, 60, 60]);
        for (i, bar) in self.bars.iter().enumerate() {
            let x = LEFT + GAP + i as i64 * (BAR_W + GAP);
            let bh = (bar.value.clamp(0.0, 1.0) * PLOT_H as f32).round() as i64;
            fill(&mut img, x, TOP + PLOT_H - bh, BAR_W, bh.max(1), bar.color);
            let tw = text_width(&bar.value_label, 2) as i64;
            let y = TOP + PLOT_H - bh - 14;
            draw_text(&mut img, x + (BAR_W - tw) / 2, y, &bar.value_label, 2, INK);
            let nw = text_width(&bar.label, 2) as i64;
            let y = TOP + PLOT_H + 10;
            draw_text(&mut img, x + (BAR_W - nw) / 2, y, &bar.label, 2, INK);
        }
        img
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart(value: f32) -> BarChart {
        BarChart {
            title: "T".into(),
            bars: vec![Bar {
                label: "A".into(),
                value,
                value_label: String::new(),
                color: [1, 2, 3],
            }],
            grid: vec![(0.0, "0".into())],
        }
    }

    #[test]
    fn bar_height_follows_the_value() {
        let img = chart(0.5).render();
        assert_eq!((img.width(), img.height()), (160, 240));
        let x = (LEFT + GAP + BAR_W / 2) as u32;
        // half of the 160-pixel axis is filled, from the axis line up
        let top_of_bar = (TOP + PLOT_H - 80) as u32;
        assert_eq!(img.get_pixel(x, top_of_bar).0, [1, 2, 3]);
        assert_eq!(img.get_pixel(x, top_of_bar - 1).0, [255, 255, 255]);
        assert_ne!(chart(0.25).render(), img);
    }
}
