//! The bounded hand-over of mesh chunks from the mapper thread to the network task.
//!
//! A chunk is re-meshed every time a keyframe touches it, and only its newest version matters to
//! a subscriber, so the queue holds at most one version per chunk: a newer version replaces the
//! waiting one in place (keeping its turn) and is counted as superseded. The publisher gives the
//! queue one place per chunk the volume can hold (`mesh.max_blocks`: a chunk holds at least one
//! block), so a slow network costs versions, never chunks; the payloads are reference-counted
//! and shared with the [`ChunkStore`], so waiting costs no extra memory. Should the queue still
//! be full when a new chunk arrives, the chunk that has waited longest is pushed out and counted
//! as dropped; its newest version stays in the store, where the queryable serves it. Nothing
//! here ever waits on the network: the mapper thread holds the lock only to move a few handles.

use endo_map::ChunkId;
use std::collections::{HashMap, VecDeque};

/// One chunk waiting to be sent.
#[derive(Debug, Clone, PartialEq)]
pub struct Pending<P> {
    /// The chunk.
    pub id: ChunkId,
    /// Its newest GLB, or `None` when the chunk was removed (sent as a zenoh DELETE).
    pub payload: Option<P>,
    /// Sequence number and capture time of the keyframe behind this version.
    pub stamp: crate::WireStamp,
}

/// What [`MeshQueue::push`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Queued at the back.
    Queued,
    /// Replaced a waiting older version of the same chunk.
    Superseded,
    /// Queued at the back after pushing out the chunk that waited longest.
    DroppedOldest(ChunkId),
}

/// At most one waiting version per chunk, at most `capacity` chunks, oldest first.
#[derive(Debug)]
pub struct MeshQueue<P> {
    order: VecDeque<ChunkId>,
    waiting: HashMap<ChunkId, Pending<P>>,
    capacity: usize,
}

impl<P> MeshQueue<P> {
    /// An empty queue with room for `capacity` chunks (at least 1), allocated now.
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self { order: VecDeque::with_capacity(capacity), waiting: HashMap::with_capacity(capacity), capacity }
    }

    /// Queues `p`, replacing a waiting version of the same chunk.
    pub fn push(&mut self, p: Pending<P>) -> Pushed {
        if let Some(slot) = self.waiting.get_mut(&p.id) {
            *slot = p;
            return Pushed::Superseded;
        }
        let mut result = Pushed::Queued;
        if self.order.len() >= self.capacity
            && let Some(old) = self.order.pop_front()
        {
            self.waiting.remove(&old);
            result = Pushed::DroppedOldest(old);
        }
        self.order.push_back(p.id);
        self.waiting.insert(p.id, p);
        result
    }

    /// The chunk that has waited longest.
    pub fn pop(&mut self) -> Option<Pending<P>> {
        while let Some(id) = self.order.pop_front() {
            if let Some(p) = self.waiting.remove(&id) {
                return Some(p);
            }
        }
        None
    }

    /// Chunks waiting.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// True when nothing waits.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
}

/// The newest version of every current chunk, as the queryable serves it.
#[derive(Debug)]
pub struct ChunkStore<P> {
    chunks: HashMap<ChunkId, (P, crate::WireStamp, usize)>,
    bytes: usize,
}

impl<P: Clone> ChunkStore<P> {
    /// An empty store.
    pub fn new() -> Self {
        Self { chunks: HashMap::new(), bytes: 0 }
    }

    /// Records the newest version of a chunk (`len` bytes), or removes it (`None`).
    pub fn update(&mut self, id: ChunkId, payload: Option<(P, usize)>, stamp: crate::WireStamp) {
        let old = match payload {
            Some((p, len)) => {
                self.bytes += len;
                self.chunks.insert(id, (p, stamp, len))
            }
            None => self.chunks.remove(&id),
        };
        if let Some((_, _, len)) = old {
            self.bytes -= len;
        }
    }

    /// Every chunk, in no particular order, with its stamp.
    pub fn snapshot(&self) -> Vec<(ChunkId, P, crate::WireStamp)> {
        self.chunks.iter().map(|(id, (p, s, _))| (*id, p.clone(), *s)).collect()
    }

    /// Chunks held.
    pub fn len(&self) -> usize {
        self.chunks.len()
    }

    /// True when no chunk is held.
    pub fn is_empty(&self) -> bool {
        self.chunks.is_empty()
    }

    /// Bytes of GLB held.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

impl<P: Clone> Default for ChunkStore<P> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::WireStamp;
    use proptest::prelude::*;

    fn p(id: i32, version: u64) -> Pending<u64> {
        Pending {
            id: ChunkId([id, 0, 0]),
            payload: Some(version),
            stamp: WireStamp { seq: version, t_capture_unix_ns: 0, t_source_s: 0.0 },
        }
    }

    #[test]
    fn newer_version_replaces_in_place_and_full_queue_drops_oldest() {
        let mut q = MeshQueue::new(2);
        assert_eq!(q.push(p(1, 1)), Pushed::Queued);
        assert_eq!(q.push(p(2, 1)), Pushed::Queued);
        assert_eq!(q.push(p(1, 2)), Pushed::Superseded);
        assert_eq!(q.len(), 2);
        assert_eq!(q.push(p(3, 1)), Pushed::DroppedOldest(ChunkId([1, 0, 0])));
        assert_eq!(q.pop(), Some(p(2, 1)));
        assert_eq!(q.pop(), Some(p(3, 1)));
        assert_eq!(q.pop(), None);
    }

    proptest! {
        /// Whatever arrives, the queue never exceeds its capacity, never holds two versions of a
        /// chunk, hands out the newest version of what it holds, and accounts for every push.
        #[test]
        fn bounded_newest_wins(cap in 1usize..6, pushes in proptest::collection::vec(0i32..8, 0..60)) {
            let mut q = MeshQueue::new(cap);
            let mut newest = HashMap::new();
            let (mut queued, mut superseded, mut dropped) = (0, 0, 0);
            for (v, id) in pushes.iter().enumerate() {
                newest.insert(*id, v as u64);
                match q.push(p(*id, v as u64)) {
                    Pushed::Queued => queued += 1,
                    Pushed::Superseded => superseded += 1,
                    Pushed::DroppedOldest(_) => { queued += 1; dropped += 1 }
                }
                prop_assert!(q.len() <= cap);
            }
            prop_assert_eq!(queued + superseded, pushes.len());
            let mut seen = std::collections::HashSet::new();
            let mut out = 0;
            while let Some(x) = q.pop() {
                prop_assert!(seen.insert(x.id));
                prop_assert_eq!(x.payload, Some(newest[&x.id.0[0]]));
                out += 1;
            }
            prop_assert_eq!(out, queued - dropped);
        }
    }

    #[test]
    fn store_tracks_bytes_and_removals() {
        let mut s = ChunkStore::new();
        let st = WireStamp { seq: 1, t_capture_unix_ns: 0, t_source_s: 0.0 };
        s.update(ChunkId([0, 0, 0]), Some((1u8, 100)), st);
        s.update(ChunkId([1, 0, 0]), Some((2u8, 50)), st);
        s.update(ChunkId([0, 0, 0]), Some((3u8, 70)), st);
        assert_eq!((s.len(), s.bytes()), (2, 120));
        s.update(ChunkId([1, 0, 0]), None, st);
        assert_eq!((s.len(), s.bytes()), (1, 70));
        assert_eq!(s.snapshot()[0].1, 3);
    }
}
