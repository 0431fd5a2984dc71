//! Job: inspecting a checkpoint's CoT streams — decoded CoT, the depth probe, PNG panels.
//!
//! What the two CoT streams carry, read from outside the policy. Checkpoint frames and their
//! run's dataset layout ([`frames`]); [`explain`] loads a checkpoint and turns frames into H_vis,
//! greedily decoded CoT text and probe training sets; decoded CoT scored against the expert's
//! ([`cot_match`]); the depth probe on the frozen H_vis ([`probe`]); the linear read-out of an object's 3-D position
//! ([`position_probe`]); the PNG panels and page of
//! an explanation ([`panel`]). Serving and training do not depend on this crate.

pub mod cot_match;
pub mod error;
pub mod explain;
pub mod frames;
pub mod panel;
pub mod position_probe;
pub mod probe;

pub use error::{InspectError, Result};
