//! Job: serving a policy over websockets (openpi and starVLA requests), knowing no model.
//!
//! An openpi-compatible websocket policy server.
//!
//! Wire format (openpi `openpi-client==0.1.2`): on connect the server sends one binary msgpack
//! frame with the policy metadata; then the client sends one msgpack observation per binary
//! frame and gets one msgpack action dict back (`actions`, `server_timing`, `policy_timing`).
//! numpy arrays use openpi's `msgpack_numpy` encoding ([`msgpack`]). Errors are sent as a text
//! frame followed by close code 1011. `GET /healthz` answers `200 OK`. starVLA's
//! `{type, request_id, payload}` envelope is understood on the same port.
//!
//! By job: [`config`] (settings and their checks), [`server`] (bind, accept, shutdown), `http`
//! (upgrade, health, API key), `session` (one websocket connection), `batcher` (the inference
//! thread batching across connections), `openpi` and `starvla` (the two request formats).
//!
//! Plug a real policy in by implementing [`PolicyBackend`] (with a [`SessionState`] per
//! connection where answers must not depend on other clients) and calling [`run`] or [`serve`].
//! [`Client`] is the matching blocking client.

pub mod backend;
pub mod background;
mod batcher;
pub mod client;
pub mod config;
mod http;
pub mod msgpack;
mod openpi;
pub mod schema;
pub mod server;
mod session;
mod starvla;

pub use backend::{ActionChunk, EchoBackend, PolicyBackend, SessionState, SlowBackend};
pub use background::BackgroundServer;
pub use client::{Client, ClientError, ReplyActions};
pub use config::{Protocol, ServeError, ServerConfig};
pub use msgpack::{DType, NdArray, Value};
pub use schema::{Image, Observation, ObservationSchema};
pub use server::{run, serve, Server};
