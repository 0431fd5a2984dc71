//! mp4 video for LeRobot datasets.
//!
//! **Reading** — what the loader does — is in process ([`reader`]: FFmpeg's libraries through
//! `ffmpeg-next`, decoders kept open per file and pooled, RGB24 by swscale exactly as the
//! `ffmpeg` command line converts). **Writing** ([`encode`]: `sim record`, the dataset writer),
//! probing and the command-line decode below stay on the `ffmpeg` / `ffprobe` executables
//! ([`std::process::Command`]; `DUALCOT_FFMPEG` / `DUALCOT_FFPROBE` name others than those on
//! `PATH`): encoding needs whatever encoders the installed FFmpeg has (Debian 12: libsvtav1,
//! libaom-av1, libx264), and the command-line decode is the reference the in-process one is
//! tested against, frame for frame.
//!
//! # Frame-accurate decoding (the command-line path)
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
//!
//! # Modules, one job each
//!
//! `reader` decodes in process (what datasets use); `tools` runs the FFmpeg executables;
//! `probe` reads a file's properties; `encode` writes frames to an mp4; `showinfo` reads the
//! decoder's per-frame times; `decode` is one command-line decode run (and whole-file
//! decoding); `frames_at` finds the frames at dataset timestamps with it.

mod decode;
mod encode;
mod frames_at;
mod probe;
mod reader;
mod showinfo;
mod tools;

pub use decode::decode_all;
pub use encode::{encode, Codec, EncodeOptions};
pub use frames_at::decode_at;
pub use probe::{probe, VideoInfo};
pub use reader::{frames_at, VideoReader};
pub use tools::ffmpeg_available;
