//! The Foxglove WebSocket protocol (Foxglove, Lichtblick) with the official `foxglove` crate,
//! and an MCAP recording of the same channels:
//!
//! - `/endo/scene`: `foxglove.SceneUpdate`, one entity per chunk (id = the chunk's id) holding a
//!   `ModelPrimitive` with the chunk's GLB; a deletion when a chunk goes. A client that
//!   subscribes gets the whole current map.
//! - `/endo/camera`: `foxglove.FrameTransform` `endo_world` → `endo_camera`, every frame.
//! - `/endo/keyframe`: `foxglove.CompressedImage` (JPEG), every keyframe.
//! - `/endo/status`: the status message (JSON), once a period.
//!
//! The pipeline's threads hand over under short locks (chunks: newest version per chunk; poses:
//! a bounded queue, oldest dropped and counted; the keyframe: a mailbox allocated at start), and
//! one worker thread encodes and logs. The crate queues per client (oldest dropped when a
//! client is slow) and writes the MCAP file from that worker, so no pipeline thread writes.

use crate::{ImageSlot, lock, unix_ns_at};
use bytes::Bytes;
use endo_core::frame::{Frame, Stamp};
use endo_map::{ChunkId, ChunkSink, ChunkUpdate};
use foxglove::schemas::{
    CompressedImage, FrameTransform, ModelPrimitive, Pose, Quaternion, SceneEntity, SceneEntityDeletion, SceneUpdate,
    Timestamp, Vector3, scene_entity_deletion,
};
use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// The scene's topic.
pub const SCENE_TOPIC: &str = "/endo/scene";
/// The camera's topic.
pub const CAMERA_TOPIC: &str = "/endo/camera";
/// The keyframes' topic.
pub const KEYFRAME_TOPIC: &str = "/endo/keyframe";
/// The status topic.
pub const STATUS_TOPIC: &str = "/endo/status";
/// The map's frame.
pub const WORLD_FRAME: &str = "endo_world";
/// The camera's frame.
pub const CAMERA_FRAME: &str = "endo_camera";
/// Poses waiting for the worker, at most.
const POSES: usize = 256;
/// Entities per `SceneUpdate` when a client is sent the whole map.
const PER_UPDATE: usize = 16;

/// Why the Foxglove server could not start.
#[derive(Debug, thiserror::Error)]
pub enum FoxgloveError {
    /// `foxglove.listen` is not an address and port.
    #[error("foxglove.listen = {0:?}: not an address and port such as 127.0.0.1:8765")]
    Listen(String),
    /// Beyond loopback without consent.
    #[error(
        "foxglove.listen = {0}: beyond loopback anyone on that network could watch the video and the map \
         (the protocol is served without TLS); set foxglove.allow_plaintext = true"
    )]
    Plaintext(String),
    /// The server did not start (the port is in use).
    #[error("foxglove: cannot serve on {addr}: {reason}")]
    Start {
        /// The address.
        addr: String,
        /// The crate's reason.
        reason: String,
    },
    /// The MCAP file could not be created.
    #[error("foxglove.mcap = {file}: {reason}")]
    Mcap {
        /// The file.
        file: String,
        /// Why.
        reason: String,
    },
    /// The runtime could not be built.
    #[error("foxglove: cannot start the runtime: {0}")]
    Runtime(std::io::Error),
}

/// What the Foxglove server needs.
#[derive(Debug, Clone)]
pub struct FoxgloveOptions {
    /// Where to listen.
    pub listen: String,
    /// Also record to this MCAP file.
    pub mcap: Option<PathBuf>,
    /// Allow beyond loopback.
    pub allow_plaintext: bool,
    /// Bytes of the largest keyframe image (RGB), allocated at start.
    pub image_capacity: usize,
    /// JPEG quality, 1 to 100.
    pub jpeg_quality: u8,
}

impl FoxgloveOptions {
    /// Options from `[foxglove]`.
    pub fn from_config(cfg: &config::Config, image_capacity: usize) -> Self {
        let f = &cfg.foxglove;
        Self {
            listen: f.listen.clone(),
            mcap: (!f.mcap.as_os_str().is_empty()).then(|| f.mcap.clone()),
            allow_plaintext: f.allow_plaintext,
            image_capacity,
            jpeg_quality: cfg.publish.jpeg_quality,
        }
    }
}

/// What the Foxglove server did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct FoxgloveReport {
    /// The address it listened on.
    pub listen: String,
    /// The MCAP file, when recording.
    pub mcap: Option<String>,
    /// Clients connected now.
    pub clients: usize,
    /// Chunk versions handed over.
    pub chunk_updates: u64,
    /// Chunk versions replaced by a newer one before they were logged.
    pub chunks_superseded: u64,
    /// Scene updates logged (entities and deletions).
    pub scene_updates: u64,
    /// Entities sent to clients that subscribed late (the whole map each time).
    pub resent_entities: u64,
    /// Camera transforms logged.
    pub transforms: u64,
    /// Poses dropped because the worker was behind.
    pub poses_dropped: u64,
    /// Keyframe images logged.
    pub images: u64,
    /// Keyframe images skipped (the worker held the mailbox, or a newer one replaced it).
    pub images_skipped: u64,
    /// Status messages logged.
    pub status: u64,
    /// Chunks that could not be encoded.
    pub encode_errors: u64,
}

impl std::fmt::Display for FoxgloveReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "foxglove {}: {} client(s), {} scene updates ({} superseded), {} transforms ({} dropped), {} images{}",
            self.listen,
            self.clients,
            self.scene_updates,
            self.chunks_superseded,
            self.transforms,
            self.poses_dropped,
            self.images,
            self.mcap.as_ref().map_or(String::new(), |m| format!(", recorded to {m}")),
        )
    }
}

#[derive(Debug, Clone, Copy)]
struct PoseItem {
    t_ns: u64,
    p: [f64; 3],
    q: [f64; 4],
}

#[derive(Default)]
struct Inbox {
    /// Newest unlogged version per chunk (`None` payload: removed).
    chunks: BTreeMap<ChunkId, (u32, u64, Option<Bytes>)>,
    poses: std::collections::VecDeque<PoseItem>,
    status: Option<(u64, Vec<u8>)>,
    /// Sinks (clients) that subscribed to the scene and need the whole map.
    resend: Vec<foxglove::SinkId>,
    closing: bool,
}

#[derive(Default)]
struct Counters {
    chunk_updates: AtomicU64,
    chunks_superseded: AtomicU64,
    scene_updates: AtomicU64,
    resent_entities: AtomicU64,
    transforms: AtomicU64,
    poses_dropped: AtomicU64,
    images: AtomicU64,
    images_skipped: AtomicU64,
    status: AtomicU64,
    encode_errors: AtomicU64,
}

struct Shared {
    inbox: Mutex<Inbox>,
    wake: Condvar,
    mailbox: Mutex<ImageSlot>,
    counters: Counters,
    clients: AtomicU64,
    listen: std::sync::OnceLock<String>,
    mcap: Option<String>,
}

impl Shared {
    fn wake(&self) {
        self.wake.notify_one();
    }

    fn on_chunk(&self, u: &ChunkUpdate<'_>) {
        self.counters.chunk_updates.fetch_add(1, Relaxed);
        let Ok(payload) = crate::chunk_glb(u, "foxglove") else {
            self.counters.encode_errors.fetch_add(1, Relaxed);
            return;
        };
        let t = unix_ns_at(u.stamp.t_capture);
        if lock(&self.inbox).chunks.insert(u.id, (u.version, t, payload)).is_some() {
            self.counters.chunks_superseded.fetch_add(1, Relaxed);
        }
        self.wake();
    }

    fn on_frame(&self, f: &Frame) {
        if f.pose.has_pose() {
            let t = f.pose.world_from_camera.translation.vector;
            let q = f.pose.world_from_camera.rotation.coords;
            let item = PoseItem {
                t_ns: unix_ns_at(f.stamp.t_capture),
                p: [t.x / 1000.0, t.y / 1000.0, t.z / 1000.0],
                q: [q.x, q.y, q.z, q.w],
            };
            let mut inbox = lock(&self.inbox);
            if inbox.poses.len() == POSES {
                inbox.poses.pop_front();
                self.counters.poses_dropped.fetch_add(1, Relaxed);
            }
            inbox.poses.push_back(item);
        }
        if f.pose.keyframe && f.pose.has_pose() {
            // A replaced image and a skipped one are both images Foxglove never gets.
            match crate::offer_keyframe(&self.mailbox, f) {
                crate::Offer::Stored { replaced: false } => {}
                crate::Offer::Stored { replaced: true } | crate::Offer::Skipped => {
                    self.counters.images_skipped.fetch_add(1, Relaxed);
                }
            }
        }
        self.wake();
    }

    fn report(&self) -> FoxgloveReport {
        let c = &self.counters;
        FoxgloveReport {
            listen: self.listen.get().cloned().unwrap_or_default(),
            mcap: self.mcap.clone(),
            clients: self.clients.load(Relaxed) as usize,
            chunk_updates: c.chunk_updates.load(Relaxed),
            chunks_superseded: c.chunks_superseded.load(Relaxed),
            scene_updates: c.scene_updates.load(Relaxed),
            resent_entities: c.resent_entities.load(Relaxed),
            transforms: c.transforms.load(Relaxed),
            poses_dropped: c.poses_dropped.load(Relaxed),
            images: c.images.load(Relaxed),
            images_skipped: c.images_skipped.load(Relaxed),
            status: c.status.load(Relaxed),
            encode_errors: c.encode_errors.load(Relaxed),
        }
    }
}

/// Hears the crate's client events: counts clients, and asks the worker to send the whole map
/// to a client that subscribes to the scene.
struct Listener(Arc<Shared>);

impl foxglove::websocket::ServerListener for Listener {
    fn on_subscribe(&self, client: foxglove::websocket::Client, channel: foxglove::websocket::ChannelView) {
        if channel.topic() == SCENE_TOPIC
            && let Some(sink) = client.sink_id()
        {
            lock(&self.0.inbox).resend.push(sink);
            self.0.wake();
        }
    }
    fn on_client_connect(&self) {
        self.0.clients.fetch_add(1, Relaxed);
    }
    fn on_client_disconnect(&self) {
        self.0.clients.fetch_sub(1, Relaxed);
    }
}

fn timestamp(t_ns: u64) -> Timestamp {
    Timestamp::new((t_ns / 1_000_000_000) as u32, (t_ns % 1_000_000_000) as u32)
}

/// The entity of one chunk. The GLB's root node turns the map's millimetres (camera axes: y
/// down, z forward) into glTF's metres, y up; the model's pose turns that half turn back, so the
/// mesh lies in `endo_world` like the camera's transforms.
fn entity(id: ChunkId, version: u32, t_ns: u64, glb: &Bytes) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(t_ns)),
        frame_id: WORLD_FRAME.into(),
        id: id.to_string(),
        metadata: vec![foxglove::schemas::KeyValuePair { key: "version".into(), value: version.to_string() }],
        models: vec![ModelPrimitive {
            pose: Some(Pose {
                position: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
                orientation: Some(Quaternion { x: 1.0, y: 0.0, z: 0.0, w: 0.0 }),
            }),
            scale: Some(Vector3 { x: 1.0, y: 1.0, z: 1.0 }),
            color: None,
            override_color: false,
            url: String::new(),
            media_type: "model/gltf-binary".into(),
            data: glb.clone(),
        }],
        ..Default::default()
    }
}

struct Channels {
    scene: foxglove::Channel<SceneUpdate>,
    camera: foxglove::Channel<FrameTransform>,
    keyframe: foxglove::Channel<CompressedImage>,
    status: Arc<foxglove::RawChannel>,
}

/// The worker: logs what the pipeline handed over, keeps the current map for late subscribers.
fn worker(shared: &Shared, ch: &Channels, jpeg_quality: u8, capacity: usize) {
    let mut map: HashMap<ChunkId, (u32, u64, Bytes)> = HashMap::new();
    let mut rgb: Vec<u8> = Vec::with_capacity(capacity);
    loop {
        let (chunks, poses, status, resend, closing) = {
            let mut inbox = lock(&shared.inbox);
            while inbox.chunks.is_empty()
                && inbox.poses.is_empty()
                && inbox.status.is_none()
                && inbox.resend.is_empty()
                && !inbox.closing
                && !shared.mailbox.try_lock().is_ok_and(|s| s.full)
            {
                inbox = shared
                    .wake
                    .wait_timeout(inbox, Duration::from_millis(100))
                    .map_or_else(|e| e.into_inner().0, |r| r.0);
            }
            (
                std::mem::take(&mut inbox.chunks),
                std::mem::take(&mut inbox.poses),
                inbox.status.take(),
                std::mem::take(&mut inbox.resend),
                inbox.closing,
            )
        };
        for p in poses {
            ch.camera.log_with_time(
                &FrameTransform {
                    timestamp: Some(timestamp(p.t_ns)),
                    parent_frame_id: WORLD_FRAME.into(),
                    child_frame_id: CAMERA_FRAME.into(),
                    translation: Some(Vector3 { x: p.p[0], y: p.p[1], z: p.p[2] }),
                    rotation: Some(Quaternion { x: p.q[0], y: p.q[1], z: p.q[2], w: p.q[3] }),
                },
                p.t_ns,
            );
            shared.counters.transforms.fetch_add(1, Relaxed);
        }
        if !chunks.is_empty() {
            let mut update = SceneUpdate::default();
            let mut t_last = 0;
            for (id, (version, t, payload)) in chunks {
                t_last = t_last.max(t);
                match payload {
                    Some(glb) => {
                        update.entities.push(entity(id, version, t, &glb));
                        map.insert(id, (version, t, glb));
                    }
                    None => {
                        map.remove(&id);
                        update.deletions.push(SceneEntityDeletion {
                            timestamp: Some(timestamp(t)),
                            r#type: scene_entity_deletion::Type::MatchingId as i32,
                            id: id.to_string(),
                        });
                    }
                }
            }
            ch.scene.log_with_time(&update, t_last);
            shared.counters.scene_updates.fetch_add(1, Relaxed);
        }
        for sink in resend {
            let mut all: Vec<_> = map.iter().collect();
            all.sort_by_key(|(id, _)| **id);
            for part in all.chunks(PER_UPDATE) {
                let update = SceneUpdate {
                    deletions: Vec::new(),
                    entities: part.iter().map(|(id, (v, t, g))| entity(**id, *v, *t, g)).collect(),
                };
                ch.scene.log_to_sink(&update, Some(sink));
                shared.counters.resent_entities.fetch_add(part.len() as u64, Relaxed);
            }
        }
        let image = {
            let mut slot = lock(&shared.mailbox);
            slot.full.then(|| {
                slot.full = false;
                rgb.clear();
                rgb.extend_from_slice(&slot.rgb);
                (slot.id, slot.stamp, slot.width, slot.height)
            })
        };
        if let Some((id, stamp, w, h)) = image {
            log_image(shared, ch, &rgb, (id, stamp, w, h), jpeg_quality);
        }
        if let Some((t, json)) = status {
            ch.status.log_with_meta(&json, foxglove::PartialMetadata { log_time: Some(t) });
            shared.counters.status.fetch_add(1, Relaxed);
        }
        if closing {
            return;
        }
    }
}

fn log_image(shared: &Shared, ch: &Channels, rgb: &[u8], (id, stamp, w, h): (u32, Stamp, u32, u32), quality: u8) {
    let mut jpeg = Vec::new();
    match image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality).encode(
        rgb,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    ) {
        Ok(()) => {
            let t = unix_ns_at(stamp.t_capture);
            ch.keyframe.log_with_time(
                &CompressedImage {
                    timestamp: Some(timestamp(t)),
                    frame_id: CAMERA_FRAME.into(),
                    data: Bytes::from(jpeg),
                    format: "jpeg".into(),
                },
                t,
            );
            shared.counters.images.fetch_add(1, Relaxed);
        }
        Err(e) => tracing::warn!(keyframe = id, "foxglove: cannot encode the keyframe image: {e}"),
    }
}

/// A running Foxglove server (and recording).
pub struct FoxgloveServer {
    /// The crate's context: channels and sinks live as long as it does.
    _ctx: Arc<foxglove::Context>,
    runtime: tokio::runtime::Runtime,
    shared: Arc<Shared>,
    server: Option<foxglove::WebSocketServerHandle>,
    mcap: Option<foxglove::McapWriterHandle<std::io::BufWriter<std::fs::File>>>,
    worker: Option<std::thread::JoinHandle<()>>,
    addr: SocketAddr,
}

impl FoxgloveServer {
    /// Starts serving (and recording); errors name the key.
    pub fn start(opts: FoxgloveOptions) -> Result<Self, FoxgloveError> {
        let addr: SocketAddr = opts.listen.parse().map_err(|_| FoxgloveError::Listen(opts.listen.clone()))?;
        if !addr.ip().is_loopback() {
            if !opts.allow_plaintext {
                return Err(FoxgloveError::Plaintext(opts.listen));
            }
            tracing::warn!(listen = %addr, "FOXGLOVE WITHOUT TLS beyond this machine (foxglove.allow_plaintext = true)");
        }
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("endo-foxglove")
            .on_thread_start(|| endo_core::priority::enter_background("endo-foxglove"))
            .enable_all()
            .build()
            .map_err(FoxgloveError::Runtime)?;
        let ctx = foxglove::Context::new();
        let channels = Channels {
            scene: ctx.channel_builder(SCENE_TOPIC).build::<SceneUpdate>(),
            camera: ctx.channel_builder(CAMERA_TOPIC).build::<FrameTransform>(),
            keyframe: ctx.channel_builder(KEYFRAME_TOPIC).build::<CompressedImage>(),
            status: ctx
                .channel_builder(STATUS_TOPIC)
                .message_encoding("json")
                .schema(foxglove::Schema::new(
                    "endo_edge.Status",
                    "jsonschema",
                    br#"{"type":"object","description":"endo-edge status (docs/zenoh-protocol.md)"}"#.as_slice(),
                ))
                .build_raw()
                .map_err(|e| FoxgloveError::Start { addr: opts.listen.clone(), reason: e.to_string() })?,
        };
        let mcap = match &opts.mcap {
            Some(path) => Some(
                ctx.mcap_writer()
                    .create_new_buffered_file(path)
                    .map_err(|e| FoxgloveError::Mcap { file: path.display().to_string(), reason: e.to_string() })?,
            ),
            None => None,
        };
        let shared = Arc::new(Shared {
            inbox: Mutex::new(Inbox::default()),
            wake: Condvar::new(),
            mailbox: Mutex::new(ImageSlot {
                full: false,
                id: 0,
                stamp: Stamp::now(),
                width: 0,
                height: 0,
                rgb: Vec::with_capacity(opts.image_capacity),
            }),
            counters: Counters::default(),
            clients: AtomicU64::new(0),
            listen: std::sync::OnceLock::new(),
            mcap: opts.mcap.as_ref().map(|p| p.display().to_string()),
        });
        let server = runtime
            .block_on(
                ctx.websocket_server()
                    .name(format!("endo-edge {}", env!("CARGO_PKG_VERSION")))
                    .bind(addr.ip().to_string(), addr.port())
                    .listener(Arc::new(Listener(Arc::clone(&shared))))
                    .message_backlog_size(4096)
                    .tokio_runtime(runtime.handle())
                    .start(),
            )
            .map_err(|e| FoxgloveError::Start { addr: opts.listen.clone(), reason: e.to_string() })?;
        let local = SocketAddr::new(addr.ip(), server.port());
        let _ = shared.listen.set(local.to_string());
        let w = Arc::clone(&shared);
        let (quality, capacity) = (opts.jpeg_quality.clamp(1, 100), opts.image_capacity);
        let worker = std::thread::Builder::new()
            .name("endo-foxglove".into())
            .spawn(move || {
                endo_core::priority::enter_background("endo-foxglove");
                worker(&w, &channels, quality, capacity)
            })
            .map_err(FoxgloveError::Runtime)?;
        Ok(Self { _ctx: ctx, runtime, shared, server: Some(server), mcap, worker: Some(worker), addr: local })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The chunk sink to install on the mapper.
    pub fn chunk_sink(&self) -> ChunkSink {
        let s = Arc::clone(&self.shared);
        Box::new(move |u: &ChunkUpdate<'_>| s.on_chunk(u))
    }

    /// The frame sink to install on the pipeline.
    pub fn frame_sink(&self) -> endo_core::runner::Sink {
        let s = Arc::clone(&self.shared);
        Box::new(move |f: &Frame| s.on_frame(f))
    }

    /// Hands over the status message.
    pub fn publish_status(&self, status: &serde_json::Value) {
        let t = crate::unix_ns_now();
        lock(&self.shared.inbox).status = Some((t, status.to_string().into_bytes()));
        self.shared.wake();
    }

    /// The counters as of now.
    pub fn report(&self) -> FoxgloveReport {
        self.shared.report()
    }

    /// Logs what is still waiting, closes the recording and stops serving.
    pub fn finish(mut self, grace: Duration) -> FoxgloveReport {
        lock(&self.shared.inbox).closing = true;
        self.shared.wake();
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
        if let Some(m) = self.mcap.take()
            && let Err(e) = m.close()
        {
            tracing::error!("foxglove: the MCAP recording did not close cleanly: {e}");
        }
        if let Some(s) = self.server.take() {
            let done = s.stop();
            let _ = self.runtime.block_on(async { tokio::time::timeout(grace, done.wait()).await });
        }
        self.shared.report()
    }
}
