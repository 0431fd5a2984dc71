//! LeRobot dataset metadata: `meta/info.json` (both versions), tasks and episodes (v2.1 JSONL,
//! v3.0 parquet), and the `{key:03d}` path templates.

use crate::table::{Column, Table};
use crate::{DataError, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `float32`, `int64`, `image`, `video`, `string`, ...
    pub dtype: String,
    pub shape: Vec<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub names: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

impl Feature {
    pub fn is_visual(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }
}

/// `meta/info.json`. Unknown keys are kept in `extra` and written back unchanged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    #[serde(default)]
    pub total_tasks: u64,
    #[serde(default = "default_chunks")]
    pub chunks_size: u64,
    pub fps: f64,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: BTreeMap<String, Feature>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_chunks() -> u64 {
    1000
}

/// The layout generation of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    V21,
    V30,
}

impl Info {
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| DataError::format(&path, e.to_string()))
    }

    pub fn version(&self, root: &Path) -> Result<Version> {
        match self.codebase_version.as_str() {
            "v2.0" | "v2.1" => Ok(Version::V21),
            "v3.0" => Ok(Version::V30),
            other => Err(DataError::format(
                root.join("meta/info.json"),
                format!("codebase_version `{other}` is not supported (v2.1 or v3.0)"),
            )),
        }
    }

    /// The feature `key`, or an error naming info.json and the features it declares.
    pub fn feature(&self, root: &Path, key: &str) -> Result<&Feature> {
        self.features.get(key).ok_or_else(|| {
            DataError::format(
                root.join("meta/info.json"),
                format!(
                    "no feature `{key}` (features: {})",
                    self.features.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    }

    /// Width of a vector feature (product of its shape).
    pub fn width(&self, root: &Path, key: &str) -> Result<usize> {
        Ok(self
            .feature(root, key)?
            .shape
            .iter()
            .product::<i64>()
            .max(0) as usize)
    }
}

/// One episode's metadata; the v3.0 file locations are filled for v3.0 datasets.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub index: i64,
    pub tasks: Vec<String>,
    pub length: i64,
    /// v3.0: data file (chunk, file) and the episode's global row range `[from, to)`.
    pub data_file: Option<(i64, i64)>,
    pub rows: Option<(i64, i64)>,
    /// v3.0: per video key, (chunk, file, from_timestamp, to_timestamp).
    pub videos: BTreeMap<String, (i64, i64, f64, f64)>,
}

/// Tasks by index.
pub fn read_tasks(root: &Path, version: Version) -> Result<BTreeMap<i64, String>> {
    match version {
        Version::V21 => {
            let path = root.join("meta/tasks.jsonl");
            #[derive(Deserialize)]
            struct Row {
                task_index: i64,
                task: String,
            }
            Ok(read_jsonl::<Row>(&path)?
                .into_iter()
                .map(|r| (r.task_index, r.task))
                .collect())
        }
        Version::V30 => {
            let path = root.join("meta/tasks.parquet");
            let table = Table::read(&path)?;
            let index = table.i64("task_index")?;
            // pandas stores the index (the task text) as `task` or `__index_level_0__`
            let text = ["task", "__index_level_0__"]
                .iter()
                .find_map(|k| table.strings(k).ok())
                .ok_or_else(|| {
                    DataError::format(&path, "no task text column (`task` or `__index_level_0__`)")
                })?;
            Ok(index
                .iter()
                .zip(text)
                .map(|(&i, t)| (i, t.clone().unwrap_or_default()))
                .collect())
        }
    }
}

pub fn read_episodes(root: &Path, info: &Info, version: Version) -> Result<Vec<Episode>> {
    let mut episodes = match version {
        Version::V21 => {
            #[derive(Deserialize)]
            struct Row {
                episode_index: i64,
                #[serde(default)]
                tasks: Vec<String>,
                length: i64,
            }
            read_jsonl::<Row>(&root.join("meta/episodes.jsonl"))?
                .into_iter()
                .map(|r| Episode {
                    index: r.episode_index,
                    tasks: r.tasks,
                    length: r.length,
                    data_file: None,
                    rows: None,
                    videos: BTreeMap::new(),
                })
                .collect()
        }
        Version::V30 => read_v3_episodes(root, info)?,
    };
    episodes.sort_by_key(|e| e.index);
    Ok(episodes)
}

fn read_v3_episodes(root: &Path, info: &Info) -> Result<Vec<Episode>> {
    let dir = root.join("meta/episodes");
    let mut files = Vec::new();
    collect_parquet(&dir, &mut files)?;
    files.sort();
    if files.is_empty() {
        return Err(DataError::format(&dir, "no episode metadata parquet files"));
    }
    let video_keys: Vec<&String> = info
        .features
        .iter()
        .filter(|(_, f)| f.dtype == "video")
        .map(|(k, _)| k)
        .collect();
    let mut out = Vec::new();
    for path in files {
        let t = Table::read(&path)?;
        let index = t.i64("episode_index")?;
        let length = t.i64("length")?;
        let tasks: Vec<Vec<String>> = match t.column("tasks")? {
            Column::StrLists(v) => v.clone(),
            Column::Str(v) => v.iter().map(|s| s.iter().cloned().collect()).collect(),
            _ => vec![vec![]; index.len()],
        };
        let chunk = t.i64("data/chunk_index")?;
        let file = t.i64("data/file_index")?;
        let from = t.i64("dataset_from_index")?;
        let to = t.i64("dataset_to_index")?;
        for i in 0..index.len() {
            let mut videos = BTreeMap::new();
            for key in &video_keys {
                let c = t.i64(&format!("videos/{key}/chunk_index"))?[i];
                let f = t.i64(&format!("videos/{key}/file_index"))?[i];
                let (_, ft) = t.f32(&format!("videos/{key}/from_timestamp"))?;
                let (_, tt) = t.f32(&format!("videos/{key}/to_timestamp"))?;
                videos.insert((*key).clone(), (c, f, f64::from(ft[i]), f64::from(tt[i])));
            }
            out.push(Episode {
                index: index[i],
                tasks: tasks.get(i).cloned().unwrap_or_default(),
                length: length[i],
                data_file: Some((chunk[i], file[i])),
                rows: Some((from[i], to[i])),
                videos,
            });
        }
    }
    Ok(out)
}

fn collect_parquet(dir: &Path, out: &mut Vec<std::path::PathBuf>) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    for entry in entries {
        let path = entry.map_err(|e| DataError::io(dir, e))?.path();
        if path.is_dir() {
            collect_parquet(&path, out)?;
        } else if path.extension().is_some_and(|x| x == "parquet") {
            out.push(path);
        }
    }
    Ok(())
}

pub fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| DataError::format(path, format!("line {}: {e}", i + 1)))
        })
        .collect()
}

/// Expands a Python format template such as `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.
pub fn format_path(
    template: &str,
    values: &[(&str, &str)],
    numbers: &[(&str, i64)],
) -> Result<String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').map(|c| open + c).ok_or_else(|| {
            DataError::input(format!("unclosed `{{` in path template `{template}`"))
        })?;
        let spec = &rest[open + 1..close];
        let (name, format) = spec.split_once(':').unwrap_or((spec, ""));
        if let Some((_, v)) = values.iter().find(|(k, _)| *k == name) {
            out.push_str(v);
        } else if let Some((_, n)) = numbers.iter().find(|(k, _)| *k == name) {
            let width: usize = format
                .trim_start_matches('0')
                .trim_end_matches('d')
                .parse()
                .unwrap_or(0);
            out.push_str(&format!("{n:0width$}"));
        } else {
            return Err(DataError::input(format!(
                "path template `{template}` names unknown field `{name}`"
            )));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::format_path;

    #[test]
    fn python_templates_expand() {
        let p = format_path(
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            &[("video_key", "observation.images.wrist")],
            &[("episode_chunk", 1), ("episode_index", 42)],
        )
        .unwrap();
        assert_eq!(
            p,
            "videos/chunk-001/observation.images.wrist/episode_000042.mp4"
        );
        assert!(format_path("data/{nope}.parquet", &[], &[]).is_err());
        assert!(format_path("data/{oops", &[], &[]).is_err());
    }
}
