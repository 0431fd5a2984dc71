//! mp4 video for LeRobot datasets through the FFmpeg command-line tools.
//!
//! We drive the `ffmpeg` / `ffprobe` executables with [`std::process::Command`] instead of
//! linking FFmpeg: no native build dependency, and whatever codecs the installed FFmpeg has
//! (Debian 12: libsvtav1, libaom-av1, libx264 encoders; libdav1d, h264 decoders) are usable.
//! Set `DUALCOT_FFMPEG` / `DUALCOT_FFPROBE` to use executables other than the ones on `PATH`.
//!
//! # Frame-accurate decoding
//!
//! A LeRobot frame at dataset timestamp `ts` is the decoded frame whose presentation time (pts)
//! is closest to `ts`, and it must lie within `tolerance_s` of it (LeRobot: `1e-4`). Decoding
//! runs one `ffmpeg` per call:
//!
//! ```text
//! ffmpeg -hide_banner -nostdin -nostats -loglevel info -copyts [-ss START] -i FILE
//!        -map 0:v:0 -an -sn -dn -vf showinfo -fps_mode passthrough
//!        -pix_fmt rgb24 -f rawvideo pipe:1
//! ```
//!
//! - `-copyts` keeps the file's own timestamps (no shift to zero after the seek), so the times
//!   are those LeRobot's `timestamp` / `from_timestamp` columns refer to.
//! - `-fps_mode passthrough` (`-vsync passthrough` before FFmpeg 5.1) passes every decoded frame
//!   through exactly once: no frame is duplicated or dropped to fit a constant rate, so the n-th
//!   frame on stdout is the n-th frame `showinfo` reports.
//! - The `showinfo` filter logs each frame's integer `pts` on stderr; with the
//!   `config in time_base: N/D` line it prints first, the time is computed exactly as
//!   `pts * N / D` (its own `pts_time:` field is printed with only 6 significant digits, which
//!   is too coarse for 1e-4 s tolerances in long v3.0 files). This needs no second process
//!   (`ffprobe -show_frames` would demux and decode the file a second time).
//! - stdout carries raw rgb24 frames, read whole-frame at a time; stderr is read on a thread
//!   that forwards the per-frame times over a channel, so neither pipe can fill up and block.
//!   A frame's `showinfo` line is logged before the frame is written to stdout, so the reader
//!   receives the time first and then reads exactly one frame's bytes.
//! - `-ss START` (input seeking: jump to the key frame before START, decode from there and
//!   drop frames before START) starts 0.1 s before the earliest wanted time; once a frame past
//!   the latest wanted time (+ tolerance) arrives, ffmpeg is killed and reaped.
//!
//! Input `-ss` is relative to the file's start time. LeRobot files start at 0; for a file with
//! a positive start time the missing-frames case is detected, the start time probed and the
//! decode rerun with the seek corrected.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::sync::OnceLock;
use std::thread::JoinHandle;

use image::RgbImage;

use crate::{DataError, Result};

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

/// How far before the earliest wanted timestamp decoding starts (seconds).
const SEEK_MARGIN_S: f64 = 0.1;
/// How many of ffmpeg's last non-frame stderr lines are kept for error messages.
const STDERR_TAIL: usize = 24;

const INSTALL_HINT: &str = "install FFmpeg (Debian/Ubuntu: `apt-get install ffmpeg`) or set \
                            DUALCOT_FFMPEG / DUALCOT_FFPROBE to the executables";

fn ffmpeg_bin() -> OsString {
    std::env::var_os("DUALCOT_FFMPEG").unwrap_or_else(|| "ffmpeg".into())
}

fn ffprobe_bin() -> OsString {
    std::env::var_os("DUALCOT_FFPROBE").unwrap_or_else(|| "ffprobe".into())
}

fn video_err(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Video {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn spawn_err(path: &Path, tool: &OsString, e: std::io::Error) -> DataError {
    if e.kind() == std::io::ErrorKind::NotFound {
        video_err(
            path,
            format!("`{}` not found: {INSTALL_HINT}", tool.to_string_lossy()),
        )
    } else {
        video_err(
            path,
            format!("cannot run `{}`: {e}", tool.to_string_lossy()),
        )
    }
}

/// True when both `ffmpeg` and `ffprobe` can be run (checked once per process).
pub fn ffmpeg_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        let runs = |bin: OsString| {
            Command::new(bin)
                .arg("-version")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .map(|s| s.success())
                .unwrap_or(false)
        };
        runs(ffmpeg_bin()) && runs(ffprobe_bin())
    })
}

/// `ffmpeg -version` parsed once: (major, minor), `None` for builds without a release number.
fn ffmpeg_version() -> Option<(u32, u32)> {
    static VERSION: OnceLock<Option<(u32, u32)>> = OnceLock::new();
    *VERSION.get_or_init(|| {
        let out = Command::new(ffmpeg_bin())
            .arg("-version")
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .output()
            .ok()?;
        let text = String::from_utf8_lossy(&out.stdout);
        let version = text.split_whitespace().nth(2)?;
        let version = version.trim_start_matches('n');
        let mut parts = version.split(|c: char| !c.is_ascii_digit());
        let major = parts.next()?.parse().ok()?;
        let minor = parts.next().and_then(|m| m.parse().ok()).unwrap_or(0);
        Some((major, minor))
    })
}

/// `-fps_mode` appeared in FFmpeg 5.1; older versions only know `-vsync`.
fn passthrough_args() -> [&'static str; 2] {
    match ffmpeg_version() {
        Some((major, minor)) if major < 5 || (major == 5 && minor < 1) => ["-vsync", "passthrough"],
        _ => ["-fps_mode", "passthrough"],
    }
}

/// The encoder names this ffmpeg has (`ffmpeg -encoders`, read once).
fn encoders() -> &'static [String] {
    static ENCODERS: OnceLock<Vec<String>> = OnceLock::new();
    ENCODERS.get_or_init(|| {
        let Ok(out) = Command::new(ffmpeg_bin())
            .args(["-hide_banner", "-encoders"])
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .output()
        else {
            return Vec::new();
        };
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|line| {
                let mut words = line.split_whitespace();
                let flags = words.next()?;
                // Encoder rows start with a 6-letter flag field whose first letter is the type.
                (flags.len() == 6 && flags.starts_with('V'))
                    .then(|| words.next().map(str::to_string))
                    .flatten()
            })
            .collect()
    })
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

fn check_exists(path: &Path) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => Ok(()),
        Ok(_) => Err(video_err(path, "not a regular file")),
        Err(e) => Err(DataError::io(path, e)),
    }
}

fn ensure_ffmpeg(path: &Path) -> Result<()> {
    if ffmpeg_available() {
        Ok(())
    } else {
        Err(video_err(
            path,
            format!("ffmpeg/ffprobe cannot be run: {INSTALL_HINT}"),
        ))
    }
}

/// The last meaningful line of a tool's stderr (SVT-AV1's `Svt[info]` banner is skipped).
fn last_line(lines: &[String]) -> String {
    lines
        .iter()
        .rev()
        .map(|l| l.trim())
        .find(|l| !l.is_empty() && !l.starts_with("Svt[info]"))
        .unwrap_or("(no message)")
        .to_string()
}

fn stderr_lines(bytes: &[u8]) -> Vec<String> {
    String::from_utf8_lossy(bytes)
        .lines()
        .map(str::to_string)
        .collect()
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
fn start_time(path: &Path) -> Result<f64> {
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
fn last_packet_time(path: &Path) -> Result<Option<f64>> {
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

/// Kills and reaps the child on drop unless it was waited for: no zombies on early returns.
struct ChildGuard {
    child: Child,
    waited: bool,
}

impl ChildGuard {
    fn new(child: Child) -> Self {
        ChildGuard {
            child,
            waited: false,
        }
    }

    fn take_stdin(&mut self) -> Option<std::process::ChildStdin> {
        self.child.stdin.take()
    }

    fn take_stdout(&mut self) -> Option<ChildStdout> {
        self.child.stdout.take()
    }

    fn take_stderr(&mut self) -> Option<std::process::ChildStderr> {
        self.child.stderr.take()
    }

    fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        let status = self.child.wait()?;
        self.waited = true;
        Ok(status)
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.wait();
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if !self.waited {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// One frame's line from the `showinfo` filter.
struct FrameMeta {
    /// Presentation time in seconds (`None`: the frame had no pts).
    pts_s: Option<f64>,
    width: u32,
    height: u32,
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
fn read_stderr(stderr: std::process::ChildStderr, tx: mpsc::Sender<FrameMeta>) -> VecDeque<String> {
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

/// What the frame callback wants next.
enum Flow {
    Continue,
    Stop,
}

/// Facts about a finished decode run.
struct RunSummary {
    frames: usize,
    first_pts: Option<f64>,
    last_pts: Option<f64>,
    /// The run was stopped by the callback (the file goes on past `last_pts`).
    stopped: bool,
}

/// Decodes the first video stream from `seek_s` (relative to the file start; `None`: from the
/// beginning), calling `on_frame(pts_s, width, height, rgb)` for each frame in output order.
/// `rgb` may be taken (`std::mem::take`); a new buffer is then allocated for the next frame.
fn run_decode(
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

fn check_timestamps(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<()> {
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
    if let Some(last) = last.filter(|&last| ts > last + tolerance_s) {
        return video_err(
            path,
            format!(
                "timestamp {ts} s is past the end of the video: its last frame is at {last} s \
                 (tolerance_s {tolerance_s})"
            ),
        );
    }
    let nearest = all_pts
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

    #[test]
    fn rates() {
        assert_eq!(rate_arg(30.0), "30");
        assert_eq!(rate_arg(30000.0 / 1001.0), "30000/1001");
        assert_eq!(rate_arg(12.5), "12.5");
        assert_eq!(parse_rational("30000/1001"), Some(30000.0 / 1001.0));
        assert_eq!(parse_rational("0/0"), None);
    }
}
