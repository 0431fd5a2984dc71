//! `sim`: the embedded tabletop benchmark. A small, fast, deterministic stand-in for LIBERO
//! with the same structure (suites spatial / object / goal / long, seeded initial states,
//! 7-D delta actions, 8-D proprio), an RGB + depth renderer for an agent-view and a wrist
//! camera, a scripted expert that writes a three-part chain of thought per frame, episode
//! recording, and a closed-loop evaluator with a markdown / PNG report.
//!
//! Success is always decided by [`task::Task::success`] on the simulator's state.

/// Version of what a recording of this simulator contains (world, renderer, expert,
/// perturbations). Recordings carry it, so `dualcot demo` does not reuse demonstrations an
/// older simulator recorded; bump it with any change that alters recorded frames or labels.
pub const SIM_VERSION: u32 = 2;

pub mod agreement;
pub mod bench;
pub mod chain;
pub mod ensemble;
pub mod episode;
pub mod eval;
pub mod expert;
pub mod grasps;
pub mod policy;
pub mod render;
pub mod report;
pub mod rng;
pub mod stats;
pub mod task;
pub mod world;

pub use agreement::{AgreementLog, AgreementSummary};
pub use chain::ChainCounts;
pub use ensemble::ChunkEnsemble;
pub use episode::{record_episode, Episode, Frame, RecordOptions};
pub use eval::{evaluate, EpisodeResult, EvalConfig, EvalReport, SuiteResult, TaskResult};
pub use expert::Expert;
pub use grasps::{Closing, GraspLog, GraspSummary, Held};
pub use policy::{make_policy, ExpertPolicy, NoopPolicy, Observation, Policy, RandomPolicy};
pub use render::{DepthImage, Renderer, RgbImage, View, Views};
pub use report::write_report;
pub use stats::{fisher_greater, wilson_interval, Z_95};
pub use task::{Goal, Relation, Suite, Task, INIT_STATES};
pub use world::{Action, World};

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
