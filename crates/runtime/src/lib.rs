//! Job: acting from a checkpoint — its directory layout, its input schema, the loaded policy.
//!
//! [`layout`] names every file of a checkpoint directory and where checkpoints sit in a training
//! output directory; [`checkpoint`] finds one (a directory itself, or a run's newest) and checks
//! its head version; [`schema`] is what it was trained to see and produce (cameras, state, action,
//! horizon); [`loaded`] reads it whole — weights, policy config, normalisation stats, the VLM's
//! tokenizer and processor — and turns raw frames, instruction and state into action chunks;
//! serving and evaluation drive it. Nothing here trains: no optimizer, schedule or training loop.

pub mod checkpoint;
pub mod error;
pub mod layout;
pub mod loaded;
pub mod schema;

pub use error::{Result, RuntimeError};
pub use loaded::{ActInput, LoadedPolicy};
pub use schema::InputSchema;
