//! What a video file is, from `ffprobe`: the first video stream's size, frame rate, frame
//! count, codec, pixel format and duration ([`probe`]); and the container's start time and last
//! packet time, which frame lookup needs for files that do not start at 0 and for its errors.

use super::tools::{
    check_exists, ensure_ffmpeg, ffprobe_bin, last_line, spawn_err, stderr_lines, video_err,
};
use crate::Result;
use std::path::Path;
use std::process::{Command, Stdio};

/// What ffprobe says about a file's first video stream.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    /// `avg_frame_rate` (falls back to `r_frame_rate`).
    pub fps: f64,
    /// `nb_frames` when the container records it (mp4 does).
    pub frames: Option<u64>,
    /// ffprobe's `codec_name`, e.g. `"av1"`, `"h264"`.
    pub codec: String,
    pub pix_fmt: String,
    /// The stream's duration, else the container's.
    pub duration_s: Option<f64>,
}

fn parse_rational(s: &str) -> Option<f64> {
    let (n, d) = s.split_once('/').unwrap_or((s, "1"));
    let n: f64 = n.trim().parse().ok()?;
    let d: f64 = d.trim().parse().ok()?;
    (d != 0.0 && n.is_finite() && n > 0.0).then_some(n / d)
}

fn json_f64(v: &serde_json::Value) -> Option<f64> {
    match v {
        serde_json::Value::String(s) => s.parse().ok(),
        serde_json::Value::Number(n) => n.as_f64(),
        _ => None,
    }
}

fn json_u64(v: &serde_json::Value) -> Option<u64> {
    match v {
        serde_json::Value::String(s) => s.parse().ok(),
        serde_json::Value::Number(n) => n.as_u64(),
        _ => None,
    }
}

fn run_ffprobe(path: &Path, args: &[&str]) -> Result<Vec<u8>> {
    check_exists(path)?;
    ensure_ffmpeg(path)?;
    let bin = ffprobe_bin();
    // `output()` reads stdout and stderr concurrently and reaps the child.
    let out = Command::new(&bin)
        .args(["-v", "error"])
        .args(args)
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| spawn_err(path, &bin, e))?;
    if !out.status.success() {
        return Err(video_err(
            path,
            format!(
                "ffprobe failed ({}): {}",
                out.status,
                last_line(&stderr_lines(&out.stderr))
            ),
        ));
    }
    Ok(out.stdout)
}

/// Reads the first video stream's properties (`ffprobe -show_streams -show_format -of json`).
pub fn probe(path: &Path) -> Result<VideoInfo> {
    let stdout = run_ffprobe(
        path,
        &[
            "-select_streams",
            "v:0",
            "-show_streams",
            "-show_format",
            "-of",
            "json",
        ],
    )?;
    let json: serde_json::Value = serde_json::from_slice(&stdout)
        .map_err(|e| video_err(path, format!("unreadable ffprobe output: {e}")))?;
    let stream = json
        .get("streams")
        .and_then(|s| s.as_array())
        .and_then(|s| s.first())
        .ok_or_else(|| video_err(path, "no video stream"))?;
    let dim = |key: &str| {
        stream
            .get(key)
            .and_then(json_u64)
            .and_then(|v| u32::try_from(v).ok())
            .filter(|&v| v > 0)
            .ok_or_else(|| video_err(path, format!("ffprobe reports no {key}")))
    };
    let rate = |key: &str| {
        stream
            .get(key)
            .and_then(|v| v.as_str())
            .and_then(parse_rational)
    };
    let fps = rate("avg_frame_rate")
        .or_else(|| rate("r_frame_rate"))
        .ok_or_else(|| video_err(path, "ffprobe reports no frame rate"))?;
    let text = |key: &str| {
        stream
            .get(key)
            .and_then(|v| v.as_str())
            .unwrap_or("")
            .to_string()
    };
    let duration_s = stream
        .get("duration")
        .and_then(json_f64)
        .or_else(|| json.get("format")?.get("duration").and_then(json_f64));
    Ok(VideoInfo {
        width: dim("width")?,
        height: dim("height")?,
        fps,
        frames: stream.get("nb_frames").and_then(json_u64),
        codec: text("codec_name"),
        pix_fmt: text("pix_fmt"),
        duration_s,
    })
}

/// The container's start time (seconds; 0 when unknown).
pub(super) fn start_time(path: &Path) -> Result<f64> {
    let out = run_ffprobe(
        path,
        &[
            "-show_entries",
            "format=start_time",
            "-of",
            "default=noprint_wrappers=1:nokey=1",
        ],
    )?;
    Ok(String::from_utf8_lossy(&out)
        .trim()
        .parse::<f64>()
        .unwrap_or(0.0))
}

/// The largest packet presentation time of the first video stream (no decoding; for errors).
pub(super) fn last_packet_time(path: &Path) -> Result<Option<f64>> {
    let out = run_ffprobe(
        path,
        &[
            "-select_streams",
            "v:0",
            "-show_entries",
            "packet=pts_time",
            "-of",
            "csv=p=0",
        ],
    )?;
    Ok(String::from_utf8_lossy(&out)
        .lines()
        .filter_map(|l| l.trim().trim_end_matches(',').parse::<f64>().ok())
        .reduce(f64::max))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates() {
        assert_eq!(parse_rational("30000/1001"), Some(30000.0 / 1001.0));
        assert_eq!(parse_rational("0/0"), None);
    }
}
