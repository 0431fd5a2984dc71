//! `dualcot bench train --nproc 1,2`: samples/s of `dualcot train` as N ranks on c10d (Gloo,
//! one libtorch thread each, launched by the venv's torchrun), next to one process with
//! today's in-process data parallelism (`optim.data_parallel` = the largest N, one thread per
//! copy) and one process with as many libtorch threads — each a `dualcot train` process of its
//! own, alternating over `--rounds`, timed from the `step_ms` rank 0 logs.

use anyhow::{bail, Context, Result};
use models::bench::Timings;
use std::path::{Path, PathBuf};
use std::process::Command;

/// What `bench train` passes on: the run's config and sizes, and the `--set` overrides every
/// run gets (dataset, steps, batch, logging; `output.dir` is added per run).
pub struct RanksBench {
    pub config: PathBuf,
    pub batch_size: usize,
    pub steps: u64,
    pub warmup: u64,
    pub rounds: usize,
    pub json: bool,
    /// `--device` of every run: on CUDA each rank takes its own GPU, and only rank layouts run.
    pub device: String,
    pub sets: Vec<String>,
}

/// One way to run the same training.
#[derive(Debug, Clone)]
struct Layout {
    label: String,
    /// torchrun ranks (0: a plain process).
    ranks: usize,
    data_parallel: usize,
    /// OMP_NUM_THREADS of each process.
    threads: usize,
}

fn layouts(nproc: &[usize], cuda: bool) -> Vec<Layout> {
    let mut out: Vec<Layout> = nproc
        .iter()
        .map(|&n| Layout {
            label: format!("{n} rank{} (torchrun, Gloo)", if n == 1 { "" } else { "s" }),
            ranks: n,
            data_parallel: 1,
            threads: 1,
        })
        .collect();
    let n = nproc.iter().copied().max().unwrap_or(1);
    // the in-process layouts split work over CPU threads
    if n > 1 && !cuda {
        out.push(Layout {
            label: format!("1 process, optim.data_parallel = {n}"),
            ranks: 0,
            data_parallel: n,
            threads: 1,
        });
        out.push(Layout {
            label: format!("1 process, {n} libtorch threads"),
            ranks: 0,
            data_parallel: 1,
            threads: n,
        });
    }
    out
}

/// The Python whose torch provides torchrun: `DUALCOT_PYTHON` (set by `./x`) or
/// `PYTHON_SYS_EXECUTABLE`, else `python3`.
fn python() -> PathBuf {
    std::env::var_os("DUALCOT_PYTHON")
        .or_else(|| std::env::var_os("PYTHON_SYS_EXECUTABLE"))
        .map_or_else(|| PathBuf::from("python3"), PathBuf::from)
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Trains `layout` into `out` with `train_args`; the timed steps' `step_ms` and (rank 0's)
/// `communication_ms`.
fn run_layout(
    layout: &Layout,
    train_args: &[String],
    out: &Path,
    warmup: u64,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let exe = std::env::current_exe().context("the dualcot binary's path")?;
    let mut args = train_args.to_vec();
    args.extend([
        "--set".into(),
        format!("output.dir={}", out.display()),
        "--set".into(),
        format!("optim.data_parallel={}", layout.data_parallel),
    ]);
    let mut cmd = if layout.ranks == 0 {
        let mut c = Command::new(&exe);
        c.args(&args);
        c
    } else {
        let mut c = Command::new(python());
        c.args(["-m", "torch.distributed.run", "--nproc-per-node"])
            .arg(layout.ranks.to_string())
            .arg(format!("--master-port={}", free_port()?))
            .arg("--no-python")
            .arg(&exe)
            .args(&args);
        c
    };
    cmd.env("OMP_NUM_THREADS", layout.threads.to_string());
    let o = cmd.output().with_context(|| {
        format!(
            "starting {} (torchrun needs {})",
            layout.label,
            python().display()
        )
    })?;
    if !o.status.success() {
        bail!(
            "{} exited {}: {}",
            layout.label,
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let records = train::metrics::MetricsLog::read(&out.join(train::run::METRICS_FILE))?;
    let field = |f| crate::bench_train_settings::per_step(&records, f, warmup);
    Ok((field("step_ms"), field("communication_ms")))
}

pub fn run(args: &RanksBench, nproc: &[usize], dataset: &Path, scratch: &Path) -> Result<()> {
    if nproc.contains(&0) {
        bail!("--nproc: rank counts are positive");
    }
    let n_max = nproc.iter().copied().max().unwrap_or(1);
    if !args.batch_size.is_multiple_of(n_max) {
        bail!(
            "--batch-size {} does not split over {n_max} ranks",
            args.batch_size
        );
    }
    let mut train_args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        args.config.display().to_string(),
        "--quiet".into(),
        "--device".into(),
        args.device.clone(),
    ];
    let mut sets = args.sets.clone();
    sets.push(format!(
        "data.teacher_cache_dir={}",
        scratch.join("cache").display()
    ));
    for s in sets {
        train_args.extend(["--set".into(), s]);
    }
    let all = layouts(nproc, args.device.starts_with("cuda"));
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); all.len()];
    let mut comm: Vec<Vec<f64>> = vec![Vec::new(); all.len()];
    for round in 0..args.rounds {
        let mut order: Vec<usize> = (0..all.len()).collect();
        if round % 2 == 1 {
            order.reverse();
        }
        for i in order {
            eprintln!("  round {}: {} ...", round + 1, all[i].label);
            let out = scratch.join(format!("ranks-{round}-{i}"));
            let (step, c) = run_layout(&all[i], &train_args, &out, args.warmup)?;
            times[i].extend(step);
            comm[i].extend(c);
        }
    }
    let timings: Vec<Timings> = times.into_iter().map(Timings::from_samples).collect();
    let comm: Vec<Timings> = comm.into_iter().map(Timings::from_samples).collect();
    let samples_per_s = |t: &Timings| args.batch_size as f64 * 1e3 / t.median_ms;
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "training throughput by process layout: {}, global batch {}, {} timed steps after {} \
         warm-up per run, {} round(s), dataset {}, device {}, {cores} cores",
        args.config.display(),
        args.batch_size,
        args.steps,
        args.warmup,
        args.rounds,
        dataset.display(),
        args.device
    );
    println!(
        "| layout | processes × threads | median ms/step | p10 | p90 | collectives ms/step | samples/s | vs first |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let base = samples_per_s(&timings[0]);
    let mut rows = Vec::new();
    for ((l, t), c) in all.iter().zip(&timings).zip(&comm) {
        let sps = samples_per_s(t);
        println!(
            "| {} | {} × {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2}x |",
            l.label,
            l.ranks.max(1),
            l.threads * l.data_parallel,
            t.median_ms,
            t.p10_ms,
            t.p90_ms,
            c.median_ms,
            sps,
            sps / base
        );
        rows.push(serde_json::json!({
            "layout": l.label,
            "ranks": l.ranks,
            "data_parallel": l.data_parallel,
            "threads_per_process": l.threads,
            "step": t,
            "communication": c,
            "samples_per_s": sps,
        }));
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({"rows": rows, "batch_size": args.batch_size, "cores": cores})
        );
    }
    Ok(())
}
