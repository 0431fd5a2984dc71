//! `dualcot bench serve`: load test of the policy server on loopback. N concurrent clients
//! (blocking openpi-protocol clients, one thread each) send the same LIBERO-shaped observation
//! to an in-process server running a checkpoint, with server-side batching off (max batch 1) and
//! on; reported: p50/p99 round-trip latency, throughput and the mean batch the policy ran. The
//! server's overhead is measured against the in-process call the server makes (same model, same
//! input), alternating one in-process call and one round trip so that drift in the machine's
//! load hits both alike.

use crate::serve_cmd::{server_config, CheckpointBackend};
use anyhow::{bail, Context, Result};
use numeric::quantile::quantile_sorted;
use runtime::loaded::LoadedPolicy;
use serve::{
    ActionChunk, BackgroundServer, Client, Image, Observation, ObservationSchema, PolicyBackend,
    SessionState, Value,
};
use std::path::PathBuf;
use std::sync::{Arc, Barrier, Mutex};
use std::time::{Duration, Instant};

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
    /// Runs of every configuration (interleaved).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Untimed requests per client first (and untimed pairs before the overhead pairs).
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
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Weights and compute dtype of the served policy: f32 or bf16.
    #[arg(long, default_value = "f32")]
    dtype: String,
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
    fn open_session(&self) -> SessionState {
        self.inner.open_session()
    }
    fn infer(
        &self,
        batch: &[Observation],
        sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        if let Ok(mut b) = self.batches.lock() {
            b.push(batch.len());
        }
        self.inner.infer(batch, sessions)
    }
}

/// A fixed observation in the checkpoint's layout: a gradient frame per camera, a state when
/// it takes one, an instruction.
fn observation(size: usize, schema: &ObservationSchema) -> Observation {
    let frame = |name: &str, phase: usize| Image {
        name: name.into(),
        height: size,
        width: size,
        rgb: (0..size * size * 3)
            .map(|i| ((i / 3 * 7 + i % 3 * 50 + phase) % 256) as u8)
            .collect(),
    };
    Observation {
        images: (schema.image_keys.iter().enumerate())
            .map(|(i, key)| frame(key, 90 * i))
            .collect(),
        state: schema
            .state_dim
            .map(|dim| (0..dim).map(|d| 0.05 * d as f32).collect()),
        prompt: "put the red block on the plate".into(),
    }
}

#[derive(serde::Serialize)]
struct Row {
    batching: bool,
    clients: usize,
    requests: usize,
    repeats: usize,
    p50_ms: f64,
    p99_ms: f64,
    mean_ms: f64,
    /// Median over the repeats.
    throughput_rps: f64,
    throughput_range: [f64; 2],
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
    on_start: impl Fn(),
) -> Result<ClientRun> {
    let warmed = (|| -> Result<Client> {
        let mut c = Client::connect(url, None, Duration::from_secs(300))?;
        for _ in 0..warmup {
            c.infer(request)?;
        }
        Ok(c)
    })();
    // every client reaches the barriers, even one that failed, so none waits forever; between
    // them one client resets the batch log, so it holds the timed phase only
    if start.wait().is_leader() {
        on_start();
    }
    start.wait();
    let mut c = warmed?;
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
) -> Result<Repeat> {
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
            .map(|_| {
                s.spawn(|| {
                    let reset = || backend.batches.lock().map(|mut b| b.clear()).unwrap_or(());
                    run_client(&url, request, args.warmup, args.requests, &barrier, reset)
                })
            })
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
    let latencies: Vec<f64> = runs.iter().flat_map(|r| r.0.iter().map(|s| s.0)).collect();
    let policy: Vec<f64> = runs.iter().flat_map(|r| r.0.iter().map(|s| s.1)).collect();
    let batches = std::mem::take(&mut *backend.batches.lock().unwrap_or_else(|e| e.into_inner()));
    Ok(Repeat {
        throughput: latencies.len() as f64 / (end - start).as_secs_f64(),
        latencies,
        policy,
        batches,
    })
}

/// One run of one configuration.
struct Repeat {
    latencies: Vec<f64>,
    policy: Vec<f64>,
    throughput: f64,
    batches: Vec<usize>,
}

/// Latencies pooled over the repeats; throughput: the median repeat's (and the range).
fn row(batching: bool, clients: usize, repeats: &[Repeat]) -> Row {
    let mut lat: Vec<f64> = repeats.iter().flat_map(|r| r.latencies.clone()).collect();
    let mut pol: Vec<f64> = repeats.iter().flat_map(|r| r.policy.clone()).collect();
    let mut tp: Vec<f64> = repeats.iter().map(|r| r.throughput).collect();
    let batches: Vec<usize> = repeats.iter().flat_map(|r| r.batches.clone()).collect();
    for v in [&mut lat, &mut pol, &mut tp] {
        v.sort_by(f64::total_cmp);
    }
    Row {
        batching,
        clients,
        requests: lat.len(),
        repeats: repeats.len(),
        p50_ms: quantile_sorted(&lat, 0.5),
        p99_ms: quantile_sorted(&lat, 0.99),
        mean_ms: lat.iter().sum::<f64>() / lat.len().max(1) as f64,
        throughput_rps: quantile_sorted(&tp, 0.5),
        throughput_range: [tp[0], tp[tp.len() - 1]],
        policy_infer_p50_ms: quantile_sorted(&pol, 0.5),
        mean_batch: batches.iter().sum::<usize>() as f64 / batches.len().max(1) as f64,
    }
}

#[derive(serde::Serialize)]
struct Overhead {
    pairs: usize,
    in_process_ms: f64,
    round_trip_ms: f64,
    /// Median of (round trip - in-process) over the pairs.
    overhead_ms: f64,
    /// Median of (round trip - the server-reported policy time).
    outside_policy_ms: f64,
    /// libtorch intra-op threads on the in-process thread (as on the server's worker).
    threads: i32,
}

/// One client, no batching: alternately the server's policy call made in-process (wire images
/// to frames, one forward, unnormalise; on a thread of its own, like the server's worker) and
/// one round trip through the server, same model and input.
fn overhead_pairs(
    base: &serve::ServerConfig,
    backend: &Arc<CheckpointBackend>,
    obs: &Observation,
    request: &Value,
    args: &ServeBenchArgs,
) -> Result<Overhead> {
    let cfg = serve::ServerConfig {
        host: "127.0.0.1".into(),
        port: 0,
        max_batch: 1,
        request_timeout_s: 600.0,
        ..base.clone()
    };
    let server = BackgroundServer::start(cfg, backend.clone())?;
    let mut client = Client::connect(&server.url(), None, Duration::from_secs(300))?;
    let batch = [obs.clone()];
    // the in-process calls sample from a connection state of their own, as a client would
    let sessions = [backend.open_session()];
    let pairs = args.requests.max(20);
    let result = std::thread::scope(|s| {
        s.spawn(|| -> Result<Overhead> {
            let mut local = Vec::with_capacity(pairs);
            let mut remote = Vec::with_capacity(pairs);
            let mut diff = Vec::with_capacity(pairs);
            let mut outside = Vec::with_capacity(pairs);
            // a pause before each call: libtorch's intra-op threads of the other thread's
            // pool spin for a while after a call; both halves start with them parked
            let settle = || std::thread::sleep(Duration::from_millis(5));
            for i in 0..args.warmup + pairs {
                settle();
                let t = Instant::now();
                backend
                    .infer(&batch, &sessions)
                    .map_err(anyhow::Error::msg)?;
                let l = t.elapsed().as_secs_f64() * 1e3;
                settle();
                let t = Instant::now();
                let reply = client.infer(request)?;
                let r = t.elapsed().as_secs_f64() * 1e3;
                client.actions(&reply)?;
                let policy = reply
                    .get("policy_timing")
                    .and_then(|p| p.get("infer_ms"))
                    .and_then(Value::as_f64)
                    .unwrap_or(f64::NAN);
                if i >= args.warmup {
                    local.push(l);
                    remote.push(r);
                    diff.push(r - l);
                    outside.push(r - policy);
                }
            }
            for v in [&mut local, &mut remote, &mut diff, &mut outside] {
                v.sort_by(f64::total_cmp);
            }
            Ok(Overhead {
                pairs,
                in_process_ms: quantile_sorted(&local, 0.5),
                round_trip_ms: quantile_sorted(&remote, 0.5),
                overhead_ms: quantile_sorted(&diff, 0.5),
                outside_policy_ms: quantile_sorted(&outside, 0.5),
                threads: tch::get_num_threads(),
            })
        })
        .join()
        .map_err(|_| anyhow::anyhow!("overhead thread panicked"))?
    });
    client.close();
    server.stop().context("stopping the server")?;
    result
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
    if args.requests == 0 || args.repeats == 0 || args.max_batch == 0 || args.image_size < 28 {
        bail!("--requests, --repeats and --max-batch must be at least 1, --image-size at least 28");
    }
    tch::set_num_threads(args.threads);
    let dir = runtime::checkpoint::resolve(&args.checkpoint)?;
    let loaded = LoadedPolicy::load_as(
        &dir,
        models::pipeline::parse_device(&args.device)?,
        models::pipeline::parse_dtype(&args.dtype)?,
    )?;
    let base = server_config(&loaded.inputs, &[])?;
    let obs = observation(args.image_size, &base.schema);
    let request = base.schema.to_openpi(&obs).map_err(anyhow::Error::msg)?;
    let backend = Arc::new(CheckpointBackend::new(
        loaded,
        base.schema.clone(),
        args.max_batch,
        None,
    ));

    let overhead = overhead_pairs(&base, &backend, &obs, &request, args)?;
    let counting = Arc::new(Counting {
        inner: backend,
        batches: Mutex::new(Vec::new()),
    });
    // configurations interleaved, repeated: drift in the machine's load spreads over all
    let configs: Vec<(bool, usize)> = [false, true]
        .iter()
        .flat_map(|&b| clients.iter().map(move |&n| (b, n)))
        .collect();
    let mut repeats: Vec<Vec<Repeat>> = configs.iter().map(|_| Vec::new()).collect();
    for _ in 0..args.repeats {
        for (i, &(batching, n)) in configs.iter().enumerate() {
            let r = load_test(&base, counting.clone(), n, &request, args, batching)?;
            repeats[i].push(r);
        }
    }
    let rows: Vec<Row> = configs
        .iter()
        .zip(&repeats)
        .map(|(&(b, n), r)| row(b, n, r))
        .collect();

    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!(
        "policy server on loopback: {}, {cores} CPU cores, no GPU, libtorch {} threads ({} on a worker thread), two {}x{} frames per request",
        dir.display(),
        args.threads,
        overhead.threads,
        args.image_size,
        args.image_size,
    );
    println!(
        "server overhead, 1 client, {} alternating pairs: round trip median {:.2} ms, in-process median {:.2} ms, median paired difference {:.2} ms ({:.2} ms outside the policy call the server timed)",
        overhead.pairs,
        overhead.round_trip_ms,
        overhead.in_process_ms,
        overhead.overhead_ms,
        overhead.outside_policy_ms
    );
    println!(
        "{} timed requests per client, {} interleaved repeats (latencies pooled, throughput: median repeat):",
        args.requests, args.repeats
    );
    println!(
        "| batching | clients | p50 ms | p99 ms | throughput req/s (range) | mean batch | policy p50 ms |"
    );
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        let mode = if r.batching {
            format!("max {}", args.max_batch)
        } else {
            "off".into()
        };
        println!(
            "| {mode} | {} | {:.2} | {:.2} | {:.1} ({:.1}-{:.1}) | {:.2} | {:.2} |",
            r.clients,
            r.p50_ms,
            r.p99_ms,
            r.throughput_rps,
            r.throughput_range[0],
            r.throughput_range[1],
            r.mean_batch,
            r.policy_infer_p50_ms
        );
    }
    for &n in &clients {
        let tp = |b: bool| {
            rows.iter()
                .find(|r| r.batching == b && r.clients == n)
                .map_or(f64::NAN, |r| r.throughput_rps)
        };
        println!(
            "{n} clients: throughput with / without batching = {:.2}x",
            tp(true) / tp(false)
        );
    }
    if args.json {
        let summary = serde_json::json!({
            "checkpoint": dir,
            "cpu_cores": cores,
            "threads": args.threads,
            "image_size": args.image_size,
            "max_batch": args.max_batch,
            "max_wait_ms": args.max_wait_ms,
            "repeats": args.repeats,
            "overhead": overhead,
            "rows": rows,
        });
        println!("{summary}");
    }
    Ok(())
}
