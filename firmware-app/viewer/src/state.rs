//! What the pages see, held once for all of them: the current chunks (with a change log, so a
//! page's task sends only what changed since it last looked, newest version first), the last
//! poses and the trajectory, the newest keyframe image and the newest status.
//!
//! The pipeline's threads write here under short locks (copies of bounded size, never I/O);
//! the pages' tasks read under the same locks and send outside them.

use bytes::Bytes;
use endo_core::frame::{PoseEstimate, Stamp};
use endo_map::ChunkId;
use std::collections::{BTreeMap, HashMap, VecDeque};

/// Removed chunks remembered so that a page that was behind still hears of the removal;
/// beyond this many the oldest are forgotten and a page that had not seen them compares its
/// whole map again (a resync, counted).
pub(crate) const TOMBSTONES: usize = 4096;
/// Poses kept for pages that are behind; a page further behind skips the rest (counted).
pub(crate) const POSE_RING: usize = 256;
/// Trajectory points kept for pages that join; when full, every other point is dropped and
/// from then on every second pose is kept (and so on), so the whole path stays.
pub(crate) const TRAJECTORY: usize = 16_384;

/// One chunk's newest version.
#[derive(Debug, Clone)]
pub(crate) struct ChunkEntry {
    /// The change that made it (the key in the log).
    pub seq: u64,
    /// Its version (from the mapper).
    pub version: u32,
    /// The keyframe whose fusion made it.
    pub keyframe_id: u32,
    /// That keyframe's capture time, Unix nanoseconds.
    pub t_capture_unix_ns: u64,
    /// The chunk as GLB; `None`: removed.
    pub glb: Option<Bytes>,
}

/// The map as pages see it.
#[derive(Debug, Default)]
pub(crate) struct Chunks {
    entries: HashMap<ChunkId, ChunkEntry>,
    log: BTreeMap<u64, ChunkId>,
    next_seq: u64,
    tombstones: usize,
    /// Changes up to here may have been forgotten.
    forgotten_to: u64,
    live: usize,
    bytes: usize,
}

/// What changed for one page.
pub(crate) enum Changes {
    /// These changes, in order, then the page is at `cursor`.
    Since { changes: Vec<(ChunkId, ChunkEntry)>, cursor: u64 },
    /// The page was too far behind: compare against every chunk.
    Resync,
}

impl Chunks {
    /// Records a chunk's new version (`glb` `None`: removed).
    pub fn update(&mut self, id: ChunkId, version: u32, keyframe_id: u32, t_capture_unix_ns: u64, glb: Option<Bytes>) {
        if glb.is_none() && !self.entries.contains_key(&id) {
            // Never seen: nothing to remove.
            return;
        }
        self.next_seq += 1;
        let seq = self.next_seq;
        let new_len = glb.as_ref().map_or(0, Bytes::len);
        if let Some(old) = self.entries.get(&id) {
            self.log.remove(&old.seq);
            match &old.glb {
                Some(b) => {
                    self.live -= 1;
                    self.bytes -= b.len();
                }
                None => self.tombstones -= 1,
            }
        }
        if glb.is_some() {
            self.live += 1;
            self.bytes += new_len;
        } else {
            self.tombstones += 1;
        }
        self.entries.insert(id, ChunkEntry { seq, version, keyframe_id, t_capture_unix_ns, glb });
        self.log.insert(seq, id);
        while self.tombstones > TOMBSTONES {
            let Some((&s, &oldest)) =
                self.log.iter().find(|(_, id)| self.entries.get(id).is_some_and(|e| e.glb.is_none()))
            else {
                break;
            };
            self.log.remove(&s);
            self.entries.remove(&oldest);
            self.tombstones -= 1;
            self.forgotten_to = self.forgotten_to.max(s);
        }
    }

    /// The changes after `cursor`, at most `max` of them.
    pub fn since(&self, cursor: u64, max: usize) -> Changes {
        if cursor < self.forgotten_to {
            return Changes::Resync;
        }
        let mut changes = Vec::new();
        let mut at = cursor;
        for (&seq, id) in self.log.range(cursor + 1..).take(max) {
            if let Some(e) = self.entries.get(id) {
                changes.push((*id, e.clone()));
            }
            at = seq;
        }
        Changes::Since { changes, cursor: at }
    }

    /// Every live chunk and the newest change: what a page compares against when it joins or
    /// resyncs.
    pub fn all(&self) -> (Vec<(ChunkId, ChunkEntry)>, u64) {
        let mut v: Vec<_> =
            self.entries.iter().filter(|(_, e)| e.glb.is_some()).map(|(id, e)| (*id, e.clone())).collect();
        v.sort_by_key(|(_, e)| e.seq);
        (v, self.next_seq)
    }

    /// Live chunks.
    pub fn live(&self) -> usize {
        self.live
    }

    /// GLB bytes of the live chunks.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// The newest change.
    #[cfg(test)]
    pub fn head(&self) -> u64 {
        self.next_seq
    }
}

/// One frame's pose as pages get it.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub(crate) struct PoseMsg {
    /// Frame sequence number.
    pub seq: u64,
    /// Capture time, Unix nanoseconds.
    pub t_capture_unix_ns: u64,
    /// Tracking state (`tracking`, `lost`, ...).
    pub state: &'static str,
    /// Camera position in the world, millimetres; absent without a pose.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub p: Option<[f32; 3]>,
    /// Camera orientation (x, y, z, w), world from camera.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub q: Option<[f32; 4]>,
    /// A keyframe was made from this frame.
    pub keyframe: bool,
    /// The current keyframe.
    pub keyframe_id: u32,
}

impl PoseMsg {
    pub fn of(stamp: &Stamp, t_capture_unix_ns: u64, p: &PoseEstimate) -> Self {
        let (pos, q) = if p.has_pose() {
            let t = p.world_from_camera.translation.vector;
            let q = p.world_from_camera.rotation.coords;
            (Some([t.x as f32, t.y as f32, t.z as f32]), Some([q.x as f32, q.y as f32, q.z as f32, q.w as f32]))
        } else {
            (None, None)
        };
        Self {
            seq: stamp.seq,
            t_capture_unix_ns,
            state: p.state.name(),
            p: pos,
            q,
            keyframe: p.keyframe,
            keyframe_id: p.keyframe_id,
        }
    }
}

/// The last poses and the decimated trajectory.
#[derive(Debug)]
pub(crate) struct Poses {
    ring: VecDeque<PoseMsg>,
    /// Poses pushed so far (a page's cursor counts the same way).
    pushed: u64,
    trajectory: Vec<[f32; 3]>,
    stride: u64,
    since_kept: u64,
}

impl Default for Poses {
    fn default() -> Self {
        Self {
            ring: VecDeque::with_capacity(POSE_RING),
            pushed: 0,
            trajectory: Vec::with_capacity(TRAJECTORY),
            stride: 1,
            since_kept: 0,
        }
    }
}

impl Poses {
    pub fn push(&mut self, m: PoseMsg) {
        if self.ring.len() == POSE_RING {
            self.ring.pop_front();
        }
        self.ring.push_back(m);
        self.pushed += 1;
        if let Some(p) = m.p {
            self.since_kept += 1;
            if self.since_kept >= self.stride {
                self.since_kept = 0;
                if self.trajectory.len() == TRAJECTORY {
                    let mut i = 0;
                    self.trajectory.retain(|_| {
                        i += 1;
                        i % 2 == 1
                    });
                    self.stride *= 2;
                }
                self.trajectory.push(p);
            }
        }
    }

    /// The poses after `cursor` (a count of poses) and how many of them were already gone.
    pub fn since(&self, cursor: u64) -> (Vec<PoseMsg>, u64, u64) {
        let first = self.pushed - self.ring.len() as u64;
        let skipped = first.saturating_sub(cursor);
        let from = cursor.max(first);
        let v = self.ring.iter().skip((from - first) as usize).copied().collect();
        (v, skipped, self.pushed)
    }

    /// Poses pushed so far.
    pub fn head(&self) -> u64 {
        self.pushed
    }

    /// The trajectory so far (decimated when long).
    pub fn trajectory(&self) -> &[[f32; 3]] {
        &self.trajectory
    }
}

/// The newest keyframe image, JPEG.
#[derive(Debug, Clone)]
pub(crate) struct KeyframeImage {
    /// Counts images (pages compare it).
    pub n: u64,
    /// The keyframe.
    pub id: u32,
    /// Its frame.
    pub seq: u64,
    /// Its capture time, Unix nanoseconds.
    pub t_capture_unix_ns: u64,
    /// Size.
    pub width: u32,
    /// Size.
    pub height: u32,
    /// The JPEG.
    pub jpeg: Bytes,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn glb(n: usize) -> Option<Bytes> {
        Some(Bytes::from(vec![7u8; n]))
    }

    #[test]
    fn changes_come_once_newest_version_only() {
        let mut c = Chunks::default();
        let (a, b) = (ChunkId([0, 0, 0]), ChunkId([1, 0, 0]));
        c.update(a, 1, 1, 10, glb(10));
        c.update(b, 1, 1, 10, glb(20));
        c.update(a, 2, 2, 20, glb(30));
        assert_eq!((c.live(), c.bytes()), (2, 50));
        let Changes::Since { changes, cursor } = c.since(0, 100) else { panic!("no resync expected") };
        let got: Vec<_> = changes.iter().map(|(id, e)| (*id, e.version)).collect();
        assert_eq!(got, vec![(b, 1), (a, 2)], "a's first version is superseded");
        let Changes::Since { changes, cursor: again } = c.since(cursor, 100) else { panic!() };
        assert!(changes.is_empty() && again == cursor);
        c.update(b, 2, 3, 30, None);
        assert_eq!((c.live(), c.bytes()), (1, 30));
        let Changes::Since { changes, .. } = c.since(cursor, 100) else { panic!() };
        assert_eq!(changes.len(), 1);
        assert!(changes[0].1.glb.is_none(), "the removal is a change");
        let (all, head) = c.all();
        assert_eq!(all.len(), 1);
        assert_eq!(head, c.head());
        // Removing what was never there changes nothing.
        c.update(ChunkId([9, 9, 9]), 1, 1, 1, None);
        assert_eq!(c.head(), head);
    }

    #[test]
    fn forgotten_removals_make_a_late_page_resync() {
        let mut c = Chunks::default();
        for i in 0..(TOMBSTONES as i32 + 10) {
            c.update(ChunkId([i, 0, 0]), 1, 1, 1, glb(1));
        }
        let Changes::Since { cursor, .. } = c.since(0, usize::MAX) else { panic!() };
        for i in 0..(TOMBSTONES as i32 + 10) {
            c.update(ChunkId([i, 0, 0]), 2, 2, 2, None);
        }
        assert_eq!(c.live(), 0);
        assert!(matches!(c.since(cursor, 10), Changes::Resync), "removals were forgotten");
        assert!(matches!(c.since(c.head(), 10), Changes::Since { .. }), "an up-to-date page need not resync");
    }

    #[test]
    fn poses_report_what_a_slow_page_missed_and_the_trajectory_stays_bounded() {
        let mut p = Poses::default();
        let stamp = Stamp::now();
        let mut est = PoseEstimate { state: endo_core::frame::TrackState::Tracking, ..Default::default() };
        for i in 0..(TRAJECTORY as u64 * 3) {
            est.world_from_camera = nalgebra::Isometry3::translation(i as f64, 0.0, 0.0);
            p.push(PoseMsg::of(&Stamp { seq: i, ..stamp }, 0, &est));
        }
        let (v, skipped, head) = p.since(0);
        assert_eq!(v.len(), POSE_RING);
        assert_eq!(skipped, TRAJECTORY as u64 * 3 - POSE_RING as u64);
        assert_eq!(head, TRAJECTORY as u64 * 3);
        let (v, skipped, _) = p.since(head - 3);
        assert_eq!((v.len(), skipped), (3, 0));
        let t = p.trajectory();
        assert!(t.len() <= TRAJECTORY && t.len() > TRAJECTORY / 4, "{}", t.len());
        assert_eq!(t[0], [0.0, 0.0, 0.0], "the start stays");
        assert!(t.windows(2).all(|w| w[1][0] > w[0][0]), "in order");
        assert!(t[t.len() - 1][0] > (TRAJECTORY as f32 * 3.0) - 10.0, "up to the end");
    }
}
