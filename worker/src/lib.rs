//! The data-parallel worker process: joins a job through the coordinator, trains with
//! `trainer` over the TCP ring, heartbeats, and rejoins when a generation ends.
//!
//! - [`launch_env`]: what Slurm, Kubernetes or torchrun tell a worker through the environment;
//! - [`session`]: register → train → rejoin, with the heartbeat task.

pub mod launch_env;
pub mod session;

pub use launch_env::LaunchEnv;
pub use session::{WorkerOptions, hostname, run};

/// Errors of the worker.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A launcher variable is present but unusable.
    #[error("environment variable {name}={value}: {message}")]
    Env { name: String, value: String, message: String },
    /// The coordinator could not be reached, or stopped answering.
    #[error("{0}")]
    Coordinator(String),
    /// The coordinator refused this worker (wrong token).
    #[error("{0}")]
    Refused(String),
    /// The job ended (failed, timed out, or finished without this worker).
    #[error("the job ended: {0}")]
    JobEnded(String),
    /// Training failed in a way that is not a generation change.
    #[error(transparent)]
    Train(#[from] trainer::Error),
}
