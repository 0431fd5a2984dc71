//! The sim crate's error type.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown suite {0:?} (expected spatial, object, goal, long or all)")]
    UnknownSuite(String),
    #[error("task index {index} out of range for suite {suite} ({count} tasks)")]
    TaskIndex {
        suite: String,
        index: usize,
        count: usize,
    },
    #[error("initial state index {index} out of range ({count} per task)")]
    InitIndex { index: usize, count: usize },
    #[error("action component {index} is not finite ({value})")]
    NonFiniteAction { index: usize, value: f32 },
    #[error("resolution {width}x{height} out of range (8..=1024 a side)")]
    Resolution { width: u32, height: u32 },
    #[error("could not sample a valid initial state for {suite} task {task} init {init}")]
    Sampling {
        suite: String,
        task: usize,
        init: usize,
    },
    #[error("could not sample a base layout for {suite} task {task}")]
    BaseLayout { suite: String, task: usize },
    #[error("unknown policy {0:?} (built in: expert, random, noop)")]
    UnknownPolicy(String),
    #[error("policy {policy} returned an empty action chunk at step {step}")]
    EmptyChunk { policy: String, step: usize },
    #[error("no task has the instruction {0:?}")]
    UnknownInstruction(String),
    #[error("policy {policy} failed: {message}")]
    Policy { policy: String, message: String },
    #[error("invalid world state: {0}")]
    InvalidWorld(String),
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("I/O error at {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("could not write image {path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("JSON error: {0}")]
    Json(#[from] serde_json::Error),
}
