//! Straggler scores: each rank's compute time (not its wait in collectives, which a slow peer
//! inflates on everyone) over the median rank's, averaged over a window of steps. A score near 1
//! is normal; a rank whose step time stays above `factor` × the median for a whole window of
//! consecutive steps is named once in a warning.

use std::collections::VecDeque;

/// Scores over a sliding window of steps.
#[derive(Clone, Debug)]
pub struct StragglerWatch {
    window: usize,
    factor: f64,
    history: VecDeque<Vec<f64>>,
    over: Vec<usize>,
    warned: Vec<bool>,
}

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

impl StragglerWatch {
    pub fn new(window: usize, factor: f64) -> Self {
        StragglerWatch { window: window.max(1), factor, history: VecDeque::new(), over: Vec::new(), warned: Vec::new() }
    }

    /// One step's compute time per rank; returns every rank's score.
    pub fn push(&mut self, compute_ms: &[f64]) -> Vec<f64> {
        let m = median(compute_ms);
        let ratios: Vec<f64> = compute_ms.iter().map(|&t| if m > 0.0 { t / m } else { 1.0 }).collect();
        if self.history.front().is_some_and(|h| h.len() != ratios.len()) {
            self.history.clear();
        }
        self.history.push_back(ratios);
        while self.history.len() > self.window {
            self.history.pop_front();
        }
        let n = compute_ms.len();
        self.over.resize(n, 0);
        self.warned.resize(n, false);
        let scores: Vec<f64> =
            (0..n).map(|r| self.history.iter().map(|h| h[r]).sum::<f64>() / self.history.len() as f64).collect();
        // "Stays over": every step of a window, so one slow step (a blip) is never named.
        let latest = self.history.back().cloned().unwrap_or_default();
        for (r, &ratio) in latest.iter().enumerate() {
            self.over[r] = if ratio > self.factor { self.over[r] + 1 } else { 0 };
        }
        scores
    }

    /// Ranks whose score has stayed above the factor for a whole window, each reported once
    /// (again only after it recovered).
    pub fn persistent(&mut self) -> Vec<usize> {
        let mut out = Vec::new();
        for r in 0..self.over.len() {
            if self.over[r] >= self.window && !self.warned[r] {
                self.warned[r] = true;
                out.push(r);
            } else if self.over[r] == 0 {
                self.warned[r] = false;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rank_that_stays_slow_is_named_once_and_a_blip_is_not() {
        let mut w = StragglerWatch::new(5, 1.5);
        // Rank 2 has one slow step (a blip), then from step 10 on is twice as slow.
        let mut named = Vec::new();
        let mut last = Vec::new();
        for step in 0..30 {
            let slow = if step == 3 {
                4.0
            } else if step >= 10 {
                2.0
            } else {
                1.0
            };
            last = w.push(&[100.0, 101.0, 100.0 * slow, 99.0]);
            for r in w.persistent() {
                named.push((step, r));
            }
        }
        assert_eq!(named.len(), 1, "{named:?}");
        assert_eq!(named[0].1, 2);
        assert!((10..=20).contains(&named[0].0), "named at step {}", named[0].0);
        assert!((last[2] - 2.0).abs() < 0.05 && (last[0] - 1.0).abs() < 0.05, "{last:?}");
    }

    #[test]
    fn scores_are_relative_to_the_median() {
        let mut w = StragglerWatch::new(1, 1.5);
        assert_eq!(w.push(&[10.0, 20.0, 30.0]), vec![0.5, 1.0, 1.5]);
        assert_eq!(w.push(&[0.0]), vec![1.0]);
    }
}
