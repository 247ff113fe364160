//! A small flight recorder: the last operations of a collective (sequence number, kind, bucket,
//! bytes, time spent waiting), so that a failure can say what was in flight.

use std::collections::VecDeque;

/// How many operations are kept.
pub const CAPACITY: usize = 64;

/// One collective operation.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct OpRecord {
    /// Monotonic per-rank sequence number (every rank issues the same sequence).
    pub seq: u64,
    pub op: &'static str,
    /// Index of the bucket within its step (0 for single-buffer ops).
    pub bucket: usize,
    pub bytes: usize,
    /// Seconds spent blocked on the network (receiving) during the op.
    pub wait_s: f64,
    /// Total seconds of the op.
    pub total_s: f64,
    pub ok: bool,
}

/// Ring buffer of the last [`CAPACITY`] operations.
#[derive(Clone, Debug, Default)]
pub struct FlightRecorder {
    next_seq: u64,
    ops: VecDeque<OpRecord>,
}

impl FlightRecorder {
    /// Start an operation: returns its sequence number.
    pub fn begin(&mut self) -> u64 {
        let seq = self.next_seq;
        self.next_seq += 1;
        seq
    }

    pub fn push(&mut self, record: OpRecord) {
        if self.ops.len() == CAPACITY {
            self.ops.pop_front();
        }
        self.ops.push_back(record);
    }

    /// Run one operation `f` (which returns the seconds it spent waiting), record it, add its
    /// wait to `waited`, and on failure log the recent operations.
    pub fn record(
        &mut self,
        rank: usize,
        op: &'static str,
        bytes: usize,
        waited: &mut f64,
        f: impl FnOnce() -> crate::Result<f64>,
    ) -> crate::Result<()> {
        let seq = self.begin();
        let started = std::time::Instant::now();
        let result = f();
        let wait_s = *result.as_ref().unwrap_or(&0.0);
        *waited += wait_s;
        let ok = result.is_ok();
        self.push(OpRecord { seq, op, bucket: 0, bytes, wait_s, total_s: started.elapsed().as_secs_f64(), ok });
        if let Err(e) = &result {
            tracing::error!(rank, error = %e, recent = %self.dump(), "collective failed");
        }
        result.map(|_| ())
    }

    pub fn ops(&self) -> impl Iterator<Item = &OpRecord> {
        self.ops.iter()
    }

    /// The recent operations as one JSON line per op, oldest first.
    pub fn dump(&self) -> String {
        self.ops.iter().map(|r| serde_json::to_string(r).unwrap_or_default()).collect::<Vec<_>>().join("\n")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_most_recent_operations_in_order() {
        let mut r = FlightRecorder::default();
        for _ in 0..CAPACITY + 5 {
            let seq = r.begin();
            r.push(OpRecord { seq, op: "all_reduce", bucket: 0, bytes: 4, wait_s: 0.0, total_s: 0.0, ok: true });
        }
        let seqs: Vec<u64> = r.ops().map(|o| o.seq).collect();
        assert_eq!(seqs.len(), CAPACITY);
        assert_eq!(seqs[0], 5);
        assert_eq!(*seqs.last().unwrap(), (CAPACITY + 4) as u64);
        assert!(r.dump().lines().count() == CAPACITY);
    }
}
