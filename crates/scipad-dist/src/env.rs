//! The environment contracts of the engines that launch scipad, so no wrapper script is needed.
//!
//! | engine | rank | world size | coordinator |
//! | --- | --- | --- | --- |
//! | torchrun / PyTorch-style | `RANK` | `WORLD_SIZE` | `MASTER_ADDR`:`MASTER_PORT` |
//! | Kubeflow Trainer (PyTorch) | `PET_NODE_RANK` | `PET_NNODES` | `PET_MASTER_ADDR`:`PET_MASTER_PORT` |
//! | Slurm (`srun`) | `SLURM_PROCID` | `SLURM_NTASKS` | `SLURM_LAUNCH_NODE_IPADDR`:`MASTER_PORT` (steps of 2+ tasks) |
//! | Kubernetes Indexed Job | `JOB_COMPLETION_INDEX` | (flag) | (flag) |
//!
//! Explicit flags win over the environment; the first variable of a row that is set wins.
//!
//! Slurm has no coordinator variable. `srun` sets `SLURM_LAUNCH_NODE_IPADDR` to the node it
//! was run from, which is where a batch script starts `scipad-coord` before `srun
//! scipad-worker`; the port is `MASTER_PORT` (default [`crate::DEFAULT_PORT`]). A step of one
//! task is left alone, so `srun scipad-worker --data ...` still trains on its own.

use crate::error::{DistError, Result};

/// What the launcher told this process.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LaunchEnv {
    pub rank: Option<u32>,
    pub world_size: Option<u32>,
    /// `host:port` of the coordinator.
    pub coordinator: Option<String>,
}

const RANK_VARS: [&str; 4] = [
    "RANK",
    "PET_NODE_RANK",
    "SLURM_PROCID",
    "JOB_COMPLETION_INDEX",
];
const WORLD_VARS: [&str; 3] = ["WORLD_SIZE", "PET_NNODES", "SLURM_NTASKS"];

/// Reads the contracts through `get` (e.g. `|k| std::env::var(k).ok()`).
///
/// # Errors
/// A variable that is set but is not a non-negative integer, naming it.
pub fn read_launch_env(get: impl Fn(&str) -> Option<String>) -> Result<LaunchEnv> {
    let number = |vars: &[&str]| -> Result<Option<u32>> {
        for v in vars {
            if let Some(text) = get(v).filter(|t| !t.trim().is_empty()) {
                return text.trim().parse().map(Some).map_err(|_| {
                    DistError::Environment(format!("{v}={text:?} is not a non-negative integer"))
                });
            }
        }
        Ok(None)
    };
    let rank = number(&RANK_VARS)?;
    let world_size = number(&WORLD_VARS)?;
    let mut coordinator = None;
    for (host, port) in [
        ("MASTER_ADDR", "MASTER_PORT"),
        ("PET_MASTER_ADDR", "PET_MASTER_PORT"),
    ] {
        if let Some(h) = get(host).filter(|h| !h.is_empty()) {
            let p = get(port).unwrap_or_else(|| crate::DEFAULT_PORT.to_string());
            coordinator = Some(format!("{h}:{p}"));
            break;
        }
    }
    let slurm_tasks = get("SLURM_NTASKS").and_then(|n| n.trim().parse::<u32>().ok());
    if coordinator.is_none() && slurm_tasks.is_some_and(|n| n > 1) {
        if let Some(h) = get("SLURM_LAUNCH_NODE_IPADDR").filter(|h| !h.trim().is_empty()) {
            let p = get("MASTER_PORT").unwrap_or_else(|| crate::DEFAULT_PORT.to_string());
            coordinator = Some(format!("{}:{p}", h.trim()));
        }
    }
    Ok(LaunchEnv {
        rank,
        world_size,
        coordinator,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env<'a>(pairs: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            pairs
                .iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    }

    #[test]
    fn slurm_coordinator_is_the_srun_launch_node() {
        let step = [
            ("SLURM_PROCID", "3"),
            ("SLURM_NTASKS", "4"),
            ("SLURM_LAUNCH_NODE_IPADDR", "10.1.2.3"),
        ];
        let e = read_launch_env(env(&step)).unwrap();
        assert_eq!((e.rank, e.world_size), (Some(3), Some(4)));
        assert_eq!(e.coordinator.as_deref(), Some("10.1.2.3:29400"));
        let with_port = [&step[..], &[("MASTER_PORT", "29555")]].concat();
        let e = read_launch_env(env(&with_port)).unwrap();
        assert_eq!(e.coordinator.as_deref(), Some("10.1.2.3:29555"));
        // MASTER_ADDR (set by the script or the user) wins.
        let explicit = [&step[..], &[("MASTER_ADDR", "head")]].concat();
        let e = read_launch_env(env(&explicit)).unwrap();
        assert_eq!(e.coordinator.as_deref(), Some("head:29400"));
    }

    #[test]
    fn single_task_slurm_step_trains_alone() {
        let e = read_launch_env(env(&[
            ("SLURM_PROCID", "0"),
            ("SLURM_NTASKS", "1"),
            ("SLURM_LAUNCH_NODE_IPADDR", "10.1.2.3"),
        ]))
        .unwrap();
        assert_eq!(e.coordinator, None);
    }
}
