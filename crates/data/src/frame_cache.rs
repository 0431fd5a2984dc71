//! Decoded camera frames kept between batches, bounded in bytes: once a dataset's frames fit,
//! later epochs read them from memory instead of decoding video or PNG again. Least recently
//! used frames leave first. Shared by the loader's worker threads.

use image::RgbImage;
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Which frame: the camera feature and the dataset's global frame index.
type Key = (Arc<str>, usize);

pub struct FrameCache {
    capacity_bytes: usize,
    inner: Mutex<Inner>,
    hits: AtomicU64,
    misses: AtomicU64,
}

#[derive(Default)]
struct Inner {
    frames: HashMap<Key, (u64, Arc<RgbImage>)>,
    /// last use -> key, oldest first
    by_use: BTreeMap<u64, Key>,
    clock: u64,
    bytes: usize,
    cameras: Vec<Arc<str>>,
}

/// Hit and miss counts since the cache was made, and what it holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheStats {
    pub hits: u64,
    pub misses: u64,
    pub frames: usize,
    pub bytes: usize,
}

fn frame_bytes(img: &RgbImage) -> usize {
    img.as_raw().len()
}

impl FrameCache {
    pub fn new(capacity_bytes: usize) -> Self {
        Self {
            capacity_bytes,
            inner: Mutex::new(Inner::default()),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // a panic elsewhere while holding the lock leaves a consistent map (every update is
        // completed before the guard drops), so keep using it
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A copy of the frame when cached (it then counts as just used).
    pub fn get(&self, camera: &str, index: usize) -> Option<RgbImage> {
        let found = {
            let mut inner = self.lock();
            let key = (inner.camera(camera), index);
            inner.clock += 1;
            let now = inner.clock;
            match inner.frames.get_mut(&key) {
                Some((used, img)) => {
                    let old = std::mem::replace(used, now);
                    let img = img.clone();
                    inner.by_use.remove(&old);
                    inner.by_use.insert(now, key);
                    Some(img)
                }
                None => None,
            }
        };
        // the copy is made outside the lock
        match found {
            Some(img) => {
                self.hits.fetch_add(1, Ordering::Relaxed);
                Some((*img).clone())
            }
            None => {
                self.misses.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// Keeps a copy of the frame, dropping the least recently used ones to stay within the
    /// capacity; a frame larger than the whole capacity is not kept.
    pub fn insert(&self, camera: &str, index: usize, img: &RgbImage) {
        let size = frame_bytes(img);
        if size > self.capacity_bytes {
            return;
        }
        let mut inner = self.lock();
        let key = (inner.camera(camera), index);
        inner.clock += 1;
        let now = inner.clock;
        if let Some((used, old)) = inner.frames.remove(&key) {
            inner.by_use.remove(&used);
            inner.bytes -= frame_bytes(&old);
        }
        while inner.bytes + size > self.capacity_bytes {
            let Some((_, oldest)) = inner.by_use.pop_first() else {
                break;
            };
            if let Some((_, img)) = inner.frames.remove(&oldest) {
                inner.bytes -= frame_bytes(&img);
            }
        }
        inner.bytes += size;
        inner.by_use.insert(now, key.clone());
        inner.frames.insert(key, (now, Arc::new(img.clone())));
    }

    pub fn stats(&self) -> CacheStats {
        let inner = self.lock();
        CacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
            frames: inner.frames.len(),
            bytes: inner.bytes,
        }
    }
}

impl Inner {
    /// The shared name of a camera (a dataset has a handful; keys then cost no allocation).
    fn camera(&mut self, camera: &str) -> Arc<str> {
        if let Some(c) = self.cameras.iter().find(|c| &***c == camera) {
            return c.clone();
        }
        let c: Arc<str> = Arc::from(camera);
        self.cameras.push(c.clone());
        c
    }
}
