//! The options of `dualcot bench latency`.

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// VLM shape with random weights: tiny, small, qwen3vl-2b, qwen3vl-4b (default tiny).
    #[arg(long, conflicts_with = "checkpoint")]
    pub(super) preset: Option<String>,
    /// DiT shape: tiny, small, dit-b, dit-l (default: tiny for the tiny/demo VLM, else dit-b).
    #[arg(long, conflicts_with = "checkpoint")]
    pub(super) dit: Option<String>,
    /// A policy checkpoint (a `dualcot train` run or step directory, or `dualcot init`): its
    /// weights instead of random ones.
    #[arg(long)]
    pub(super) checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "cpu")]
    pub(super) device: String,
    /// f32 or bf16 (weights and activations).
    #[arg(long, default_value = "f32")]
    pub(super) dtype: String,
    /// Timed runs per variant (variants interleaved run by run).
    #[arg(long, default_value_t = 20)]
    pub(super) runs: usize,
    /// Untimed runs per variant at the start of each round.
    #[arg(long, default_value_t = 3)]
    pub(super) warmup: usize,
    /// Rounds of (dualcot runs, then reference runs); medians pool all rounds, so a shared
    /// machine's load drift falls on both sides alike.
    #[arg(long, default_value_t = 1)]
    pub(super) rounds: usize,
    /// CoT tokens the AR-CoT variant generates before acting (L).
    #[arg(long, default_value_t = 64)]
    pub(super) cot_tokens: usize,
    /// CPU threads for libtorch (and the reference).
    #[arg(long, default_value_t = 2)]
    pub(super) threads: i32,
    /// Cameras in the observation (224x224 each).
    #[arg(long, default_value_t = 1)]
    pub(super) images: usize,
    /// A Python with torch + transformers (e.g. .venv-goldens/bin/python): also time the three
    /// variants in PyTorch eager on the same shapes, in this run.
    #[arg(long)]
    pub(super) reference: Option<PathBuf>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    pub(super) json: bool,
}
