//! The data-parallel worker process: joins a job, trains with `trainer`, reports.
//!
//! For now it holds the launch-environment contract; joining the coordinator comes with the
//! coordinator issue.

pub mod launch_env;

pub use launch_env::LaunchEnv;

/// Errors of the worker.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A launcher variable is present but unusable.
    #[error("environment variable {name}={value}: {message}")]
    Env { name: String, value: String, message: String },
}
