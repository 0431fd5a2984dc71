//! Reading a LeRobot dataset (v2.1 or v3.0): frames in global order, their vectors, strings and
//! token ids from the data parquet files, and camera images from parquet (PNG/JPEG bytes) or
//! from mp4 files decoded at the frame's timestamp.

use crate::frame_cache::FrameCache;
use crate::lazy_images::LazyImages;
use crate::meta::{format_path, read_episodes, read_tasks, Episode, Info, Version};
use crate::table::{Column, Table};
use crate::{video, DataError, Result};
use image::RgbImage;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// Video frames must lie within this distance of the requested timestamp (LeRobot's default).
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-4;

/// Requested frames of one file further apart than this are decoded by separate runs (a seek
/// each) rather than by decoding everything between them.
const SEPARATE_RUN_GAP_S: f64 = 1.0;

/// Where one frame lives and what it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRef {
    pub table: usize,
    pub row: usize,
    pub episode_index: i64,
    pub frame_index: i64,
    pub timestamp: f64,
    pub task_index: i64,
}

pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: Info,
    pub version: Version,
    pub tasks: BTreeMap<i64, String>,
    pub episodes: Vec<Episode>,
    /// Each data file's columns but the camera images.
    tables: Vec<Table>,
    /// Each data file's camera images (features of dtype `image`), read by row when asked.
    images: Vec<Option<LazyImages>>,
    frames: Vec<FrameRef>,
    /// episode index -> its frames' range in `frames`
    episode_frames: BTreeMap<i64, Range<usize>>,
    /// Decoded frames kept between batches (see [`LeRobotDataset::set_frame_cache`]).
    frame_cache: Option<FrameCache>,
}

impl LeRobotDataset {
    pub fn open(root: &Path) -> Result<Self> {
        let info = Info::read(root)?;
        let version = info.version(root)?;
        let tasks = read_tasks(root, version)?;
        let episodes = read_episodes(root, &info, version)?;
        let mut files: Vec<PathBuf> = Vec::new();
        for ep in &episodes {
            let rel = match version {
                Version::V21 => format_path(
                    &info.data_path,
                    &[],
                    &[
                        ("episode_chunk", ep.index / info.chunks_size as i64),
                        ("episode_index", ep.index),
                    ],
                )?,
                Version::V30 => {
                    let (chunk, file) = ep.data_file.unwrap_or((0, 0));
                    format_path(
                        &info.data_path,
                        &[],
                        &[("chunk_index", chunk), ("file_index", file)],
                    )?
                }
            };
            let path = root.join(rel);
            if !files.contains(&path) {
                files.push(path);
            }
        }
        let image_keys: Vec<String> = info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "image")
            .map(|(k, _)| k.clone())
            .collect();
        let tables = files
            .iter()
            .map(|p| Table::read_except(p, &image_keys))
            .collect::<Result<Vec<_>>>()?;
        let images = files
            .iter()
            .map(|p| {
                if image_keys.is_empty() {
                    Ok(None)
                } else {
                    LazyImages::open(p, &image_keys).map(Some)
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let mut frames = Vec::new();
        for (t, table) in tables.iter().enumerate() {
            let ep = table.i64("episode_index")?;
            let fi = table.i64("frame_index")?;
            let (_, ts) = table.f32("timestamp")?;
            let task = table.i64("task_index")?;
            for row in 0..table.rows {
                frames.push(FrameRef {
                    table: t,
                    row,
                    episode_index: ep[row],
                    frame_index: fi[row],
                    timestamp: f64::from(ts[row]),
                    task_index: task[row],
                });
            }
        }
        frames.sort_by_key(|f| (f.episode_index, f.frame_index));
        let mut episode_frames = BTreeMap::new();
        let mut start = 0;
        while start < frames.len() {
            let e = frames[start].episode_index;
            let end = start
                + frames[start..]
                    .iter()
                    .take_while(|f| f.episode_index == e)
                    .count();
            episode_frames.insert(e, start..end);
            start = end;
        }
        let ds = Self {
            root: root.to_owned(),
            info,
            version,
            tasks,
            episodes,
            tables,
            images,
            frames,
            episode_frames,
            frame_cache: None,
        };
        ds.check()?;
        Ok(ds)
    }

    /// Consistency between the metadata and the data files, with messages naming the episode.
    fn check(&self) -> Result<()> {
        for ep in &self.episodes {
            let n = self.episode_frames.get(&ep.index).map_or(0, Range::len) as i64;
            if n != ep.length {
                return Err(self.err(format!(
                    "episode {} has {n} frames in the data files but length {} in the metadata",
                    ep.index, ep.length
                )));
            }
        }
        for (t, table) in self.tables.iter().enumerate() {
            let image_rows = self.images[t].as_ref().map_or(table.rows, LazyImages::rows);
            if image_rows != table.rows {
                return Err(DataError::format(
                    &table.path,
                    format!(
                        "{} rows but its image columns have {image_rows}",
                        table.rows
                    ),
                ));
            }
        }
        for (key, feature) in &self.info.features {
            // videos live in mp4 files; images were found when the files were opened
            if feature.dtype == "video" || feature.dtype == "image" {
                continue;
            }
            let table = &self.tables[0];
            if !table.columns.contains_key(key) {
                return Err(DataError::format(
                    &table.path,
                    format!(
                        "info.json declares feature `{key}` but the data file has no such column"
                    ),
                ));
            }
            if let (Ok((width, _)), "float32" | "float64") =
                (table.f32(key), feature.dtype.as_str())
            {
                let expected = self.info.width(&self.root, key)?;
                if width != expected {
                    return Err(DataError::format(
                        &table.path,
                        format!("feature `{key}` has {width} values per frame, info.json says shape {:?}", feature.shape),
                    ));
                }
            }
        }
        Ok(())
    }

    fn err(&self, message: String) -> DataError {
        DataError::Dataset {
            dataset: self.root.clone(),
            message,
        }
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn fps(&self) -> f64 {
        self.info.fps
    }

    /// Global frame indices of episode `episode_index`.
    pub fn episode_range(&self, episode_index: i64) -> Result<Range<usize>> {
        self.episode_frames
            .get(&episode_index)
            .cloned()
            .ok_or_else(|| {
                self.err(format!(
                    "no episode {episode_index} ({} episodes)",
                    self.episodes.len()
                ))
            })
    }

    pub fn frame(&self, index: usize) -> Result<&FrameRef> {
        self.frames.get(index).ok_or_else(|| {
            self.err(format!(
                "frame {index} is past the end ({} frames)",
                self.frames.len()
            ))
        })
    }

    /// Global index of (episode, frame_index).
    pub fn find(&self, episode_index: i64, frame_index: i64) -> Result<usize> {
        let range = self.episode_range(episode_index)?;
        let len = range.len();
        range
            .clone()
            .find(|&i| self.frames[i].frame_index == frame_index)
            .ok_or_else(|| {
                self.err(format!(
                    "episode {episode_index} has no frame {frame_index} ({len} frames)"
                ))
            })
    }

    pub fn task(&self, index: usize) -> Result<&str> {
        let f = self.frame(index)?;
        self.tasks
            .get(&f.task_index)
            .map(String::as_str)
            .ok_or_else(|| {
                self.err(format!(
                    "frame {index} names task {} which is not in the task list",
                    f.task_index
                ))
            })
    }

    fn column(&self, key: &str, index: usize) -> Result<(&Column, usize)> {
        let f = self.frame(index)?;
        let table = &self.tables[f.table];
        Ok((table.column(key)?, f.row))
    }

    /// The float vector of feature `key` at a frame.
    pub fn vector(&self, key: &str, index: usize) -> Result<&[f32]> {
        let f = *self.frame(index)?;
        let (width, values) = self.tables[f.table].f32(key)?;
        Ok(&values[f.row * width..(f.row + 1) * width])
    }

    /// A string column's value (e.g. per-frame CoT text); None where empty.
    pub fn text(&self, key: &str, index: usize) -> Result<Option<&str>> {
        match self.column(key, index)? {
            (Column::Str(v), row) => Ok(v[row].as_deref().filter(|s| !s.is_empty())),
            (other, _) => Err(self.err(format!("column `{key}` is not text ({other:?})"))),
        }
    }

    /// A token-id list column's value (e.g. DeepThinkVLA's `reasoning`).
    pub fn ids(&self, key: &str, index: usize) -> Result<&[i64]> {
        match self.column(key, index)? {
            (Column::I64Lists(v), row) => Ok(&v[row]),
            (Column::I64(v), row) => Ok(std::slice::from_ref(&v[row])),
            (other, _) => {
                Err(self.err(format!("column `{key}` is not a token-id list ({other:?})")))
            }
        }
    }

    /// Keeps up to `bytes` of decoded frames in memory between calls (least recently used
    /// leave first), so frames asked for again are not decoded again; 0 turns it off.
    pub fn set_frame_cache(&mut self, bytes: usize) {
        self.frame_cache = (bytes > 0).then(|| FrameCache::new(bytes));
    }

    pub fn frame_cache(&self) -> Option<&FrameCache> {
        self.frame_cache.as_ref()
    }

    /// Images of camera `key` at the given frames: from the frame cache where it has them,
    /// the rest decoded (all of one file's in one call).
    pub fn images(&self, key: &str, indices: &[usize]) -> Result<Vec<RgbImage>> {
        let feature = self.info.feature(&self.root, key)?;
        let decode = match feature.dtype.as_str() {
            "image" => Self::parquet_images,
            "video" => Self::video_images,
            other => {
                return Err(self.err(format!("feature `{key}` is {other}, not an image or video")))
            }
        };
        let Some(cache) = &self.frame_cache else {
            return decode(self, key, indices);
        };
        let mut out: Vec<Option<RgbImage>> = indices.iter().map(|&i| cache.get(key, i)).collect();
        let missing: Vec<usize> = (0..indices.len()).filter(|&s| out[s].is_none()).collect();
        if !missing.is_empty() {
            let wanted: Vec<usize> = missing.iter().map(|&s| indices[s]).collect();
            for (&slot, img) in missing.iter().zip(decode(self, key, &wanted)?) {
                cache.insert(key, indices[slot], &img);
                out[slot] = Some(img);
            }
        }
        self.every_frame(key, out)
    }

    /// Frames of camera `key` from its mp4 files, decoded in process: requests grouped by file
    /// and, within a file, into runs of nearby frames.
    fn video_images(&self, key: &str, indices: &[usize]) -> Result<Vec<RgbImage>> {
        // group requests by file
        let mut by_file: BTreeMap<PathBuf, Vec<(usize, f64)>> = BTreeMap::new();
        for (slot, &i) in indices.iter().enumerate() {
            let (path, ts) = self.video_location(key, i)?;
            by_file.entry(path).or_default().push((slot, ts));
        }
        // Within a file, frames far apart are separate runs (seek + a few frames) rather than
        // one decode over everything between them: shuffled batches touch a few frames spread
        // over a whole file.
        let mut runs: Vec<(PathBuf, Vec<(usize, f64)>)> = Vec::new();
        for (path, mut wanted) in by_file {
            wanted.sort_by(|a, b| a.1.total_cmp(&b.1));
            let mut run: Vec<(usize, f64)> = Vec::new();
            for w in wanted {
                if run
                    .last()
                    .is_some_and(|last| w.1 - last.1 > SEPARATE_RUN_GAP_S)
                {
                    runs.push((path.clone(), std::mem::take(&mut run)));
                }
                run.push(w);
            }
            runs.push((path, run));
        }
        // in process, on this thread: the loader's workers are the parallelism, and each run
        // takes a pooled reader that usually stands just before it (`video::frames_at`)
        let decoded: Vec<Result<Vec<RgbImage>>> = runs
            .iter()
            .map(|(path, run)| {
                let times: Vec<f64> = run.iter().map(|w| w.1).collect();
                video::frames_at(path, &times, TIMESTAMP_TOLERANCE_S)
            })
            .collect();
        let mut out: Vec<Option<RgbImage>> = vec![None; indices.len()];
        for ((_, run), frames) in runs.iter().zip(decoded) {
            for (&(slot, _), img) in run.iter().zip(frames?) {
                out[slot] = Some(img);
            }
        }
        self.every_frame(key, out)
    }

    /// `out` with every slot filled, or an error naming the camera.
    fn every_frame(&self, key: &str, out: Vec<Option<RgbImage>>) -> Result<Vec<RgbImage>> {
        out.into_iter()
            .map(|o| {
                o.ok_or_else(|| {
                    self.err(format!("camera `{key}`: a requested frame was not decoded"))
                })
            })
            .collect()
    }

    /// Images of camera `key` stored in the data files: each file's rows read in one call.
    fn parquet_images(&self, key: &str, indices: &[usize]) -> Result<Vec<RgbImage>> {
        let mut by_table: BTreeMap<usize, Vec<(usize, usize)>> = BTreeMap::new();
        for (slot, &i) in indices.iter().enumerate() {
            let f = self.frame(i)?;
            by_table.entry(f.table).or_default().push((slot, f.row));
        }
        let mut out: Vec<Option<RgbImage>> = vec![None; indices.len()];
        for (table, wanted) in by_table {
            let lazy = self.images[table].as_ref().ok_or_else(|| {
                self.err(format!(
                    "image feature `{key}` has no column in the data files"
                ))
            })?;
            let rows: Vec<usize> = wanted.iter().map(|w| w.1).collect();
            for ((slot, _), bytes) in wanted.into_iter().zip(lazy.read(key, &rows)?) {
                let index = indices[slot];
                let bytes = bytes
                    .ok_or_else(|| self.err(format!("frame {index}: image `{key}` is empty")))?;
                let img = image::load_from_memory(&bytes)
                    .map_err(|e| self.err(format!("frame {index}: image `{key}`: {e}")))?;
                out[slot] = Some(models::processor::to_rgb_like_pil(img));
            }
        }
        self.every_frame(key, out)
    }

    /// The mp4 holding camera `key` for a frame, and the frame's time in that file.
    pub fn video_location(&self, key: &str, index: usize) -> Result<(PathBuf, f64)> {
        let f = *self.frame(index)?;
        let template = self
            .info
            .video_path
            .as_deref()
            .ok_or_else(|| self.err("info.json has no video_path".into()))?;
        match self.version {
            Version::V21 => {
                let chunk = f.episode_index / self.info.chunks_size as i64;
                let rel = format_path(
                    template,
                    &[("video_key", key)],
                    &[("episode_chunk", chunk), ("episode_index", f.episode_index)],
                )?;
                Ok((self.root.join(rel), f.timestamp))
            }
            Version::V30 => {
                let ep = self
                    .episodes
                    .iter()
                    .find(|e| e.index == f.episode_index)
                    .ok_or_else(|| {
                        self.err(format!("no metadata for episode {}", f.episode_index))
                    })?;
                let &(chunk, file, from, _) = ep.videos.get(key).ok_or_else(|| {
                    self.err(format!("episode {} has no video for `{key}`", ep.index))
                })?;
                let rel = format_path(
                    template,
                    &[("video_key", key)],
                    &[("chunk_index", chunk), ("file_index", file)],
                )?;
                Ok((self.root.join(rel), from + f.timestamp))
            }
        }
    }
}
