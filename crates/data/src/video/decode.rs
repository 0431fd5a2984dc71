//! One decode run: a single `ffmpeg` process from an optional seek point, every frame passed
//! through exactly once as raw rgb24 with its exact presentation time (read from `showinfo` on
//! stderr on a second thread, so neither pipe blocks), stopped as soon as the caller has what it
//! wants; and [`decode_all`], every frame of a file.

use super::showinfo::{read_stderr, FrameMeta};
use super::tools::{
    check_exists, ensure_ffmpeg, ffmpeg_bin, last_line, passthrough_args, spawn_err, video_err,
    ChildGuard,
};
use crate::{DataError, Result};
use image::RgbImage;
use std::collections::VecDeque;
use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::thread::JoinHandle;

/// What the frame callback wants next.
pub(super) enum Flow {
    Continue,
    Stop,
}

/// Facts about a finished decode run.
pub(super) struct RunSummary {
    pub(super) frames: usize,
    pub(super) first_pts: Option<f64>,
    pub(super) last_pts: Option<f64>,
    /// The run was stopped by the callback (the file goes on past `last_pts`).
    pub(super) stopped: bool,
}

/// Decodes the first video stream from `seek_s` (relative to the file start; `None`: from the
/// beginning), calling `on_frame(pts_s, width, height, rgb)` for each frame in output order.
/// `rgb` may be taken (`std::mem::take`); a new buffer is then allocated for the next frame.
pub(super) fn run_decode(
    path: &Path,
    seek_s: Option<f64>,
    mut on_frame: impl FnMut(f64, u32, u32, &mut Vec<u8>) -> Result<Flow>,
) -> Result<RunSummary> {
    let bin = ffmpeg_bin();
    let mut cmd = Command::new(&bin);
    cmd.args([
        "-hide_banner",
        "-nostdin",
        "-nostats",
        "-loglevel",
        "info",
        "-copyts",
    ]);
    if let Some(s) = seek_s {
        cmd.arg("-ss").arg(format!("{s:.6}"));
    }
    cmd.arg("-i")
        .arg(path)
        .args(["-map", "0:v:0", "-an", "-sn", "-dn", "-vf", "showinfo"])
        .args(passthrough_args())
        .args(["-pix_fmt", "rgb24", "-f", "rawvideo", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = ChildGuard::new(cmd.spawn().map_err(|e| spawn_err(path, &bin, e))?);
    let mut stdout = child
        .take_stdout()
        .ok_or_else(|| video_err(path, "no stdout pipe"))?;
    let stderr = child
        .take_stderr()
        .ok_or_else(|| video_err(path, "no stderr pipe"))?;
    let (tx, rx): (_, Receiver<FrameMeta>) = mpsc::channel();
    let stderr_thread: JoinHandle<VecDeque<String>> =
        std::thread::spawn(move || read_stderr(stderr, tx));

    let mut summary = RunSummary {
        frames: 0,
        first_pts: None,
        last_pts: None,
        stopped: false,
    };
    let mut size: Option<(u32, u32)> = None;
    let mut buf: Vec<u8> = Vec::new();
    let mut failure: Option<DataError> = None;
    // `recv` fails once ffmpeg closed stderr, i.e. it exited.
    while let Ok(meta) = rx.recv() {
        let (w, h) = *size.get_or_insert((meta.width, meta.height));
        if (meta.width, meta.height) != (w, h) {
            failure = Some(video_err(
                path,
                format!(
                    "frame size changes mid-stream ({w}x{h} to {}x{}); not supported",
                    meta.width, meta.height
                ),
            ));
            break;
        }
        let Some(pts) = meta.pts_s else {
            failure = Some(video_err(
                path,
                format!("decoded frame {} has no presentation time", summary.frames),
            ));
            break;
        };
        let len = w as usize * h as usize * 3;
        buf.resize(len, 0);
        if let Err(e) = stdout.read_exact(&mut buf) {
            failure = Some(video_err(
                path,
                format!("ffmpeg's output ended inside frame {}: {e}", summary.frames),
            ));
            break;
        }
        summary.frames += 1;
        summary.first_pts.get_or_insert(pts);
        summary.last_pts = Some(pts);
        match on_frame(pts, w, h, &mut buf) {
            Ok(Flow::Continue) => {}
            Ok(Flow::Stop) => {
                summary.stopped = true;
                break;
            }
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
    }
    let early = summary.stopped || failure.is_some();
    if early {
        child.kill();
    }
    drop(stdout);
    drop(rx);
    let status = child.wait();
    let tail: Vec<String> = stderr_thread.join().map(Vec::from).unwrap_or_default();
    if let Some(e) = failure {
        return Err(e);
    }
    if !early {
        let status = status.map_err(|e| DataError::io(path, e))?;
        if !status.success() {
            return Err(video_err(
                path,
                format!(
                    "ffmpeg could not decode it ({status}): {}",
                    last_line(&tail)
                ),
            ));
        }
    }
    Ok(summary)
}

/// All frames of a file with their presentation times (seconds), in presentation order.
pub fn decode_all(path: &Path) -> Result<Vec<(f64, RgbImage)>> {
    check_exists(path)?;
    ensure_ffmpeg(path)?;
    let mut frames = Vec::new();
    let summary = run_decode(path, None, |pts, w, h, rgb| {
        let image = RgbImage::from_raw(w, h, std::mem::take(rgb))
            .ok_or_else(|| video_err(path, "internal: frame buffer has the wrong size"))?;
        frames.push((pts, image));
        Ok(Flow::Continue)
    })?;
    if summary.frames == 0 {
        return Err(video_err(path, "the video has no frames"));
    }
    Ok(frames)
}
