//! `dualcot init --preset tiny --out DIR [--schema libero|sim] [--seed N]`: a randomly
//! initialised checkpoint that `serve`, `sim eval` and the benchmarks load like a trained one.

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
}

pub fn run(args: &InitArgs) -> Result<()> {
    let spec = InitSpec {
        preset: args.preset.clone(),
        schema: args.schema.parse()?,
        seed: args.seed,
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
