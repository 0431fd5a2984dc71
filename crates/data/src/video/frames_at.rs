//! Frame-accurate lookup: the frame nearest each dataset timestamp, within a tolerance, from
//! one decode run over the span the timestamps cover (seeking to just before the earliest),
//! with the seek corrected for files that do not start at 0, and errors that say how far the
//! nearest frame was or where the video ends.

use super::decode::{run_decode, Flow, RunSummary};
use super::probe::{last_packet_time, start_time};
use super::tools::{check_exists, ensure_ffmpeg, video_err};
use crate::{DataError, Result};
use image::RgbImage;
use std::path::Path;

/// How far before the earliest wanted timestamp decoding starts (seconds).
const SEEK_MARGIN_S: f64 = 0.1;
pub(super) fn check_timestamps(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<()> {
    if !(tolerance_s.is_finite() && tolerance_s >= 0.0) {
        return Err(DataError::input(format!(
            "{}: tolerance_s must be finite and >= 0, got {tolerance_s}",
            path.display()
        )));
    }
    if let Some(ts) = timestamps.iter().find(|t| !t.is_finite()) {
        return Err(DataError::input(format!(
            "{}: timestamp {ts} is not a finite number",
            path.display()
        )));
    }
    Ok(())
}

/// Decodes the frames nearest to each timestamp (seconds, in the file's time base; any order,
/// duplicates allowed) and returns them in the order of `timestamps`.
///
/// The span from just before the earliest timestamp to the latest is decoded once,
/// sequentially, by one ffmpeg process. A timestamp whose nearest frame is more than
/// `tolerance_s` away is an error naming the file and the timestamp (and, past the end of the
/// file, the last frame's time).
pub fn decode_at(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<RgbImage>> {
    check_exists(path)?;
    check_timestamps(path, timestamps, tolerance_s)?;
    if timestamps.is_empty() {
        return Ok(Vec::new());
    }
    ensure_ffmpeg(path)?;
    let mut wanted: Vec<f64> = timestamps.to_vec();
    wanted.sort_by(f64::total_cmp);
    wanted.dedup();
    let lo = wanted[0];
    let seek_abs = lo - tolerance_s - SEEK_MARGIN_S;

    let mut matched = decode_matching(path, &wanted, tolerance_s, seek_abs, 0.0)?;
    if seek_abs > 0.0
        && matched
            .summary
            .first_pts
            .is_none_or(|first| first > lo - tolerance_s)
    {
        // Input seeking is relative to the file's start time: correct for a nonzero one.
        let start = start_time(path)?;
        if start > 1e-9 {
            matched = decode_matching(path, &wanted, tolerance_s, seek_abs, start)?;
        }
    }

    let Matched {
        summary,
        best,
        kept,
        all_pts,
        size,
    } = matched;
    let (w, h) = size.unwrap_or((0, 0));
    let mut by_wanted: Vec<usize> = Vec::with_capacity(wanted.len());
    for (i, &ts) in wanted.iter().enumerate() {
        match best[i] {
            Some((_, slot)) => by_wanted.push(slot),
            None => {
                return Err(missing_frame_error(
                    path,
                    ts,
                    tolerance_s,
                    &summary,
                    &all_pts,
                ))
            }
        }
    }
    let mut out = Vec::with_capacity(timestamps.len());
    for ts in timestamps {
        let i = wanted
            .binary_search_by(|p| p.total_cmp(ts))
            .map_err(|_| video_err(path, "internal: timestamp lost"))?;
        let frame = RgbImage::from_raw(w, h, kept[by_wanted[i]].clone())
            .ok_or_else(|| video_err(path, "internal: frame buffer has the wrong size"))?;
        out.push(frame);
    }
    Ok(out)
}

struct Matched {
    summary: RunSummary,
    /// Per wanted timestamp: (distance, index into `kept`) of the nearest frame in tolerance.
    best: Vec<Option<(f64, usize)>>,
    kept: Vec<Vec<u8>>,
    all_pts: Vec<f64>,
    size: Option<(u32, u32)>,
}

fn decode_matching(
    path: &Path,
    wanted: &[f64],
    tolerance_s: f64,
    seek_abs: f64,
    start_time: f64,
) -> Result<Matched> {
    let hi = wanted[wanted.len() - 1];
    let seek_rel = seek_abs - start_time;
    let mut best: Vec<Option<(f64, usize)>> = vec![None; wanted.len()];
    let mut kept: Vec<Vec<u8>> = Vec::new();
    let mut all_pts = Vec::new();
    let mut size = None;
    let summary = run_decode(
        path,
        (seek_rel > 0.0).then_some(seek_rel),
        |pts, w, h, rgb| {
            size = Some((w, h));
            all_pts.push(pts);
            // Wanted timestamps within tolerance of this frame: a contiguous range of `wanted`.
            let from = wanted.partition_point(|&t| t < pts - tolerance_s);
            let to = wanted.partition_point(|&t| t <= pts + tolerance_s);
            let mut slot = None;
            for i in from..to {
                let dist = (wanted[i] - pts).abs();
                if dist <= tolerance_s && best[i].is_none_or(|(d, _)| dist < d) {
                    let s = *slot.get_or_insert_with(|| {
                        kept.push(std::mem::take(rgb));
                        kept.len() - 1
                    });
                    best[i] = Some((dist, s));
                }
            }
            Ok(if pts > hi + tolerance_s {
                Flow::Stop
            } else {
                Flow::Continue
            })
        },
    )?;
    Ok(Matched {
        summary,
        best,
        kept,
        all_pts,
        size,
    })
}

fn missing_frame_error(
    path: &Path,
    ts: f64,
    tolerance_s: f64,
    summary: &RunSummary,
    all_pts: &[f64],
) -> DataError {
    let last = if summary.stopped {
        None
    } else if let Some(last) = summary.last_pts {
        Some(last)
    } else {
        // The seek landed past the last frame: find it from the packets (no decoding).
        last_packet_time(path).ok().flatten()
    };
    missing_frame(path, ts, tolerance_s, last, all_pts)
}

/// The error for timestamp `ts` that no frame matched: past the end when `last` (the video's
/// last frame, when known) is before it, else the nearest of the `decoded` frames' times.
pub(super) fn missing_frame(
    path: &Path,
    ts: f64,
    tolerance_s: f64,
    last: Option<f64>,
    decoded: &[f64],
) -> DataError {
    if let Some(last) = last.filter(|&last| ts > last + tolerance_s) {
        return video_err(
            path,
            format!(
                "timestamp {ts} s is past the end of the video: its last frame is at {last} s \
                 (tolerance_s {tolerance_s})"
            ),
        );
    }
    let nearest = decoded
        .iter()
        .copied()
        .min_by(|a, b| (a - ts).abs().total_cmp(&(b - ts).abs()));
    match nearest {
        Some(p) => video_err(
            path,
            format!(
                "no frame within tolerance_s {tolerance_s} of timestamp {ts} s: the nearest \
                 decoded frame is at {p} s ({:.6} s off)",
                (p - ts).abs()
            ),
        ),
        None => video_err(
            path,
            format!(
                "no frame within tolerance_s {tolerance_s} of timestamp {ts} s: nothing decoded"
            ),
        ),
    }
}
