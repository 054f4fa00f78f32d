//! Where a new session goes: the rule of `docs/cluster.md`, and the
//! rendezvous hash that spreads a lost node's sessions.

use std::collections::BTreeMap;
use std::time::Instant;

use super::Cluster;

/// A placement under way; counted against its node until dropped.
pub struct Placement {
    cluster: Cluster,
    pub node: String,
}

impl Drop for Placement {
    fn drop(&mut self) {
        let mut v = self.cluster.view();
        if let Some(k) = v.in_flight.get_mut(&self.node) {
            *k -= 1;
            if *k == 0 {
                v.in_flight.remove(&self.node);
            }
        }
    }
}

impl Placement {
    /// The owner took the session as `id`.
    pub fn placed(self, id: u64) {
        self.cluster.view().placed.insert(id, (self.node.clone(), Instant::now()));
    }
}

impl Cluster {
    /// Sessions the directory gives each node.
    pub fn sessions_by_node(&self) -> BTreeMap<String, usize> {
        self.view().load().into_iter().map(|(n, k)| (n.to_string(), k)).collect()
    }

    /// Where a new session goes (see the module's rule); `None` when no
    /// live node has room.
    pub fn place(&self) -> Option<Placement> {
        let now = Instant::now();
        let mut v = self.view();
        let load = v.load();
        let best = v
            .live(now)
            .filter(|r| !r.draining && r.capacity > 0)
            .map(|r| {
                let n = load.get(r.node.as_str()).copied().unwrap_or(0);
                (r, n)
            })
            .filter(|(r, n)| *n < r.capacity)
            .min_by(|(a, na), (b, nb)| {
                let (ua, ub) = (*na as f64 / a.capacity as f64, *nb as f64 / b.capacity as f64);
                ua.total_cmp(&ub).then(na.cmp(nb)).then(a.node.cmp(&b.node))
            })
            .map(|(r, _)| r.node.clone())?;
        *v.in_flight.entry(best.clone()).or_default() += 1;
        drop(v);
        Some(Placement { cluster: self.clone(), node: best })
    }
}

/// The rendezvous (highest random weight) score of node `node` for
/// session `id`: every node computes the same, and the sessions of a lost
/// node spread evenly over the rest.
pub(super) fn rendezvous(id: u64, node: &str) -> u64 {
    // FNV-1a over the id and the name, then a SplitMix64 finish.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in id.to_le_bytes().iter().chain(node.as_bytes()) {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h ^= h >> 30;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    pub(super) fn rendezvous_spreads_sessions_evenly() {
        let nodes = ["a", "b", "c"];
        let mut n = [0usize; 3];
        for id in 1..=3000u64 {
            let (k, _) = nodes.iter().enumerate().max_by_key(|(_, name)| rendezvous(id, name)).unwrap();
            n[k] += 1;
        }
        assert!(n.iter().all(|k| (900..=1100).contains(k)), "{n:?}");
        // Without one node, only its share moves.
        let moved = (1..=3000u64)
            .filter(|id| {
                let all = nodes.iter().max_by_key(|name| rendezvous(*id, name)).unwrap();
                let two = nodes[..2].iter().max_by_key(|name| rendezvous(*id, name)).unwrap();
                all != two
            })
            .count();
        assert_eq!(moved, n[2]);
    }
}
