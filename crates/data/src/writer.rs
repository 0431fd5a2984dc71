//! Writing a LeRobot v3.0 dataset: many episodes per data/video file, `meta/info.json`,
//! `meta/tasks.parquet`, `meta/episodes/chunk-000/file-NNN.parquet`, `meta/stats.json` with
//! q01/q99. Camera features are either mp4 videos (LeRobot's AV1 defaults) or PNG bytes in the
//! data parquet. The whole dataset is written into a partial directory beside the target and
//! moved into place when [`DatasetWriter::finish`] completes it ([`staging`]), so an error or a
//! killed process leaves the previous dataset (or none) at the target, never a part of one.

mod staging;

pub use staging::RemovedPartial;

use crate::meta::{format_path, Feature, Info};
use crate::normalize::FeatureStats;
use crate::table::{self, Column};
use crate::video::{self, EncodeOptions};
use crate::{DataError, Result};
use image::RgbImage;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// One frame's values by feature key.
#[derive(Debug, Clone, Default)]
pub struct FrameData {
    pub vectors: BTreeMap<String, Vec<f32>>,
    pub images: BTreeMap<String, RgbImage>,
    pub texts: BTreeMap<String, String>,
}

#[derive(Debug, Clone)]
pub struct WriterOptions {
    pub fps: f64,
    pub robot_type: Option<String>,
    /// `Some` = camera features as mp4 with these settings; `None` = PNG bytes in parquet.
    pub video: Option<EncodeOptions>,
    /// Episodes per data/video file before starting the next file.
    pub episodes_per_file: usize,
    /// Replace a LeRobot dataset already at the target (a directory with `meta/info.json`)
    /// when the new one is complete; without it such a target is an error. A directory that
    /// holds anything but a dataset is never replaced.
    pub replace: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            fps: 10.0,
            robot_type: None,
            video: Some(EncodeOptions::default()),
            episodes_per_file: 50,
            replace: false,
        }
    }
}

struct EpisodeRecord {
    index: i64,
    task: String,
    length: i64,
    file_index: i64,
    from_row: i64,
    /// per video key: (from_timestamp, to_timestamp) in its file
    video_span: BTreeMap<String, (f64, f64)>,
}

pub struct DatasetWriter {
    /// The partial directory the files are written into, moved to the target by `finish`.
    staged: staging::Staged,
    /// `staged`'s path.
    root: PathBuf,
    /// user features (vectors, cameras, texts), without the standard index columns
    features: BTreeMap<String, Feature>,
    opts: WriterOptions,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRecord>,
    /// frames of the episodes of the file being filled
    pending: Vec<(i64, FrameData)>,
    file_index: i64,
    total_frames: i64,
    stats_rows: BTreeMap<String, Vec<Vec<f32>>>,
}

impl DatasetWriter {
    /// Starts a dataset to be written at `root`, which must not exist, be empty, or (with
    /// [`WriterOptions::replace`]) hold a LeRobot dataset, replaced when this one is finished.
    /// `features` are the dataset's own features: `float32` vectors, `image`/`video` cameras
    /// (shape [H, W, 3]) and `string` columns. Partial directories that killed writers of
    /// `root` left are removed ([`Self::removed_partials`]).
    pub fn create(
        root: &Path,
        features: BTreeMap<String, Feature>,
        opts: WriterOptions,
    ) -> Result<Self> {
        check_target(root, opts.replace)?;
        for (key, f) in &features {
            let ok = match f.dtype.as_str() {
                "float32" | "string" => true,
                "image" | "video" => f.shape.len() == 3 && f.shape[2] == 3,
                _ => false,
            };
            if !ok {
                return Err(DataError::input(format!(
                    "feature `{key}`: unsupported dtype/shape {} {:?}",
                    f.dtype, f.shape
                )));
            }
            if f.dtype == "video" && opts.video.is_none() {
                return Err(DataError::input(format!(
                    "feature `{key}` is a video but no video options were given"
                )));
            }
        }
        let staged = staging::Staged::begin(root)?;
        Ok(Self {
            root: staged.path().to_owned(),
            staged,
            features,
            opts,
            tasks: Vec::new(),
            episodes: Vec::new(),
            pending: Vec::new(),
            file_index: 0,
            total_frames: 0,
            stats_rows: BTreeMap::new(),
        })
    }

    /// The partial directories of killed writers of this target that [`Self::create`] removed.
    pub fn removed_partials(&self) -> &[RemovedPartial] {
        self.staged.removed()
    }

    /// Appends one episode; every frame must carry every feature with its declared shape.
    pub fn add_episode(&mut self, task: &str, frames: Vec<FrameData>) -> Result<()> {
        let index = self.episodes.len() as i64;
        if frames.is_empty() {
            return Err(DataError::input(format!("episode {index} has no frames")));
        }
        for (i, frame) in frames.iter().enumerate() {
            self.check_frame(index, i, frame)?;
        }
        if !self.tasks.iter().any(|t| t == task) {
            self.tasks.push(task.to_owned());
        }
        for frame in &frames {
            for (key, v) in &frame.vectors {
                self.stats_rows
                    .entry(key.clone())
                    .or_default()
                    .push(v.clone());
            }
        }
        let from_row = self.total_frames;
        self.total_frames += frames.len() as i64;
        self.episodes.push(EpisodeRecord {
            index,
            task: task.to_owned(),
            length: frames.len() as i64,
            file_index: self.file_index,
            from_row,
            video_span: BTreeMap::new(),
        });
        self.pending.extend(frames.into_iter().map(|f| (index, f)));
        let in_file = self
            .episodes
            .iter()
            .filter(|e| e.file_index == self.file_index)
            .count();
        if in_file >= self.opts.episodes_per_file.max(1) {
            self.flush()?;
        }
        Ok(())
    }

    fn check_frame(&self, episode: i64, i: usize, frame: &FrameData) -> Result<()> {
        let err = |m: String| DataError::input(format!("episode {episode} frame {i}: {m}"));
        for (key, f) in &self.features {
            match f.dtype.as_str() {
                "float32" => {
                    let want = f.shape.iter().product::<i64>() as usize;
                    let got = frame
                        .vectors
                        .get(key)
                        .ok_or_else(|| err(format!("missing `{key}`")))?;
                    if got.len() != want {
                        return Err(err(format!(
                            "`{key}` has {} values, the feature has {want}",
                            got.len()
                        )));
                    }
                }
                "image" | "video" => {
                    let img = frame
                        .images
                        .get(key)
                        .ok_or_else(|| err(format!("missing image `{key}`")))?;
                    if [img.height() as i64, img.width() as i64, 3] != f.shape[..] {
                        return Err(err(format!(
                            "image `{key}` is {}x{}, the feature is {:?}",
                            img.height(),
                            img.width(),
                            f.shape
                        )));
                    }
                }
                _ => {
                    frame
                        .texts
                        .get(key)
                        .ok_or_else(|| err(format!("missing text `{key}`")))?;
                }
            }
        }
        Ok(())
    }

    /// Writes the pending episodes as data file `file_index` (and its videos).
    fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let pending = std::mem::take(&mut self.pending);
        let fps = self.opts.fps;
        let mut columns: BTreeMap<String, Column> = BTreeMap::new();
        let first_row = self
            .episodes
            .iter()
            .find(|e| e.file_index == self.file_index)
            .map_or(0, |e| e.from_row);
        let (mut ts, mut fi, mut ep, mut idx, mut task) = (vec![], vec![], vec![], vec![], vec![]);
        let mut frame_in_episode = 0i64;
        let mut last_ep = -1;
        for (k, (e, _)) in pending.iter().enumerate() {
            if *e != last_ep {
                frame_in_episode = 0;
                last_ep = *e;
            }
            ts.push((frame_in_episode as f64 / fps) as f32);
            fi.push(frame_in_episode);
            ep.push(*e);
            idx.push(first_row + k as i64);
            let name = &self.episodes[*e as usize].task;
            task.push(self.tasks.iter().position(|t| t == name).unwrap_or(0) as i64);
            frame_in_episode += 1;
        }
        for (key, f) in &self.features {
            let column = match f.dtype.as_str() {
                "float32" => Column::F32 {
                    width: f.shape.iter().product::<i64>() as usize,
                    values: pending
                        .iter()
                        .flat_map(|(_, fr)| fr.vectors[key].iter().copied())
                        .collect(),
                },
                "image" => Column::Bytes(
                    pending
                        .iter()
                        .map(|(_, fr)| encode_png(&fr.images[key]).map(Some))
                        .collect::<Result<_>>()?,
                ),
                "video" => continue,
                _ => Column::Str(
                    pending
                        .iter()
                        .map(|(_, fr)| Some(fr.texts[key].clone()))
                        .collect(),
                ),
            };
            columns.insert(key.clone(), column);
        }
        columns.insert(
            "timestamp".into(),
            Column::F32 {
                width: 1,
                values: ts,
            },
        );
        columns.insert("frame_index".into(), Column::I64(fi));
        columns.insert("episode_index".into(), Column::I64(ep));
        columns.insert("index".into(), Column::I64(idx));
        columns.insert("task_index".into(), Column::I64(task));
        let rel = format_path(
            DATA_PATH,
            &[],
            &[("chunk_index", 0), ("file_index", self.file_index)],
        )?;
        let named: Vec<(&str, &Column)> = columns.iter().map(|(k, c)| (k.as_str(), c)).collect();
        table::write(&self.root.join(rel), &named)?;

        // videos: one file per camera, episodes back to back on the time axis
        let video_keys = self.video_keys();
        for key in video_keys {
            let frames: Vec<RgbImage> = pending
                .iter()
                .map(|(_, fr)| fr.images[&key].clone())
                .collect();
            let rel = format_path(
                VIDEO_PATH,
                &[("video_key", &key)],
                &[("chunk_index", 0), ("file_index", self.file_index)],
            )?;
            let mut opts = self.opts.video.clone().unwrap_or_default();
            opts.fps = fps;
            video::encode(&self.root.join(rel), &frames, &opts)?;
            let mut t = 0.0;
            for e in self
                .episodes
                .iter_mut()
                .filter(|e| e.file_index == self.file_index)
            {
                let span = e.length as f64 / fps;
                e.video_span.insert(key.clone(), (t, t + span));
                t += span;
            }
        }
        self.file_index += 1;
        Ok(())
    }

    /// Writes the remaining files and the metadata, and moves the dataset to its target;
    /// returns the info.json written.
    pub fn finish(self) -> Result<Info> {
        self.finish_with(&[])
    }

    /// As [`Self::finish`], with more files (path relative to the dataset root, bytes) written
    /// into the dataset before it is moved into place, e.g. a record of how it was made.
    pub fn finish_with(mut self, extra: &[(&str, &[u8])]) -> Result<Info> {
        self.flush()?;
        let meta = self.root.join("meta");
        // tasks: LeRobot reads this with pandas and expects the task text as the index
        let task_index = Column::I64((0..self.tasks.len() as i64).collect());
        let task_text = Column::Str(self.tasks.iter().cloned().map(Some).collect());
        table::write_with_metadata(
            &meta.join("tasks.parquet"),
            &[("task_index", &task_index), ("task", &task_text)],
            pandas_index_metadata("task", &[("task_index", "int64", "int64")]),
        )?;
        // episodes
        let video_keys = self.video_keys();
        let mut cols: Vec<(String, Column)> = vec![
            (
                "episode_index".into(),
                Column::I64(self.episodes.iter().map(|e| e.index).collect()),
            ),
            (
                "tasks".into(),
                Column::StrLists(self.episodes.iter().map(|e| vec![e.task.clone()]).collect()),
            ),
            (
                "length".into(),
                Column::I64(self.episodes.iter().map(|e| e.length).collect()),
            ),
            (
                "data/chunk_index".into(),
                Column::I64(vec![0; self.episodes.len()]),
            ),
            (
                "data/file_index".into(),
                Column::I64(self.episodes.iter().map(|e| e.file_index).collect()),
            ),
            (
                "dataset_from_index".into(),
                Column::I64(self.episodes.iter().map(|e| e.from_row).collect()),
            ),
            (
                "dataset_to_index".into(),
                Column::I64(
                    self.episodes
                        .iter()
                        .map(|e| e.from_row + e.length)
                        .collect(),
                ),
            ),
        ];
        for key in &video_keys {
            let span = |e: &EpisodeRecord| e.video_span.get(key).copied().unwrap_or_default();
            cols.push((
                format!("videos/{key}/chunk_index"),
                Column::I64(vec![0; self.episodes.len()]),
            ));
            cols.push((
                format!("videos/{key}/file_index"),
                Column::I64(self.episodes.iter().map(|e| e.file_index).collect()),
            ));
            cols.push((
                format!("videos/{key}/from_timestamp"),
                Column::F32 {
                    width: 1,
                    values: self.episodes.iter().map(|e| span(e).0 as f32).collect(),
                },
            ));
            cols.push((
                format!("videos/{key}/to_timestamp"),
                Column::F32 {
                    width: 1,
                    values: self.episodes.iter().map(|e| span(e).1 as f32).collect(),
                },
            ));
        }
        let named: Vec<(&str, &Column)> = cols.iter().map(|(k, c)| (k.as_str(), c)).collect();
        table::write(&meta.join("episodes/chunk-000/file-000.parquet"), &named)?;
        // stats
        let mut stats = serde_json::Map::new();
        for (key, rows) in &self.stats_rows {
            let s = FeatureStats::compute(rows.iter().map(Vec::as_slice))?;
            stats.insert(key.clone(), stats_json(&s));
        }
        write_json(&meta.join("stats.json"), &serde_json::Value::Object(stats))?;
        // info
        let info = self.info();
        write_json(
            &meta.join("info.json"),
            &serde_json::to_value(&info).map_err(|e| DataError::input(e.to_string()))?,
        )?;
        for (rel, bytes) in extra {
            let rel = Path::new(rel);
            if rel.is_absolute()
                || rel
                    .components()
                    .any(|c| !matches!(c, std::path::Component::Normal(_)))
            {
                return Err(DataError::input(format!(
                    "extra dataset file `{}` is not a path inside the dataset",
                    rel.display()
                )));
            }
            models::checkpoint::write_atomic(&self.root.join(rel), bytes)?;
        }
        // the target as `create` found it, or the commit would replace what it must not
        check_target(self.staged.target(), self.opts.replace)?;
        self.staged.commit()?;
        Ok(info)
    }

    fn video_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.clone())
            .collect()
    }

    fn info(&self) -> Info {
        let mut features = BTreeMap::new();
        for (key, f) in &self.features {
            let mut f = f.clone();
            if f.dtype == "video" {
                let codec = match self.opts.video.as_ref().map(|v| v.codec) {
                    Some(video::Codec::H264) => "h264",
                    _ => "av1",
                };
                f.info = Some(serde_json::json!({
                    "video.height": f.shape[0], "video.width": f.shape[1], "video.codec": codec,
                    "video.pix_fmt": "yuv420p", "video.is_depth_map": false, "video.fps": self.opts.fps,
                    "video.channels": 3, "has_audio": false
                }));
                f.names
                    .get_or_insert(serde_json::json!(["height", "width", "channels"]));
            }
            features.insert(key.clone(), f);
        }
        let scalar = |dtype: &str| Feature {
            dtype: dtype.into(),
            shape: vec![1],
            names: None,
            info: None,
        };
        features.insert("timestamp".into(), scalar("float32"));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(k.into(), scalar("int64"));
        }
        let mut extra = BTreeMap::new();
        extra.insert(
            "splits".into(),
            serde_json::json!({ "train": format!("0:{}", self.episodes.len()) }),
        );
        extra.insert("data_files_size_in_mb".into(), serde_json::json!(100));
        extra.insert("video_files_size_in_mb".into(), serde_json::json!(500));
        Info {
            codebase_version: "v3.0".into(),
            robot_type: self.opts.robot_type.clone(),
            total_episodes: self.episodes.len() as u64,
            total_frames: self.total_frames as u64,
            total_tasks: self.tasks.len() as u64,
            chunks_size: 1000,
            fps: self.opts.fps,
            data_path: DATA_PATH.into(),
            video_path: Some(VIDEO_PATH.into()),
            features,
            extra,
        }
    }
}

/// Whether a dataset may be written at `root`: a missing or empty directory, or with `replace`
/// one holding a LeRobot dataset (`meta/info.json`).
fn check_target(root: &Path, replace: bool) -> Result<()> {
    if !root.exists() {
        return Ok(());
    }
    let not_empty = std::fs::read_dir(root)
        .map_err(|e| DataError::io(root, e))?
        .next()
        .is_some();
    let dataset = root.join("meta/info.json").is_file();
    if not_empty && !(dataset && replace) {
        return Err(DataError::format(
            root,
            if dataset {
                "a dataset is already there, and replacing it was not asked for"
            } else {
                "output directory exists and is not empty (and holds no dataset to replace)"
            },
        ));
    }
    Ok(())
}

/// The `pandas` schema metadata of a DataFrame whose index is the string column `index` and
/// whose other columns are `(name, pandas_type, numpy_type)`.
fn pandas_index_metadata(
    index: &str,
    columns: &[(&str, &str, &str)],
) -> std::collections::HashMap<String, String> {
    let mut cols: Vec<serde_json::Value> = columns
        .iter()
        .map(|(name, pandas, numpy)| {
            serde_json::json!({"name": name, "field_name": name, "pandas_type": pandas, "numpy_type": numpy, "metadata": null})
        })
        .collect();
    cols.push(serde_json::json!({"name": index, "field_name": index, "pandas_type": "unicode", "numpy_type": "object", "metadata": null}));
    let meta = serde_json::json!({
        "index_columns": [index],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": cols,
        "creator": {"library": "dualcot", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    });
    std::iter::once(("pandas".to_owned(), meta.to_string())).collect()
}

fn stats_json(s: &FeatureStats) -> serde_json::Value {
    serde_json::json!({
        "min": s.min, "max": s.max, "mean": s.mean, "std": s.std,
        "count": [s.count], "q01": s.q01, "q99": s.q99,
    })
}

fn encode_png(img: &RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| DataError::input(format!("PNG encoding: {e}")))?;
    Ok(bytes)
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| DataError::input(e.to_string()))?;
    models::checkpoint::write_atomic(path, text.as_bytes())?;
    Ok(())
}
