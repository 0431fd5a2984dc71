//! Which rank this process is, read from its launcher's environment: torchrun's contract
//! (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `LOCAL_WORLD_SIZE`, `MASTER_ADDR`, `MASTER_PORT`,
//! `TORCHELASTIC_USE_AGENT_STORE`, `TORCHELASTIC_RESTART_COUNT`) or SLURM's (`SLURM_PROCID`,
//! `SLURM_NTASKS`, `SLURM_LOCALID`, `SLURM_NTASKS_PER_NODE` or `SLURM_TASKS_PER_NODE`, with `MASTER_ADDR` and
//! `MASTER_PORT` set by the job script). Neither present: a single process.

use crate::error::{DistError, Result};

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Launcher {
    Torchrun,
    Slurm,
}

/// One rank's place in a launched job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Launch {
    pub launcher: Launcher,
    pub rank: usize,
    pub world: usize,
    /// The rank on this node: the CUDA device it uses.
    pub local_rank: usize,
    pub local_world: usize,
    pub master_addr: String,
    pub master_port: u16,
    /// torchrun's agent hosts the TCPStore at the master address: every rank is a client.
    pub agent_store: bool,
    /// torchrun's elastic restart count (0 on the first attempt): stores keys apart per attempt.
    pub restart: u64,
}

impl Launch {
    /// This process's launch, from its environment; `None` when no launcher started it.
    pub fn from_env() -> Result<Option<Launch>> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// As [`Self::from_env`], reading variables through `var`.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<Launch>> {
        if var("RANK").is_some() || var("WORLD_SIZE").is_some() {
            return torchrun(&var).map(Some);
        }
        if var("SLURM_PROCID").is_some() {
            let tasks: usize = parse(&var, "SLURM_NTASKS")?;
            if tasks > 1 {
                return slurm(&var).map(Some);
            }
        }
        Ok(None)
    }
}

fn torchrun(var: &impl Fn(&str) -> Option<String>) -> Result<Launch> {
    let world: usize = parse(var, "WORLD_SIZE")?;
    let launch = Launch {
        launcher: Launcher::Torchrun,
        rank: parse(var, "RANK")?,
        world,
        local_rank: parse(var, "LOCAL_RANK")?,
        local_world: parse(var, "LOCAL_WORLD_SIZE")?,
        master_addr: required(var, "MASTER_ADDR")?,
        master_port: parse(var, "MASTER_PORT")?,
        agent_store: match var("TORCHELASTIC_USE_AGENT_STORE").as_deref() {
            None | Some("False") | Some("false") | Some("0") => false,
            Some("True") | Some("true") | Some("1") => true,
            Some(other) => {
                return Err(DistError::Launch(format!(
                    "TORCHELASTIC_USE_AGENT_STORE = {other:?}: expected True or False"
                )))
            }
        },
        restart: match var("TORCHELASTIC_RESTART_COUNT") {
            Some(_) => parse(var, "TORCHELASTIC_RESTART_COUNT")?,
            None => 0,
        },
    };
    check(launch)
}

fn slurm(var: &impl Fn(&str) -> Option<String>) -> Result<Launch> {
    let hint = "srun starts the ranks but not a rendezvous: export MASTER_ADDR=$(scontrol show \
                hostnames \"$SLURM_JOB_NODELIST\" | head -n1) and MASTER_PORT (e.g. 29500) in \
                the job script";
    let need = |name: &str| {
        var(name).ok_or_else(|| DistError::Launch(format!("{name} is not set; {hint}")))
    };
    let master_port = need("MASTER_PORT")?;
    let launch = Launch {
        launcher: Launcher::Slurm,
        rank: parse(var, "SLURM_PROCID")?,
        world: parse(var, "SLURM_NTASKS")?,
        local_rank: parse(var, "SLURM_LOCALID")?,
        // "4" or "4(x2)": tasks on each node (srun always sets the second; sbatch
        // --ntasks-per-node the first)
        local_world: match var("SLURM_NTASKS_PER_NODE") {
            Some(v) => tasks_per_node("SLURM_NTASKS_PER_NODE", &v)?,
            None => tasks_per_node(
                "SLURM_TASKS_PER_NODE",
                &required(var, "SLURM_TASKS_PER_NODE")?,
            )?,
        },
        master_addr: need("MASTER_ADDR")?,
        master_port: master_port.parse().map_err(|_| {
            DistError::Launch(format!(
                "MASTER_PORT = {master_port:?} is not a port number"
            ))
        })?,
        agent_store: false,
        restart: 0,
    };
    check(launch)
}

fn tasks_per_node(name: &str, v: &str) -> Result<usize> {
    let head = v.split(['(', ',']).next().unwrap_or(v);
    head.trim().parse().map_err(|_| {
        DistError::Launch(format!(
            "{name} = {v:?}: expected a count such as 4 or 4(x2)"
        ))
    })
}

fn check(l: Launch) -> Result<Launch> {
    if l.world == 0 || l.rank >= l.world {
        return Err(DistError::Launch(format!(
            "rank {} does not fit a world of {} processes",
            l.rank, l.world
        )));
    }
    if l.local_world == 0 || l.local_rank >= l.local_world {
        return Err(DistError::Launch(format!(
            "local rank {} does not fit {} processes per node",
            l.local_rank, l.local_world
        )));
    }
    Ok(l)
}

fn required(var: &impl Fn(&str) -> Option<String>, name: &str) -> Result<String> {
    var(name).ok_or_else(|| {
        DistError::Launch(format!(
            "{name} is not set, but the launcher set the others of its contract"
        ))
    })
}

fn parse<T: std::str::FromStr>(var: &impl Fn(&str) -> Option<String>, name: &str) -> Result<T> {
    let v = required(var, name)?;
    v.trim()
        .parse()
        .map_err(|_| DistError::Launch(format!("{name} = {v:?} is not a non-negative integer")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn vars(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    const TORCHRUN: &[(&str, &str)] = &[
        ("RANK", "1"),
        ("WORLD_SIZE", "4"),
        ("LOCAL_RANK", "1"),
        ("LOCAL_WORLD_SIZE", "2"),
        ("MASTER_ADDR", "10.0.0.1"),
        ("MASTER_PORT", "29500"),
        ("TORCHELASTIC_USE_AGENT_STORE", "True"),
        ("TORCHELASTIC_RESTART_COUNT", "2"),
    ];

    #[test]
    fn no_launcher_is_a_single_process() {
        assert_eq!(Launch::from_vars(vars(&[])).unwrap(), None);
        let one_task = vars(&[("SLURM_PROCID", "0"), ("SLURM_NTASKS", "1")]);
        assert_eq!(Launch::from_vars(one_task).unwrap(), None);
    }

    #[test]
    fn torchrun_contract() {
        let l = Launch::from_vars(vars(TORCHRUN)).unwrap().unwrap();
        assert_eq!(l.launcher, Launcher::Torchrun);
        assert_eq!((l.rank, l.world, l.local_rank, l.local_world), (1, 4, 1, 2));
        assert_eq!((l.master_addr.as_str(), l.master_port), ("10.0.0.1", 29500));
        assert!(l.agent_store);
        assert_eq!(l.restart, 2);
    }

    #[test]
    fn a_missing_or_bad_variable_is_named() {
        let without: Vec<_> = TORCHRUN
            .iter()
            .copied()
            .filter(|(k, _)| *k != "MASTER_PORT")
            .collect();
        let e = Launch::from_vars(vars(&without)).unwrap_err().to_string();
        assert!(e.contains("MASTER_PORT is not set"), "{e}");
        let mut bad = TORCHRUN.to_vec();
        bad[0] = ("RANK", "4");
        let e = Launch::from_vars(vars(&bad)).unwrap_err().to_string();
        assert!(e.contains("rank 4 does not fit a world of 4"), "{e}");
        bad[0] = ("RANK", "one");
        let e = Launch::from_vars(vars(&bad)).unwrap_err().to_string();
        assert!(e.contains("RANK = \"one\""), "{e}");
    }

    #[test]
    fn slurm_contract_needs_a_master_address() {
        let base = [
            ("SLURM_PROCID", "3"),
            ("SLURM_NTASKS", "8"),
            ("SLURM_LOCALID", "3"),
            ("SLURM_TASKS_PER_NODE", "4(x2)"),
        ];
        let e = Launch::from_vars(vars(&base)).unwrap_err().to_string();
        assert!(
            e.contains("MASTER_PORT is not set") && e.contains("scontrol"),
            "{e}"
        );
        let mut full = base.to_vec();
        full.extend([("MASTER_ADDR", "node01"), ("MASTER_PORT", "29511")]);
        let l = Launch::from_vars(vars(&full)).unwrap().unwrap();
        assert_eq!(l.launcher, Launcher::Slurm);
        assert_eq!((l.rank, l.world, l.local_rank, l.local_world), (3, 8, 3, 4));
        assert!(!l.agent_store);
    }
}
