//! mp4 encode / probe / decode through the FFmpeg CLI (`data::video`).
//!
//! Without FFmpeg every test prints `SKIP: …` and passes, or fails under `DUALCOT_REQUIRE_ALL`
//! (`testkit`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use data::video::{decode_all, decode_at, encode, ffmpeg_available, probe, Codec, EncodeOptions};
use image::{Rgb, RgbImage};

/// Tolerance for frame times in the tests, as LeRobot's `tolerance_s`.
const TOL: f64 = 1e-4;

#[track_caller]
fn skip() -> bool {
    !testkit::require_that(ffmpeg_available(), FFMPEG)
}

const FFMPEG: &str = "the FFmpeg tools (ffmpeg and ffprobe, or $DUALCOT_FFMPEG / $DUALCOT_FFPROBE)";

/// A fresh directory under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let dir = std::env::temp_dir().join(format!(
            "dualcot-video-{tag}-{}-{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Smooth gradients plus a moving square: benign for lossy codecs, different in every frame.
/// The square's edges sit on even pixels so 4:2:0 chroma subsampling does not smear them.
fn synthetic_frames(n: usize, width: u32, height: u32, phase: usize) -> Vec<RgbImage> {
    (0..n)
        .map(|k| {
            let k = (k + phase) as u32;
            let side = (width.min(height) / 4).max(4) & !1;
            let sx = ((k * 2) % (width - side)) & !1;
            let sy = ((k * 2) % (height - side)) & !1;
            // A slow triangle wave: the background brightens and darkens smoothly over time.
            let tri = (k * 3) % 120;
            let blue = 70 + if tri < 60 { tri } else { 120 - tri };
            RgbImage::from_fn(width, height, |x, y| {
                if x >= sx && x < sx + side && y >= sy && y < sy + side {
                    Rgb([200, 90, 70])
                } else {
                    Rgb([
                        (50 + x * 140 / width) as u8,
                        (50 + y * 140 / height) as u8,
                        blue as u8,
                    ])
                }
            })
        })
        .collect()
}

fn opts(codec: Codec, fps: f64) -> EncodeOptions {
    EncodeOptions {
        codec,
        fps,
        ..EncodeOptions::default()
    }
}

/// (mean abs error, max abs error) per channel between two frames.
fn errors(a: &RgbImage, b: &RgbImage) -> ([f64; 3], [u8; 3]) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut sum = [0f64; 3];
    let mut max = [0u8; 3];
    for (pa, pb) in a.pixels().zip(b.pixels()) {
        for c in 0..3 {
            let d = pa[c].abs_diff(pb[c]);
            sum[c] += d as f64;
            max[c] = max[c].max(d);
        }
    }
    let n = (a.width() * a.height()) as f64;
    ([sum[0] / n, sum[1] / n, sum[2] / n], max)
}

/// Codec tolerance at LeRobot's crf 30 on these tiny 64x48 frames, per channel over a frame:
/// mean abs error < 6 and max abs error < 110. Measured (FFmpeg 5.1, Debian 12): AV1
/// (libaom-av1; libsvtav1 refuses frames under 64x64) worst frame mean 4.5 / max 84, H.264
/// (libx264) 3.9 / 75; the max sits on the square's edges. A lossless yuv420p round trip
/// alone (colour conversion + 4:2:0) already gives mean 1.6 / max 10.
const MEAN_TOL: f64 = 6.0;
const MAX_TOL: u8 = 110;

/// Sum over channels of the mean abs error.
fn distance(a: &RgbImage, b: &RgbImage) -> f64 {
    errors(a, b).0.iter().sum()
}

/// Each decoded frame must be nearer its own original than the originals of frames k-1, k+1
/// (catches off-by-one frame alignment, which the loose codec tolerance alone would not).
fn assert_aligned(decoded: &[RgbImage], originals: &[RgbImage], what: &str) {
    for (k, img) in decoded.iter().enumerate() {
        let own = distance(img, &originals[k]);
        for j in [k.wrapping_sub(1), k + 1] {
            if let Some(other) = originals.get(j) {
                let d = distance(img, other);
                assert!(
                    own < d,
                    "{what}: decoded frame {k} is nearer original {j} ({d} vs {own})"
                );
            }
        }
    }
}

fn round_trip(codec: Codec) {
    if skip() {
        return;
    }
    let dir = TempDir::new("rt");
    let path = dir.path("nested/episode_000000.mp4");
    let frames = synthetic_frames(40, 64, 48, 0);
    encode(&path, &frames, &opts(codec, 10.0)).unwrap();
    assert!(path.is_file());
    // No temp file is left behind next to the video.
    let leftovers: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n != "episode_000000.mp4")
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");

    let info = probe(&path).unwrap();
    println!("{codec:?}: {info:?}");
    assert_eq!((info.width, info.height), (64, 48));
    assert!((info.fps - 10.0).abs() < 1e-9, "fps {}", info.fps);
    assert_eq!(info.codec, codec.ffmpeg_name());
    assert_eq!(info.pix_fmt, "yuv420p");
    assert_eq!(info.frames, Some(40));
    let duration = info.duration_s.unwrap();
    assert!((duration - 4.0).abs() < 0.11, "duration {duration}");

    let decoded = decode_all(&path).unwrap();
    assert_eq!(decoded.len(), 40);
    let mut worst_mean = [0f64; 3];
    let mut worst_max = [0u8; 3];
    for (k, ((pts, img), orig)) in decoded.iter().zip(&frames).enumerate() {
        assert!(
            (pts - k as f64 / 10.0).abs() < 1e-6,
            "frame {k} at {pts}, expected {}",
            k as f64 / 10.0
        );
        let (mean, max) = errors(img, orig);
        for c in 0..3 {
            worst_mean[c] = worst_mean[c].max(mean[c]);
            worst_max[c] = worst_max[c].max(max[c]);
        }
    }
    println!(
        "{codec:?} round trip: worst per-frame mean abs error {worst_mean:.3?}, max {worst_max:?}"
    );
    let images: Vec<RgbImage> = decoded.into_iter().map(|(_, img)| img).collect();
    assert_aligned(&images, &frames, &format!("{codec:?}"));
    for c in 0..3 {
        assert!(
            worst_mean[c] < MEAN_TOL,
            "{codec:?} channel {c}: mean {}",
            worst_mean[c]
        );
        assert!(
            worst_max[c] < MAX_TOL,
            "{codec:?} channel {c}: max {}",
            worst_max[c]
        );
    }
}

#[test]
fn round_trip_av1() {
    round_trip(Codec::Av1);
}

#[test]
fn round_trip_h264() {
    round_trip(Codec::H264);
}

#[test]
fn av1_at_lerobot_size_uses_default_options() {
    // 64x64 and above goes through libsvtav1 (LeRobot's encoder), smaller through libaom-av1.
    if skip() {
        return;
    }
    let dir = TempDir::new("svt");
    let path = dir.path("e.mp4");
    // Every third frame: more change between frames, so the alignment check stays clear of
    // libsvtav1's weaker non-key frames at this tiny size.
    let frames: Vec<RgbImage> = synthetic_frames(36, 96, 64, 0)
        .into_iter()
        .step_by(3)
        .collect();
    encode(&path, &frames, &EncodeOptions::default()).unwrap();
    let info = probe(&path).unwrap();
    assert_eq!(
        (info.width, info.height, info.codec.as_str()),
        (96, 64, "av1")
    );
    assert!((info.fps - 30.0).abs() < 1e-9);
    let decoded = decode_all(&path).unwrap();
    assert_eq!(decoded.len(), 12);
    for (k, (pts, img)) in decoded.iter().enumerate() {
        assert!((pts - k as f64 / 30.0).abs() < 1e-6, "frame {k} at {pts}");
        let (mean, _) = errors(img, &frames[k]);
        assert!(mean.iter().all(|&m| m < MEAN_TOL), "frame {k}: {mean:?}");
    }
    let images: Vec<RgbImage> = decoded.into_iter().map(|(_, img)| img).collect();
    assert_aligned(&images, &frames, "libsvtav1");
}

#[test]
fn decode_at_shuffled_and_duplicated() {
    if skip() {
        return;
    }
    for codec in [Codec::Av1, Codec::H264] {
        let dir = TempDir::new("at");
        let path = dir.path("episode_000000.mp4");
        encode(&path, &synthetic_frames(40, 64, 48, 0), &opts(codec, 10.0)).unwrap();
        let all = decode_all(&path).unwrap();
        let ks = [17usize, 3, 39, 3, 0, 25, 26, 17, 12];
        // Slightly off the exact times, within tolerance.
        let ts: Vec<f64> = ks
            .iter()
            .enumerate()
            .map(|(i, &k)| k as f64 / 10.0 + if i % 2 == 0 { 4e-5 } else { -4e-5 })
            .collect();
        let got = decode_at(&path, &ts, TOL).unwrap();
        assert_eq!(got.len(), ks.len());
        for (&k, img) in ks.iter().zip(&got) {
            assert!(
                *img == all[k].1,
                "{codec:?}: frame {k} differs from decode_all's"
            );
        }
        // A late single frame (decoding starts at a seek, not at 0).
        let got = decode_at(&path, &[3.3], TOL).unwrap();
        assert!(got[0] == all[33].1, "{codec:?}: frame 33 after a seek");
        // The last frame exactly.
        let got = decode_at(&path, &[3.9], TOL).unwrap();
        assert!(got[0] == all[39].1, "{codec:?}: last frame");
        assert!(decode_at(&path, &[], TOL).unwrap().is_empty());
    }
}

#[test]
fn v3_style_concatenated_episodes() {
    if skip() {
        return;
    }
    let dir = TempDir::new("v3");
    let path = dir.path("file-000.mp4");
    let fps = 10.0;
    let ep1 = synthetic_frames(23, 64, 48, 0);
    let ep2 = synthetic_frames(17, 64, 48, 100);
    let both: Vec<RgbImage> = ep1.iter().chain(&ep2).cloned().collect();
    encode(&path, &both, &opts(Codec::Av1, fps)).unwrap();
    // Episode 2's [from_timestamp, to_timestamp) in the file.
    let from = ep1.len() as f64 / fps;
    let ts: Vec<f64> = (0..ep2.len()).map(|k| from + k as f64 / fps).collect();
    let got = decode_at(&path, &ts, TOL).unwrap();
    let all = decode_all(&path).unwrap();
    assert_eq!(all.len(), 40);
    for (k, img) in got.iter().enumerate() {
        assert!(*img == all[ep1.len() + k].1, "episode 2 frame {k}");
        let (mean, _) = errors(img, &ep2[k]);
        assert!(
            mean.iter().all(|&m| m < MEAN_TOL),
            "episode 2 frame {k}: {mean:?}"
        );
    }
    assert_aligned(&got, &ep2, "episode 2");
    // Its first frame is episode 2's, not episode 1's last.
    assert!(distance(&got[0], &ep2[0]) < distance(&got[0], &ep1[ep1.len() - 1]));
}

#[test]
fn file_with_a_nonzero_start_time() {
    // Input seeking (-ss) is relative to the container's start time; timestamps are not.
    if skip() {
        return;
    }
    let dir = TempDir::new("offset");
    let plain = dir.path("plain.mp4");
    encode(
        &plain,
        &synthetic_frames(30, 64, 48, 0),
        &opts(Codec::H264, 10.0),
    )
    .unwrap();
    let shifted = dir.path("shifted.mp4");
    let status = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-i"])
        .arg(&plain)
        .args(["-c", "copy", "-output_ts_offset", "2"])
        .arg(&shifted)
        .status()
        .unwrap();
    assert!(status.success());
    let all = decode_all(&shifted).unwrap();
    assert_eq!(all.len(), 30);
    for (k, (pts, _)) in all.iter().enumerate() {
        assert!(
            (pts - (2.0 + k as f64 / 10.0)).abs() < 1e-6,
            "frame {k} at {pts}"
        );
    }
    let got = decode_at(&shifted, &[3.5, 2.0, 4.9], TOL).unwrap();
    assert!(got[0] == all[15].1 && got[1] == all[0].1 && got[2] == all[29].1);
    let s = err_text(decode_at(&shifted, &[1.0], TOL));
    assert!(s.contains("nearest decoded frame is at 2 s"), "{s}");
    let s = err_text(decode_at(&shifted, &[5.5], TOL));
    assert!(s.contains("past the end") && s.contains("4.9"), "{s}");
}

fn err_text<T: std::fmt::Debug>(r: data::Result<T>) -> String {
    let e = r.expect_err("expected an error");
    let s = e.to_string();
    println!("error: {s}");
    s
}

#[test]
fn errors_name_the_problem() {
    if skip() {
        return;
    }
    let dir = TempDir::new("err");

    let missing = dir.path("missing.mp4");
    let s = err_text(decode_all(&missing));
    assert!(s.contains("missing.mp4"), "{s}");
    let s = err_text(decode_at(&missing, &[0.0], TOL));
    assert!(s.contains("missing.mp4"), "{s}");
    let s = err_text(probe(&missing));
    assert!(s.contains("missing.mp4"), "{s}");

    let garbage = dir.path("garbage.mp4");
    std::fs::write(
        &garbage,
        (0..5000u32)
            .map(|i| (i * 7919 % 251) as u8)
            .collect::<Vec<_>>(),
    )
    .unwrap();
    let s = err_text(decode_all(&garbage));
    assert!(
        s.contains("garbage.mp4") && s.contains("Invalid data"),
        "{s}"
    );
    let s = err_text(decode_at(&garbage, &[0.5], TOL));
    assert!(
        s.contains("garbage.mp4") && s.contains("Invalid data"),
        "{s}"
    );
    let s = err_text(probe(&garbage));
    assert!(
        s.contains("garbage.mp4") && s.contains("Invalid data"),
        "{s}"
    );

    let good = dir.path("good.mp4");
    encode(
        &good,
        &synthetic_frames(20, 64, 48, 0),
        &opts(Codec::H264, 10.0),
    )
    .unwrap();
    // Past the end: names the timestamp and the last frame's time (1.9 s).
    let s = err_text(decode_at(&good, &[0.5, 2.5], TOL));
    assert!(
        s.contains("2.5") && s.contains("past the end") && s.contains("1.9"),
        "{s}"
    );
    let s = err_text(decode_at(&good, &[7.0], TOL));
    assert!(
        s.contains("7") && s.contains("past the end") && s.contains("1.9"),
        "{s}"
    );
    // Between two frames, outside tolerance.
    let s = err_text(decode_at(&good, &[0.55], TOL));
    assert!(s.contains("0.55") && s.contains("tolerance"), "{s}");
    let s = err_text(decode_at(&good, &[f64::NAN], TOL));
    assert!(s.contains("NaN"), "{s}");

    let odd = dir.path("odd.mp4");
    let s = err_text(encode(
        &odd,
        &synthetic_frames(4, 63, 48, 0),
        &opts(Codec::H264, 10.0),
    ));
    assert!(
        s.contains("odd") && s.contains("63x48") && s.contains("yuv420p"),
        "{s}"
    );
    assert!(!odd.exists());

    let mut mixed = synthetic_frames(3, 64, 48, 0);
    mixed.extend(synthetic_frames(1, 32, 48, 0));
    let s = err_text(encode(&odd, &mixed, &opts(Codec::Av1, 10.0)));
    assert!(
        s.contains("frame 3") && s.contains("32x48") && s.contains("same size"),
        "{s}"
    );
    let s = err_text(encode(&odd, &[], &opts(Codec::Av1, 10.0)));
    assert!(s.contains("no frames"), "{s}");
    assert!(!odd.exists());
}

#[test]
fn no_leftover_temp_file_when_encoding_fails() {
    if skip() {
        return;
    }
    let dir = TempDir::new("fail");
    let path = dir.path("bad.mp4");
    let o = EncodeOptions {
        pix_fmt: "not_a_pix_fmt".into(),
        ..opts(Codec::H264, 10.0)
    };
    let s = err_text(encode(&path, &synthetic_frames(4, 64, 48, 0), &o));
    assert!(s.contains("bad.mp4") && s.contains("ffmpeg"), "{s}");
    let entries: Vec<_> = std::fs::read_dir(&dir.0).unwrap().collect();
    assert!(entries.is_empty(), "left behind: {entries:?}");
}

fn path_str(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn decode_speed_224_av1() {
    if skip() {
        return;
    }
    let dir = TempDir::new("speed");
    let path = dir.path("speed.mp4");
    let frames = synthetic_frames(100, 224, 224, 0);
    let t = Instant::now();
    encode(&path, &frames, &EncodeOptions::default()).unwrap();
    let enc_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let all = decode_all(&path).unwrap();
    let dec_s = t.elapsed().as_secs_f64();
    assert_eq!(all.len(), 100);
    let ts: Vec<f64> = (40..72).map(|k| k as f64 / 30.0).collect();
    let t = Instant::now();
    let some = decode_at(&path, &ts, TOL).unwrap();
    let at_s = t.elapsed().as_secs_f64();
    assert!(some[0] == all[40].1);
    println!(
        "{}: 224x224 AV1 (libsvtav1, crf 30, g 2), 100 frames: encode {:.0} frames/s, \
         decode_all {:.0} frames/s ({:.3} s incl. process start), decode_at 32 frames {:.3} s",
        path_str(&path),
        100.0 / enc_s,
        100.0 / dec_s,
        dec_s,
        at_s
    );
}

// ---- in-process decoding (data::video::VideoReader / frames_at) against the CLI ----

use data::video::{frames_at, VideoReader};

/// A GOP-2, crf-30 file of 40 frames at 10 fps in `codec`, as LeRobot writes them.
fn lerobot_like(dir: &TempDir, codec: Codec, size: u32) -> PathBuf {
    let path = dir.path(&format!("{codec:?}-{size}.mp4"));
    let opts = EncodeOptions {
        codec,
        fps: 10.0,
        ..Default::default()
    };
    encode(&path, &synthetic_frames(40, size, size, 3), &opts).unwrap();
    path
}

fn assert_same_frames(a: &[RgbImage], b: &[RgbImage], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: frame count");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(x.dimensions(), y.dimensions(), "{what}: frame {i} size");
        let diff = x
            .as_raw()
            .iter()
            .zip(y.as_raw())
            .map(|(p, q)| p.abs_diff(*q))
            .max()
            .unwrap_or(0);
        assert_eq!(diff, 0, "{what}: frame {i} max |Δ| = {diff}");
    }
}

#[test]
fn in_process_frames_equal_the_cli_for_av1_and_h264() {
    if skip() {
        return;
    }
    let dir = TempDir::new("inproc");
    for codec in [Codec::Av1, Codec::H264] {
        for size in [64, 256] {
            let path = lerobot_like(&dir, codec, size);
            // first frame, last frame, a seek across GOP boundaries, repeats out of order, a
            // time between frames within the tolerance
            let sets: [&[f64]; 5] = [
                &[0.0],
                &[3.9],
                &[2.0, 2.1, 3.3],
                &[1.5, 0.2, 1.5, 0.9],
                &[1.00005, 2.99996],
            ];
            for ts in sets {
                let ours = frames_at(&path, ts, TOL).unwrap();
                let cli = decode_at(&path, ts, TOL).unwrap();
                assert_same_frames(&ours, &cli, &format!("{codec:?} {size}px {ts:?}"));
            }
            // one reader walking forward (no seeks), then back
            let mut r = VideoReader::open(&path).unwrap();
            for k in 0..10 {
                let ts = [k as f64 * 0.4, k as f64 * 0.4 + 0.1];
                let got = r.frames_at(&ts, TOL).unwrap();
                assert_same_frames(&got, &decode_at(&path, &ts, TOL).unwrap(), "forward");
            }
            let back = [0.3];
            let got = r.frames_at(&back, TOL).unwrap();
            assert_same_frames(&got, &decode_at(&path, &back, TOL).unwrap(), "back");
        }
    }
}

#[test]
fn in_process_errors_name_the_file_and_the_timestamp() {
    if skip() {
        return;
    }
    let dir = TempDir::new("inproc-errors");
    let path = lerobot_like(&dir, Codec::Av1, 64);
    let text = |r: data::Result<Vec<RgbImage>>| r.err().map(|e| e.to_string()).unwrap_or_default();
    let name = path.display().to_string();
    let e = text(frames_at(&path, &[1.05], TOL));
    assert!(
        e.contains(&name) && e.contains("no frame within tolerance_s 0.0001 of timestamp 1.05 s"),
        "{e}"
    );
    let e = text(frames_at(&path, &[10.0], TOL));
    assert!(
        e.contains("timestamp 10 s is past the end of the video: its last frame is at 3.9 s"),
        "{e}"
    );
    let missing = dir.path("missing.mp4");
    let e = text(frames_at(&missing, &[0.0], TOL));
    assert!(e.contains("missing.mp4"), "{e}");
    // truncated to a third: the late frames are gone, and that is an error, not a panic
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path("truncated.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let e = text(frames_at(&cut, &[3.5], TOL));
    assert!(e.contains("truncated.mp4"), "{e}");
    // not a video at all
    let junk = dir.path("junk.mp4");
    std::fs::write(&junk, vec![0x5a; 4096]).unwrap();
    let e = text(frames_at(&junk, &[0.0], TOL));
    assert!(
        e.contains("junk.mp4") && e.contains("cannot open as a video"),
        "{e}"
    );
}
