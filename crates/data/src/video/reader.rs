//! In-process, frame-accurate decoding through FFmpeg's libraries (`ffmpeg-next` against the
//! system's libavformat / libavcodec / libswscale): a [`VideoReader`] keeps one file's demuxer
//! and decoder open, so the frames a loader asks for next — usually a little further on in the
//! same file — cost decoding only, not a process, a probe and a seek each. Frames are converted
//! to RGB24 by swscale with the flags the `ffmpeg` command line uses (bicubic), so the pixels
//! equal `ffmpeg -pix_fmt rgb24`'s; only the frames that are asked for are converted.
//!
//! A request for timestamps `ts` (sorted: lo..hi) continues decoding forward when the reader
//! already stands before lo and less than [`FORWARD_LIMIT_S`] from it; otherwise it seeks to
//! the key frame before `lo - tolerance - 0.1 s` and decodes from there. The frame decoded past
//! `hi + tolerance` (the first not asked for) is held for the next request.

use super::tools::{check_exists, video_err};
use crate::Result;
use ffmpeg_next as ff;
use image::RgbImage;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, Once};

/// How far back before the earliest wanted timestamp a seek lands (seconds), as the CLI path.
const SEEK_MARGIN_S: f64 = 0.1;
/// Decode forward instead of seeking when the wanted frames are at most this far ahead.
pub const FORWARD_LIMIT_S: f64 = 1.0;

fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // errors come back as values; the libraries' own chatter (decoder banners) is noise
        let _ = ff::init();
        ff::log::set_level(ff::log::Level::Fatal);
    });
}

pub struct VideoReader {
    path: PathBuf,
    input: ff::format::context::Input,
    stream: usize,
    /// The stream's time base as (numerator, denominator).
    time_base: (i32, i32),
    decoder: ff::decoder::Video,
    scaler: Option<(ff::format::Pixel, u32, u32, ff::software::scaling::Context)>,
    /// The latest decoded frame's time, when the decoder has decoded since its last seek.
    position: Option<f64>,
    /// A decoded frame not yet handed out (the first one past the previous request).
    held: Option<(f64, ff::frame::Video)>,
    /// The demuxer reached the end of the file since the last seek.
    at_end: bool,
    /// The times of the frames decoded in the current request, for error messages.
    seen: Vec<f64>,
}

// SAFETY: the reader owns its FFmpeg contexts; none has thread affinity (swscale's context is
// plain memory), and a `&mut` is needed for every call, so one thread uses it at a time.
unsafe impl Send for VideoReader {}

impl VideoReader {
    /// Opens `path`'s first video stream with a one-thread decoder (loaders run one reader per
    /// worker thread).
    pub fn open(path: &Path) -> Result<Self> {
        init();
        check_exists(path)?;
        let err = |what: &str, e: ff::Error| video_err(path, format!("{what}: {e}"));
        let input = ff::format::input(&path).map_err(|e| err("cannot open as a video", e))?;
        let stream = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| video_err(path, "no video stream"))?;
        let index = stream.index();
        let tb = stream.time_base();
        let mut ctx = ff::codec::context::Context::from_parameters(stream.parameters())
            .map_err(|e| err("reading the stream's codec parameters", e))?;
        ctx.set_threading(ff::threading::Config {
            kind: ff::threading::Type::Frame,
            count: 1,
            ..Default::default()
        });
        let decoder = ctx
            .decoder()
            .video()
            .map_err(|e| err("no decoder for the stream's codec", e))?;
        Ok(Self {
            path: path.to_path_buf(),
            input,
            stream: index,
            time_base: (tb.numerator(), tb.denominator()),
            decoder,
            scaler: None,
            position: None,
            held: None,
            at_end: false,
            seen: Vec::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The frames nearest each of `timestamps` (seconds, the file's own times; any order,
    /// repeats allowed), in the order asked. A timestamp with no frame within `tolerance_s` is
    /// an error naming the file and the timestamp.
    pub fn frames_at(&mut self, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<RgbImage>> {
        super::frames_at::check_timestamps(&self.path, timestamps, tolerance_s)?;
        if timestamps.is_empty() {
            return Ok(Vec::new());
        }
        let mut wanted: Vec<f64> = timestamps.to_vec();
        wanted.sort_by(f64::total_cmp);
        wanted.dedup();
        let (lo, hi) = (wanted[0], wanted[wanted.len() - 1]);
        let forward = self
            .position
            .is_some_and(|p| p <= lo + tolerance_s && lo - p < FORWARD_LIMIT_S);
        if !forward {
            self.seek(lo - tolerance_s - SEEK_MARGIN_S)?;
        }
        self.seen.clear();
        // per wanted timestamp: (distance, the converted frame)
        let mut best: Vec<Option<(f64, usize)>> = vec![None; wanted.len()];
        let mut kept: Vec<RgbImage> = Vec::new();
        let mut consider = |this: &mut Self, t: f64, frame: &ff::frame::Video| -> Result<()> {
            this.seen.push(t);
            let from = wanted.partition_point(|&w| w < t - tolerance_s);
            let to = wanted.partition_point(|&w| w <= t + tolerance_s);
            let mut slot = None;
            for i in from..to {
                let d = (wanted[i] - t).abs();
                if d <= tolerance_s && best[i].is_none_or(|(bd, _)| d < bd) {
                    let s = match slot {
                        Some(s) => s,
                        None => {
                            kept.push(this.convert_to_rgb(frame, t)?);
                            slot = Some(kept.len() - 1);
                            kept.len() - 1
                        }
                    };
                    best[i] = Some((d, s));
                }
            }
            Ok(())
        };
        if let Some((t, frame)) = self.held.take() {
            if t > hi + tolerance_s {
                // still past this request: keep it for the next
                self.held = Some((t, frame));
            } else {
                consider(self, t, &frame)?;
            }
        }
        while self.held.is_none() {
            match self.next_frame(hi)? {
                Some((t, frame)) => {
                    if t > hi + tolerance_s {
                        self.held = Some((t, frame));
                    } else {
                        consider(self, t, &frame)?;
                    }
                }
                None => break,
            }
        }
        let mut out = Vec::with_capacity(timestamps.len());
        for ts in timestamps {
            let i = wanted
                .binary_search_by(|w| w.total_cmp(ts))
                .map_err(|_| video_err(&self.path, "internal: timestamp lost"))?;
            match best[i] {
                Some((_, s)) => out.push(kept[s].clone()),
                None => return Err(self.missing(*ts, tolerance_s)),
            }
        }
        Ok(out)
    }

    fn seek(&mut self, to_s: f64) -> Result<()> {
        // AV_TIME_BASE units with no stream: the key frame at or before `to_s`
        let ts = (to_s.max(0.0) * 1e6).floor() as i64;
        self.input
            .seek(ts, ..ts)
            .map_err(|e| video_err(&self.path, format!("seeking to {to_s:.6} s: {e}")))?;
        self.decoder.flush();
        self.position = None;
        self.held = None;
        self.at_end = false;
        Ok(())
    }

    /// The next decoded frame and its time; `None` at the end of the stream. `wanted` names
    /// the timestamp being read for in errors.
    fn next_frame(&mut self, wanted: f64) -> Result<Option<(f64, ff::frame::Video)>> {
        loop {
            let mut frame = ff::frame::Video::empty();
            match self.decoder.receive_frame(&mut frame) {
                Ok(()) => {
                    let pts = frame
                        .timestamp()
                        .or(frame.pts())
                        .ok_or_else(|| video_err(&self.path, "a decoded frame has no timestamp"))?;
                    let t = pts as f64 * self.time_base.0 as f64 / self.time_base.1 as f64;
                    self.position = Some(t);
                    return Ok(Some((t, frame)));
                }
                Err(ff::Error::Eof) => return Ok(None),
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {}
                Err(e) => {
                    return Err(video_err(
                        &self.path,
                        format!("decoding toward timestamp {wanted} s: {e}"),
                    ))
                }
            }
            if self.at_end {
                return Ok(None);
            }
            let mut packet = ff::Packet::empty();
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() == self.stream {
                        self.decoder.send_packet(&packet).map_err(|e| {
                            video_err(
                                &self.path,
                                format!("decoding toward timestamp {wanted} s: {e}"),
                            )
                        })?;
                    }
                }
                Err(ff::Error::Eof) => {
                    self.at_end = true;
                    // the decoder returns what it still holds, then Eof
                    let _ = self.decoder.send_eof();
                }
                Err(e) => {
                    return Err(video_err(
                        &self.path,
                        format!("reading toward timestamp {wanted} s: {e}"),
                    ))
                }
            }
        }
    }

    /// `frame` as RGB24, converted as `ffmpeg -pix_fmt rgb24` converts (bicubic swscale).
    fn convert_to_rgb(&mut self, frame: &ff::frame::Video, t: f64) -> Result<RgbImage> {
        let (fmt, w, h) = (frame.format(), frame.width(), frame.height());
        if !matches!(&self.scaler, Some((f, sw, sh, _)) if *f == fmt && *sw == w && *sh == h) {
            let ctx = ff::software::scaling::Context::get(
                fmt,
                w,
                h,
                ff::format::Pixel::RGB24,
                w,
                h,
                ff::software::scaling::Flags::BICUBIC,
            )
            .map_err(|e| video_err(&self.path, format!("no RGB conversion from {fmt:?}: {e}")))?;
            self.scaler = Some((fmt, w, h, ctx));
        }
        let (_, _, _, scaler) = self.scaler.as_mut().expect("set above");
        let mut rgb = ff::frame::Video::empty();
        scaler
            .run(frame, &mut rgb)
            .map_err(|e| video_err(&self.path, format!("converting the frame at {t} s: {e}")))?;
        let (stride, row) = (rgb.stride(0), w as usize * 3);
        let data = rgb.data(0);
        let mut px = Vec::with_capacity(row * h as usize);
        for y in 0..h as usize {
            px.extend_from_slice(&data[y * stride..y * stride + row]);
        }
        RgbImage::from_raw(w, h, px)
            .ok_or_else(|| video_err(&self.path, "internal: frame buffer has the wrong size"))
    }

    fn missing(&self, ts: f64, tolerance_s: f64) -> crate::DataError {
        // the last decoded frame is the video's last when the demuxer reached the end
        let last = self
            .seen
            .last()
            .copied()
            .filter(|_| self.at_end && self.held.is_none());
        super::frames_at::missing_frame(&self.path, ts, tolerance_s, last, &self.seen)
    }
}

/// Open readers shared by the threads that decode: a request takes one for its file (or
/// opens one) and puts it back, so a loader's next batch reuses the decoders its last one
/// left. At most [`POOL_FILES`] files keep readers (the least recently used go first), at most
/// [`POOL_PER_FILE`] each.
struct Pool {
    readers: HashMap<PathBuf, (u64, Vec<VideoReader>)>,
    clock: u64,
}

pub const POOL_FILES: usize = 64;
pub const POOL_PER_FILE: usize = 8;

static POOL: Mutex<Option<Pool>> = Mutex::new(None);

/// [`VideoReader::frames_at`] on a pooled reader of `path`.
pub fn frames_at(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<RgbImage>> {
    let taken = {
        let mut guard = POOL.lock().unwrap_or_else(|e| e.into_inner());
        let pool = guard.get_or_insert_with(|| Pool {
            readers: HashMap::new(),
            clock: 0,
        });
        pool.readers.get_mut(path).and_then(|(_, v)| v.pop())
    };
    let mut reader = match taken {
        Some(r) => r,
        None => VideoReader::open(path)?,
    };
    let out = reader.frames_at(timestamps, tolerance_s);
    if out.is_ok() {
        let mut guard = POOL.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(pool) = guard.as_mut() {
            pool.clock += 1;
            let now = pool.clock;
            let entry = pool
                .readers
                .entry(path.to_path_buf())
                .or_insert_with(|| (now, Vec::new()));
            entry.0 = now;
            if entry.1.len() < POOL_PER_FILE {
                entry.1.push(reader);
            }
            if pool.readers.len() > POOL_FILES {
                if let Some(oldest) = pool
                    .readers
                    .iter()
                    .min_by_key(|(_, (used, _))| *used)
                    .map(|(p, _)| p.clone())
                {
                    pool.readers.remove(&oldest);
                }
            }
        }
    }
    out
}
