//! `dualcot init --preset tiny --out DIR [--schema libero|sim] [--seed N] [--starvla-head CKPT]`:
//! a randomly initialised checkpoint that `serve`, `sim eval` and the benchmarks load like a
//! trained one, optionally with a starVLA checkpoint's action head.

use anyhow::Result;
use std::path::PathBuf;
use train::init::{init_checkpoint, InitSpec};

#[derive(clap::Args)]
pub struct InitArgs {
    /// Model sizes: tiny (the fixture Qwen3-VL's shape, the tiny DiT and aux-LM width).
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// The checkpoint directory to create (must not exist, or be empty).
    #[arg(long)]
    out: PathBuf,
    /// libero: two 224x224 cameras, 8-D state, 7-D actions, chunk 7; sim: `dualcot sim
    /// record`'s 64x64 cameras, chunk 8.
    #[arg(long, default_value = "libero")]
    schema: String,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Take the action head from a starVLA checkpoint
    /// (`<run>/checkpoints/steps_N_model.safetensors`, its sizes from `<run>/config.yaml`): its
    /// action and state dims and horizon replace the schema's.
    #[arg(long, value_name = "CHECKPOINT")]
    starvla_head: Option<PathBuf>,
}

pub fn run(args: &InitArgs) -> Result<()> {
    let spec = InitSpec {
        preset: args.preset.clone(),
        schema: args.schema.parse()?,
        seed: args.seed,
        starvla_head: args.starvla_head.clone(),
    };
    let dir = init_checkpoint(&args.out, &spec)?;
    println!(
        "wrote a random {} checkpoint ({} schema, seed {}) to {}",
        spec.preset,
        spec.schema.name(),
        spec.seed,
        dir.display()
    );
    Ok(())
}
