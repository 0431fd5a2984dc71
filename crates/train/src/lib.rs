//! Job: training the policy — the run, its step, optimizer, schedule, checkpoints, metrics.
//!
//! Training DualCoT-VLA: AdamW with parameter groups and checkpointable state ([`optim`]; on CPU
//! its elementwise work runs as fused loops over the raw f32 values, [`fused_cpu`]), warmup +
//! cosine schedule ([`schedule`]), an EMA of the weights ([`ema`]), atomic checkpoints with exact
//! resume ([`checkpoint`], in the layout of [`runtime::layout`]), dataset samples to policy inputs
//! ([`batch`]), random checkpoints for tests and serving ([`init`]; with a starVLA action head,
//! [`starvla_head`]), JSONL metrics ([`metrics`]) and their PNG plots ([`plots`]), the teacher or
//! its feature cache ([`teacher`], [`teacher_cache`]; the pointmap teacher's intrinsics in
//! [`pointmap`], the targets' standardisation in [`teacher_stats`]), the step itself ([`step`], each thread's
//! micro-batch in [`micro_batch`], the trainable parameters in [`params`]) and its data-parallel
//! replicas on CPU threads ([`replicas`]) or across processes on c10d ([`ranks`]). [`trainer::Trainer`] owns what a step changes and is the
//! one place a step happens; [`run`] is a whole `dualcot train` run, stage by stage.

pub mod aux_pretrain;
pub mod batch;
pub mod budget;
pub mod checkpoint;
pub mod config;
pub mod da3;
pub mod ema;
pub mod error;
pub mod fused_cpu;
pub mod init;
pub mod memory;
pub mod memory_plan;
pub mod metrics;
pub mod micro_batch;
pub mod optim;
pub mod params;
pub mod plots;
pub mod pointmap;
pub mod ranks;
pub mod replicas;
pub mod run;
pub mod schedule;
pub mod starvla_head;
pub mod step;
pub mod teacher;
pub mod teacher_cache;
pub mod teacher_stats;
pub mod trainer;

pub use error::{Result, TrainError};
