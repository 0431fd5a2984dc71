//! Reading `ffmpeg`'s stderr while it decodes: the `showinfo` filter's time base and per-frame
//! lines (integer pts, so a frame's time is exact), forwarded frame by frame, and the tail of
//! the other lines kept for error messages.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader};
use std::sync::mpsc;

/// How many of ffmpeg's last non-frame stderr lines are kept for error messages.
const STDERR_TAIL: usize = 24;

/// One frame's line from the `showinfo` filter.
pub(super) struct FrameMeta {
    /// Presentation time in seconds (`None`: the frame had no pts).
    pub(super) pts_s: Option<f64>,
    pub(super) width: u32,
    pub(super) height: u32,
}

/// Parses `config in time_base: N/D, ...`.
fn parse_time_base(line: &str) -> Option<(i128, i128)> {
    let rest = &line[line.find("config in time_base:")? + "config in time_base:".len()..];
    let token = rest.split([',', ' ']).find(|t| !t.is_empty())?;
    let (n, d) = token.split_once('/')?;
    let (n, d): (i128, i128) = (n.parse().ok()?, d.parse().ok()?);
    (d != 0).then_some((n, d))
}

fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let at = line.find(key)? + key.len();
    line[at..].split_whitespace().next()
}

/// Parses a `showinfo` frame line (`n: 0 pts: 11264 pts_time:1.1 ... s:64x48 ...`).
fn parse_frame_line(line: &str, time_base: Option<(i128, i128)>) -> Option<FrameMeta> {
    if !line.contains("] n:") {
        return None;
    }
    let pts = field(line, " pts:")?;
    let (w, h) = field(line, " s:")?.split_once('x')?;
    let pts_s = match (pts.parse::<i128>(), time_base) {
        (Ok(p), Some((n, d))) => Some((p * n) as f64 / d as f64),
        _ => None,
    };
    Some(FrameMeta {
        pts_s,
        width: w.parse().ok()?,
        height: h.parse().ok()?,
    })
}

/// Reads ffmpeg's stderr: forwards each frame's `showinfo` line, keeps the other lines' tail.
pub(super) fn read_stderr(
    stderr: std::process::ChildStderr,
    tx: mpsc::Sender<FrameMeta>,
) -> VecDeque<String> {
    let mut tail = VecDeque::with_capacity(STDERR_TAIL);
    let mut reader = BufReader::with_capacity(1 << 16, stderr);
    let mut raw = Vec::with_capacity(512);
    let mut time_base = None;
    loop {
        raw.clear();
        match reader.read_until(b'\n', &mut raw) {
            Ok(0) | Err(_) => break,
            Ok(_) => {}
        }
        let line = String::from_utf8_lossy(&raw);
        let line = line.trim_end();
        if line.starts_with("[Parsed_showinfo") {
            if let Some(tb) = parse_time_base(line) {
                time_base = Some(tb);
            } else if let Some(meta) = parse_frame_line(line, time_base) {
                // The receiver may have stopped early; keep draining stderr regardless.
                let _ = tx.send(meta);
            }
            continue;
        }
        if tail.len() == STDERR_TAIL {
            tail.pop_front();
        }
        tail.push_back(line.to_string());
    }
    tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_showinfo_lines() {
        let tb = parse_time_base(
            "[Parsed_showinfo_0 @ 0x5642] config in time_base: 1/10240, frame_rate: 10/1",
        );
        assert_eq!(tb, Some((1, 10240)));
        let meta = parse_frame_line(
            "[Parsed_showinfo_0 @ 0x5642] n:   1 pts:  12288 pts_time:1.2     pos:     5201 \
             fmt:yuv420p sar:1/1 s:64x48 i:P iskey:1 type:I checksum:285EC90D",
            tb,
        )
        .unwrap();
        assert_eq!((meta.width, meta.height), (64, 48));
        assert!((meta.pts_s.unwrap() - 1.2).abs() < 1e-12);
        assert!(parse_frame_line("[Parsed_showinfo_0 @ 0x1] color_range:tv", tb).is_none());
    }
}
