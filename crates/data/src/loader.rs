//! The training loader: an epoch order shuffled deterministically by seed, cut into batches,
//! decoded by worker threads ahead of the trainer through a bounded queue, handed out in order.

use crate::dataset::LeRobotDataset;
use crate::sample::{Sample, SampleReader};
use crate::{DataError, Result};
use numeric::splitmix::SplitMix64;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoaderConfig {
    pub batch_size: usize,
    pub shuffle: bool,
    pub seed: u64,
    /// Decoding threads (0 = decode on the caller's thread).
    pub workers: usize,
    /// Batches decoded ahead of the consumer, at most.
    pub prefetch: usize,
    pub drop_last: bool,
    /// The frames of one epoch, a frame listed k times to be drawn k times per epoch (weighted
    /// sampling that keeps every epoch the same length); `None` = every frame once.
    #[serde(skip)]
    pub pool: Option<std::sync::Arc<Vec<usize>>>,
    /// `(rank, world)`: read only this rank's contiguous share of every batch (the batch split
    /// into `world` equal parts), as one rank of a multi-process job does; `None` = all of it.
    #[serde(skip)]
    pub shard: Option<(usize, usize)>,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            batch_size: 8,
            shuffle: true,
            seed: 0,
            workers: 2,
            prefetch: 4,
            drop_last: true,
            pool: None,
            shard: None,
        }
    }
}

/// The frame order of `epoch`: a Fisher–Yates shuffle driven by [`SplitMix64`] seeded with
/// `seed` and the epoch, so every run and every worker count sees the same order.
pub fn epoch_order(len: usize, seed: u64, epoch: u64, shuffle: bool) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    if shuffle {
        let mut rng = SplitMix64::new(seed ^ epoch.wrapping_mul(SplitMix64::GAMMA));
        for i in (1..len).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
    }
    order
}

/// The epoch pool that draws every frame of the tasks `repeats` names that many times per
/// epoch (0 leaves a task out) and every other frame once; `None` when `repeats` is empty. Each
/// name must be one of the dataset's tasks, written exactly as in `meta/tasks`.
pub fn task_pool(
    ds: &LeRobotDataset,
    repeats: &BTreeMap<String, usize>,
) -> Result<Option<Vec<usize>>> {
    if repeats.is_empty() {
        return Ok(None);
    }
    let in_dataset = |message: String| DataError::Dataset {
        dataset: ds.root.clone(),
        message,
    };
    let mut per_task: BTreeMap<i64, usize> = BTreeMap::new();
    for (name, &k) in repeats {
        let Some((&index, _)) = ds.tasks.iter().find(|(_, t)| *t == name) else {
            let known: Vec<&str> = ds.tasks.values().map(String::as_str).collect();
            return Err(in_dataset(format!(
                "no task `{name}` to repeat; its tasks: {}",
                known.join(" | ")
            )));
        };
        per_task.insert(index, k);
    }
    let mut pool = Vec::new();
    for i in 0..ds.len() {
        let k = per_task.get(&ds.frame(i)?.task_index).copied().unwrap_or(1);
        pool.extend(std::iter::repeat_n(i, k));
    }
    if pool.is_empty() {
        return Err(in_dataset(format!(
            "the task repeat counts leave none of its {} frames",
            ds.len()
        )));
    }
    Ok(Some(pool))
}

/// Batches of frame indices for one epoch of a dataset of `len` frames (or of `cfg.pool`).
pub fn epoch_batches(len: usize, cfg: &LoaderConfig, epoch: u64) -> Vec<Vec<usize>> {
    let order = match &cfg.pool {
        None => epoch_order(len, cfg.seed, epoch, cfg.shuffle),
        Some(pool) => epoch_order(pool.len(), cfg.seed, epoch, cfg.shuffle)
            .into_iter()
            .map(|i| pool[i])
            .collect(),
    };
    let size = cfg.batch_size.max(1);
    order
        .chunks(size)
        .filter(|c| !cfg.drop_last || c.len() == size)
        .map(<[usize]>::to_vec)
        .collect()
}

/// Runs `consume` on every batch of one epoch, in order, while `cfg.workers` threads decode the
/// following batches (at most `prefetch` ahead). Stops at the first error.
pub fn for_each_batch(
    reader: &SampleReader,
    cfg: &LoaderConfig,
    epoch: u64,
    mut consume: impl FnMut(usize, Vec<Sample>) -> Result<()>,
) -> Result<()> {
    run_epoch(reader, cfg, epoch, 0, |i, b| {
        consume(i, b).map(|_| Flow::Continue)
    })
}

/// Whether the consumer wants more batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// Rank `rank`'s contiguous share of `batch` split into `world` parts of `ceil(len / world)`
/// (the last ones shorter, or empty, when `world` does not divide it).
pub fn shard_of(batch: &[usize], rank: usize, world: usize) -> &[usize] {
    let per = batch.len().div_ceil(world.max(1));
    let start = (rank * per).min(batch.len());
    &batch[start..(start + per).min(batch.len())]
}

/// As [`for_each_batch`], starting at batch `start` of the epoch (resuming mid-epoch) and
/// stopping early when `consume` says so. Batch indices passed to `consume` count from the
/// start of the epoch.
pub fn run_epoch(
    reader: &SampleReader,
    cfg: &LoaderConfig,
    epoch: u64,
    start: usize,
    mut consume: impl FnMut(usize, Vec<Sample>) -> Result<Flow>,
) -> Result<()> {
    let all = epoch_batches(reader.dataset.len(), cfg, epoch);
    let batches: Vec<Vec<usize>> = all
        .into_iter()
        .skip(start)
        .map(|b| match cfg.shard {
            Some((rank, world)) => shard_of(&b, rank, world).to_vec(),
            None => b,
        })
        .collect();
    let mut consume = move |i: usize, b: Vec<Sample>| consume(start + i, b);
    if cfg.workers == 0 {
        for (i, b) in batches.iter().enumerate() {
            if consume(i, reader.samples(b)?)? == Flow::Stop {
                break;
            }
        }
        return Ok(());
    }
    let next_job = AtomicUsize::new(0);
    // a worker may only take batch i once the consumer is within `prefetch` of it
    let consumed = AtomicUsize::new(0);
    let prefetch = cfg.prefetch.max(1);
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = mpsc::sync_channel::<(usize, Result<Vec<Sample>>)>(prefetch);
        for _ in 0..cfg.workers {
            let tx = tx.clone();
            let (batches, next_job, consumed) = (&batches, &next_job, &consumed);
            scope.spawn(move || loop {
                let i = next_job.fetch_add(1, Ordering::SeqCst);
                if i >= batches.len() {
                    break;
                }
                while i >= consumed.load(Ordering::SeqCst) + prefetch {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                let result = reader.samples(&batches[i]);
                if tx.send((i, result)).is_err() {
                    break; // the consumer stopped
                }
            });
        }
        drop(tx);
        // on every way out (an error included), release workers waiting for the window
        struct Release<'a>(&'a AtomicUsize);
        impl Drop for Release<'_> {
            fn drop(&mut self) {
                self.0.store(usize::MAX / 2, Ordering::SeqCst);
            }
        }
        let _release = Release(&consumed);
        let mut waiting: BTreeMap<usize, Vec<Sample>> = BTreeMap::new();
        let mut want = 0;
        while want < batches.len() {
            if let Some(batch) = waiting.remove(&want) {
                if consume(want, batch)? == Flow::Stop {
                    break;
                }
                want += 1;
                consumed.store(want, Ordering::SeqCst);
                continue;
            }
            match rx.recv() {
                Ok((i, result)) => {
                    waiting.insert(i, result?);
                }
                Err(_) => break,
            }
        }
        Ok(())
    })
}
