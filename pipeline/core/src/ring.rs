//! Fixed-capacity rings that carry frame handles from one stage to the next.
//!
//! Built on `crossbeam_queue::ArrayQueue`: a bounded, preallocated, lock-free ring whose
//! `force_push` replaces the oldest element atomically. That is what "overwrite oldest" needs from
//! the producer side; `ringbuf`'s split SPSC ring cannot evict from the producer without a lock.
//!
//! One [`RingSender`] and one [`RingReceiver`] per ring. In real-time mode a push never waits: a
//! full ring applies its [`WhenFull`] policy and counts the frame it dropped. In lockstep mode a
//! push waits for room, so nothing is dropped. A receiver that goes away (its stage ended) makes
//! further pushes drop and count instead of waiting, so a failed stage cannot deadlock its
//! producer.

use crate::pool::FrameHandle;
pub use config::WhenFull;
use crossbeam_queue::ArrayQueue;
use crossbeam_utils::sync::{Parker, Unparker};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// How long a waiting side sleeps before it looks again, should a wake-up be missed.
const PARK: Duration = Duration::from_millis(2);

/// Counters of one ring, readable while the pipeline runs.
#[derive(Debug, Default)]
pub struct RingCounters {
    /// Frames accepted.
    pub pushed: AtomicU64,
    /// Queued frames evicted by `overwrite-oldest`.
    pub overwritten: AtomicU64,
    /// New frames refused by `drop-newest`, or pushed after the receiver went away.
    pub dropped_newest: AtomicU64,
}

struct Ring {
    name: &'static str,
    queue: ArrayQueue<FrameHandle>,
    policy: WhenFull,
    lockstep: bool,
    closed: AtomicBool,
    receiver_gone: AtomicBool,
    counters: RingCounters,
    wake_receiver: Unparker,
    wake_sender: Unparker,
}

/// A read-only view of a ring's counters for status output.
#[derive(Clone)]
pub struct RingMonitor {
    ring: Arc<Ring>,
}

impl RingMonitor {
    /// The ring's name.
    pub fn name(&self) -> &'static str {
        self.ring.name
    }
    /// Its capacity.
    pub fn capacity(&self) -> usize {
        self.ring.queue.capacity()
    }
    /// Its policy when full.
    pub fn policy(&self) -> WhenFull {
        self.ring.policy
    }
    /// Frames queued right now.
    pub fn len(&self) -> usize {
        self.ring.queue.len()
    }
    /// True when nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.ring.queue.is_empty()
    }
    /// Its counters.
    pub fn counters(&self) -> &RingCounters {
        &self.ring.counters
    }
}

/// The producing end of a ring.
pub struct RingSender {
    ring: Arc<Ring>,
    parker: Parker,
}

/// The consuming end of a ring.
pub struct RingReceiver {
    ring: Arc<Ring>,
    parker: Parker,
}

/// What became of a pushed frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Queued, nothing dropped.
    Queued,
    /// Queued; the oldest queued frame was dropped to make room.
    OverwroteOldest,
    /// Not queued: the ring was full (`drop-newest`) or its receiver is gone.
    DroppedNewest,
}

/// Makes a ring of `capacity` slots (at least 1).
pub fn ring(name: &'static str, capacity: usize, policy: WhenFull, lockstep: bool) -> (RingSender, RingReceiver) {
    let sender_parker = Parker::new();
    let receiver_parker = Parker::new();
    let ring = Arc::new(Ring {
        name,
        queue: ArrayQueue::new(capacity.max(1)),
        policy,
        lockstep,
        closed: AtomicBool::new(false),
        receiver_gone: AtomicBool::new(false),
        counters: RingCounters::default(),
        wake_receiver: receiver_parker.unparker().clone(),
        wake_sender: sender_parker.unparker().clone(),
    });
    (RingSender { ring: Arc::clone(&ring), parker: sender_parker }, RingReceiver { ring, parker: receiver_parker })
}

impl RingSender {
    /// Hands a frame to the next stage, applying the ring's policy; see the module docs.
    pub fn push(&self, frame: FrameHandle) -> Pushed {
        let r = &*self.ring;
        let outcome = if r.receiver_gone.load(Ordering::Acquire) {
            drop(frame);
            Pushed::DroppedNewest
        } else if r.lockstep {
            self.push_waiting(frame)
        } else {
            match r.policy {
                WhenFull::OverwriteOldest => match r.queue.force_push(frame) {
                    None => Pushed::Queued,
                    Some(evicted) => {
                        drop(evicted);
                        Pushed::OverwroteOldest
                    }
                },
                WhenFull::DropNewest => match r.queue.push(frame) {
                    Ok(()) => Pushed::Queued,
                    Err(refused) => {
                        drop(refused);
                        Pushed::DroppedNewest
                    }
                },
            }
        };
        match outcome {
            Pushed::Queued => {
                r.counters.pushed.fetch_add(1, Ordering::Relaxed);
            }
            Pushed::OverwroteOldest => {
                r.counters.pushed.fetch_add(1, Ordering::Relaxed);
                r.counters.overwritten.fetch_add(1, Ordering::Relaxed);
            }
            Pushed::DroppedNewest => {
                r.counters.dropped_newest.fetch_add(1, Ordering::Relaxed);
            }
        }
        if outcome != Pushed::DroppedNewest {
            r.wake_receiver.unpark();
        }
        outcome
    }

    fn push_waiting(&self, mut frame: FrameHandle) -> Pushed {
        let r = &*self.ring;
        loop {
            match r.queue.push(frame) {
                Ok(()) => return Pushed::Queued,
                Err(back) => frame = back,
            }
            if r.receiver_gone.load(Ordering::Acquire) {
                drop(frame);
                return Pushed::DroppedNewest;
            }
            r.wake_receiver.unpark();
            self.parker.park_timeout(PARK);
        }
    }

    /// A view of the counters.
    pub fn monitor(&self) -> RingMonitor {
        RingMonitor { ring: Arc::clone(&self.ring) }
    }
}

impl Drop for RingSender {
    /// Closing: the receiver drains what is queued, then sees the end.
    fn drop(&mut self) {
        self.ring.closed.store(true, Ordering::Release);
        self.ring.wake_receiver.unpark();
    }
}

impl RingReceiver {
    /// The next frame, waiting while the ring is empty; `None` once the sender has closed the
    /// ring and everything queued has been taken.
    pub fn recv(&self) -> Option<FrameHandle> {
        let r = &*self.ring;
        loop {
            if let Some(frame) = r.queue.pop() {
                r.wake_sender.unpark();
                return Some(frame);
            }
            if r.closed.load(Ordering::Acquire) {
                // The sender may have pushed right before closing.
                return r.queue.pop();
            }
            self.parker.park_timeout(PARK);
        }
    }

    /// The next frame if one is queued, without waiting.
    pub fn try_recv(&self) -> Option<FrameHandle> {
        let f = self.ring.queue.pop();
        if f.is_some() {
            self.ring.wake_sender.unpark();
        }
        f
    }

    /// A view of the counters.
    pub fn monitor(&self) -> RingMonitor {
        RingMonitor { ring: Arc::clone(&self.ring) }
    }
}

impl Drop for RingReceiver {
    fn drop(&mut self) {
        self.ring.receiver_gone.store(true, Ordering::Release);
        // Queued frames go back to the pool.
        while self.ring.queue.pop().is_some() {}
        self.ring.wake_sender.unpark();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Frame;
    use crate::pool::FramePool;

    fn pool(n: usize) -> FramePool {
        FramePool::new(n, || Frame::with_capacity(4, 4, 1, false))
    }

    fn take(pool: &FramePool, seq: u64) -> FrameHandle {
        let mut f = pool.try_take().expect("free slot");
        f.stamp.seq = seq;
        f
    }

    #[test]
    fn overwrite_oldest_keeps_the_newest_and_counts() {
        let p = pool(8);
        let (tx, rx) = ring("t", 2, WhenFull::OverwriteOldest, false);
        for seq in 0..5 {
            tx.push(take(&p, seq));
        }
        let m = tx.monitor();
        assert_eq!(m.counters().overwritten.load(Ordering::Relaxed), 3);
        assert_eq!(rx.try_recv().map(|f| f.stamp.seq), Some(3));
        assert_eq!(rx.try_recv().map(|f| f.stamp.seq), Some(4));
        assert!(rx.try_recv().is_none());
        assert_eq!(p.free(), 8, "evicted frames went back to the pool");
    }

    #[test]
    fn drop_newest_keeps_the_oldest_and_counts() {
        let p = pool(8);
        let (tx, rx) = ring("t", 2, WhenFull::DropNewest, false);
        let outcomes: Vec<_> = (0..4).map(|s| tx.push(take(&p, s))).collect();
        assert_eq!(outcomes[3], Pushed::DroppedNewest);
        assert_eq!(tx.monitor().counters().dropped_newest.load(Ordering::Relaxed), 2);
        assert_eq!(rx.try_recv().map(|f| f.stamp.seq), Some(0));
        assert_eq!(rx.try_recv().map(|f| f.stamp.seq), Some(1));
    }

    #[test]
    fn lockstep_waits_and_delivers_everything_in_order() {
        let p = pool(4);
        let (tx, rx) = ring("t", 1, WhenFull::DropNewest, true);
        let consumer = std::thread::spawn(move || {
            let mut seen = Vec::new();
            while let Some(f) = rx.recv() {
                seen.push(f.stamp.seq);
            }
            seen
        });
        for seq in 0..500 {
            loop {
                if let Some(mut f) = p.try_take() {
                    f.stamp.seq = seq;
                    assert_eq!(tx.push(f), Pushed::Queued);
                    break;
                }
                std::thread::yield_now();
            }
        }
        drop(tx);
        let seen = consumer.join().expect("consumer");
        assert_eq!(seen, (0..500).collect::<Vec<_>>());
    }

    #[test]
    fn a_vanished_receiver_never_blocks_a_lockstep_sender() {
        let p = pool(4);
        let (tx, rx) = ring("t", 1, WhenFull::DropNewest, true);
        drop(rx);
        assert_eq!(tx.push(take(&p, 0)), Pushed::DroppedNewest);
        assert_eq!(tx.push(take(&p, 1)), Pushed::DroppedNewest);
        assert_eq!(p.free(), 4);
    }
}
