//! The environment contracts of the engines that launch scipad, so no wrapper script is needed.
//!
//! | engine | rank | world size | coordinator |
//! | --- | --- | --- | --- |
//! | torchrun / PyTorch-style | `RANK` | `WORLD_SIZE` | `MASTER_ADDR`:`MASTER_PORT` |
//! | Kubeflow Trainer (PyTorch) | `PET_NODE_RANK` | `PET_NNODES` | `PET_MASTER_ADDR`:`PET_MASTER_PORT` |
//! | Slurm | `SLURM_PROCID` | `SLURM_NTASKS` | (flag or `MASTER_ADDR`) |
//! | Kubernetes Indexed Job | `JOB_COMPLETION_INDEX` | (flag) | (flag) |
//!
//! Explicit flags win over the environment; the first variable of a row that is set wins.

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
    Ok(LaunchEnv {
        rank,
        world_size,
        coordinator,
    })
}
