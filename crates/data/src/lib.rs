//! Job: LeRobot datasets in and out — read, write, video, CoT text, normalisation, batches.
//!
//! - [`writer`]: writing a v3.0 dataset (episodes, videos or PNGs, metadata, stats).
//! - [`cot`]: CoT text from a text column, a token-id column or a JSONL sidecar.
//! - [`sample`]: training samples (images, instruction, state, action chunk + mask, CoT).
//! - [`loader`]: seeded epoch shuffling, batches, worker threads, bounded prefetch.
//! - [`inspect`]: the dataset summary and frame dump of `dualcot data inspect`.
//! - [`dataset`]: reading a dataset: frames, vectors, text, token ids, images.
//! - [`meta`]: info.json, tasks, episodes (v2.1 and v3.0), path templates.
//! - [`table`]: parquet files as typed columns (read and write).
//! - [`video`]: frame-accurate decoding and encoding of mp4 (AV1, H.264) through FFmpeg.
//! - [`normalize`]: statistics and the min-max / quantile / mean-std normalisers.
//! - [`transforms`]: resize, resize-with-pad, 180° rotation, conversion for the processor.

pub mod cot;
pub mod dataset;
pub mod error;
pub mod frame_cache;
pub mod inspect;
pub mod lazy_images;
pub mod loader;
pub mod meta;
pub mod normalize;
pub mod sample;
pub mod synthetic;
pub mod table;
pub mod transforms;
pub mod video;
pub mod writer;

pub use error::{DataError, Result};
