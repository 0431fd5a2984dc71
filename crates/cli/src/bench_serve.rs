//! `dualcot bench serve`: load test of the policy server on loopback. N concurrent clients
//! (blocking openpi-protocol clients, one thread each) send the same LIBERO-shaped observation
//! to an in-process server running a checkpoint, with server-side batching off (max batch 1) and
//! on; reported: p50/p99 round-trip latency, throughput and the mean batch the policy ran. The
//! baseline, measured in the same run on the same model and input, is the in-process call the
//! server makes, so the difference is the server's overhead (decode, validation, queueing,
//! transport).

use crate::serve_cmd::{server_config, CheckpointBackend};
use anyhow::{bail, Context, Result};
use models::bench::time_runs;
use serve::{
    ActionChunk, BackgroundServer, Client, Image, Observation, ObservationSchema, PolicyBackend,
    Value,
};
use std::path::PathBuf;
use std::sync::{Arc, Barrier, Mutex};
use std::time::{Duration, Instant};
use train::inference::LoadedPolicy;

#[derive(clap::Args)]
pub struct ServeBenchArgs {
    /// A checkpoint directory, or a training output directory (its newest checkpoint is used).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Numbers of concurrent clients, comma-separated.
    #[arg(long, default_value = "1,4,16")]
    clients: String,
    /// Timed requests per client (after its warm-up).
    #[arg(long, default_value_t = 30)]
    requests: usize,
    /// Untimed requests per client first (and in-process calls before the baseline).
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Largest batch of the batching configuration.
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// How long the server waits to fill a batch.
    #[arg(long, default_value_t = 5)]
    max_wait_ms: u64,
    /// Side of the square camera frames the clients send (LIBERO sends 224).
    #[arg(long, default_value_t = 224)]
    image_size: usize,
    /// CPU threads for libtorch.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

/// Wraps the backend to record the batch sizes the worker ran.
struct Counting {
    inner: Arc<CheckpointBackend>,
    batches: Mutex<Vec<usize>>,
}

impl PolicyBackend for Counting {
    fn metadata(&self) -> serde_json::Value {
        self.inner.metadata()
    }
    fn max_batch(&self) -> usize {
        self.inner.max_batch()
    }
    fn infer(&self, batch: &[Observation]) -> Result<Vec<ActionChunk>, String> {
        if let Ok(mut b) = self.batches.lock() {
            b.push(batch.len());
        }
        self.inner.infer(batch)
    }
}

/// numpy's default (linear) percentile of sorted samples.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// A fixed LIBERO-shaped observation: two gradient frames, a state, an instruction.
fn observation(size: usize, state_dim: usize) -> Observation {
    let frame = |name: &str, phase: usize| Image {
        name: name.into(),
        height: size,
        width: size,
        rgb: (0..size * size * 3)
            .map(|i| ((i / 3 * 7 + i % 3 * 50 + phase) % 256) as u8)
            .collect(),
    };
    Observation {
        images: vec![
            frame("observation/image", 0),
            frame("observation/wrist_image", 90),
        ],
        state: Some((0..state_dim).map(|d| 0.05 * d as f32).collect()),
        prompt: "put the red block on the plate".into(),
    }
}

#[derive(serde::Serialize)]
struct Row {
    batching: bool,
    clients: usize,
    requests: usize,
    p50_ms: f64,
    p99_ms: f64,
    mean_ms: f64,
    throughput_rps: f64,
    /// Median of the server-reported `policy_timing.infer_ms` (the batched forward).
    policy_infer_p50_ms: f64,
    mean_batch: f64,
}

/// One client's timed round trips: (latency ms, server policy ms), start, end.
type ClientRun = (Vec<(f64, f64)>, Instant, Instant);

fn run_client(
    url: &str,
    request: &Value,
    warmup: usize,
    requests: usize,
    start: &Barrier,
) -> Result<ClientRun> {
    let mut c = Client::connect(url, None, Duration::from_secs(300))?;
    for _ in 0..warmup {
        c.infer(request)?;
    }
    start.wait();
    let t0 = Instant::now();
    let mut samples = Vec::with_capacity(requests);
    for _ in 0..requests {
        let t = Instant::now();
        let reply = c.infer(request)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        c.actions(&reply)?;
        let policy_ms = reply
            .get("policy_timing")
            .and_then(|p| p.get("infer_ms"))
            .and_then(Value::as_f64)
            .unwrap_or(f64::NAN);
        samples.push((ms, policy_ms));
    }
    let t1 = Instant::now();
    c.close();
    Ok((samples, t0, t1))
}

fn load_test(
    base: &serve::ServerConfig,
    backend: Arc<Counting>,
    clients: usize,
    request: &Value,
    args: &ServeBenchArgs,
    batching: bool,
) -> Result<Row> {
    let cfg = serve::ServerConfig {
        host: "127.0.0.1".into(),
        port: 0,
        max_batch: if batching { args.max_batch } else { 1 },
        max_wait_ms: args.max_wait_ms,
        request_timeout_s: 600.0,
        ..base.clone()
    };
    let server = BackgroundServer::start(cfg, backend.clone())?;
    let url = server.url();
    let barrier = Barrier::new(clients);
    let runs: Vec<Result<ClientRun>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients)
            .map(|_| s.spawn(|| run_client(&url, request, args.warmup, args.requests, &barrier)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("client thread panicked")))
            })
            .collect()
    });
    server.stop().context("stopping the server")?;
    let runs = runs.into_iter().collect::<Result<Vec<_>>>()?;
    let start = runs.iter().map(|r| r.1).min().context("no clients")?;
    let end = runs.iter().map(|r| r.2).max().context("no clients")?;
    let mut lat: Vec<f64> = runs.iter().flat_map(|r| r.0.iter().map(|s| s.0)).collect();
    let mut pol: Vec<f64> = runs.iter().flat_map(|r| r.0.iter().map(|s| s.1)).collect();
    lat.sort_by(f64::total_cmp);
    pol.sort_by(f64::total_cmp);
    // batch sizes of the timed phase are mixed with warm-up ones; all are the same load
    let batches = std::mem::take(&mut *backend.batches.lock().unwrap_or_else(|e| e.into_inner()));
    Ok(Row {
        batching,
        clients,
        requests: lat.len(),
        p50_ms: percentile(&lat, 0.5),
        p99_ms: percentile(&lat, 0.99),
        mean_ms: lat.iter().sum::<f64>() / lat.len().max(1) as f64,
        throughput_rps: lat.len() as f64 / (end - start).as_secs_f64(),
        policy_infer_p50_ms: percentile(&pol, 0.5),
        mean_batch: batches.iter().sum::<usize>() as f64 / batches.len().max(1) as f64,
    })
}

pub fn run(args: &ServeBenchArgs) -> Result<()> {
    let clients: Vec<usize> = args
        .clients
        .split(',')
        .map(|c| {
            c.trim()
                .parse::<usize>()
                .ok()
                .filter(|&n| n >= 1)
                .with_context(|| format!("--clients: `{c}` is not a positive number"))
        })
        .collect::<Result<_>>()?;
    if args.requests == 0 || args.max_batch == 0 || args.image_size < 28 {
        bail!("--requests and --max-batch must be at least 1, --image-size at least 28");
    }
    tch::set_num_threads(args.threads);
    let dir = train::checkpoint::resolve(&args.checkpoint)?;
    let loaded = LoadedPolicy::load(&dir, tch::Device::Cpu)?;
    let state_dim = loaded.policy.config.state_dim.unwrap_or(8) as usize;
    let obs = observation(args.image_size, state_dim);
    let base = server_config(&loaded);
    let request = ObservationSchema {
        image_size: None,
        ..ObservationSchema::libero()
    }
    .to_openpi(&obs)
    .map_err(anyhow::Error::msg)?;

    // baseline: the call the server's worker makes (wire images to frames, one batched
    // forward, unnormalise), on a thread of its own like the worker, same model and input
    let backend = Arc::new(CheckpointBackend::new(loaded, args.max_batch));
    let runs = args.requests.max(20);
    let (in_process, worker_threads) = std::thread::scope(|s| {
        s.spawn(|| {
            let batch = [obs.clone()];
            let t = time_runs(tch::Device::Cpu, args.warmup, runs, || {
                backend.infer(&batch).map(|_| ())
            });
            (t, tch::get_num_threads())
        })
        .join()
        .map_err(|_| anyhow::anyhow!("baseline thread panicked"))
    })?;
    let in_process = in_process.map_err(anyhow::Error::msg)?;
    let counting = Arc::new(Counting {
        inner: backend,
        batches: Mutex::new(Vec::new()),
    });
    let mut rows = Vec::new();
    for batching in [false, true] {
        for &n in &clients {
            let row = load_test(&base, counting.clone(), n, &request, args, batching)?;
            rows.push(row);
        }
    }

    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "policy server load test: {} on loopback, {cores} CPU cores, no GPU, libtorch {} threads ({worker_threads} on a worker thread), two {}x{} frames per request, {} timed requests per client",
        dir.display(),
        args.threads,
        args.image_size,
        args.image_size,
        args.requests
    );
    println!(
        "in-process (the server's policy call, same model and input, no server): median {:.2} ms (p10 {:.2}, p90 {:.2}) over {} runs",
        in_process.median_ms, in_process.p10_ms, in_process.p90_ms, in_process.runs
    );
    println!(
        "| batching | clients | p50 ms | p99 ms | throughput req/s | mean batch | policy p50 ms |"
    );
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {:.2} | {:.2} | {:.1} | {:.2} | {:.2} |",
            if r.batching {
                format!("max {}", args.max_batch)
            } else {
                "off".into()
            },
            r.clients,
            r.p50_ms,
            r.p99_ms,
            r.throughput_rps,
            r.mean_batch,
            r.policy_infer_p50_ms
        );
    }
    let single = rows
        .iter()
        .find(|r| !r.batching && r.clients == 1)
        .map(|r| (r.p50_ms, r.policy_infer_p50_ms));
    let overhead = single.map(|(p50, _)| p50 - in_process.median_ms);
    if let Some((p50, policy)) = single {
        println!(
            "server overhead, 1 client: p50 round trip {p50:.2} ms - in-process {:.2} ms = {:.2} ms ({:.2} ms of it outside the policy call the server timed)",
            in_process.median_ms,
            p50 - in_process.median_ms,
            p50 - policy
        );
    }
    for &n in &clients {
        let tp = |b: bool| {
            rows.iter()
                .find(|r| r.batching == b && r.clients == n)
                .map_or(f64::NAN, |r| r.throughput_rps)
        };
        println!(
            "{n} clients: batching / no batching throughput = {:.2}x",
            tp(true) / tp(false)
        );
    }
    if args.json {
        let summary = serde_json::json!({
            "checkpoint": dir,
            "cpu_cores": cores,
            "threads": args.threads,
            "worker_threads": worker_threads,
            "image_size": args.image_size,
            "max_batch": args.max_batch,
            "max_wait_ms": args.max_wait_ms,
            "in_process": in_process,
            "rows": rows,
            "overhead_ms": overhead,
        });
        println!("{summary}");
    }
    Ok(())
}
