//! Job: the `dualcot` command line.
//!
//! `dualcot`: the command-line entry point. Parsing and wiring only; the work is done by the
//! library crates.

mod assets;
mod bench;
mod bench_da3;
mod bench_device;
mod bench_latency;
mod bench_loader;
mod bench_reference;
mod bench_serve;
mod bench_train;
mod bench_train_ranks;
mod bench_train_settings;
mod data_cmd;
mod demo;
mod doctor;
mod explain_cmd;
mod init_cmd;
mod probe_cmd;
mod probe_position;
mod serve_cmd;
mod sim_cmd;
mod sim_policy;
mod sim_record;
mod sim_remote;
mod sim_trace;
mod teacher_features;
mod train_cmd;
mod vlm_forward;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "dualcot",
    version,
    about = "DualCoT-VLA in Rust: train, serve and inspect a vision-language-action policy"
)]
struct Cli {
    /// A dualcot checkout, for the Python reference scripts of `bench … --reference` (default:
    /// the checkout this binary was built from).
    #[arg(long, value_name = "DIR")]
    repo: Option<std::path::PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the offline end-to-end job on the embedded defaults.
    Demo(demo::DemoArgs),
    /// Train a DualCoT-VLA policy on a LeRobot dataset.
    Train(train_cmd::TrainArgs),
    /// Write a randomly initialised policy checkpoint (tests, serving smoke tests, benchmarks).
    Init(init_cmd::InitArgs),
    /// Serve a checkpoint over the openpi websocket protocol.
    Serve(serve_cmd::ServeArgs),
    /// Run a Qwen3-VL checkpoint on one image + prompt and save the tensors.
    VlmForward(vlm_forward::Args),
    /// LeRobot datasets.
    Data {
        #[command(subcommand)]
        which: data_cmd::DataCommand,
    },
    /// The embedded tabletop benchmark: render, eval, record, tasks, bench.
    Sim {
        #[command(subcommand)]
        cmd: sim_cmd::SimCommand,
    },
    /// One image through a visual-CoT teacher (DA3 or depth), features to a file.
    TeacherFeatures(teacher_features::Args),
    /// Show what a checkpoint's CoT streams carry: decoded CoT text and probe depth (PNG + page).
    Explain(explain_cmd::ExplainArgs),
    /// The depth probe on a checkpoint's frozen visual CoT: train, eval.
    Probe {
        #[command(subcommand)]
        cmd: probe_cmd::ProbeCommand,
    },
    /// What this machine gives dualcot: libtorch, its CUDA backend, devices, cuDNN, NCCL.
    Doctor(doctor::DoctorArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: bench::Which,
    },
}

fn main() {
    // `dualcot ... | head` should end quietly like other Unix tools, not panic on a closed pipe
    #[cfg(unix)]
    // SAFETY: restoring the default action of one signal before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_target(false)
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// libtorch frees and re-allocates the same activation buffers every step. By default glibc
/// hands blocks over 128 KiB back to the kernel (and lowers the heap top), so each step pays
/// for zeroed fresh pages again: a 2,200-step demo took 25 million page faults. Keeping freed
/// memory for reuse cut the page faults of `bench train` (demo config) 4-5x and its system
/// time 2-2.5x; its step time moved less than the machine's noise.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

fn run(cli: Cli) -> Result<()> {
    if let Some(dir) = cli.repo {
        assets::set_repo(dir);
    }
    match cli.command {
        Command::Demo(args) => demo::run(&args),
        Command::VlmForward(args) => vlm_forward::run(&args),
        Command::Train(args) => train_cmd::run(&args),
        Command::Init(args) => init_cmd::run(&args),
        Command::Serve(args) => serve_cmd::run(&args),
        Command::Bench { which } => bench::run(which),
        Command::Data { which } => data_cmd::run(which),
        Command::Sim { cmd } => sim_cmd::run(cmd),
        Command::TeacherFeatures(args) => teacher_features::run(&args),
        Command::Explain(args) => explain_cmd::run(&args),
        Command::Probe { cmd } => probe_cmd::run(cmd),
        Command::Doctor(args) => doctor::run(&args),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_eval_defaults_are_the_demos_evaluation() {
        let parse = |args: &[&str]| Cli::try_parse_from(args).unwrap().command;
        let Command::Demo(demo) = parse(&["dualcot", "demo"]) else {
            panic!("not the demo")
        };
        let Command::Sim {
            cmd:
                sim_cmd::SimCommand::Eval {
                    episodes,
                    seed,
                    replan,
                    ensemble,
                    batch,
                    res,
                    max_steps,
                    suite,
                    ..
                },
        } = parse(&["dualcot", "sim", "eval"])
        else {
            panic!("not sim eval")
        };
        assert_eq!(episodes, demo.eval_episodes);
        // the demo evaluates from the initial states after its demonstrations'
        assert_eq!(seed, demo.seed + demo.episodes_per_task as u64);
        assert_eq!(replan, demo.replan);
        assert_eq!(ensemble, demo.ensemble);
        assert_eq!(batch, sim::eval::protocol::BATCH);
        assert_eq!(res, demo.resolution);
        assert_eq!(max_steps, demo.eval_max_steps);
        assert_eq!(suite, "all");
    }
}
