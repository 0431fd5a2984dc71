//! What a server is told: where it listens, the protocol its connections speak, its limits
//! (message size, batch size and wait, timeouts), the API key and the observation schema; and
//! the checks [`crate::server::Server::bind`] makes of them.

use crate::schema::ObservationSchema;
use std::time::Duration;

/// Which request format a connection speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// Decide per connection from its first message: a map with `type: "infer" | "ping"` is
    /// starVLA, anything else openpi.
    Auto,
    /// openpi: observation map in, action map out; errors → text frame + close 1011.
    OpenPi,
    /// starVLA envelope: `{type, request_id, payload}`; errors → `ok: false` reply, kept open.
    StarVla,
}

/// Server settings. `Default` listens on 0.0.0.0:8000 like openpi's `serve_policy.py`.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub host: String,
    /// 0 picks a free port (see [`crate::server::Server::local_addr`]).
    pub port: u16,
    /// If set, websocket upgrades need `Authorization: Api-Key <key>` (else HTTP 401).
    pub api_key: Option<String>,
    /// Largest accepted websocket message (and frame).
    pub max_message_bytes: usize,
    /// Upper bound on the batch size (also capped by
    /// [`crate::backend::PolicyBackend::max_batch`]).
    pub max_batch: usize,
    /// How long the worker waits for more requests when several connections are open.
    pub max_wait_ms: u64,
    /// Limit on waiting for one inference result, and on sending one reply.
    pub request_timeout_s: f64,
    /// Limit on receiving the HTTP upgrade request.
    pub handshake_timeout_s: f64,
    pub protocol: Protocol,
    pub schema: ObservationSchema,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            host: "0.0.0.0".into(),
            port: 8000,
            api_key: None,
            max_message_bytes: 64 << 20,
            max_batch: 8,
            max_wait_ms: 5,
            request_timeout_s: 60.0,
            handshake_timeout_s: 10.0,
            protocol: Protocol::Auto,
            schema: ObservationSchema::libero(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("config: {0}")]
    Config(String),
}

impl ServerConfig {
    /// Refuses settings the server cannot run with, for a backend batching at most
    /// `backend_max_batch` observations.
    pub fn check(&self, backend_max_batch: usize) -> Result<(), ServeError> {
        if self.max_batch == 0 || backend_max_batch == 0 {
            return Err(ServeError::Config("max_batch must be at least 1".into()));
        }
        for (name, t) in [
            ("request_timeout_s", self.request_timeout_s),
            ("handshake_timeout_s", self.handshake_timeout_s),
        ] {
            // Also rules out NaN/inf, so `Duration::from_secs_f64` later cannot panic.
            if !(t > 0.0 && Duration::try_from_secs_f64(t).is_ok() && t < 1e9) {
                return Err(ServeError::Config(format!(
                    "{name} must be a positive number of seconds, got {t}"
                )));
            }
        }
        if self.max_wait_ms > 60_000 {
            return Err(ServeError::Config(format!(
                "max_wait_ms must be at most 60000, got {}",
                self.max_wait_ms
            )));
        }
        if self.max_message_bytes == 0 {
            return Err(ServeError::Config(
                "max_message_bytes must be positive".into(),
            ));
        }
        Ok(())
    }
}
