//! The job coordinator: admits workers, assigns ranks and the ring order, watches heartbeats and
//! restarts the job from the last committed checkpoint. This crate holds no model code.
//!
//! For now it holds the rank assignment; the gRPC service comes with the coordinator issue.

pub mod ranks;

pub use ranks::{RankAssignment, WorkerSlot, assign_ranks};

/// Errors of the coordinator.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The registered workers do not form the configured world.
    #[error("world: {0}")]
    World(String),
}
