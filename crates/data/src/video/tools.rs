//! The FFmpeg command-line tools: where they are (`DUALCOT_FFMPEG` / `DUALCOT_FFPROBE`, else
//! `PATH`), whether they run, the version and encoders of this `ffmpeg`, the errors naming a
//! video file, and a child-process guard that never leaves a zombie.

use crate::{DataError, Result};
use std::ffi::OsString;
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::OnceLock;

const INSTALL_HINT: &str = "install FFmpeg (Debian/Ubuntu: `apt-get install ffmpeg`) or set \
                            DUALCOT_FFMPEG / DUALCOT_FFPROBE to the executables";

pub(super) fn ffmpeg_bin() -> OsString {
    std::env::var_os("DUALCOT_FFMPEG").unwrap_or_else(|| "ffmpeg".into())
}

pub(super) fn ffprobe_bin() -> OsString {
    std::env::var_os("DUALCOT_FFPROBE").unwrap_or_else(|| "ffprobe".into())
}

pub(super) fn video_err(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Video {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

pub(super) fn spawn_err(path: &Path, tool: &OsString, e: std::io::Error) -> DataError {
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
pub(super) fn passthrough_args() -> [&'static str; 2] {
    match ffmpeg_version() {
        Some((major, minor)) if major < 5 || (major == 5 && minor < 1) => ["-vsync", "passthrough"],
        _ => ["-fps_mode", "passthrough"],
    }
}

/// The encoder names this ffmpeg has (`ffmpeg -encoders`, read once).
pub(super) fn encoders() -> &'static [String] {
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

pub(super) fn check_exists(path: &Path) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => Ok(()),
        Ok(_) => Err(video_err(path, "not a regular file")),
        Err(e) => Err(DataError::io(path, e)),
    }
}

pub(super) fn ensure_ffmpeg(path: &Path) -> Result<()> {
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
pub(super) fn last_line(lines: &[String]) -> String {
    lines
        .iter()
        .rev()
        .map(|l| l.trim())
        .find(|l| !l.is_empty() && !l.starts_with("Svt[info]"))
        .unwrap_or("(no message)")
        .to_string()
}

pub(super) fn stderr_lines(bytes: &[u8]) -> Vec<String> {
    String::from_utf8_lossy(bytes)
        .lines()
        .map(str::to_string)
        .collect()
}

/// Kills and reaps the child on drop unless it was waited for: no zombies on early returns.
pub(super) struct ChildGuard {
    child: Child,
    waited: bool,
}

impl ChildGuard {
    pub(super) fn new(child: Child) -> Self {
        ChildGuard {
            child,
            waited: false,
        }
    }

    pub(super) fn take_stdin(&mut self) -> Option<std::process::ChildStdin> {
        self.child.stdin.take()
    }

    pub(super) fn take_stdout(&mut self) -> Option<ChildStdout> {
        self.child.stdout.take()
    }

    pub(super) fn take_stderr(&mut self) -> Option<std::process::ChildStderr> {
        self.child.stderr.take()
    }

    pub(super) fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        let status = self.child.wait()?;
        self.waited = true;
        Ok(status)
    }

    pub(super) fn kill(&mut self) {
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
