//! Two ranks on Gloo: every collective against the value it must give, under both rendezvous —
//! rank 0 hosting the TCPStore (as under SLURM), and torchrun's agent hosting it (`python -m
//! torch.distributed.run --no-python`, with the project venv's torch). Then a rank that dies
//! mid-job: the survivor's error names it.
//!
//! The test binary is its own rank program: started with `RANK` set it runs one rank's part and
//! exits with its status; started plainly it launches the ranks and checks their exits.

use dist::{Dist, ReduceOp};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

const TIMEOUT: Duration = Duration::from_secs(30);

/// One test: given the path of this binary, which it starts as ranks.
type Test = fn(&std::path::Path) -> Result<(), String>;

fn main() {
    if std::env::var("RANK").is_ok() {
        let role = std::env::var("DIST_TEST_ROLE").unwrap_or_default();
        let code = match rank_main(&role) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("{e}");
                1
            }
        };
        std::process::exit(code);
    }
    let exe = std::env::current_exe().expect("the test binary's path");
    let tests: [(&str, Test); 3] = [
        ("collectives, rank 0 hosting the store", own_store),
        ("collectives under torchrun", under_torchrun),
        ("a rank that dies is named", dead_rank),
    ];
    let mut failed = 0;
    for (name, test) in tests {
        match test(&exe) {
            Ok(()) => println!("test {name} ... ok"),
            Err(e) => {
                failed += 1;
                println!("test {name} ... FAILED\n{e}");
            }
        }
    }
    if failed > 0 {
        std::process::exit(1);
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn spawn_ranks(exe: &std::path::Path, role: &str) -> Vec<std::process::Child> {
    let port = free_port().to_string();
    (0..2)
        .map(|rank| {
            Command::new(exe)
                .envs([
                    ("RANK", rank.to_string()),
                    ("WORLD_SIZE", "2".into()),
                    ("LOCAL_RANK", rank.to_string()),
                    ("LOCAL_WORLD_SIZE", "2".into()),
                    ("MASTER_ADDR", "127.0.0.1".into()),
                    ("MASTER_PORT", port.clone()),
                    ("DIST_TEST_ROLE", role.into()),
                ])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("starting a rank")
        })
        .collect()
}

fn own_store(exe: &std::path::Path) -> Result<(), String> {
    for (rank, child) in spawn_ranks(exe, "collectives").into_iter().enumerate() {
        let out = child.wait_with_output().map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(format!(
                "rank {rank} exited {}: {}",
                out.status,
                String::from_utf8_lossy(&out.stderr)
            ));
        }
    }
    Ok(())
}

fn under_torchrun(exe: &std::path::Path) -> Result<(), String> {
    let python = std::env::var("PYTHON_SYS_EXECUTABLE")
        .map_err(|_| "PYTHON_SYS_EXECUTABLE (the venv's python; `./x` sets it) is not set")?;
    let out = Command::new(python)
        .args(["-m", "torch.distributed.run", "--nproc-per-node", "2"])
        .arg(format!("--master-port={}", free_port()))
        .arg("--no-python")
        .arg(exe)
        .env("DIST_TEST_ROLE", "torchrun")
        .output()
        .map_err(|e| format!("starting torchrun: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "torchrun exited {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(())
}

fn dead_rank(exe: &std::path::Path) -> Result<(), String> {
    let start = Instant::now();
    let mut outs = Vec::new();
    for child in spawn_ranks(exe, "dies") {
        outs.push(child.wait_with_output().map_err(|e| e.to_string())?);
    }
    let survivor = String::from_utf8_lossy(&outs[0].stderr).to_string();
    if outs[0].status.success() {
        return Err("rank 0 exited 0 although rank 1 died".into());
    }
    if !survivor.contains("rank 0 of 2: all_reduce failed")
        || !survivor.contains("rank 1 stopped responding")
    {
        return Err(format!("rank 0's error does not name rank 1: {survivor}"));
    }
    if start.elapsed() > TIMEOUT + Duration::from_secs(15) {
        return Err(format!("the survivor took {:?} to stop", start.elapsed()));
    }
    Ok(())
}

fn rank_main(role: &str) -> Result<(), String> {
    let d = Dist::from_env(Device::Cpu, TIMEOUT).map_err(|e| e.to_string())?;
    let g = d.group().ok_or("a world of 2 has a process group")?;
    let rank = d.rank();
    if d.world() != 2 {
        return Err(format!("world {}", d.world()));
    }
    if role == "torchrun" && !d.launch().is_some_and(|l| l.agent_store) {
        return Err("under torchrun the agent hosts the store".into());
    }
    if role == "dies" {
        let t = Tensor::ones([4], (Kind::Float, Device::Cpu));
        g.all_reduce(&[t.shallow_clone()], ReduceOp::Sum)
            .map_err(|e| e.to_string())?;
        if rank == 1 {
            std::process::exit(3);
        }
        std::thread::sleep(Duration::from_millis(300));
        return g
            .all_reduce(&[t], ReduceOp::Sum)
            .map_err(|e| d.explain(e).to_string());
    }
    let r = rank as f64;
    let check = |what: &str, got: &Tensor, want: &[f32]| -> Result<(), String> {
        let got: Vec<f32> =
            Vec::try_from(got.flatten(0, -1)).map_err(|e: tch::TchError| e.to_string())?;
        if got != want {
            return Err(format!(
                "rank {rank}: {what} gave {got:?}, expected {want:?}"
            ));
        }
        Ok(())
    };
    let err = |e: dist::DistError| e.to_string();
    // all-reduce, one tensor and coalesced
    let a = Tensor::from_slice(&[1.0f32, 2.0]) + r;
    g.all_reduce(&[a.shallow_clone()], ReduceOp::Sum)
        .map_err(err)?;
    check("all_reduce sum", &a, &[3.0, 5.0])?;
    let (b, c) = (
        Tensor::from_slice(&[r as f32]),
        Tensor::from_slice(&[10.0f32 * r as f32, 1.0]),
    );
    g.all_reduce(&[b.shallow_clone(), c.shallow_clone()], ReduceOp::Avg)
        .map_err(err)?;
    check("coalesced avg", &b, &[0.5])?;
    check("coalesced avg", &c, &[5.0, 1.0])?;
    let m = Tensor::from_slice(&[r as f32, -(r as f32)]);
    g.all_reduce(&[m.shallow_clone()], ReduceOp::Max)
        .map_err(err)?;
    check("all_reduce max", &m, &[1.0, 0.0])?;
    // buckets of one tensor each give the same sums
    let ts: Vec<Tensor> = (0..5)
        .map(|i| Tensor::from_slice(&[i as f32 + r as f32; 3]))
        .collect();
    g.all_reduce_bucketed(&ts, ReduceOp::Sum, 12).map_err(err)?;
    for (i, t) in ts.iter().enumerate() {
        check("bucketed", t, &[2.0 * i as f32 + 1.0; 3])?;
    }
    // bucketed broadcast from rank 1 and reduce into rank 0: several tensors flattened per
    // bucket, one larger than a bucket, one not contiguous
    let shapes: [&[i64]; 4] = [&[2], &[3, 2], &[1], &[4]];
    let ts: Vec<Tensor> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| Tensor::ones(*s, (Kind::Float, Device::Cpu)) * (10.0 * r + i as f64))
        .collect();
    let transposed = Tensor::ones([2, 3], (Kind::Float, Device::Cpu)).tr() * (r + 1.0);
    let mut all: Vec<Tensor> = ts.iter().map(|t| t.shallow_clone()).collect();
    all.push(transposed.shallow_clone());
    g.broadcast_bucketed(&all, 1, 32).map_err(err)?;
    for (i, t) in ts.iter().enumerate() {
        check("broadcast_bucketed", t, &vec![10.0 + i as f32; t.numel()])?;
    }
    check("broadcast_bucketed (strided)", &transposed, &[2.0; 6])?;
    g.reduce_bucketed(&all, 0, ReduceOp::Sum, 32).map_err(err)?;
    if rank == 0 {
        for (i, t) in ts.iter().enumerate() {
            check(
                "reduce_bucketed",
                t,
                &vec![2.0 * (10.0 + i as f32); t.numel()],
            )?;
        }
        check("reduce_bucketed (strided)", &transposed, &[4.0; 6])?;
    }
    // broadcast from rank 1
    let x = Tensor::from_slice(&[r as f32 + 7.0]);
    g.broadcast(&[x.shallow_clone()], 1).map_err(err)?;
    check("broadcast", &x, &[8.0])?;
    // reduce to rank 1
    let y = Tensor::from_slice(&[2.0f32]);
    g.reduce(&y, 1, ReduceOp::Sum).map_err(err)?;
    if rank == 1 {
        check("reduce", &y, &[4.0])?;
    }
    // all-gather and reduce-scatter
    let outs: Vec<Tensor> = (0..2)
        .map(|_| Tensor::zeros([2], (Kind::Float, Device::Cpu)))
        .collect();
    g.all_gather(
        &outs,
        &(Tensor::ones([2], (Kind::Float, Device::Cpu)) * (r + 1.0)),
    )
    .map_err(err)?;
    check("all_gather[0]", &outs[0], &[1.0, 1.0])?;
    check("all_gather[1]", &outs[1], &[2.0, 2.0])?;
    let ins: Vec<Tensor> = (0..2)
        .map(|k| Tensor::from_slice(&[k as f32 + 10.0 * r as f32]))
        .collect();
    let out = Tensor::zeros([1], (Kind::Float, Device::Cpu));
    g.reduce_scatter(&out, &ins, ReduceOp::Sum).map_err(err)?;
    check("reduce_scatter", &out, &[2.0 * r as f32 + 10.0])?;
    // every rank's value, in rank order
    let v = g.gather_values(100 + rank as i64).map_err(err)?;
    if v != [100, 101] {
        return Err(format!("gather_values gave {v:?}"));
    }
    // a wrong count of per-rank tensors is an error naming the operation
    let e = g.all_gather(&outs[..1], &out).unwrap_err().to_string();
    if !e.contains("all_gather") || !e.contains("one per rank needs 2") {
        return Err(format!("bad all_gather error: {e}"));
    }
    g.barrier().map_err(err)?;
    Ok(())
}
