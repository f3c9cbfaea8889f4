//! The frame pool: every frame slot is allocated once, at start, and recycled forever.
//!
//! A [`FrameHandle`] owns one slot while a stage works on it or while it waits in a ring; when
//! the handle is dropped — at the end of the pipeline, or when a ring overwrites or drops it — the
//! slot goes back to the pool. Nothing is ever lost or leaked, and nothing allocates per frame.

use crate::frame::Frame;
use crossbeam_queue::ArrayQueue;
use std::ops::{Deref, DerefMut};
use std::sync::Arc;

struct Shared {
    free: ArrayQueue<Box<Frame>>,
    slots: usize,
}

/// A fixed set of preallocated frame slots, shared by all stages.
#[derive(Clone)]
pub struct FramePool {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for FramePool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FramePool").field("slots", &self.shared.slots).field("free", &self.free()).finish()
    }
}

impl FramePool {
    /// Allocates `slots` frames, each built by `make`.
    pub fn new(slots: usize, mut make: impl FnMut() -> Frame) -> Self {
        let free = ArrayQueue::new(slots.max(1));
        for _ in 0..slots {
            // Cannot fail: the queue was made with room for every slot.
            let _ = free.push(Box::new(make()));
        }
        Self { shared: Arc::new(Shared { free, slots }) }
    }

    /// Takes a free slot, or `None` when every slot is in use (never waits).
    pub fn try_take(&self) -> Option<FrameHandle> {
        let mut frame = self.shared.free.pop()?;
        frame.reset();
        Some(FrameHandle { frame: Some(frame), home: Arc::clone(&self.shared) })
    }

    /// Slots in the pool.
    pub fn slots(&self) -> usize {
        self.shared.slots
    }

    /// Slots free right now.
    pub fn free(&self) -> usize {
        self.shared.free.len()
    }
}

/// Exclusive ownership of one pooled frame; returns it to the pool on drop.
pub struct FrameHandle {
    frame: Option<Box<Frame>>,
    home: Arc<Shared>,
}

impl std::fmt::Debug for FrameHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameHandle").field("seq", &self.stamp.seq).finish()
    }
}

impl Deref for FrameHandle {
    type Target = Frame;
    fn deref(&self) -> &Frame {
        // The option is only emptied in `drop`.
        self.frame.as_deref().unwrap_or_else(|| unreachable!("frame handle used after drop"))
    }
}

impl DerefMut for FrameHandle {
    fn deref_mut(&mut self) -> &mut Frame {
        self.frame.as_deref_mut().unwrap_or_else(|| unreachable!("frame handle used after drop"))
    }
}

impl Drop for FrameHandle {
    fn drop(&mut self) {
        if let Some(frame) = self.frame.take() {
            // Cannot fail: the queue has room for every slot and this slot came from it.
            let _ = self.home.free.push(frame);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_return_on_drop_and_never_grow() {
        let pool = FramePool::new(3, || Frame::with_capacity(8, 8, 2, false));
        let a = pool.try_take().expect("slot");
        let b = pool.try_take().expect("slot");
        let c = pool.try_take().expect("slot");
        assert!(pool.try_take().is_none(), "a fourth slot must not appear");
        assert_eq!(pool.free(), 0);
        drop(b);
        assert_eq!(pool.free(), 1);
        drop((a, c));
        assert_eq!(pool.free(), 3);
        assert_eq!(pool.slots(), 3);
    }
}
