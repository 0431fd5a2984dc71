//! Job: the exact numerics crates share — sample quantiles and the SplitMix64 generator.
//!
//! [`quantile`]: numpy's linear-interpolation quantiles; [`splitmix`]: the generator. No
//! dependencies, no tensors, no I/O: each function is defined once here so that a dataset's
//! statistics, a benchmark's percentiles and a simulator's medians use the same rule, and every
//! seeded shuffle or simulated draw the same generator.

pub mod quantile;
pub mod splitmix;
