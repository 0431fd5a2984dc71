//! The batcher: one inference thread that gathers requests from every connection into
//! batches (up to `max_batch`, waiting up to `max_wait` for more only while other connections
//! are open), runs the backend once per batch with each request's connection state, checks
//! what it returned, and answers each request through its own channel. Requests are taken in
//! the order they arrive, so one connection's reach the backend in the order it sent them. A
//! backend error or panic answers the whole batch with the error; requests whose client went
//! away are dropped unanswered.

use crate::backend::{ActionChunk, PolicyBackend, SessionState};
use crate::schema::Observation;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// The action chunk and the batch's inference time in ms, or why there is none.
pub type JobResult = Result<(ActionChunk, f64), String>;

/// One observation to infer, the state of the connection it came from, and where its result
/// goes.
pub struct Job {
    pub obs: Observation,
    pub session: SessionState,
    pub reply: oneshot::Sender<JobResult>,
}

/// Starts the inference thread over `backend`; it runs until every sender of the returned
/// channel is dropped. `sessions` counts the open connections.
pub fn spawn(
    backend: Arc<dyn PolicyBackend>,
    max_batch: usize,
    max_wait: Duration,
    sessions: Arc<AtomicUsize>,
) -> std::io::Result<mpsc::Sender<Job>> {
    let (tx, rx) = mpsc::channel::<Job>();
    std::thread::Builder::new()
        .name("serve-infer".into())
        .spawn(move || worker(rx, backend, max_batch, max_wait, sessions))?;
    Ok(tx)
}

fn worker(
    rx: mpsc::Receiver<Job>,
    backend: Arc<dyn PolicyBackend>,
    max_batch: usize,
    max_wait: Duration,
    sessions: Arc<AtomicUsize>,
) {
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        while jobs.len() < max_batch {
            match rx.try_recv() {
                Ok(j) => jobs.push(j),
                Err(_) => break,
            }
        }
        // Only wait when other connections could still contribute a request.
        let deadline = Instant::now() + max_wait;
        while jobs.len() < max_batch.min(sessions.load(Ordering::SeqCst)) {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            match rx.recv_timeout(deadline - now) {
                Ok(j) => jobs.push(j),
                Err(_) => break,
            }
        }
        // Requests whose client went away are dropped unanswered.
        jobs.retain(|j| !j.reply.is_closed());
        if jobs.is_empty() {
            continue;
        }
        let mut obs = Vec::with_capacity(jobs.len());
        let mut sessions = Vec::with_capacity(jobs.len());
        let mut replies = Vec::with_capacity(jobs.len());
        for j in jobs {
            obs.push(j.obs);
            sessions.push(j.session);
            replies.push(j.reply);
        }
        let t0 = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| backend.infer(&obs, &sessions)));
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let result = match result {
            Ok(Ok(chunks)) if chunks.len() == obs.len() => {
                match chunks
                    .iter()
                    .find(|c| c.horizon.checked_mul(c.dim) != Some(c.actions.len()))
                {
                    Some(c) => Err(format!(
                        "backend returned a chunk with {} values for horizon {} × dim {}",
                        c.actions.len(),
                        c.horizon,
                        c.dim
                    )),
                    None => Ok(chunks),
                }
            }
            Ok(Ok(chunks)) => Err(format!(
                "backend returned {} chunks for a batch of {}",
                chunks.len(),
                obs.len()
            )),
            Ok(Err(e)) => Err(format!("policy inference failed: {e}")),
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                Err(format!("policy inference panicked: {msg}"))
            }
        };
        tracing::debug!(batch = obs.len(), ms, "inference");
        match result {
            Ok(chunks) => {
                for (r, c) in replies.into_iter().zip(chunks) {
                    let _ = r.send(Ok((c, ms)));
                }
            }
            Err(e) => {
                tracing::warn!("{e}");
                for r in replies {
                    let _ = r.send(Err(e.clone()));
                }
            }
        }
    }
}
