//! What a launcher tells a worker through the environment: torchrun (`RANK`, `WORLD_SIZE`,
//! `LOCAL_RANK`, `MASTER_ADDR`, `MASTER_PORT`), Slurm (`SLURM_PROCID`, `SLURM_LOCALID`,
//! `SLURM_NTASKS`, `SLURM_NODEID`) or a Kubernetes Indexed Job (`JOB_COMPLETION_INDEX`).
//! The first variable present wins, in that order.

use crate::Error;

/// Placement hints from the launcher; every field is optional.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LaunchEnv {
    pub rank: Option<usize>,
    pub world_size: Option<usize>,
    pub local_rank: Option<usize>,
    pub node_rank: Option<usize>,
    /// `host:port` of the coordinator.
    pub coordinator: Option<String>,
}

impl LaunchEnv {
    /// Read from the process environment.
    pub fn from_process() -> Result<Self, Error> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// Read through `lookup` (testable without touching the process environment).
    pub fn from_lookup(lookup: impl Fn(&str) -> Option<String>) -> Result<Self, Error> {
        let number = |names: &[&str]| -> Result<Option<usize>, Error> {
            for &name in names {
                if let Some(value) = lookup(name) {
                    return value.trim().parse().map(Some).map_err(|_| Error::Env {
                        name: name.into(),
                        value: value.clone(),
                        message: "not a non-negative integer".into(),
                    });
                }
            }
            Ok(None)
        };
        let coordinator = match (lookup("MASTER_ADDR"), lookup("MASTER_PORT")) {
            (Some(addr), Some(port)) => Some(format!("{addr}:{port}")),
            (Some(addr), None) => Some(addr),
            _ => None,
        };
        Ok(LaunchEnv {
            rank: number(&["RANK", "SLURM_PROCID"])?,
            world_size: number(&["WORLD_SIZE", "SLURM_NTASKS"])?,
            local_rank: number(&["LOCAL_RANK", "SLURM_LOCALID"])?,
            node_rank: number(&["GROUP_RANK", "NODE_RANK", "SLURM_NODEID", "JOB_COMPLETION_INDEX"])?,
            coordinator,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let map: HashMap<String, String> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        move |k| map.get(k).cloned()
    }

    #[test]
    fn torchrun_variables_win_over_slurm_ones() {
        let e = LaunchEnv::from_lookup(env(&[
            ("RANK", "5"),
            ("SLURM_PROCID", "9"),
            ("WORLD_SIZE", "32"),
            ("SLURM_LOCALID", "3"),
            ("SLURM_NODEID", "1"),
            ("MASTER_ADDR", "10.0.0.1"),
            ("MASTER_PORT", "29500"),
        ]))
        .unwrap();
        assert_eq!(e.rank, Some(5));
        assert_eq!(e.world_size, Some(32));
        assert_eq!(e.local_rank, Some(3));
        assert_eq!(e.node_rank, Some(1));
        assert_eq!(e.coordinator.as_deref(), Some("10.0.0.1:29500"));
    }

    #[test]
    fn a_malformed_variable_is_named() {
        let err = LaunchEnv::from_lookup(env(&[("LOCAL_RANK", "x")])).unwrap_err().to_string();
        assert!(err.contains("LOCAL_RANK=x"), "{err}");
        assert_eq!(LaunchEnv::from_lookup(env(&[])).unwrap(), LaunchEnv::default());
    }
}
