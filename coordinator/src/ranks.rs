//! Rank assignment: a node's workers get consecutive ranks, so ring neighbours are node-local
//! except at the node boundaries (one inter-node hop per node in the ring).

use crate::Error;

/// A worker as it registered: its node and its device on that node.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WorkerSlot {
    pub node_id: String,
    pub device_index: u32,
    pub address: String,
}

/// The rank of every registered worker (index into the registration list) and the ring order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RankAssignment {
    /// `rank_of[i]` is the rank of the i-th registered worker.
    pub rank_of: Vec<usize>,
    /// `ring[r]` is the registration index of rank r; rank r sends to rank (r + 1) % world.
    pub ring: Vec<usize>,
}

/// Order nodes by id and workers by device index, then number them.
pub fn assign_ranks(workers: &[WorkerSlot], nodes: usize, workers_per_node: usize) -> Result<RankAssignment, Error> {
    if workers.len() != nodes * workers_per_node {
        return Err(Error::World(format!(
            "{} workers registered, the config wants {nodes} nodes × {workers_per_node}",
            workers.len()
        )));
    }
    let mut order: Vec<usize> = (0..workers.len()).collect();
    order.sort_by(|&a, &b| {
        (&workers[a].node_id, workers[a].device_index).cmp(&(&workers[b].node_id, workers[b].device_index))
    });
    for pair in order.windows(2) {
        let (a, b) = (&workers[pair[0]], &workers[pair[1]]);
        if a.node_id == b.node_id && a.device_index == b.device_index {
            return Err(Error::World(format!("two workers claim device {} of node {}", a.device_index, a.node_id)));
        }
    }
    let mut per_node = std::collections::BTreeMap::<&str, usize>::new();
    for w in workers {
        *per_node.entry(&w.node_id).or_default() += 1;
    }
    if per_node.len() != nodes || per_node.values().any(|&n| n != workers_per_node) {
        return Err(Error::World(format!(
            "workers per node {per_node:?}, expected {nodes} nodes × {workers_per_node}"
        )));
    }
    let mut rank_of = vec![0; workers.len()];
    for (rank, &i) in order.iter().enumerate() {
        rank_of[i] = rank;
    }
    Ok(RankAssignment { rank_of, ring: order })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(node: &str, device: u32) -> WorkerSlot {
        WorkerSlot { node_id: node.into(), device_index: device, address: format!("{node}:{device}") }
    }

    #[test]
    fn node_local_workers_are_ring_neighbours() {
        let workers = vec![slot("b", 1), slot("a", 1), slot("b", 0), slot("a", 0)];
        let a = assign_ranks(&workers, 2, 2).unwrap();
        assert_eq!(a.ring, vec![3, 1, 2, 0]);
        assert_eq!(a.rank_of, vec![3, 1, 2, 0]);
        // Only two ring edges cross nodes: a→b and b→a (wrap-around).
        let crossings = (0..4).filter(|&r| workers[a.ring[r]].node_id != workers[a.ring[(r + 1) % 4]].node_id).count();
        assert_eq!(crossings, 2);
    }

    #[test]
    fn an_incomplete_or_duplicated_world_is_refused() {
        assert!(assign_ranks(&[slot("a", 0)], 1, 2).is_err());
        assert!(assign_ranks(&[slot("a", 0), slot("a", 0)], 1, 2).is_err());
        assert!(assign_ranks(&[slot("a", 0), slot("a", 1), slot("a", 2), slot("b", 0)], 2, 2).is_err());
    }
}
