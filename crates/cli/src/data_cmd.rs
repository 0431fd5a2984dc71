//! `dualcot data ...`: looking into LeRobot datasets.

use anyhow::Result;
use data::cot::CotSource;
use data::dataset::LeRobotDataset;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum DataCommand {
    /// Summary of a dataset (version, fps, episodes, frames, features, tasks) and optionally
    /// one frame's state, action, task, CoT and image shapes.
    Inspect(InspectArgs),
}

#[derive(clap::Args)]
pub struct InspectArgs {
    /// Dataset root (the folder with meta/info.json).
    dir: PathBuf,
    #[arg(long)]
    episode: Option<i64>,
    #[arg(long, default_value_t = 0)]
    frame: i64,
    /// Text column holding per-frame CoT (e.g. `cot`).
    #[arg(long)]
    cot_column: Option<String>,
    /// Write the frame's camera images as OUT/<feature key>.png.
    #[arg(long)]
    dump_images: Option<PathBuf>,
    /// One JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: DataCommand) -> Result<()> {
    match cmd {
        DataCommand::Inspect(args) => inspect(&args),
    }
}

fn inspect(args: &InspectArgs) -> Result<()> {
    let ds = LeRobotDataset::open(&args.dir)?;
    let mut out = data::inspect::summary(&ds);
    if let Some(episode) = args.episode.or(args.dump_images.as_ref().map(|_| 0)) {
        let cot = match &args.cot_column {
            Some(column) => CotSource::Text {
                column: column.clone(),
            },
            None if ds.info.features.contains_key("cot") => CotSource::Text {
                column: "cot".into(),
            },
            None => CotSource::None,
        };
        out["frame"] =
            data::inspect::frame(&ds, episode, args.frame, cot, args.dump_images.as_deref())?;
    }
    if args.json {
        println!("{out}");
        return Ok(());
    }
    println!(
        "{} ({}, {} fps)",
        args.dir.display(),
        out["codebase_version"].as_str().unwrap_or("?"),
        out["fps"]
    );
    println!(
        "episodes {}, frames {}",
        out["total_episodes"], out["total_frames"]
    );
    println!("features:");
    for (key, f) in out["features"].as_object().into_iter().flatten() {
        println!(
            "  {key:<40} {:<8} {}",
            f["dtype"].as_str().unwrap_or(""),
            f["shape"]
        );
    }
    println!("tasks:");
    for (i, t) in out["tasks"].as_array().into_iter().flatten().enumerate() {
        println!("  {i:>4}  {}", t.as_str().unwrap_or(""));
    }
    if let Some(frame) = out.get("frame") {
        println!("frame: {}", serde_json::to_string_pretty(frame)?);
    }
    Ok(())
}
