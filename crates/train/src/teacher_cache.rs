//! The teacher-feature cache: the frozen teacher's features `[P, d_t]` of every frame of a
//! dataset, computed once and memory-mapped for the epochs after.
//!
//! It knows nothing about any particular teacher: it stores what a `Fn(&Sample) -> Tensor` gives
//! for each frame, under the frame's [`Sample::teacher_key`], together with a [`CacheKey`] naming
//! the teacher (kind and config), the feature shape and a fingerprint of the dataset's files. A
//! cache whose key differs, or whose file is truncated or damaged, is rebuilt rather than used.
//!
//! File layout (little-endian): a 64-byte preamble (`MAGIC`, format version, header offset,
//! header length), the rows `f32 [frames, P, d_t]` in dataset order from byte 64, then the JSON
//! header (key, frame count, the frames' keys in row order). It is written to
//! `<file>.tmp.<pid>` and renamed when complete, so a crash mid-write never leaves a file that
//! looks finished.

use crate::{Result, TrainError};
use data::dataset::LeRobotDataset;
use data::loader::{for_each_batch, LoaderConfig};
use data::sample::{Sample, SampleReader};
use memmap2::Mmap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

const MAGIC: &[u8; 16] = b"DUALCOT-TEACHER\0";
const VERSION: u64 = 1;
const PREAMBLE: usize = 64;

/// What the cached features are of; a cache is used only when its key equals the run's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheKey {
    /// The teacher's kind and configuration, as the run describes it.
    pub teacher: serde_json::Value,
    /// The teacher code's output version (e.g. `DepthPatchTeacher::OUTPUT_VERSION`): a cache
    /// made by code that computed other features is stale. Files written before the field
    /// existed read as 0.
    #[serde(default)]
    pub teacher_code: u64,
    /// P and d_t.
    pub patches: i64,
    pub dim: i64,
    /// [`dataset_fingerprint`] of the dataset the features were computed on.
    pub dataset: String,
}

#[derive(Serialize, Deserialize)]
struct Header {
    key: CacheKey,
    frames: usize,
    /// `Sample::teacher_key` of each row.
    keys: Vec<String>,
}

/// Why an existing file cannot serve as the cache.
enum Unusable {
    Missing,
    Stale(String),
    Corrupt(String),
}

/// How [`TeacherCache::open_or_build`] got its cache.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CacheStatus {
    pub path: PathBuf,
    pub frames: usize,
    /// `None`: an up-to-date cache was reused; otherwise why it was (re)built.
    pub built: Option<String>,
    /// Time spent opening or building it.
    pub seconds: f64,
}

pub struct TeacherCache {
    path: PathBuf,
    map: Mmap,
    rows: HashMap<String, usize>,
    patches: i64,
    dim: i64,
}

fn cache_error(path: &Path, message: impl std::fmt::Display) -> TrainError {
    TrainError::Input(format!("teacher cache {}: {message}", path.display()))
}

fn read_u64(bytes: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[at..at + 8]);
    u64::from_le_bytes(b)
}

impl TeacherCache {
    /// (P, d_t) of every cached frame.
    pub fn dims(&self) -> (i64, i64) {
        (self.patches, self.dim)
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The cached `[P, d_t]` f32 features of the frame with this teacher key.
    pub fn features(&self, key: &str) -> Result<Tensor> {
        let row = *self.rows.get(key).ok_or_else(|| {
            cache_error(
                &self.path,
                format!("no features for frame `{key}` (the cache is of another dataset?)"),
            )
        })?;
        self.row(row)
    }

    /// The `[P, d_t]` features of row `row` (rows are in dataset order, `0..len()`).
    pub fn row(&self, row: usize) -> Result<Tensor> {
        if row >= self.len() {
            return Err(cache_error(
                &self.path,
                format!("no row {row} of {}", self.len()),
            ));
        }
        let n = (self.patches * self.dim) as usize * 4;
        let at = PREAMBLE + row * n;
        Ok(Tensor::f_from_data_size(
            &self.map[at..at + n],
            &[self.patches, self.dim],
            Kind::Float,
        )?)
    }

    /// Opens the cache at `path` for `key`; an error says why it cannot be used (missing,
    /// truncated, of another teacher or dataset).
    pub fn open(path: &Path, key: &CacheKey) -> Result<Self> {
        Self::try_open(path, key)?.map_err(|why| match why {
            Unusable::Missing => cache_error(path, "does not exist"),
            Unusable::Stale(m) | Unusable::Corrupt(m) => cache_error(path, m),
        })
    }

    fn try_open(path: &Path, key: &CacheKey) -> Result<std::result::Result<Self, Unusable>> {
        let file = match std::fs::File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(Err(Unusable::Missing))
            }
            Err(e) => return Err(TrainError::io(path, e)),
        };
        // SAFETY: the file is only ever replaced by rename, never rewritten in place, so the
        // mapped bytes do not change under us (a user truncating it by hand is not guarded).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| TrainError::io(path, e))?;
        Ok(Self::parse(path, map, key))
    }

    fn parse(path: &Path, map: Mmap, key: &CacheKey) -> std::result::Result<Self, Unusable> {
        let len = map.len();
        if len < PREAMBLE {
            return Err(Unusable::Corrupt(format!(
                "truncated: {len} bytes, shorter than its {PREAMBLE}-byte preamble"
            )));
        }
        if &map[..16] != MAGIC {
            return Err(Unusable::Corrupt("not a teacher-feature cache".into()));
        }
        let version = read_u64(&map, 16);
        if version != VERSION {
            return Err(Unusable::Stale(format!(
                "format version {version}, this build writes {VERSION}"
            )));
        }
        let (offset, header_len) = (read_u64(&map, 24), read_u64(&map, 32));
        let end = offset.checked_add(header_len);
        if offset < PREAMBLE as u64 || end != Some(len as u64) {
            return Err(Unusable::Corrupt(format!(
                "truncated or damaged: its header should span bytes {offset}..{}, the file has \
                 {len}",
                end.map_or("?".into(), |e| e.to_string())
            )));
        }
        let header: Header = serde_json::from_slice(&map[offset as usize..])
            .map_err(|e| Unusable::Corrupt(format!("unreadable header: {e}")))?;
        if header.key.teacher != key.teacher {
            return Err(Unusable::Stale(format!(
                "made by teacher {}, this run's is {}",
                header.key.teacher, key.teacher
            )));
        }
        if header.key.teacher_code != key.teacher_code {
            return Err(Unusable::Stale(format!(
                "made by teacher code of output version {}, this build's is {}",
                header.key.teacher_code, key.teacher_code
            )));
        }
        if (header.key.patches, header.key.dim) != (key.patches, key.dim) {
            return Err(Unusable::Stale(format!(
                "features of shape [{}, {}], this run's teacher gives [{}, {}]",
                header.key.patches, header.key.dim, key.patches, key.dim
            )));
        }
        if header.key.dataset != key.dataset {
            return Err(Unusable::Stale(
                "made from another dataset (or the dataset's files changed)".into(),
            ));
        }
        let row_bytes = (key.patches * key.dim) as u64 * 4;
        let rows = header.frames as u64;
        if header.keys.len() != header.frames || PREAMBLE as u64 + rows * row_bytes != offset {
            return Err(Unusable::Corrupt(format!(
                "{} keys and {} frames of {row_bytes} bytes do not fill bytes {PREAMBLE}..{offset}",
                header.keys.len(),
                header.frames
            )));
        }
        let index: HashMap<String, usize> = header
            .keys
            .into_iter()
            .enumerate()
            .map(|(i, k)| (k, i))
            .collect();
        if index.len() != header.frames {
            return Err(Unusable::Corrupt("a frame key appears twice".into()));
        }
        Ok(Self {
            path: path.to_owned(),
            map,
            rows: index,
            patches: key.patches,
            dim: key.dim,
        })
    }

    /// Computes `features` of every frame `reader` yields (dataset order, `workers` decoding
    /// threads) and writes them as the cache at `path` for `key`.
    pub fn build(
        path: &Path,
        key: &CacheKey,
        reader: &SampleReader,
        workers: usize,
        features: &dyn Fn(&Sample) -> Result<Tensor>,
    ) -> Result<Self> {
        if cfg!(target_endian = "big") {
            return Err(cache_error(path, "needs a little-endian machine"));
        }
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        }
        // a name of this process's own, so two runs building one cache cannot mix their bytes
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(format!(".tmp.{}", std::process::id()));
        let tmp = PathBuf::from(tmp);
        let written = Self::write(&tmp, key, reader, workers, features);
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))?;
        Self::open(path, key)
    }

    fn write(
        tmp: &Path,
        key: &CacheKey,
        reader: &SampleReader,
        workers: usize,
        features: &dyn Fn(&Sample) -> Result<Tensor>,
    ) -> Result<()> {
        let io = |e| TrainError::io(tmp, e);
        let mut out = std::io::BufWriter::new(std::fs::File::create(tmp).map_err(io)?);
        out.write_all(&[0u8; PREAMBLE]).map_err(io)?;
        let mut keys = Vec::with_capacity(reader.dataset.len());
        let loader = LoaderConfig {
            batch_size: 32,
            shuffle: false,
            workers,
            drop_last: false,
            ..Default::default()
        };
        let mut failure = None;
        for_each_batch(reader, &loader, 0, |_, samples| {
            for s in &samples {
                let row = features(s).and_then(|f| {
                    if f.size() != [key.patches, key.dim] {
                        return Err(cache_error(
                            tmp,
                            format!(
                                "the teacher gave frame `{}` features of shape {:?}, expected \
                                 [{}, {}]",
                                s.teacher_key,
                                f.size(),
                                key.patches,
                                key.dim
                            ),
                        ));
                    }
                    let flat = f
                        .f_to_device(Device::Cpu)?
                        .f_to_kind(Kind::Float)?
                        .f_contiguous()?
                        .f_flatten(0, -1)?;
                    Ok(Vec::<f32>::try_from(flat)?)
                });
                let bytes: Vec<u8> = match row {
                    Ok(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    Err(e) => {
                        failure = Some(e);
                        return Err(data::DataError::input("teacher features failed"));
                    }
                };
                out.write_all(&bytes)
                    .map_err(|e| data::DataError::input(format!("{}: {e}", tmp.display())))?;
                keys.push(s.teacher_key.clone());
            }
            Ok(())
        })
        .map_err(|e| failure.take().unwrap_or_else(|| cache_error(tmp, e)))?;
        let header = serde_json::to_vec(&Header {
            key: key.clone(),
            frames: keys.len(),
            keys,
        })
        .map_err(|e| cache_error(tmp, e))?;
        let offset = out.stream_position().map_err(io)?;
        out.write_all(&header).map_err(io)?;
        let mut preamble = [0u8; PREAMBLE];
        preamble[..16].copy_from_slice(MAGIC);
        preamble[16..24].copy_from_slice(&VERSION.to_le_bytes());
        preamble[24..32].copy_from_slice(&offset.to_le_bytes());
        preamble[32..40].copy_from_slice(&(header.len() as u64).to_le_bytes());
        out.seek(SeekFrom::Start(0)).map_err(io)?;
        out.write_all(&preamble).map_err(io)?;
        let file = out.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)
    }

    /// The cache at `path`, which another process (rank 0) has just built for `key`: one that
    /// is missing, stale or truncated here is an error.
    pub fn open_built_elsewhere(path: &Path, key: &CacheKey) -> Result<(Self, CacheStatus)> {
        Self::open_current(path, key, Instant::now())?.map_err(|why| {
            TrainError::Input(format!(
                "the teacher cache rank 0 prepared at {} cannot be used here ({why}); every rank \
                 must see the same output.dir (or data.teacher_cache_dir)",
                path.display()
            ))
        })
    }

    /// The cache at `path` when it is up to date for `key` (with its status, timed from
    /// `start`), or why it is not: missing, stale or corrupt.
    fn open_current(
        path: &Path,
        key: &CacheKey,
        start: Instant,
    ) -> Result<std::result::Result<(Self, CacheStatus), String>> {
        Ok(match Self::try_open(path, key)? {
            Ok(cache) => {
                let status = CacheStatus {
                    path: path.to_owned(),
                    frames: cache.len(),
                    built: None,
                    seconds: start.elapsed().as_secs_f64(),
                };
                Ok((cache, status))
            }
            Err(Unusable::Missing) => Err("no cache yet".to_owned()),
            Err(Unusable::Stale(m)) => Err(format!("stale: {m}")),
            Err(Unusable::Corrupt(m)) => Err(m),
        })
    }

    /// The cache at `path` when it is up to date for `key`; otherwise (missing, stale,
    /// truncated) it is built anew from `reader` and `features`.
    pub fn open_or_build(
        path: &Path,
        key: &CacheKey,
        reader: &SampleReader,
        workers: usize,
        features: &dyn Fn(&Sample) -> Result<Tensor>,
    ) -> Result<(Self, CacheStatus)> {
        let start = Instant::now();
        let built = match Self::open_current(path, key, start)? {
            Ok(opened) => return Ok(opened),
            Err(why) => why,
        };
        let cache = Self::build(path, key, reader, workers, features)?;
        let status = CacheStatus {
            path: path.to_owned(),
            frames: cache.len(),
            built: Some(built),
            seconds: start.elapsed().as_secs_f64(),
        };
        Ok((cache, status))
    }
}

/// FNV-1a, 64 bits: a stable hash for fingerprints and file names (not for security).
fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}
const FNV_START: u64 = 0xcbf2_9ce4_8422_2325;

/// A fingerprint of a dataset's contents as files: the relative path, size and modification
/// time of everything under `meta/`, `data/` and `videos/`, and the frame count. Re-recording
/// or editing a dataset changes it; copying with preserved times does not.
pub fn dataset_fingerprint(ds: &LeRobotDataset) -> Result<String> {
    let mut files = Vec::new();
    for sub in ["meta", "data", "videos", "images"] {
        collect_files(&ds.root, &ds.root.join(sub), &mut files)?;
    }
    files.sort();
    let mut h = fnv1a(&(ds.len() as u64).to_le_bytes(), FNV_START);
    for (rel, size, mtime) in &files {
        h = fnv1a(rel.as_bytes(), h);
        h = fnv1a(&size.to_le_bytes(), h);
        h = fnv1a(&mtime.to_le_bytes(), h);
    }
    Ok(format!(
        "{:016x}-{}frames-{}files",
        h,
        ds.len(),
        files.len()
    ))
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<(String, u64, u128)>) -> Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(TrainError::io(dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| TrainError::io(dir, e))?;
        let path = entry.path();
        let meta = entry.metadata().map_err(|e| TrainError::io(&path, e))?;
        if meta.is_dir() {
            collect_files(root, &path, out)?;
        } else {
            let rel = path.strip_prefix(root).unwrap_or(&path);
            let mtime = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            out.push((rel.to_string_lossy().into_owned(), meta.len(), mtime));
        }
    }
    Ok(())
}

/// The cache file of a teacher under `dir`: one file per teacher description, so runs with
/// different teachers can share a directory.
pub fn cache_path(dir: &Path, teacher: &serde_json::Value) -> PathBuf {
    let h = fnv1a(teacher.to_string().as_bytes(), FNV_START);
    dir.join(format!("teacher-{h:016x}.bin"))
}
