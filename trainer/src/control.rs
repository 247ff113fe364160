//! Steering a run from outside the training loop (a worker's heartbeat thread): stop or
//! checkpoint at a step every rank agrees on, or abort the step in flight.
//!
//! Stop and checkpoint requests only count on rank 0; the loop all-reduces them with the step's
//! loss normalisers, so every rank sees rank 0's decision at the same step and the ranks never
//! disagree about which collective comes next.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// Shared between the training loop and whoever steers it.
#[derive(Default)]
pub struct RunControl {
    stop: AtomicBool,
    checkpoint: AtomicBool,
    aborted: Mutex<Option<String>>,
    abort_flag: Arc<AtomicBool>,
    on_abort: Mutex<Vec<Box<dyn Fn() + Send>>>,
}

impl std::fmt::Debug for RunControl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunControl")
            .field("stop", &self.stop)
            .field("checkpoint", &self.checkpoint)
            .field("aborted", &self.aborted())
            .finish()
    }
}

impl RunControl {
    pub fn new() -> Self {
        Self::default()
    }

    /// Finish the next agreed step, commit a checkpoint, and return.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Commit a checkpoint at the next agreed step.
    pub fn request_checkpoint(&self) {
        self.checkpoint.store(true, Ordering::SeqCst);
    }

    /// Make the loop fail with [`crate::Error::Aborted`] as soon as possible: the callbacks
    /// registered with [`RunControl::on_abort`] run now (they break a collective in flight).
    pub fn abort(&self, reason: impl Into<String>) {
        {
            let mut aborted = self.aborted.lock().unwrap_or_else(|e| e.into_inner());
            if aborted.is_some() {
                return;
            }
            *aborted = Some(reason.into());
        }
        self.abort_flag.store(true, Ordering::SeqCst);
        for f in self.on_abort.lock().unwrap_or_else(|e| e.into_inner()).iter() {
            f();
        }
    }

    /// Run `f` on abort (at once if already aborted).
    pub fn on_abort(&self, f: impl Fn() + Send + 'static) {
        if self.aborted().is_some() {
            f();
        }
        self.on_abort.lock().unwrap_or_else(|e| e.into_inner()).push(Box::new(f));
    }

    /// A flag that turns true on abort, for code that polls (joining the ring).
    pub fn abort_flag(&self) -> Arc<AtomicBool> {
        self.abort_flag.clone()
    }

    /// Why the run was aborted, if it was.
    pub fn aborted(&self) -> Option<String> {
        self.aborted.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Rank 0's pending requests as numbers for the all-reduce (the checkpoint request is
    /// consumed); other ranks contribute zeros.
    pub(crate) fn take_flags(&self, rank: usize) -> [f32; 2] {
        if rank != 0 {
            return [0.0, 0.0];
        }
        let stop = self.stop.load(Ordering::SeqCst);
        let checkpoint = self.checkpoint.swap(false, Ordering::SeqCst);
        [stop as u8 as f32, checkpoint as u8 as f32]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn requests_count_on_rank_0_only_and_checkpoints_are_consumed() {
        let c = RunControl::new();
        c.request_checkpoint();
        assert_eq!(c.take_flags(1), [0.0, 0.0]);
        assert_eq!(c.take_flags(0), [0.0, 1.0]);
        assert_eq!(c.take_flags(0), [0.0, 0.0]);
        c.request_stop();
        assert_eq!(c.take_flags(0), [1.0, 0.0]);
        assert_eq!(c.take_flags(0), [1.0, 0.0]);
    }

    #[test]
    fn abort_runs_the_callbacks_once_and_keeps_the_first_reason() {
        let c = RunControl::new();
        let calls = Arc::new(AtomicUsize::new(0));
        let k = calls.clone();
        c.on_abort(move || {
            k.fetch_add(1, Ordering::SeqCst);
        });
        c.abort("first");
        c.abort("second");
        assert_eq!(c.aborted().as_deref(), Some("first"));
        assert_eq!(calls.load(Ordering::SeqCst), 1);
        let k = calls.clone();
        c.on_abort(move || {
            k.fetch_add(10, Ordering::SeqCst);
        });
        assert_eq!(calls.load(Ordering::SeqCst), 11, "a late callback runs at once");
    }
}
