//! `dualcot bench loader`: shuffled training samples per second of the data loader on
//! LIBERO-shaped LeRobot v3.0 datasets written for the run (two cameras, a 7-step action
//! window), by camera storage (`png` in parquet, `av1` and `h264` video as LeRobot encodes it:
//! yuv420p, GOP 2, crf 30) and worker threads; with `--reference lerobot` the same datasets
//! through stock LeRobot's `LeRobotDataset` + torch `DataLoader` (`python/bench/
//! loader_lerobot.py`), same batch, shuffling and worker count, in the same run. Timing starts
//! after each run's first batch (worker start-up), for both.

use anyhow::{bail, Context, Result};
use data::dataset::LeRobotDataset;
use data::loader::{run_epoch, Flow, LoaderConfig};
use data::sample::{SampleReader, SampleSchema};
use models::bench::Timings;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(clap::Args)]
pub struct LoaderArgs {
    /// Camera frames are SIZE×SIZE.
    #[arg(long, default_value_t = 256)]
    size: u32,
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Frames per episode.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// The action window each sample carries.
    #[arg(long, default_value_t = 7)]
    horizon: usize,
    /// Camera storages to time: png, av1, h264.
    #[arg(long, value_delimiter = ',', default_value = "png,av1,h264")]
    storage: Vec<String>,
    /// Loader worker threads to time (LeRobot: DataLoader worker processes).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Batches timed per run, after the first.
    #[arg(long, default_value_t = 60)]
    batches: usize,
    /// `lerobot`: time stock LeRobot's loader on the same datasets.
    #[arg(long)]
    reference: Option<String>,
    /// The Python with lerobot 0.4.4 for `--reference lerobot` (the test venv
    /// `target/tmp/lerobot-compat-venv/bin/python` has it).
    #[arg(long)]
    reference_python: Option<PathBuf>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
    /// Time these existing datasets (e.g. recorded by `sim record`) instead of writing
    /// synthetic ones; each (dataset, threads) runs in its own process, which reports its
    /// peak resident memory.
    #[arg(long, value_delimiter = ',')]
    dataset: Vec<PathBuf>,
    /// Camera features read from `--dataset`s.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "observation.images.image,observation.images.wrist_image"
    )]
    cameras: Vec<String>,
    /// MiB of decoded frames the loader keeps between batches (`data.frame_cache_mb`).
    #[arg(long, default_value_t = 0)]
    cache_mb: usize,
    /// Internal: time one dataset with one thread count in this process and print its row.
    #[arg(long, hide = true)]
    child: bool,
}

fn storage_options(name: &str) -> Result<Option<data::video::EncodeOptions>> {
    use data::video::{Codec, EncodeOptions};
    Ok(match name {
        "png" => None,
        "av1" => Some(EncodeOptions::default()),
        "h264" => Some(EncodeOptions {
            codec: Codec::H264,
            ..Default::default()
        }),
        other => bail!("--storage {other}: png, av1 or h264"),
    })
}

/// One run of the loader: samples/s after the first batch and the batches' latencies.
fn time_loader(
    root: &Path,
    cameras: &[String],
    args: &LoaderArgs,
    threads: usize,
) -> Result<(f64, Timings)> {
    let mut ds = LeRobotDataset::open(root)?;
    ds.set_frame_cache(args.cache_mb << 20);
    let schema = SampleSchema {
        cameras: cameras.to_vec(),
        horizon: args.horizon,
        ..Default::default()
    };
    let reader = SampleReader::new(&ds, schema)?;
    let cfg = LoaderConfig {
        batch_size: args.batch_size,
        workers: threads,
        seed: 1,
        ..Default::default()
    };
    let mut latencies = Vec::new();
    let (mut samples, mut start, mut last) = (0usize, None::<Instant>, Instant::now());
    run_epoch(&reader, &cfg, 0, 0, |i, batch| {
        let now = Instant::now();
        if i == 0 {
            start = Some(now);
        } else {
            latencies.push((now - last).as_secs_f64() * 1e3);
            samples += batch.len();
        }
        last = now;
        Ok(if i >= args.batches {
            Flow::Stop
        } else {
            Flow::Continue
        })
    })?;
    let elapsed = start.map_or(0.0, |s| (last - s).as_secs_f64());
    if latencies.is_empty() {
        bail!(
            "the dataset gave fewer than two batches of {}",
            args.batch_size
        );
    }
    Ok((samples as f64 / elapsed, Timings::from_samples(latencies)))
}

fn lerobot_reference(
    python: &Path,
    root: &Path,
    args: &LoaderArgs,
    workers: usize,
) -> Result<serde_json::Value> {
    let script = crate::assets::repo_file("python/bench/loader_lerobot.py")?;
    let hf_home = root.join("hf-home");
    let out = Command::new(python)
        .arg(&script)
        .arg(root)
        .args(["--batch-size", &args.batch_size.to_string()])
        .args(["--horizon", &args.horizon.to_string()])
        .args(["--workers", &workers.to_string()])
        .args(["--batches", &args.batches.to_string()])
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_HOME", &hf_home)
        .output()
        .with_context(|| format!("running {} with {}", script.display(), python.display()))?;
    if !out.status.success() {
        bail!(
            "LeRobot's loader failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("");
    serde_json::from_str(last).context("LeRobot's loader printed no JSON")
}

/// One row measured in this process: a `--child` run, or a row of the table.
fn row(
    root: &Path,
    cameras: &[String],
    args: &LoaderArgs,
    threads: usize,
) -> Result<serde_json::Value> {
    let (sps, lat) = time_loader(root, cameras, args, threads)?;
    let peak = train::memory::rss().map(|(_, peak)| peak as f64 / f64::from(1 << 20));
    Ok(serde_json::json!({
        "threads": threads, "samples_per_s": sps,
        "p90_batch_ms": lat.p90_ms, "median_batch_ms": lat.median_ms, "peak_rss_mb": peak,
    }))
}

/// Bytes of the files under `dir`.
fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_bytes(&e.path()),
            _ => e.metadata().map_or(0, |m| m.len()),
        })
        .sum()
}

/// `--dataset`: every (dataset, threads) in a child process of its own, so each reports its
/// own peak resident memory.
fn run_on_datasets(args: &LoaderArgs) -> Result<()> {
    let exe = std::env::current_exe().context("finding the dualcot binary")?;
    let mut rows = Vec::new();
    println!(
        "| dataset | size on disk | frames | threads | samples/s | p90 batch ms | peak RSS MiB |"
    );
    println!("|---|---|---|---|---|---|---|");
    for root in &args.dataset {
        let frames = LeRobotDataset::open(root)
            .with_context(|| format!("opening {}", root.display()))?
            .len();
        let bytes = dir_bytes(root);
        for &threads in &args.threads {
            let out = Command::new(&exe)
                .args(["bench", "loader", "--child"])
                .arg("--dataset")
                .arg(root)
                .args(["--cameras", &args.cameras.join(",")])
                .args(["--threads", &threads.to_string()])
                .args(["--batch-size", &args.batch_size.to_string()])
                .args(["--horizon", &args.horizon.to_string()])
                .args(["--batches", &args.batches.to_string()])
                .args(["--cache-mb", &args.cache_mb.to_string()])
                .output()
                .context("running the loader in a child process")?;
            if !out.status.success() {
                bail!(
                    "the loader on {} failed ({}): {}",
                    root.display(),
                    out.status,
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            let text = String::from_utf8_lossy(&out.stdout);
            let line = text
                .lines()
                .rev()
                .find(|l| l.starts_with('{'))
                .unwrap_or("");
            let mut r: serde_json::Value =
                serde_json::from_str(line).context("the loader's child printed no JSON row")?;
            r["dataset"] = serde_json::json!(root);
            r["dataset_bytes"] = serde_json::json!(bytes);
            r["frames"] = serde_json::json!(frames);
            println!(
                "| {} | {:.2} GB | {frames} | {threads} | {:.1} | {:.1} | {:.0} |",
                root.display(),
                bytes as f64 / 1e9,
                r["samples_per_s"].as_f64().unwrap_or(f64::NAN),
                r["p90_batch_ms"].as_f64().unwrap_or(f64::NAN),
                r["peak_rss_mb"].as_f64().unwrap_or(f64::NAN),
            );
            rows.push(r);
        }
    }
    if args.json {
        println!("{}", serde_json::json!({"rows": rows, "reference": null}));
    }
    Ok(())
}

pub fn run(args: &LoaderArgs) -> Result<()> {
    if args.child {
        let [root] = args.dataset.as_slice() else {
            bail!("--child times exactly one --dataset");
        };
        let [threads] = args.threads.as_slice() else {
            bail!("--child times exactly one --threads count");
        };
        println!("{}", row(root, &args.cameras, args, *threads)?);
        return Ok(());
    }
    if !args.dataset.is_empty() {
        if args.reference.is_some() {
            bail!("--reference times the synthetic datasets; leave out --dataset");
        }
        return run_on_datasets(args);
    }
    let python = match args.reference.as_deref() {
        None => None,
        Some("lerobot") => Some(args.reference_python.clone().context(
            "--reference lerobot needs --reference-python, a Python with lerobot 0.4.4",
        )?),
        Some(other) => bail!("--reference {other}: only `lerobot` is known"),
    };
    if args.threads.contains(&0) {
        bail!("--threads: counts are positive");
    }
    let scratch = std::env::temp_dir().join(format!("dualcot-bench-loader-{}", std::process::id()));
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "loader throughput: {} episodes × {} frames, two {s}×{s} cameras, shuffled batches of {} \
         with a {}-step action window, {} batches timed per run after the first; {cores} cores",
        args.episodes,
        args.frames,
        args.batch_size,
        args.horizon,
        args.batches,
        s = args.size,
    );
    let mut rows = Vec::new();
    let mut reference_rows = Vec::new();
    for storage in &args.storage {
        let video = storage_options(storage)?;
        let root = scratch.join(storage);
        let _ = std::fs::remove_dir_all(&root);
        let start = Instant::now();
        data::synthetic::write(&root, args.episodes, args.frames, args.size, video)?;
        eprintln!(
            "  {storage}: written in {:.1} s",
            start.elapsed().as_secs_f64()
        );
        let cameras: Vec<String> = data::synthetic::CAMERAS
            .iter()
            .map(|c| (*c).to_owned())
            .collect();
        for &threads in &args.threads {
            let mut r = row(&root, &cameras, args, threads)?;
            r["storage"] = serde_json::json!(storage);
            // one process measures every row, so its peak only grows: not a per-row number
            r.as_object_mut().map(|o| o.remove("peak_rss_mb"));
            rows.push(r);
            if let Some(py) = &python {
                let r = lerobot_reference(py, &root, args, threads)?;
                reference_rows.push(serde_json::json!({
                    "storage": storage, "threads": threads,
                    "samples_per_s": r["samples_per_s"], "p90_batch_ms": r["p90_batch_ms"],
                    "lerobot": r["lerobot"],
                }));
            }
        }
        let _ = std::fs::remove_dir_all(&root);
    }
    let _ = std::fs::remove_dir_all(&scratch);
    println!("| storage | threads | dualcot samples/s | p90 batch ms | LeRobot samples/s | p90 batch ms | dualcot / LeRobot |");
    println!("|---|---|---|---|---|---|---|");
    for (i, r) in rows.iter().enumerate() {
        let theirs = reference_rows.get(i);
        let f = |v: Option<&serde_json::Value>, k: &str| v.and_then(|v| v[k].as_f64());
        let (ours_sps, ours_p90) = (f(Some(r), "samples_per_s"), f(Some(r), "p90_batch_ms"));
        let (ref_sps, ref_p90) = (f(theirs, "samples_per_s"), f(theirs, "p90_batch_ms"));
        let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        println!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            r["storage"].as_str().unwrap_or("?"),
            r["threads"],
            show(ours_sps),
            show(ours_p90),
            show(ref_sps),
            show(ref_p90),
            match (ours_sps, ref_sps) {
                (Some(a), Some(b)) => format!("{:.2}x", a / b),
                _ => "-".into(),
            }
        );
    }
    if args.json {
        let reference = python
            .as_ref()
            .map(|_| serde_json::json!({"rows": reference_rows}));
        println!(
            "{}",
            serde_json::json!({"rows": rows, "reference": reference})
        );
    }
    Ok(())
}
