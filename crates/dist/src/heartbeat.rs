//! Each rank's heartbeat in the store: a counter under `<prefix>heartbeat/<rank>` bumped every
//! [`PERIOD`] by a thread with its own store connection. A failed collective does not say which
//! peer is gone (Gloo reports a closed socket, a timeout names no rank); comparing the counters
//! over two periods does.

use crate::error::Result;
use crate::group::Store;
use crate::launch::Launch;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::Duration;

pub const PERIOD: Duration = Duration::from_millis(500);

pub struct Heartbeat {
    store: Arc<Store>,
    prefix: String,
    rank: usize,
    world: usize,
    address: String,
    store_on_rank0: bool,
    stop: Arc<AtomicBool>,
    thread: Option<thread::JoinHandle<()>>,
}

impl Heartbeat {
    pub fn start(l: &Launch, prefix: &str, timeout: Duration) -> Result<Self> {
        let store = Arc::new(Store::connect(
            &l.master_addr,
            l.master_port,
            false,
            l.world,
            timeout,
        )?);
        let stop = Arc::new(AtomicBool::new(false));
        let key = format!("{prefix}heartbeat/{}", l.rank);
        store.set(&key, &0u64.to_le_bytes())?;
        let thread = {
            let (store, stop) = (store.clone(), stop.clone());
            thread::Builder::new()
                .name("dualcot-heartbeat".into())
                .spawn(move || {
                    let mut beat = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        thread::sleep(PERIOD);
                        beat += 1;
                        // a store that is gone is reported by `diagnose`, not here
                        if store.set(&key, &beat.to_le_bytes()).is_err() {
                            break;
                        }
                    }
                })
                .map_err(|e| {
                    crate::error::DistError::Launch(format!("starting the heartbeat: {e}"))
                })?
        };
        Ok(Self {
            store,
            prefix: prefix.to_string(),
            rank: l.rank,
            world: l.world,
            address: format!("{}:{}", l.master_addr, l.master_port),
            store_on_rank0: !l.agent_store,
            stop,
            thread: Some(thread),
        })
    }

    fn beats(&self) -> Result<Vec<Option<Vec<u8>>>> {
        (0..self.world)
            .map(|r| self.store.get(&format!("{}heartbeat/{r}", self.prefix)))
            .collect()
    }

    /// Which other ranks' heartbeats stopped over two periods, in words.
    pub fn diagnose(&self) -> String {
        let first = self.beats();
        thread::sleep(PERIOD * 3);
        let (first, second) = match (first, self.beats()) {
            (Ok(a), Ok(b)) => (a, b),
            (Err(e), _) | (_, Err(e)) => {
                let host = if self.store_on_rank0 {
                    "rank 0 hosts it and has probably exited"
                } else {
                    "torchrun's agent hosts it"
                };
                return format!("the store at {} is unreachable ({host}): {e}", self.address);
            }
        };
        let silent: Vec<String> = (0..self.world)
            .filter(|&r| r != self.rank)
            .filter(|&r| first[r].is_none() || first[r] == second[r])
            .map(|r| r.to_string())
            .collect();
        match silent.len() {
            0 => "every other rank's heartbeat is still running".into(),
            1 => format!("rank {} stopped responding (no heartbeat)", silent[0]),
            _ => format!(
                "ranks {} stopped responding (no heartbeat)",
                silent.join(", ")
            ),
        }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
