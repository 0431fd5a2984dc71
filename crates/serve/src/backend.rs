//! The policy interface the server calls, what a backend keeps per client connection, plus
//! small test backends.

use std::any::Any;
use std::fmt;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::schema::Observation;

/// One predicted action chunk: `horizon × dim` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub dim: usize,
}

impl ActionChunk {
    /// Checks `actions.len() == horizon * dim`.
    pub fn new(actions: Vec<f32>, horizon: usize, dim: usize) -> Result<ActionChunk, String> {
        if horizon.checked_mul(dim) != Some(actions.len()) {
            return Err(format!(
                "action chunk has {} values, expected horizon {horizon} × dim {dim}",
                actions.len()
            ));
        }
        Ok(ActionChunk {
            actions,
            horizon,
            dim,
        })
    }
}

/// What a backend keeps for one client connection — the generator its sampling noise comes
/// from, say — so that what a client gets depends on its own requests only, not on other
/// clients'. Made by [`PolicyBackend::open_session`] when the client connects, handed to
/// [`PolicyBackend::infer`] with each of that connection's observations, dropped when it
/// leaves. Clones share the one state.
#[derive(Clone, Default)]
pub struct SessionState(Option<Arc<Mutex<Box<dyn Any + Send>>>>);

impl SessionState {
    pub fn new<T: Any + Send>(state: T) -> Self {
        SessionState(Some(Arc::new(Mutex::new(Box::new(state)))))
    }

    /// Runs `f` on the state; an error when the session holds none, or no `T`.
    pub fn with<T: Any, R>(&self, f: impl FnOnce(&mut T) -> R) -> Result<R, String> {
        let cell = self
            .0
            .as_ref()
            .ok_or_else(|| "this connection has no backend state".to_owned())?;
        // a panic while it was held fails that batch only; the state itself stays usable
        let mut guard = cell.lock().unwrap_or_else(|e| e.into_inner());
        let state = guard
            .downcast_mut::<T>()
            .ok_or_else(|| "this connection's backend state has another type".to_owned())?;
        Ok(f(state))
    }
}

impl fmt::Debug for SessionState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.0.is_some() {
            "SessionState(..)"
        } else {
            "SessionState(none)"
        })
    }
}

/// A policy the server can run. `infer` is called on one dedicated worker thread (never on the
/// async runtime), with `1..=max_batch()` observations, possibly from several connections, and
/// the session state of each observation's connection (`sessions[i]` for `batch[i]`; one
/// connection's observations come in the order it sent them); it must return one chunk per
/// observation, in order. A returned `Err` (or a panic) fails that batch's requests only.
pub trait PolicyBackend: Send + Sync + 'static {
    /// Sent to each client on connect (openpi sends the policy's metadata dict).
    fn metadata(&self) -> serde_json::Value;
    /// The largest batch `infer` accepts (≥ 1).
    fn max_batch(&self) -> usize;
    /// The state of a new connection (called on the async runtime when a client connects:
    /// keep it cheap). The default keeps nothing.
    fn open_session(&self) -> SessionState {
        SessionState::default()
    }
    fn infer(
        &self,
        batch: &[Observation],
        sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String>;
}

/// Deterministic test backend: action `[t][d] = state[d % state_len] + t` (0 without state),
/// plus `0.001 * prompt.len()` on every entry. Records the batch sizes it saw.
#[derive(Debug)]
pub struct EchoBackend {
    pub horizon: usize,
    pub dim: usize,
    pub max_batch: usize,
    batches: Mutex<Vec<usize>>,
}

impl EchoBackend {
    pub fn new(horizon: usize, dim: usize, max_batch: usize) -> Self {
        EchoBackend {
            horizon,
            dim,
            max_batch,
            batches: Mutex::new(Vec::new()),
        }
    }

    /// The expected chunk for `obs` (what `infer` returns).
    pub fn expected(&self, obs: &Observation) -> ActionChunk {
        let bias = 0.001 * obs.prompt.len() as f32;
        let mut a = Vec::with_capacity(self.horizon * self.dim);
        for t in 0..self.horizon {
            for d in 0..self.dim {
                let s = match &obs.state {
                    Some(s) if !s.is_empty() => s[d % s.len()],
                    _ => 0.0,
                };
                a.push(s + t as f32 + bias);
            }
        }
        ActionChunk {
            actions: a,
            horizon: self.horizon,
            dim: self.dim,
        }
    }

    /// Sizes of all batches `infer` was called with, in order.
    pub fn batch_sizes(&self) -> Vec<usize> {
        self.batches.lock().map(|b| b.clone()).unwrap_or_default()
    }
}

impl PolicyBackend for EchoBackend {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({
            "backend": "echo",
            "action_chunk_size": self.horizon,
            "action_dim": self.dim,
            "training_obs_image_size": [224, 224],
            "action_keys": ["actions"],
            "state_keys": ["observation/state"],
        })
    }

    fn max_batch(&self) -> usize {
        self.max_batch
    }

    fn infer(
        &self,
        batch: &[Observation],
        _sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        if let Ok(mut b) = self.batches.lock() {
            b.push(batch.len());
        }
        Ok(batch.iter().map(|o| self.expected(o)).collect())
    }
}

/// Wraps a backend and sleeps `delay` before each `infer` (for ping/timeout tests); counts calls.
pub struct SlowBackend<B> {
    pub inner: B,
    pub delay: Duration,
    calls: AtomicUsize,
}

impl<B: PolicyBackend> SlowBackend<B> {
    pub fn new(inner: B, delay: Duration) -> Self {
        SlowBackend {
            inner,
            delay,
            calls: AtomicUsize::new(0),
        }
    }

    pub fn calls(&self) -> usize {
        self.calls.load(Ordering::SeqCst)
    }
}

impl<B: PolicyBackend> PolicyBackend for SlowBackend<B> {
    fn metadata(&self) -> serde_json::Value {
        self.inner.metadata()
    }
    fn max_batch(&self) -> usize {
        self.inner.max_batch()
    }
    fn open_session(&self) -> SessionState {
        self.inner.open_session()
    }
    fn infer(
        &self,
        batch: &[Observation],
        sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        std::thread::sleep(self.delay);
        self.inner.infer(batch, sessions)
    }
}

impl<B: PolicyBackend + ?Sized> PolicyBackend for Arc<B> {
    fn metadata(&self) -> serde_json::Value {
        (**self).metadata()
    }
    fn max_batch(&self) -> usize {
        (**self).max_batch()
    }
    fn open_session(&self) -> SessionState {
        (**self).open_session()
    }
    fn infer(
        &self,
        batch: &[Observation],
        sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        (**self).infer(batch, sessions)
    }
}
