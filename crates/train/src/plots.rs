//! PNG plots of a run next to its checkpoints: `loss.png` (the total loss and its three terms —
//! action flow matching, visual CoT, linguistic CoT — on a log axis) and `lr.png` (the learning
//! rate of each parameter group), both against the step, drawn from `metrics.jsonl`.

use crate::metrics::MetricsLog;
use crate::{Result, TrainError};
use models::checkpoint::write_atomic;
use plot::{LineChart, Series};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const LOSS_PLOT: &str = "loss.png";
pub const LR_PLOT: &str = "lr.png";
const SIZE: (u32, u32) = (720, 420);

/// (metrics key, legend label, colour) of each loss curve.
const LOSSES: [(&str, &str, [u8; 3]); 4] = [
    ("loss", "total", [20, 20, 20]),
    ("action", "action", [66, 133, 244]),
    ("visual", "visual cot", [52, 168, 83]),
    ("linguistic", "linguistic cot", [234, 67, 53]),
];
const LRS: [(&str, &str, [u8; 3]); 3] = [
    ("lr_vlm", "vlm", [66, 133, 244]),
    ("lr_cot", "queries/projectors", [52, 168, 83]),
    ("lr_head", "action head", [234, 67, 53]),
];

/// One record per step (a step logged twice, before a crash and after the resume, keeps its
/// last record), in step order.
fn by_step(records: &[serde_json::Value]) -> BTreeMap<u64, &serde_json::Value> {
    records
        .iter()
        .filter_map(|r| Some((r["step"].as_u64()?, r)))
        .collect()
}

fn chart(
    records: &[serde_json::Value],
    title: &str,
    log_y: bool,
    curves: &[(&str, &str, [u8; 3])],
) -> LineChart {
    let steps = by_step(records);
    let series = curves
        .iter()
        .map(|(key, label, color)| Series {
            label: (*label).into(),
            color: *color,
            points: steps
                .iter()
                .filter_map(|(s, r)| Some((*s as f64, r[*key].as_f64()?)))
                .collect(),
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    LineChart {
        title: title.into(),
        x_label: "step".into(),
        log_y,
        y_range: None,
        series,
        width: SIZE.0,
        height: SIZE.1,
    }
}

/// The loss curves (log y).
pub fn loss_chart(records: &[serde_json::Value]) -> LineChart {
    chart(records, "training loss", true, &LOSSES)
}

/// The learning rate of each parameter group (linear y).
pub fn lr_chart(records: &[serde_json::Value]) -> LineChart {
    chart(records, "learning rate", false, &LRS)
}

/// Writes `loss.png` and `lr.png` into `out` (each atomically) from these metric records;
/// nothing when there are none yet. Returns the paths written.
pub fn write_plots(records: &[serde_json::Value], out: &Path) -> Result<Vec<PathBuf>> {
    if by_step(records).is_empty() {
        return Ok(vec![]);
    }
    let mut written = Vec::new();
    for (name, chart) in [
        (LOSS_PLOT, loss_chart(records)),
        (LR_PLOT, lr_chart(records)),
    ] {
        let path = out.join(name);
        let png = plot::encode_png(&chart.render())
            .map_err(|e| TrainError::Input(format!("{}: {e}", path.display())))?;
        write_atomic(&path, &png)?;
        written.push(path);
    }
    Ok(written)
}

/// [`write_plots`] from a run's `metrics.jsonl`.
pub fn plot_metrics(metrics: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    write_plots(&MetricsLog::read(metrics)?, out)
}
