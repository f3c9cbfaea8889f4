//! The zenoh publisher: one session on a tokio multi-thread runtime, fed by bounded hand-over
//! structures that the pipeline's threads never wait on.
//!
//! - Mesh chunks: the mapper thread encodes each new chunk version as GLB and puts it in a
//!   [`MeshQueue`] (newest version per chunk wins; counted) and in the [`ChunkStore`] that the
//!   queryable serves. One task sends the queue with `CongestionControl::Block`, so large
//!   messages are never silently dropped by zenoh; when a subscriber is slow the task waits and
//!   the queue absorbs it, never the mapper.
//! - Poses: the pipeline's last thread puts every frame's pose in a fixed ring (oldest dropped
//!   when full; counted); a task sends them with `CongestionControl::Drop` and express delivery.
//! - Keyframe images: copied into a one-image mailbox allocated at start (a newer keyframe
//!   replaces an unsent one; counted), JPEG-encoded on a blocking worker and sent with Block.
//! - Status: handed over by the caller once a period, sent with Drop.
//! - A liveliness token `endo/<device>/alive` and a queryable on `endo/<device>/mesh/**` that
//!   replies with each current chunk on its own key.

mod link;
mod report;
pub mod ros2;
mod tasks;

use link::Link;

pub use report::PublishReport;
pub use ros2::{Ros2Options, Ros2Report};

use crate::queue::{ChunkStore, MeshQueue, Pending, Pushed};
use crate::{Keys, NetError, WireStamp};
use crossbeam_queue::ArrayQueue;
use endo_core::frame::{Frame, PoseEstimate, Stamp, TrackState};
use endo_core::runner::Sink;
use endo_map::encode::{ChunkMeta, glb};
use endo_map::{ChunkSink, ChunkUpdate};
use ros2::Ros2Shared;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use zenoh::bytes::ZBytes;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::{CongestionControl, Priority};

/// The zenoh encoding of mesh chunks: binary glTF's media type.
pub const GLB_ENCODING: &str = "model/gltf-binary";

/// What the publisher needs to start.
#[derive(Debug, Clone)]
pub struct PublishOptions {
    /// Device name: the `<device>` of every key.
    pub device: String,
    /// The zenoh session's configuration.
    pub zenoh: zenoh::Config,
    /// Where that configuration came from, for messages.
    pub zenoh_source: String,
    /// Mesh chunks waiting, at most: one place per chunk the volume can hold.
    pub mesh_queue: usize,
    /// Poses waiting, at most.
    pub pose_queue: usize,
    /// Publish keyframe images.
    pub keyframe_images: bool,
    /// JPEG quality, 1 to 100.
    pub jpeg_quality: u8,
    /// Bytes of the largest keyframe image (RGB), allocated at start.
    pub image_capacity: usize,
    /// Allow listening beyond loopback without TLS (`publish.allow_plaintext`).
    pub allow_plaintext: bool,
    /// ROS 2 topics over rmw_zenoh on the same session (`[ros2]`), when enabled.
    pub ros2: Option<Ros2Options>,
}

impl PublishOptions {
    /// Options from the appliance configuration; `image_capacity` is the RGB size of the
    /// largest image a keyframe can carry. Fails when the zenoh configuration file is missing
    /// or malformed, naming it.
    pub fn from_config(cfg: &config::Config, image_capacity: usize) -> Result<Self, NetError> {
        let p = &cfg.publish;
        let zenoh = crate::load_zenoh_config(&p.zenoh_config)?;
        let zenoh_source = if p.zenoh_config.as_os_str().is_empty() {
            "built-in config: loopback peer, no multicast".to_string()
        } else {
            p.zenoh_config.display().to_string()
        };
        Ok(Self {
            device: cfg.device.name.clone(),
            zenoh,
            zenoh_source,
            // Every chunk holds at least one block, so this never overflows: the queue bounds
            // versions (one per chunk), never loses a chunk.
            mesh_queue: cfg.mesh.max_blocks,
            pose_queue: p.pose_queue,
            keyframe_images: p.keyframe_images,
            jpeg_quality: p.jpeg_quality,
            image_capacity,
            allow_plaintext: p.allow_plaintext,
            ros2: Ros2Options::from_config(cfg),
        })
    }
}

/// Counters of the publisher; every replacement and drop is one of them.
#[derive(Debug, Default)]
pub struct PublishCounters {
    /// Chunk versions handed over by the mapper.
    pub mesh_updates: AtomicU64,
    /// Chunk versions that replaced a waiting older version of the same chunk.
    pub mesh_superseded: AtomicU64,
    /// Chunks pushed out of a full queue (still served by the queryable).
    pub mesh_dropped: AtomicU64,
    /// Chunk samples sent (puts).
    pub mesh_sent: AtomicU64,
    /// Chunk removals sent (deletes).
    pub mesh_deleted: AtomicU64,
    /// GLB bytes sent.
    pub mesh_bytes: AtomicU64,
    /// Chunks that could not be encoded.
    pub encode_errors: AtomicU64,
    /// Poses handed over.
    pub poses: AtomicU64,
    /// Poses dropped because the ring was full.
    pub poses_dropped: AtomicU64,
    /// Poses sent.
    pub poses_sent: AtomicU64,
    /// Keyframe images sent.
    pub keyframes_sent: AtomicU64,
    /// Keyframe images replaced by a newer keyframe before they were sent.
    pub keyframes_replaced: AtomicU64,
    /// Keyframe images skipped because the mailbox was being emptied at that instant.
    pub keyframes_busy: AtomicU64,
    /// Status messages sent.
    pub status_sent: AtomicU64,
    /// Queries answered.
    pub queries: AtomicU64,
    /// Replies sent to queries.
    pub query_replies: AtomicU64,
    /// zenoh operations that failed (put, delete, reply).
    pub send_errors: AtomicU64,
    /// Chunk versions and removals not sent because no subscriber matched (none connected,
    /// or the router down); the queryable still serves the chunks to whoever joins.
    pub mesh_unrouted: AtomicU64,
    /// Poses, keyframe images and status messages not sent because no subscriber matched.
    pub unrouted: AtomicU64,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct PoseSample {
    stamp: Stamp,
    pose: PoseEstimate,
}

/// One keyframe image between the pipeline and the encoder.
struct ImageSlot {
    full: bool,
    id: u32,
    stamp: Stamp,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

struct Shared {
    keys: Keys,
    counters: PublishCounters,
    closing: AtomicBool,
    mesh: Mutex<MeshQueue<ZBytes>>,
    store: Mutex<ChunkStore<ZBytes>>,
    mesh_ready: tokio::sync::Notify,
    poses: ArrayQueue<PoseSample>,
    pose_ready: tokio::sync::Notify,
    images: bool,
    image: Mutex<ImageSlot>,
    image_ready: tokio::sync::Notify,
    jpeg_quality: u8,
    state: AtomicU8,
    /// The newest status message not sent yet (a newer one replaces it).
    status: Mutex<Option<(Vec<u8>, WireStamp)>>,
    status_ready: tokio::sync::Notify,
    /// The ROS 2 side, when `[ros2]` is on.
    ros2: Option<Arc<Ros2Shared>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere never takes the publisher down with it: the data is plain values.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The name of a tracking state in payloads.
pub fn state_name(s: TrackState) -> &'static str {
    s.name()
}

impl Shared {
    fn on_chunk(&self, u: &ChunkUpdate<'_>) {
        self.counters.mesh_updates.fetch_add(1, Relaxed);
        let stamp = WireStamp::of(&u.stamp);
        let payload = if u.mesh.indices.is_empty() {
            None
        } else {
            let meta =
                ChunkMeta { id: u.id, version: u.version, keyframe_id: u.keyframe_id, t_source_s: u.stamp.t_source_s };
            match glb(&[(meta, u.mesh)]) {
                Ok(bytes) => Some(bytes),
                Err(e) => {
                    self.counters.encode_errors.fetch_add(1, Relaxed);
                    tracing::warn!(chunk = %u.id, "cannot encode chunk: {e}");
                    return;
                }
            }
        };
        if let Some(r2) = &self.ros2 {
            r2.on_chunk(u, stamp);
        }
        let payload = payload.map(|b| (b.len(), ZBytes::from(b)));
        lock(&self.store).update(u.id, payload.clone().map(|(len, z)| (z, len)), stamp);
        let pushed = lock(&self.mesh).push(Pending { id: u.id, payload: payload.map(|(_, z)| z), stamp });
        tasks::count_pushed(pushed, &self.counters.mesh_superseded, &self.counters.mesh_dropped);
        self.mesh_ready.notify_one();
    }

    fn on_frame(&self, f: &Frame) {
        self.state.store(f.pose.state.code(), Relaxed);
        self.counters.poses.fetch_add(1, Relaxed);
        let sample = PoseSample { stamp: f.stamp, pose: f.pose };
        if let Some(r2) = &self.ros2 {
            r2.on_pose(sample);
        }
        if self.poses.force_push(sample).is_some() {
            self.counters.poses_dropped.fetch_add(1, Relaxed);
        }
        self.pose_ready.notify_one();
        if self.images && f.pose.keyframe && f.pose.has_pose() {
            let img = if f.enhanced.is_empty() { &f.pre } else { &f.enhanced };
            let Ok(mut slot) = self.image.try_lock() else {
                self.counters.keyframes_busy.fetch_add(1, Relaxed);
                return;
            };
            let bytes = img.as_bytes();
            // Never grow the mailbox on the pipeline's thread: an image larger than planned is
            // skipped (it cannot happen with the configured sizes).
            if bytes.is_empty() || bytes.len() > slot.rgb.capacity() {
                self.counters.keyframes_busy.fetch_add(1, Relaxed);
                return;
            }
            if slot.full {
                self.counters.keyframes_replaced.fetch_add(1, Relaxed);
            }
            slot.rgb.clear();
            slot.rgb.extend_from_slice(bytes);
            slot.width = img.width();
            slot.height = img.height();
            slot.id = f.pose.keyframe_id;
            slot.stamp = f.stamp;
            slot.full = true;
            drop(slot);
            self.image_ready.notify_one();
        }
    }

    fn report(&self) -> PublishReport {
        let c = &self.counters;
        let (chunks_held, chunk_bytes_held) = {
            let s = lock(&self.store);
            (s.len(), s.bytes())
        };
        PublishReport {
            mesh_updates: c.mesh_updates.load(Relaxed),
            mesh_superseded: c.mesh_superseded.load(Relaxed),
            mesh_dropped: c.mesh_dropped.load(Relaxed),
            mesh_sent: c.mesh_sent.load(Relaxed),
            mesh_deleted: c.mesh_deleted.load(Relaxed),
            mesh_bytes: c.mesh_bytes.load(Relaxed),
            encode_errors: c.encode_errors.load(Relaxed),
            mesh_waiting: lock(&self.mesh).len(),
            chunks_held,
            chunk_bytes_held,
            poses: c.poses.load(Relaxed),
            poses_dropped: c.poses_dropped.load(Relaxed),
            poses_sent: c.poses_sent.load(Relaxed),
            keyframes_sent: c.keyframes_sent.load(Relaxed),
            keyframes_replaced: c.keyframes_replaced.load(Relaxed),
            keyframes_busy: c.keyframes_busy.load(Relaxed),
            status_sent: c.status_sent.load(Relaxed),
            queries: c.queries.load(Relaxed),
            query_replies: c.query_replies.load(Relaxed),
            send_errors: c.send_errors.load(Relaxed),
            mesh_unrouted: c.mesh_unrouted.load(Relaxed),
            unrouted: c.unrouted.load(Relaxed),
            ros2: self.ros2.as_ref().map(|r| r.report()),
        }
    }
}

/// The pose payload of `endo/<device>/pose` (JSON).
pub fn pose_json(seq: u64, t_source_s: f64, p: &PoseEstimate) -> serde_json::Value {
    let (position, orientation) = if p.has_pose() {
        let t = p.world_from_camera.translation.vector;
        let q = p.world_from_camera.rotation.coords; // x, y, z, w
        (serde_json::json!([t.x, t.y, t.z]), serde_json::json!([q.x, q.y, q.z, q.w]))
    } else {
        (serde_json::Value::Null, serde_json::Value::Null)
    };
    serde_json::json!({
        "seq": seq,
        "t_source_s": t_source_s,
        "state": state_name(p.state),
        "position_mm": position,
        "orientation_xyzw": orientation,
        "keyframe": p.keyframe,
        "keyframe_id": p.keyframe_id,
        "segment": p.segment,
        "inliers": p.inliers,
        "residual_mm": if p.residual_mm.is_finite() { serde_json::json!(p.residual_mm) } else { serde_json::Value::Null },
    })
}

/// A running publisher. Dropping it without [`Publisher::finish`] closes the session too, but
/// without sending what is still queued.
pub struct Publisher {
    runtime: tokio::runtime::Runtime,
    shared: Arc<Shared>,
    link: Arc<Link>,
    status_seq: AtomicU64,
}

impl Publisher {
    /// Opens the zenoh session, declares the liveliness token and the queryable, and starts the
    /// sending tasks. In client mode the session opens in the background, retrying with
    /// back-off while no router is reachable; the pipeline does not wait for it. Fails with the
    /// configuration's source named when it listens beyond loopback without TLS (unless
    /// allowed), or when a peer's session cannot open (a port in use, a bad certificate).
    pub fn start(opts: PublishOptions) -> Result<Self, NetError> {
        crate::check_exposure(&opts.zenoh, &opts.zenoh_source, opts.allow_plaintext)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("endo-publish")
            .on_thread_start(|| endo_core::priority::enter_background("endo-publish"))
            .enable_all()
            .build()
            .map_err(NetError::Runtime)?;
        let keys = Keys::new(&opts.device);
        let shared = Arc::new(Shared {
            keys,
            counters: PublishCounters::default(),
            closing: AtomicBool::new(false),
            mesh: Mutex::new(MeshQueue::new(opts.mesh_queue)),
            store: Mutex::new(ChunkStore::new()),
            mesh_ready: tokio::sync::Notify::new(),
            poses: ArrayQueue::new(opts.pose_queue.max(1)),
            pose_ready: tokio::sync::Notify::new(),
            images: opts.keyframe_images,
            image: Mutex::new(ImageSlot {
                full: false,
                id: 0,
                stamp: Stamp::now(),
                width: 0,
                height: 0,
                rgb: Vec::with_capacity(if opts.keyframe_images { opts.image_capacity } else { 0 }),
            }),
            image_ready: tokio::sync::Notify::new(),
            jpeg_quality: opts.jpeg_quality.clamp(1, 100),
            state: AtomicU8::new(0),
            status: Mutex::new(None),
            status_ready: tokio::sync::Notify::new(),
            ros2: opts.ros2.clone().map(|o| Arc::new(Ros2Shared::new(o, opts.mesh_queue))),
        });
        let client = link::is_client(&opts.zenoh);
        let link = Arc::new(Link { client, ..Link::default() });
        if client {
            let task = link::connect_in_background(
                Arc::clone(&shared),
                Arc::clone(&link),
                opts.zenoh,
                opts.zenoh_source,
                opts.device,
            );
            *lock(&link.connector) = Some(runtime.spawn(task));
        } else {
            let opened = link::open_now(&runtime, &shared, opts.zenoh, &opts.zenoh_source)?;
            link.install(opened, &opts.device, &opts.zenoh_source);
        }
        Ok(Self { runtime, shared, link, status_seq: AtomicU64::new(0) })
    }

    /// The chunk sink to install on the mapper (`MapperHandle::set_sink`).
    pub fn chunk_sink(&self) -> ChunkSink {
        let shared = Arc::clone(&self.shared);
        Box::new(move |u: &ChunkUpdate<'_>| shared.on_chunk(u))
    }

    /// The frame sink to install on the pipeline (`PipelineBuilder::sink`): every frame's pose,
    /// and keyframe images.
    pub fn frame_sink(&self) -> Sink {
        let shared = Arc::clone(&self.shared);
        Box::new(move |f: &Frame| shared.on_frame(f))
    }

    /// The tracking state of the last frame seen.
    pub fn tracking_state(&self) -> &'static str {
        TrackState::from_code(self.shared.state.load(Relaxed)).name()
    }

    /// Sends a status message (JSON) on `endo/<device>/status`, without waiting; counted as
    /// unrouted when no subscriber matches or the session is not open.
    pub fn publish_status(&self, status: &serde_json::Value) {
        let seq = self.status_seq.fetch_add(1, Relaxed);
        let stamp = WireStamp { seq, t_capture_unix_ns: crate::unix_ns_now(), t_source_s: 0.0 };
        let payload = serde_json::to_vec(status).unwrap_or_default();
        if let (Some(r2), Some(_)) = (&self.shared.ros2, self.link.session()) {
            r2.on_status(stamp.t_capture_unix_ns, status);
        }
        if self.link.session().is_none() {
            self.shared.counters.unrouted.fetch_add(1, Relaxed);
            return;
        }
        // One publisher, declared when the session opened, sends it (see `status_task`); a
        // message still waiting is replaced by the newer one.
        *lock(&self.shared.status) = Some((payload, stamp));
        self.shared.status_ready.notify_one();
    }

    /// zenoh peers connected to this session now (subscribers, or the router in client mode
    /// counts as none: see [`Publisher::routers`]).
    pub fn peers(&self) -> usize {
        self.link.session().map_or(0, |s| self.runtime.block_on(async { s.info().peers_zid().await.count() }))
    }

    /// zenoh routers this session is connected to now.
    pub fn routers(&self) -> usize {
        self.link.session().map_or(0, |s| self.runtime.block_on(async { s.info().routers_zid().await.count() }))
    }

    /// The network's state in a few words: `peer`, `client, router connected`, or `no router`
    /// with the attempts and the last reason.
    pub fn network(&self) -> String {
        match (self.link.client, self.link.session()) {
            (false, _) => format!("peer, {} connected", self.peers()),
            (true, Some(_)) if self.routers() > 0 => "router connected".into(),
            (true, Some(_)) => "no router (reconnecting)".into(),
            (true, None) => {
                format!("no router ({} attempts: {})", self.link.attempts.load(Relaxed), lock(&self.link.last_error))
            }
        }
    }

    /// The status line's part: the network's state and what was sent.
    pub fn status(&self) -> String {
        format!("{} | {}", self.network(), self.report().status())
    }

    /// The counters as of now.
    pub fn report(&self) -> PublishReport {
        self.shared.report()
    }

    /// Sends what is still queued (waiting at most `grace`), withdraws the liveliness token and
    /// the queryable, and closes the session.
    pub fn finish(self, grace: Duration) -> PublishReport {
        self.shared.closing.store(true, Relaxed);
        self.shared.mesh_ready.notify_one();
        self.shared.pose_ready.notify_one();
        self.shared.image_ready.notify_one();
        self.shared.status_ready.notify_one();
        if let Some(r2) = &self.shared.ros2 {
            r2.wake_all();
        }
        if let Some(c) = lock(&self.link.connector).take() {
            c.abort();
        }
        let declared = lock(&self.link.declared).take();
        let session = self.link.session().cloned();
        self.runtime.block_on(async {
            if let Some(d) = declared {
                let all = async {
                    for t in d.senders {
                        let _ = t.await;
                    }
                };
                if tokio::time::timeout(grace, all).await.is_err() {
                    tracing::warn!("publisher: gave up sending the rest after {grace:?}");
                }
                let _ = tokio::time::timeout(grace, d.token.undeclare()).await;
                for t in d.ros2_tokens {
                    let _ = tokio::time::timeout(grace, t.undeclare()).await;
                }
                d.query_task.abort();
            }
            if let Some(s) = session {
                let _ = tokio::time::timeout(grace, s.close()).await;
            }
        });
        let report = self.shared.report();
        self.runtime.shutdown_timeout(Duration::from_millis(100));
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_payload_follows_the_protocol() {
        let mut p = PoseEstimate {
            state: TrackState::Tracking,
            keyframe_id: 3,
            inliers: 50,
            residual_mm: 0.25,
            ..Default::default()
        };
        p.world_from_camera = nalgebra::Isometry3::translation(1.0, -2.0, 3.0);
        let v = pose_json(7, 0.5, &p);
        assert_eq!(v["seq"], 7);
        assert_eq!(v["state"], "tracking");
        assert_eq!(v["position_mm"], serde_json::json!([1.0, -2.0, 3.0]));
        assert_eq!(v["orientation_xyzw"], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
        assert_eq!(v["keyframe_id"], 3);
        p.state = TrackState::Lost;
        p.residual_mm = f32::NAN;
        let v = pose_json(8, 0.6, &p);
        assert_eq!(v["state"], "lost");
        assert!(v["position_mm"].is_null() && v["orientation_xyzw"].is_null() && v["residual_mm"].is_null());
    }
}
