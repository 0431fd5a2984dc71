//! Job: the embedded tabletop benchmark — scenes, renderer, scripted expert, evaluator.
//!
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
pub mod compare;
pub mod ensemble;
pub mod episode;
pub mod error;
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
pub use compare::{pair, Ablation, Paired};
pub use ensemble::ChunkEnsemble;
pub use episode::{record_episode, Episode, Frame, RecordOptions};
pub use error::SimError;
pub use eval::{evaluate, EpisodeResult, EvalConfig, EvalReport, SuiteResult, TaskResult};
pub use expert::Expert;
pub use grasps::{Closing, GraspLog, GraspSummary, Held};
pub use policy::{make_policy, ExpertPolicy, NoopPolicy, Observation, Policy, RandomPolicy};
pub use render::{DepthImage, Renderer, RgbImage, View, Views};
pub use report::{write_report, write_report_against};
pub use stats::{
    fisher_greater, interval_cell, mcnemar_greater, versus_baseline, wilson_interval, Z_95,
};
pub use task::{Goal, Relation, Suite, Task, INIT_STATES};
pub use world::{Action, World};
