//! Encoding RGB frames to an mp4 (LeRobot's settings by default: AV1 through libsvtav1,
//! yuv420p, key frame every 2, crf 30): the frames piped raw into `ffmpeg`, the file written
//! under a temporary name and renamed when complete.

use super::tools::{
    encoders, ensure_ffmpeg, ffmpeg_bin, last_line, spawn_err, stderr_lines, video_err, ChildGuard,
};
use crate::{DataError, Result};
use image::RgbImage;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Video codec of an encoded episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Codec {
    Av1,
    H264,
}

impl Codec {
    /// The codec's name as ffprobe reports it (`codec_name`) and LeRobot's `info.json` stores it
    /// (`video.codec`).
    pub fn ffmpeg_name(self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 => "h264",
        }
    }

    /// Parses an ffprobe / LeRobot codec name (`"av1"`, `"h264"`, also `"libsvtav1"`, `"avc1"` …).
    pub fn from_name(name: &str) -> Option<Codec> {
        match name.to_ascii_lowercase().as_str() {
            "av1" | "av01" | "libsvtav1" | "libaom-av1" | "libdav1d" => Some(Codec::Av1),
            "h264" | "avc" | "avc1" | "libx264" => Some(Codec::H264),
            _ => None,
        }
    }
}

/// Encoder settings; the default is LeRobot's (`libsvtav1`, yuv420p, g=2, crf=30, 30 fps).
#[derive(Debug, Clone, PartialEq)]
pub struct EncodeOptions {
    pub codec: Codec,
    pub fps: f64,
    pub crf: u32,
    /// Key-frame interval (`-g`); LeRobot uses 2 so random access decodes at most one extra frame.
    pub gop: u32,
    pub pix_fmt: String,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            codec: Codec::Av1,
            fps: 30.0,
            crf: 30,
            gop: 2,
            pix_fmt: "yuv420p".to_string(),
        }
    }
}

/// Picks the encoder for `codec`. libsvtav1 (LeRobot's) refuses frames smaller than 64×64, so
/// smaller AV1 videos use libaom-av1.
fn pick_encoder(path: &Path, codec: Codec, width: u32, height: u32) -> Result<&'static str> {
    let have = |name: &str| encoders().iter().any(|e| e == name);
    match codec {
        Codec::Av1 => {
            if have("libsvtav1") && width >= 64 && height >= 64 {
                Ok("libsvtav1")
            } else if have("libaom-av1") {
                Ok("libaom-av1")
            } else if have("libsvtav1") {
                Err(DataError::input(format!(
                    "{}: libsvtav1 needs frames of at least 64x64 (got {width}x{height}) and \
                     this ffmpeg has no libaom-av1",
                    path.display()
                )))
            } else {
                Err(video_err(
                    path,
                    "this ffmpeg has no AV1 encoder (libsvtav1 or libaom-av1)",
                ))
            }
        }
        Codec::H264 => {
            if have("libx264") {
                Ok("libx264")
            } else {
                Err(video_err(
                    path,
                    "this ffmpeg has no H.264 encoder (libx264)",
                ))
            }
        }
    }
}

fn is_even_pix_fmt(pix_fmt: &str) -> (bool, bool) {
    // (width must be even, height must be even)
    let f = pix_fmt.to_ascii_lowercase();
    if f.starts_with("yuv420")
        || f.starts_with("yuva420")
        || f.starts_with("nv12")
        || f.starts_with("nv21")
        || f.starts_with("p010")
    {
        (true, true)
    } else if f.starts_with("yuv422") || f.starts_with("yuva422") || f.starts_with("nv16") {
        (true, false)
    } else {
        (false, false)
    }
}

/// `-framerate` argument: integers exactly, NTSC rates as n/1001, else the decimal.
fn rate_arg(fps: f64) -> String {
    if (fps - fps.round()).abs() < 1e-9 {
        return format!("{}", fps.round() as u64);
    }
    let ntsc = fps * 1001.0 / 1000.0;
    if (ntsc - ntsc.round()).abs() < 1e-6 {
        return format!("{}/1001", ntsc.round() as u64 * 1000);
    }
    format!("{fps}")
}

/// A temp file next to `path` (same filesystem, so the final rename is atomic).
fn temp_path(path: &Path) -> PathBuf {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "video".into());
    path.with_file_name(format!(".{name}.tmp-{}-{n}.mp4", std::process::id()))
}

/// Encodes RGB frames (all the same size; even width/height for yuv420p) to an mp4 at `path`.
///
/// The frames are piped as rawvideo rgb24 into ffmpeg's stdin; the file is written under a
/// temporary name in the same directory and renamed to `path` when ffmpeg succeeded, so
/// readers never see a half-written video. Parent directories are created. Frame k gets
/// presentation time k / fps.
pub fn encode(path: &Path, frames: &[RgbImage], opts: &EncodeOptions) -> Result<()> {
    let first = frames
        .first()
        .ok_or_else(|| DataError::input(format!("{}: no frames to encode", path.display())))?;
    let (width, height) = first.dimensions();
    if width == 0 || height == 0 {
        return Err(DataError::input(format!(
            "{}: frames are empty ({width}x{height})",
            path.display()
        )));
    }
    if let Some((k, f)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.dimensions() != (width, height))
    {
        return Err(DataError::input(format!(
            "{}: frame {k} is {}x{} but frame 0 is {width}x{height}; all frames must have the \
             same size",
            path.display(),
            f.width(),
            f.height()
        )));
    }
    let (even_w, even_h) = is_even_pix_fmt(&opts.pix_fmt);
    if (even_w && width % 2 == 1) || (even_h && height % 2 == 1) {
        return Err(DataError::input(format!(
            "{}: frame size {width}x{height} is odd; pix_fmt {} needs even {}",
            path.display(),
            opts.pix_fmt,
            if even_h { "width and height" } else { "width" }
        )));
    }
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(DataError::input(format!(
            "{}: fps must be positive, got {}",
            path.display(),
            opts.fps
        )));
    }
    if opts.gop == 0 {
        return Err(DataError::input(format!(
            "{}: gop must be at least 1",
            path.display()
        )));
    }
    ensure_ffmpeg(path)?;
    let encoder = pick_encoder(path, opts.codec, width, height)?;

    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let tmp = temp_path(path);
    let result = encode_to(&tmp, path, frames, opts, encoder, width, height)
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e)));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn encode_to(
    tmp: &Path,
    path: &Path,
    frames: &[RgbImage],
    opts: &EncodeOptions,
    encoder: &str,
    width: u32,
    height: u32,
) -> Result<()> {
    let bin = ffmpeg_bin();
    let mut cmd = Command::new(&bin);
    cmd.args(["-hide_banner", "-nostats", "-loglevel", "error", "-y"])
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
        .arg("-video_size")
        .arg(format!("{width}x{height}"))
        .arg("-framerate")
        .arg(rate_arg(opts.fps))
        .args(["-i", "pipe:0", "-an", "-c:v", encoder])
        .arg("-pix_fmt")
        .arg(&opts.pix_fmt)
        .arg("-g")
        .arg(opts.gop.to_string())
        .arg("-crf")
        .arg(opts.crf.to_string());
    if encoder == "libaom-av1" {
        // Constant-quality mode and libaom's fastest preset (it is slow otherwise).
        cmd.args(["-b:v", "0", "-cpu-used", "8", "-row-mt", "1"]);
    }
    cmd.args(["-f", "mp4"])
        .arg(tmp)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let mut child = ChildGuard::new(cmd.spawn().map_err(|e| spawn_err(path, &bin, e))?);
    let stderr = child.take_stderr();
    let stderr_thread = std::thread::spawn(move || {
        let mut buf = Vec::new();
        if let Some(mut s) = stderr {
            let _ = s.read_to_end(&mut buf);
        }
        buf
    });
    let mut write_error = None;
    if let Some(mut stdin) = child.take_stdin() {
        for frame in frames {
            if let Err(e) = stdin.write_all(frame.as_raw()) {
                write_error = Some(e);
                break;
            }
        }
        // Dropping stdin closes the pipe: end of input for ffmpeg.
    }
    let status = child.wait().map_err(|e| DataError::io(path, e))?;
    let stderr = stderr_thread.join().unwrap_or_default();
    if !status.success() {
        return Err(video_err(
            path,
            format!(
                "ffmpeg ({encoder}) failed ({status}): {}",
                last_line(&stderr_lines(&stderr))
            ),
        ));
    }
    if let Some(e) = write_error {
        return Err(video_err(
            path,
            format!("writing frames to ffmpeg failed: {e}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates() {
        assert_eq!(rate_arg(30.0), "30");
        assert_eq!(rate_arg(30000.0 / 1001.0), "30000/1001");
        assert_eq!(rate_arg(12.5), "12.5");
    }
}
