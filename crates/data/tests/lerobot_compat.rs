//! Stock LeRobot (`lerobot==0.4.4`, `python/lerobot_compat/`) against the data crate, both
//! ways: LeRobot opens the v3.0 datasets we write (AV1 video and PNG cameras) and finds the
//! values we wrote, and we read the datasets LeRobot writes, values included.
//!
//! The venv is built once in the cargo target dir from `python/lerobot_compat/requirements.txt`
//! by `DUALCOT_PYTHON` (the Python with torch 2.11 that `./x` names), whose torch it borrows.
//! Without FFmpeg or that Python the tests print `SKIP: …` and pass, or fail under
//! `DUALCOT_REQUIRE_ALL` (`testkit`).

use data::dataset::LeRobotDataset;
use data::meta::Feature;
use data::video;
use data::writer::{DatasetWriter, FrameData, WriterOptions};
use image::RgbImage;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const CAMERA: &str = "observation.images.image";
const STATE: &str = "observation.state";
const ACTION: &str = "action";
const COT: &str = "cot";
const REQUIREMENTS: &str = "python/lerobot_compat/requirements.txt";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// `DUALCOT_PYTHON`'s site-packages, where its torch is.
fn torch_site(python: &str) -> Result<PathBuf, String> {
    let out = testkit::run(Command::new(python).args([
        "-c",
        "import importlib.metadata as m, sysconfig; m.version('torch'); \
         print(sysconfig.get_paths()['purelib'])",
    ]))
    .map_err(|e| format!("torch in DUALCOT_PYTHON ({python}): {e}"))?;
    Ok(PathBuf::from(out.trim()))
}

/// The LeRobot venv's python, built on first use (one build for all the tests here).
fn lerobot_python() -> Result<PathBuf, String> {
    static PYTHON: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    PYTHON
        .get_or_init(|| {
            let base = std::env::var("DUALCOT_PYTHON").map_err(|_| {
                "DUALCOT_PYTHON, a Python with torch 2.11 (`./x` sets it)".to_string()
            })?;
            let requirements = repo().join(REQUIREMENTS);
            let key = std::fs::read_to_string(&requirements)
                .unwrap_or_else(|e| panic!("reading {}: {e}", requirements.display()));
            testkit::Venv {
                dir: PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("lerobot-compat-venv"),
                base: base.as_ref(),
                borrow: vec![torch_site(&base)?],
                install: vec![
                    "--no-deps".into(),
                    "-r".into(),
                    requirements.display().to_string(),
                ],
                key,
            }
            .python()
        })
        .clone()
}

/// The venv's python when the prerequisites are there; `None` = skipped.
#[track_caller]
fn prerequisites() -> Option<PathBuf> {
    if !testkit::require_that(
        video::ffmpeg_available(),
        "the FFmpeg tools (ffmpeg, ffprobe) and libraries",
    ) {
        return None;
    }
    testkit::require(lerobot_python())
}

/// Runs a `python/lerobot_compat/` script offline; its stdout. A failing script fails the test.
fn run_script(python: &Path, script: &str, args: &[&Path], scratch_dir: &Path) -> String {
    let hf_home = scratch_dir.join("hf-home");
    let out = Command::new(python)
        .arg(repo().join("python/lerobot_compat").join(script))
        .args(args)
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_HOME", &hf_home)
        .output()
        .unwrap_or_else(|e| panic!("running {script}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{script} failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn feature(dtype: &str, shape: &[i64]) -> Feature {
    Feature {
        dtype: dtype.into(),
        shape: shape.to_vec(),
        names: None,
        info: None,
    }
}

/// Episode `e`, frame `t` of the dataset we write: a smooth frame with a bright square that
/// moves with `t`.
fn our_image(e: usize, t: usize) -> RgbImage {
    RgbImage::from_fn(64, 48, |x, y| {
        let square = (x as usize + 64 - (t * 4) % 64) % 64 < 16 && (16..32).contains(&y);
        if square {
            image::Rgb([230, 230, 40])
        } else {
            image::Rgb([
                (x * 2) as u8,
                (y * 3 + e as u32 * 40) as u8,
                (20 + t * 8) as u8,
            ])
        }
    })
}

fn our_state(e: usize, t: usize) -> Vec<f32> {
    (0..8)
        .map(|d| (e * 100 + t * 10 + d) as f32 * 0.01)
        .collect()
}

fn our_action(e: usize, t: usize) -> Vec<f32> {
    (0..7)
        .map(|d| e as f32 - t as f32 * 0.1 + d as f32 * 0.001)
        .collect()
}

const OUR_EPISODES: [(&str, usize); 3] = [
    ("pick up the red block", 12),
    ("open the drawer", 9),
    ("pick up the red block", 7),
];

/// Writes [`OUR_EPISODES`] as a v3.0 dataset; `video` = AV1 mp4 cameras, else PNGs.
fn write_ours(root: &Path, video: bool) {
    let camera_dtype = if video { "video" } else { "image" };
    let mut features = BTreeMap::new();
    features.insert(CAMERA.to_owned(), feature(camera_dtype, &[48, 64, 3]));
    features.insert(STATE.to_owned(), feature("float32", &[8]));
    features.insert(ACTION.to_owned(), feature("float32", &[7]));
    features.insert(COT.to_owned(), feature("string", &[1]));
    let opts = WriterOptions {
        video: if video {
            WriterOptions::default().video
        } else {
            None
        },
        episodes_per_file: 2,
        ..Default::default()
    };
    let mut w = DatasetWriter::create(root, features, opts).unwrap();
    for (e, (task, len)) in OUR_EPISODES.iter().enumerate() {
        let frames = (0..*len)
            .map(|t| {
                let mut f = FrameData::default();
                f.vectors.insert(STATE.into(), our_state(e, t));
                f.vectors.insert(ACTION.into(), our_action(e, t));
                f.images.insert(CAMERA.into(), our_image(e, t));
                f.texts.insert(
                    COT.into(),
                    format!("<think>step {t} of episode {e}</think>"),
                );
                f
            })
            .collect();
        w.add_episode(task, frames).unwrap();
    }
    w.finish().unwrap();
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap_or_else(|| panic!("not a list: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn channel_means(img: &RgbImage) -> [f64; 3] {
    let mut sums = [0.0; 3];
    for p in img.pixels() {
        for (s, c) in sums.iter_mut().zip(p.0) {
            *s += f64::from(c) / 255.0;
        }
    }
    let n = f64::from(img.width() * img.height());
    sums.map(|s| s / n)
}

/// LeRobot's view of one of our datasets (the read script's JSON line) against what we wrote.
fn check_lerobot_read(stdout: &str, video: bool) {
    let summary: serde_json::Value = serde_json::from_str(
        stdout
            .lines()
            .last()
            .unwrap_or_else(|| panic!("no output:\n{stdout}")),
    )
    .unwrap_or_else(|e| panic!("last line is not JSON ({e}):\n{stdout}"));
    let total: usize = OUR_EPISODES.iter().map(|(_, len)| len).sum();
    assert_eq!(summary["episodes"], 3, "{stdout}");
    assert_eq!(summary["frames"], total, "{stdout}");
    assert_eq!(summary["fps"].as_f64(), Some(10.0), "{stdout}");
    // the script prints items 0, 5 and the last: (episode, frame) of each
    let frames = [(0usize, 0usize, 0usize), (5, 0, 5), (total - 1, 2, 6)];
    for (index, e, t) in frames {
        let item = &summary["items"][index.to_string()];
        assert_eq!(item["episode_index"], e, "item {index}: {item}");
        assert_eq!(item["frame_index"], t, "item {index}: {item}");
        assert_eq!(item["index"], index, "item {index}: {item}");
        assert_eq!(item["task"], OUR_EPISODES[e].0, "item {index}: {item}");
        assert_eq!(
            item[COT],
            format!("<think>step {t} of episode {e}</think>"),
            "item {index}"
        );
        assert_eq!(floats(&item[STATE]), our_state(e, t), "item {index} state");
        assert_eq!(
            floats(&item[ACTION]),
            our_action(e, t),
            "item {index} action"
        );
        let image = &item[CAMERA];
        assert_eq!(image["shape"], serde_json::json!([3, 48, 64]), "{image}");
        // PNG is lossless; AV1 at crf 30 moves a channel's mean by a few levels at most
        let tolerance = if video { 4.0 / 255.0 } else { 1e-6 };
        let want = channel_means(&our_image(e, t));
        for (c, got) in floats(&image["channel_means"]).into_iter().enumerate() {
            assert!(
                (f64::from(got) - want[c]).abs() < tolerance,
                "item {index} channel {c}: LeRobot's mean {got}, written {}",
                want[c]
            );
        }
    }
}

#[test]
fn lerobot_opens_the_datasets_we_write() {
    let Some(python) = prerequisites() else {
        return;
    };
    for video in [true, false] {
        let dir = scratch(if video {
            "lr-compat-ours-video"
        } else {
            "lr-compat-ours-png"
        });
        let root = dir.join("dataset");
        write_ours(&root, video);
        let stdout = run_script(&python, "read_dualcot_dataset.py", &[&root], &dir);
        println!("{stdout}");
        check_lerobot_read(&stdout, video);
    }
}

/// Episode `e`, frame `t` of `write_lerobot_dataset.py`'s dataset: red `t * 10` everywhere and a
/// green 10×10 square in rows 10..20 from column `(t * 3) % 50`.
fn lerobot_image(t: usize) -> RgbImage {
    RgbImage::from_fn(64, 64, |x, y| {
        let left = (t * 3 % 50) as u32;
        let green = if (10..20).contains(&y) && (left..left + 10).contains(&x) {
            200
        } else {
            0
        };
        image::Rgb([(t * 10) as u8, green, 0])
    })
}

#[test]
fn we_read_the_datasets_lerobot_writes() {
    let Some(python) = prerequisites() else {
        return;
    };
    for kind in ["video", "image"] {
        let dir = scratch(&format!("lr-compat-theirs-{kind}"));
        let root = dir.join("dataset");
        let stdout = run_script(
            &python,
            "write_lerobot_dataset.py",
            &[&root, Path::new(kind)],
            &dir,
        );
        assert!(stdout.contains("written 2 30"), "{stdout}");
        let ds = LeRobotDataset::open(&root).unwrap();
        assert_eq!(ds.info.codebase_version, "v3.0");
        assert_eq!((ds.episodes.len(), ds.len(), ds.fps()), (2, 30, 10.0));
        for e in 0..2usize {
            let range = ds.episode_range(e as i64).unwrap();
            assert_eq!(range.len(), 15);
            let indices: Vec<usize> = range.clone().collect();
            let images = ds.images(CAMERA, &indices).unwrap();
            for (t, i) in range.enumerate() {
                // numpy computes in f64, then stores f32
                let state = (e as f64 + t as f64 * 0.1) as f32;
                let action = (t as f64 * 0.01 - e as f64) as f32;
                assert_eq!(ds.vector(STATE, i).unwrap(), &[state; 8][..], "e{e} t{t}");
                assert_eq!(ds.vector(ACTION, i).unwrap(), &[action; 7][..], "e{e} t{t}");
                assert_eq!(ds.task(i).unwrap(), format!("task number {e}"));
                let want = lerobot_image(t);
                if kind == "image" {
                    assert_eq!(images[t], want, "{kind} e{e} t{t} must be identical");
                } else {
                    let (got, want) = (channel_means(&images[t]), channel_means(&want));
                    for c in 0..3 {
                        assert!(
                            (got[c] - want[c]).abs() < 4.0 / 255.0,
                            "{kind} e{e} t{t} channel {c}: read mean {}, written {}",
                            got[c],
                            want[c]
                        );
                    }
                }
            }
        }
    }
}
