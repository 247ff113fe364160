//! The job coordinator: admits workers, assigns ranks and the ring order, watches heartbeats,
//! ends a generation when a worker is lost and starts the next one from the last committed
//! checkpoint, reports status and Prometheus metrics. This crate holds no model code.
//!
//! - [`job`]: the state and its rules (pure, unit-tested with time passed in);
//! - [`service`]: that state behind the gRPC service of `proto/coordinator.proto`;
//! - [`metrics`]: the Prometheus text endpoint;
//! - [`ranks`]: rank assignment with a node's workers adjacent in the ring;
//! - [`accept`]: the accept loops of both listeners, which idle or slow clients cannot stall.

pub mod accept;
pub mod job;
pub mod metrics;
pub mod ranks;
pub mod service;

pub use job::{Job, JobSpec, Phase};
pub use ranks::{RankAssignment, WorkerSlot, assign_ranks};
pub use service::{CoordinatorHandle, ResumeFrom, ServeOptions, TlsIdentity, serve};

/// The generated protocol types and gRPC client/server.
pub mod pb {
    tonic::include_proto!("hyworld.coordinator.v1");
}

/// Errors of the coordinator.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The registered workers do not form the configured world.
    #[error("world: {0}")]
    World(String),
    /// The gRPC server could not be started or failed.
    #[error("coordinator server: {0}")]
    Server(String),
    /// Reading the checkpoint store failed.
    #[error(transparent)]
    Trainer(#[from] trainer::Error),
}
