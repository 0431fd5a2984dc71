//! LeRobot datasets end to end: v3.0 write → read round trips (PNG and video cameras), a v2.1
//! dataset laid out by hand with AV1 and H.264 videos, the three CoT sources, samples with
//! masked action chunks, the loader, and corrupt inputs that must be errors naming the problem.

use data::cot::CotSource;
use data::dataset::LeRobotDataset;
use data::loader::{epoch_batches, for_each_batch, task_pool, LoaderConfig};
use data::meta::Feature;
use data::sample::{SampleReader, SampleSchema};
use data::table::{self, Column};
use data::video::{self, Codec, EncodeOptions};
use data::writer::{DatasetWriter, FrameData, WriterOptions};
use image::RgbImage;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const AGENT: &str = "observation.images.image";
const WRIST: &str = "observation.images.wrist_image";
const STATE: &str = "observation.state";
const ACTION: &str = "action";
const COT: &str = "cot";
const FFMPEG: &str = "the FFmpeg tools (ffmpeg and ffprobe, or $DUALCOT_FFMPEG / $DUALCOT_FFPROBE)";

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

/// A smooth synthetic frame (codec-friendly) that changes with `t` and the camera.
fn frame_image(t: usize, camera: u32, w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let square = (x as usize + 40 - (t * 2) % 40) % 40 < 12 && y > h / 3 && y < h / 3 + 12;
        if square {
            image::Rgb([220, 40, 40])
        } else {
            image::Rgb([
                (x * 3 + camera * 60) as u8,
                (y * 4) as u8,
                (100 + t * 3) as u8,
            ])
        }
    })
}

fn feature(dtype: &str, shape: &[i64]) -> Feature {
    Feature {
        dtype: dtype.into(),
        shape: shape.to_vec(),
        names: None,
        info: None,
    }
}

struct Episode {
    task: &'static str,
    frames: Vec<FrameData>,
}

fn episodes() -> Vec<Episode> {
    let mut out = Vec::new();
    for (e, (task, len)) in [
        ("pick up the red block", 12usize),
        ("open the drawer", 9),
        ("pick up the red block", 7),
    ]
    .into_iter()
    .enumerate()
    {
        let frames = (0..len)
            .map(|t| {
                let mut f = FrameData::default();
                f.vectors.insert(
                    STATE.into(),
                    (0..8)
                        .map(|d| (e * 100 + t * 10 + d) as f32 * 0.01)
                        .collect(),
                );
                f.vectors.insert(
                    ACTION.into(),
                    (0..7)
                        .map(|d| (e as f32 - t as f32 * 0.1) + d as f32 * 0.001)
                        .collect(),
                );
                f.images
                    .insert(AGENT.into(), frame_image(t + e * 50, 0, 64, 48));
                f.images
                    .insert(WRIST.into(), frame_image(t + e * 50, 1, 64, 48));
                let cot = if t % 4 == 3 {
                    String::new()
                } else {
                    format!("<think>step {t} of episode {e}</think>")
                };
                f.texts.insert(COT.into(), cot);
                f
            })
            .collect();
        out.push(Episode { task, frames });
    }
    out
}

fn write_dataset(root: &Path, camera_dtype: &str, opts: WriterOptions) -> Vec<Episode> {
    let mut features = BTreeMap::new();
    features.insert(AGENT.to_owned(), feature(camera_dtype, &[48, 64, 3]));
    features.insert(WRIST.to_owned(), feature(camera_dtype, &[48, 64, 3]));
    features.insert(STATE.to_owned(), feature("float32", &[8]));
    features.insert(ACTION.to_owned(), feature("float32", &[7]));
    features.insert(COT.to_owned(), feature("string", &[1]));
    let mut w = DatasetWriter::create(root, features, opts).unwrap();
    let eps = episodes();
    for ep in &eps {
        w.add_episode(ep.task, ep.frames.clone()).unwrap();
    }
    w.finish().unwrap();
    eps
}

/// The episodes of [`episodes`] with PNG cameras, for tests that do not look at video.
fn write_png_dataset(root: &Path) {
    write_dataset(
        root,
        "image",
        WriterOptions {
            video: None,
            ..Default::default()
        },
    );
}

fn max_abs_diff(a: &RgbImage, b: &RgbImage) -> (u8, f64) {
    assert_eq!(a.dimensions(), b.dimensions());
    let diffs: Vec<u8> = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y))
        .collect();
    let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / diffs.len() as f64;
    (diffs.into_iter().max().unwrap_or(0), mean)
}

fn check_round_trip(ds: &LeRobotDataset, eps: &[Episode], exact_images: bool) {
    assert_eq!(ds.info.codebase_version, "v3.0");
    assert_eq!(ds.len(), eps.iter().map(|e| e.frames.len()).sum::<usize>());
    assert_eq!(ds.episodes.len(), 3);
    assert_eq!(ds.tasks.len(), 2, "two distinct tasks");
    let mut worst = (0u8, 0.0f64);
    for (e, ep) in eps.iter().enumerate() {
        let range = ds.episode_range(e as i64).unwrap();
        assert_eq!(range.len(), ep.frames.len());
        let indices: Vec<usize> = range.clone().collect();
        let agent = ds.images(AGENT, &indices).unwrap();
        let wrist = ds.images(WRIST, &indices).unwrap();
        for (t, (i, f)) in range.zip(&ep.frames).enumerate() {
            assert_eq!(
                ds.vector(STATE, i).unwrap(),
                &f.vectors[STATE][..],
                "state e{e} t{t}"
            );
            assert_eq!(
                ds.vector(ACTION, i).unwrap(),
                &f.vectors[ACTION][..],
                "action e{e} t{t}"
            );
            assert_eq!(ds.task(i).unwrap(), ep.task);
            let cot = ds.text(COT, i).unwrap();
            assert_eq!(cot.unwrap_or(""), f.texts[COT], "cot e{e} t{t}");
            for (got, key) in [(&agent[t], AGENT), (&wrist[t], WRIST)] {
                let (max, mean) = max_abs_diff(got, &f.images[key]);
                if exact_images {
                    assert_eq!(max, 0, "{key} e{e} t{t} must be identical");
                }
                worst = (worst.0.max(max), worst.1.max(mean));
            }
        }
    }
    if !exact_images {
        println!(
            "video round trip: max |Δ| {} per channel, worst frame mean |Δ| {:.2}",
            worst.0, worst.1
        );
        // AV1 at crf 30 with 4:2:0 chroma: colour edges of a 64×48 frame move by up to ~120
        // levels, the frame average by a few
        assert!(worst.1 < 6.0, "video error too large: {worst:?}");
    }
}

#[test]
fn v30_round_trip_with_png_cameras_is_exact() {
    let root = scratch("v30-png");
    let eps = write_dataset(
        &root,
        "image",
        WriterOptions {
            video: None,
            episodes_per_file: 2,
            ..Default::default()
        },
    );
    let ds = LeRobotDataset::open(&root).unwrap();
    check_round_trip(&ds, &eps, true);
    // two data files: episodes 0-1, then 2
    assert!(root.join("data/chunk-000/file-001.parquet").is_file());
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats[ACTION]["q01"].as_array().unwrap().len(), 7);
    assert_eq!(stats[ACTION]["count"][0].as_u64().unwrap(), ds.len() as u64);
}

#[test]
fn v30_round_trip_with_av1_video_cameras() {
    if !testkit::require_that(video::ffmpeg_available(), FFMPEG) {
        return;
    }
    let root = scratch("v30-video");
    let eps = write_dataset(
        &root,
        "video",
        WriterOptions {
            episodes_per_file: 2,
            ..Default::default()
        },
    );
    assert!(root
        .join(format!("videos/{AGENT}/chunk-000/file-000.mp4"))
        .is_file());
    let ds = LeRobotDataset::open(&root).unwrap();
    check_round_trip(&ds, &eps, false);
    let info = video::probe(&root.join(format!("videos/{WRIST}/chunk-000/file-001.mp4"))).unwrap();
    assert_eq!((info.width, info.height), (64, 48));
    assert!(info.codec.contains("av1"), "{}", info.codec);
}

/// A v2.1 dataset laid out by hand: one parquet and one mp4 per camera per episode, the agent
/// camera in AV1 and the wrist camera in H.264.
fn write_v21(root: &Path, eps: &[Episode]) {
    let fps = 10.0;
    let meta = root.join("meta");
    std::fs::create_dir_all(&meta).unwrap();
    let mut tasks: Vec<&str> = Vec::new();
    let mut episodes_jsonl = String::new();
    let mut global = 0i64;
    for (e, ep) in eps.iter().enumerate() {
        if !tasks.contains(&ep.task) {
            tasks.push(ep.task);
        }
        let task_index = tasks.iter().position(|t| *t == ep.task).unwrap() as i64;
        let n = ep.frames.len();
        let cols = [
            (
                STATE,
                Column::F32 {
                    width: 8,
                    values: ep
                        .frames
                        .iter()
                        .flat_map(|f| f.vectors[STATE].clone())
                        .collect(),
                },
            ),
            (
                ACTION,
                Column::F32 {
                    width: 7,
                    values: ep
                        .frames
                        .iter()
                        .flat_map(|f| f.vectors[ACTION].clone())
                        .collect(),
                },
            ),
            (
                "timestamp",
                Column::F32 {
                    width: 1,
                    values: (0..n).map(|t| t as f32 / fps as f32).collect(),
                },
            ),
            ("frame_index", Column::I64((0..n as i64).collect())),
            ("episode_index", Column::I64(vec![e as i64; n])),
            ("index", Column::I64((global..global + n as i64).collect())),
            ("task_index", Column::I64(vec![task_index; n])),
        ];
        global += n as i64;
        let named: Vec<(&str, &Column)> = cols.iter().map(|(k, c)| (*k, c)).collect();
        table::write(
            &root.join(format!("data/chunk-000/episode_{e:06}.parquet")),
            &named,
        )
        .unwrap();
        for (key, codec) in [(AGENT, Codec::Av1), (WRIST, Codec::H264)] {
            let frames: Vec<RgbImage> = ep.frames.iter().map(|f| f.images[key].clone()).collect();
            let opts = EncodeOptions {
                codec,
                fps,
                ..Default::default()
            };
            video::encode(
                &root.join(format!("videos/chunk-000/{key}/episode_{e:06}.mp4")),
                &frames,
                &opts,
            )
            .unwrap();
        }
        episodes_jsonl.push_str(&format!(
            "{{\"episode_index\": {e}, \"tasks\": [\"{}\"], \"length\": {n}}}\n",
            ep.task
        ));
    }
    std::fs::write(meta.join("episodes.jsonl"), episodes_jsonl).unwrap();
    let tasks_jsonl: String = tasks
        .iter()
        .enumerate()
        .map(|(i, t)| format!("{{\"task_index\": {i}, \"task\": \"{t}\"}}\n"))
        .collect();
    std::fs::write(meta.join("tasks.jsonl"), tasks_jsonl).unwrap();
    let info = serde_json::json!({
        "codebase_version": "v2.1", "robot_type": "panda", "total_episodes": eps.len(), "total_frames": global,
        "total_tasks": tasks.len(), "total_videos": eps.len() * 2, "total_chunks": 1, "chunks_size": 1000, "fps": fps,
        "splits": {"train": format!("0:{}", eps.len())},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            AGENT: {"dtype": "video", "shape": [48, 64, 3], "names": ["height", "width", "channel"]},
            WRIST: {"dtype": "video", "shape": [48, 64, 3], "names": ["height", "width", "channel"]},
            STATE: {"dtype": "float32", "shape": [8], "names": null},
            ACTION: {"dtype": "float32", "shape": [7], "names": null},
            "timestamp": {"dtype": "float32", "shape": [1], "names": null},
            "frame_index": {"dtype": "int64", "shape": [1], "names": null},
            "episode_index": {"dtype": "int64", "shape": [1], "names": null},
            "index": {"dtype": "int64", "shape": [1], "names": null},
            "task_index": {"dtype": "int64", "shape": [1], "names": null}
        }
    });
    std::fs::write(
        meta.join("info.json"),
        serde_json::to_string_pretty(&info).unwrap(),
    )
    .unwrap();
}

#[test]
fn v21_with_av1_and_h264_videos_reads_at_the_right_timestamps() {
    if !testkit::require_that(video::ffmpeg_available(), FFMPEG) {
        return;
    }
    let root = scratch("v21");
    let eps = episodes();
    write_v21(&root, &eps);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.info.codebase_version, "v2.1");
    assert_eq!(ds.len(), 28);
    // frames asked out of order, across episodes and both codecs, must be the right ones: each
    // decoded frame is closer to its own source frame than to its neighbours
    let picks = [(2i64, 6i64), (0, 0), (1, 8), (0, 11), (1, 0)];
    let indices: Vec<usize> = picks.iter().map(|&(e, f)| ds.find(e, f).unwrap()).collect();
    for key in [AGENT, WRIST] {
        let imgs = ds.images(key, &indices).unwrap();
        for (&(e, f), img) in picks.iter().zip(&imgs) {
            let frames = &eps[e as usize].frames;
            let own = max_abs_diff(img, &frames[f as usize].images[key]).1;
            for other in [f - 1, f + 1]
                .into_iter()
                .filter(|&o| o >= 0 && (o as usize) < frames.len())
            {
                let neighbour = max_abs_diff(img, &frames[other as usize].images[key]).1;
                assert!(
                    own < neighbour,
                    "{key} e{e} f{f}: own {own:.2} vs frame {other} {neighbour:.2}"
                );
            }
            assert!(own < 4.0, "{key} e{e} f{f}: mean |Δ| {own}");
        }
        let (path, ts) = ds.video_location(key, ds.find(1, 8).unwrap()).unwrap();
        assert!(path.ends_with(format!("videos/chunk-000/{key}/episode_000001.mp4")));
        assert!((ts - 0.8).abs() < 1e-6);
    }
}

#[test]
fn samples_have_masked_chunks_and_cot_sources_work() {
    let root = scratch("v30-samples");
    let eps = write_dataset(
        &root,
        "image",
        WriterOptions {
            video: None,
            ..Default::default()
        },
    );
    let ds = LeRobotDataset::open(&root).unwrap();
    let schema = SampleSchema {
        cameras: vec![AGENT.into(), WRIST.into()],
        horizon: 5,
        cot: CotSource::Text { column: COT.into() },
        ..Default::default()
    };
    let reader = SampleReader::new(&ds, schema.clone()).unwrap();
    // the last frames of episode 1 (9 frames): chunk runs past the end
    let i = ds.find(1, 6).unwrap();
    let s = reader.samples(&[i]).unwrap().remove(0);
    assert_eq!(s.action_mask, vec![true, true, true, false, false]);
    assert_eq!(&s.actions[..7], &eps[1].frames[6].vectors[ACTION][..]);
    assert_eq!(
        &s.actions[4 * 7..],
        &eps[1].frames[8].vectors[ACTION][..],
        "padding repeats the last action"
    );
    assert_eq!(s.images.len(), 2);
    assert_eq!(s.instruction, "open the drawer");
    assert_eq!(s.cot.as_deref(), Some("<think>step 6 of episode 1</think>"));
    let blank = reader.samples(&[ds.find(1, 3).unwrap()]).unwrap().remove(0);
    assert_eq!(blank.cot, None, "a frame without CoT is marked, not faked");
    assert_eq!(blank.teacher_key, "ep000001_f000003");

    // JSONL sidecar
    let sidecar = root.join("cot.jsonl");
    std::fs::write(&sidecar, "{\"episode_index\": 2, \"frame_index\": 1, \"cot\": \"<think>from the sidecar</think>\"}\n").unwrap();
    let side = SampleReader::new(
        &ds,
        SampleSchema {
            cot: CotSource::Sidecar { path: sidecar },
            ..schema.clone()
        },
    )
    .unwrap();
    assert_eq!(
        side.samples(&[ds.find(2, 1).unwrap()]).unwrap()[0]
            .cot
            .as_deref(),
        Some("<think>from the sidecar</think>")
    );
    assert_eq!(
        side.samples(&[ds.find(2, 2).unwrap()]).unwrap()[0].cot,
        None
    );
}

#[test]
fn token_id_cot_column_decodes_to_the_original_text() {
    // DeepThinkVLA stores CoT as pad-filled token ids; here with the tiny fixture tokenizer
    let tokenizer = fixtures().join("qwen3vl_tiny/tokenizer.json");
    let tok = models::prompt::Tokenizer::from_file(&tokenizer).unwrap();
    let texts = [
        "<think>the red block is left of the bowl</think>",
        "",
        "<think>grasp the handle</think>",
    ];
    let pad = 500;
    let ids: Vec<Vec<i64>> = texts
        .iter()
        .map(|t| {
            let mut v = tok.encode(t).unwrap();
            v.resize(24, pad);
            v
        })
        .collect();
    let root = scratch("v30-token-cot");
    let mut features = BTreeMap::new();
    features.insert(ACTION.to_owned(), feature("float32", &[7]));
    let mut w = DatasetWriter::create(
        &root,
        features,
        WriterOptions {
            video: None,
            ..Default::default()
        },
    )
    .unwrap();
    let frames: Vec<FrameData> = (0..3)
        .map(|_| {
            let mut f = FrameData::default();
            f.vectors.insert(ACTION.into(), vec![0.0; 7]);
            f
        })
        .collect();
    w.add_episode("wipe the table", frames).unwrap();
    w.finish().unwrap();
    // add the token column to the data file, as the annotated dataset has it
    let data = root.join("data/chunk-000/file-000.parquet");
    let mut t = table::Table::read(&data).unwrap();
    t.columns.insert("reasoning".into(), Column::I64Lists(ids));
    let named: Vec<(&str, &Column)> = t.columns.iter().map(|(k, c)| (k.as_str(), c)).collect();
    table::write(&data, &named).unwrap();

    let ds = LeRobotDataset::open(&root).unwrap();
    let schema = SampleSchema {
        cameras: vec![],
        state: None,
        horizon: 1,
        cot: CotSource::TokenIds {
            column: "reasoning".into(),
            tokenizer,
            pad_id: pad,
        },
        ..Default::default()
    };
    let reader = SampleReader::new(&ds, schema).unwrap();
    let got: Vec<Option<String>> = reader
        .samples(&[0, 1, 2])
        .unwrap()
        .into_iter()
        .map(|s| s.cot)
        .collect();
    assert_eq!(got[0].as_deref(), Some(texts[0]));
    assert_eq!(got[1], None, "all-pad row = no CoT");
    assert_eq!(got[2].as_deref(), Some(texts[2]));
}

#[test]
fn loader_is_deterministic_and_covers_the_epoch() {
    let root = scratch("v30-loader");
    write_png_dataset(&root);
    let ds = LeRobotDataset::open(&root).unwrap();
    let schema = SampleSchema {
        cameras: vec![AGENT.into()],
        horizon: 3,
        ..Default::default()
    };
    let reader = SampleReader::new(&ds, schema).unwrap();
    let cfg = LoaderConfig {
        batch_size: 4,
        seed: 3,
        workers: 2,
        prefetch: 2,
        drop_last: false,
        ..Default::default()
    };
    let run = |workers: usize| {
        let mut seen = Vec::new();
        for_each_batch(
            &reader,
            &LoaderConfig {
                workers,
                ..cfg.clone()
            },
            0,
            |i, batch| {
                assert_eq!(i, seen.len() / 4);
                seen.extend(batch.iter().map(|s| s.index));
                Ok(())
            },
        )
        .unwrap();
        seen
    };
    let threaded = run(2);
    assert_eq!(threaded, run(0), "worker threads must not change the order");
    let mut sorted = threaded.clone();
    sorted.sort();
    assert_eq!(
        sorted,
        (0..ds.len()).collect::<Vec<_>>(),
        "every frame once per epoch"
    );
    assert_ne!(threaded, (0..ds.len()).collect::<Vec<_>>(), "shuffled");
    assert_ne!(
        epoch_batches(ds.len(), &cfg, 0),
        epoch_batches(ds.len(), &cfg, 1),
        "epochs differ"
    );
    assert_eq!(
        epoch_batches(ds.len(), &cfg, 1),
        epoch_batches(ds.len(), &cfg, 1)
    );
    // two ranks read disjoint halves of every batch, which together are the batch
    let sharded = |rank: usize| {
        let mut seen: Vec<Vec<usize>> = Vec::new();
        let shard_cfg = LoaderConfig {
            shard: Some((rank, 2)),
            ..cfg.clone()
        };
        for_each_batch(&reader, &shard_cfg, 0, |_, batch| {
            seen.push(batch.iter().map(|s| s.index).collect());
            Ok(())
        })
        .unwrap();
        seen
    };
    let (r0, r1) = (sharded(0), sharded(1));
    let whole: Vec<Vec<usize>> = epoch_batches(ds.len(), &cfg, 0);
    assert_eq!(r0.len(), whole.len());
    for ((a, b), w) in r0.iter().zip(&r1).zip(&whole) {
        assert_eq!(
            [a.clone(), b.clone()].concat(),
            *w,
            "rank 0's half, then rank 1's"
        );
        assert_eq!(a.len(), w.len().div_ceil(2));
    }
}

#[test]
fn task_repeats_weigh_the_epoch_and_name_unknown_tasks() {
    let root = scratch("v30-task-pool");
    write_png_dataset(&root);
    let ds = LeRobotDataset::open(&root).unwrap();
    let repeats = |pairs: &[(&str, usize)]| -> BTreeMap<String, usize> {
        pairs.iter().map(|(t, k)| (t.to_string(), *k)).collect()
    };
    assert_eq!(task_pool(&ds, &BTreeMap::new()).unwrap(), None);

    // episodes: red block (12 frames), drawer (9), red block (7)
    let pool = task_pool(&ds, &repeats(&[("open the drawer", 3)]))
        .unwrap()
        .unwrap();
    assert_eq!(pool.len(), 12 + 3 * 9 + 7);
    let cfg = LoaderConfig {
        batch_size: 5,
        seed: 7,
        drop_last: false,
        pool: Some(std::sync::Arc::new(pool)),
        ..Default::default()
    };
    for epoch in 0..2 {
        let mut drawn = vec![0usize; ds.len()];
        for i in epoch_batches(ds.len(), &cfg, epoch).concat() {
            drawn[i] += 1;
        }
        for (i, &n) in drawn.iter().enumerate() {
            let want = if ds.task(i).unwrap() == "open the drawer" {
                3
            } else {
                1
            };
            assert_eq!(n, want, "frame {i} drawn {n} times in epoch {epoch}");
        }
    }
    let pool = task_pool(&ds, &repeats(&[("pick up the red block", 0)]))
        .unwrap()
        .unwrap();
    assert_eq!(
        pool,
        (12..21).collect::<Vec<_>>(),
        "only the drawer's frames"
    );

    let err = task_pool(&ds, &repeats(&[("open the drawr", 2)]))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no task `open the drawr`") && err.contains("open the drawer"),
        "{err}"
    );
    let none = repeats(&[("open the drawer", 0), ("pick up the red block", 0)]);
    let err = task_pool(&ds, &none).unwrap_err().to_string();
    assert!(err.contains("leave none of its 28 frames"), "{err}");
}

fn open_err(root: &Path) -> String {
    LeRobotDataset::open(root)
        .err()
        .expect("open must fail")
        .to_string()
}

#[test]
fn corrupt_inputs_are_errors_that_name_the_problem() {
    // truncated parquet
    let root = scratch("bad-truncated");
    write_png_dataset(&root);
    let data = root.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 3]).unwrap();
    let e = open_err(&root);
    assert!(e.contains("file-000.parquet"), "{e}");

    // info.json naming a feature that is not there
    let root = scratch("bad-feature");
    write_png_dataset(&root);
    let info_path = root.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]["observation.effort"] = serde_json::json!({"dtype": "float32", "shape": [7]});
    std::fs::write(&info_path, info.to_string()).unwrap();
    let e = open_err(&root);
    assert!(e.contains("observation.effort"), "{e}");

    // mismatched shapes
    info["features"]
        .as_object_mut()
        .unwrap()
        .remove("observation.effort");
    info["features"][STATE]["shape"] = serde_json::json!([9]);
    std::fs::write(&info_path, info.to_string()).unwrap();
    let e = open_err(&root);
    assert!(e.contains(STATE) && e.contains('9'), "{e}");

    // frame index past the end, unknown episode, unknown feature
    let root = scratch("bad-index");
    write_png_dataset(&root);
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = ds.vector(ACTION, 10_000).unwrap_err().to_string();
    assert!(e.contains("10000") && e.contains("past the end"), "{e}");
    let e = ds.find(1, 99).unwrap_err().to_string();
    assert!(e.contains("episode 1") && e.contains("99"), "{e}");
    let e = ds
        .images("observation.images.top", &[0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("observation.images.top"), "{e}");

    // a missing video file
    if testkit::require_that(video::ffmpeg_available(), FFMPEG) {
        let root = scratch("bad-video");
        write_dataset(&root, "video", WriterOptions::default());
        let mp4 = root.join(format!("videos/{WRIST}/chunk-000/file-000.mp4"));
        std::fs::remove_file(&mp4).unwrap();
        let ds = LeRobotDataset::open(&root).unwrap();
        let e = ds.images(WRIST, &[0]).unwrap_err().to_string();
        assert!(e.contains("file-000.mp4"), "{e}");
    }

    // a writer given a frame of the wrong shape loses nothing and says which frame
    let root = scratch("bad-writer");
    let mut features = BTreeMap::new();
    features.insert(ACTION.to_owned(), feature("float32", &[7]));
    let mut w = DatasetWriter::create(
        &root,
        features,
        WriterOptions {
            video: None,
            ..Default::default()
        },
    )
    .unwrap();
    let mut f = FrameData::default();
    f.vectors.insert(ACTION.into(), vec![0.0; 6]);
    let e = w.add_episode("x", vec![f]).unwrap_err().to_string();
    assert!(e.contains("frame 0") && e.contains(ACTION), "{e}");
    assert!(
        DatasetWriter::create(&root.join(".."), BTreeMap::new(), WriterOptions::default()).is_err(),
        "non-empty dir"
    );
}
