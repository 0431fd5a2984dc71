//! Small exact numerics shared by crates that share nothing else: sample quantiles
//! ([`quantile`]) and the SplitMix64 generator ([`splitmix`]).
//!
//! No dependencies, no tensors, no I/O: each function is defined once here so that a dataset's
//! statistics, a benchmark's percentiles and a simulator's medians use the same rule, and every
//! seeded shuffle or simulated draw the same generator.

pub mod quantile;
pub mod splitmix;
