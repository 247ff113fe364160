//! The deterministic sampler: a fresh seeded permutation of the dataset each epoch, consumed in
//! order. Its whole state is the number of samples consumed, so a resumed run — even with another
//! world size — continues the same global sample order.

use crate::rng::Rng;

/// Position in the global sample order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sampler {
    len: usize,
    seed: u64,
    /// Samples consumed so far (across epochs).
    pub position: u64,
    epoch_order: Option<(u64, Vec<usize>)>,
}

impl Sampler {
    pub fn new(len: usize, seed: u64) -> Self {
        Sampler { len, seed, position: 0, epoch_order: None }
    }

    /// Resume at a saved position.
    pub fn at(len: usize, seed: u64, position: u64) -> Self {
        Sampler { position, ..Sampler::new(len, seed) }
    }

    /// The same global order at a saved position.
    pub fn moved_to(&self, position: u64) -> Self {
        Sampler::at(self.len, self.seed, position)
    }

    /// The permutation of epoch `e`.
    pub fn epoch_order(len: usize, seed: u64, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..len).collect();
        Rng::derive(seed, "epoch", epoch).shuffle(&mut order);
        order
    }

    /// The next `n` sample indices of the global order.
    pub fn next_indices(&mut self, n: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let epoch = self.position / self.len as u64;
            let offset = (self.position % self.len as u64) as usize;
            if self.epoch_order.as_ref().is_none_or(|(e, _)| *e != epoch) {
                self.epoch_order = Some((epoch, Self::epoch_order(self.len, self.seed, epoch)));
            }
            if let Some((_, order)) = &self.epoch_order {
                out.push(order[offset]);
            }
            self.position += 1;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sample_once_per_epoch_and_resume_continues_the_order() {
        let mut s = Sampler::new(10, 3);
        let first: Vec<usize> = s.next_indices(10);
        let mut sorted = first.clone();
        sorted.sort();
        assert_eq!(sorted, (0..10).collect::<Vec<_>>());
        let mut a = Sampler::new(10, 3);
        let all = a.next_indices(25);
        let mut b = Sampler::new(10, 3);
        b.next_indices(7);
        let mut resumed = Sampler::at(10, 3, b.position);
        assert_eq!(resumed.next_indices(18), all[7..].to_vec());
        assert_ne!(all[..10], all[10..20]);
    }
}
