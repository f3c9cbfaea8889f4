//! The live 3D viewer of endo-edge: one page served from the binary (three.js, vendored) and
//! one WebSocket per page carrying the map's chunks as GLB, the poses, the newest keyframe and
//! the status (`docs/viewer.md`).
//!
//! Like the other network edges it is fed by the mapper's chunk sink and the pipeline's frame
//! sink, and never makes them wait: they write into one shared state under short locks (the
//! chunk's GLB, one pose, a copy of a keyframe's pixels into a mailbox allocated at start),
//! and each page has its own task on a small tokio runtime that sends what changed since it
//! last looked. A slow page therefore skips chunk versions (newest wins) and poses, both
//! counted, and a page that takes longer than `client_timeout_s` over one message is
//! disconnected; the pipeline never notices. A page that joins late, or reconnects after a
//! restart, gets the whole current map.
#![forbid(unsafe_code)]

mod assets;
pub mod foxglove;
mod server;
mod state;

use bytes::Bytes;
use endo_core::frame::{Frame, Stamp, TrackState};
use endo_map::encode::{ChunkMeta, glb};
use endo_map::{ChunkSink, ChunkUpdate};
use state::{Chunks, KeyframeImage, PoseMsg, Poses};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, AtomicUsize, Ordering::Relaxed};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

/// Why the viewer could not start.
#[derive(Debug, thiserror::Error)]
pub enum ViewerError {
    /// `viewer.listen` is not an address and port.
    #[error("viewer.listen = {listen:?}: {reason}")]
    Listen {
        /// The value.
        listen: String,
        /// Why.
        reason: String,
    },
    /// Plain HTTP beyond loopback without `allow_plaintext`.
    #[error(
        "viewer.listen = {0}: beyond loopback without TLS anyone on that network could watch the video and the map; \
         set viewer.tls_cert and viewer.tls_key, or viewer.allow_plaintext = true"
    )]
    Plaintext(String),
    /// A TLS file is missing or not PEM of the right kind.
    #[error("{key} = {file}: {reason}")]
    Tls {
        /// `viewer.tls_cert` or `viewer.tls_key`.
        key: &'static str,
        /// The file.
        file: String,
        /// What is wrong.
        reason: String,
    },
    /// The socket could not be bound (the port is in use, the address is not this machine's).
    #[error("viewer: cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The runtime could not be built.
    #[error("viewer: cannot start the runtime: {0}")]
    Runtime(std::io::Error),
}

/// The camera model pages draw the frustum with, in pixels of the frames the poses belong to.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CameraModel {
    /// Focal length, x.
    pub fx: f64,
    /// Focal length, y.
    pub fy: f64,
    /// Principal point, x.
    pub cx: f64,
    /// Principal point, y.
    pub cy: f64,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
}

/// What the viewer needs to start.
#[derive(Debug, Clone)]
pub struct ViewerOptions {
    /// The device name, shown on the page.
    pub device: String,
    /// Where to listen.
    pub listen: String,
    /// Pages at once.
    pub max_clients: usize,
    /// How long one message to a page may take.
    pub client_timeout: Duration,
    /// PEM certificate chain and key: HTTPS and WSS.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Allow plain HTTP beyond loopback.
    pub allow_plaintext: bool,
    /// The camera, for the frustum (a default field of view when unknown).
    pub camera: Option<CameraModel>,
    /// Bytes of the largest keyframe image (RGB), allocated at start.
    pub image_capacity: usize,
    /// JPEG quality of keyframe images, 1 to 100.
    pub jpeg_quality: u8,
}

impl ViewerOptions {
    /// Options from `[viewer]`; `image_capacity` is the RGB size of the largest keyframe image.
    pub fn from_config(cfg: &config::Config, image_capacity: usize) -> Self {
        let v = &cfg.viewer;
        let tls = (!v.tls_cert.as_os_str().is_empty()).then(|| (v.tls_cert.clone(), v.tls_key.clone()));
        let camera = (cfg.camera.intrinsics == config::IntrinsicsSource::Config).then_some(CameraModel {
            fx: cfg.camera.fx,
            fy: cfg.camera.fy,
            cx: cfg.camera.cx,
            cy: cfg.camera.cy,
            width: cfg.source.width,
            height: cfg.source.height,
        });
        Self {
            device: cfg.device.name.clone(),
            listen: v.listen.clone(),
            max_clients: v.max_clients,
            client_timeout: Duration::from_secs_f64(v.client_timeout_s),
            tls,
            allow_plaintext: v.allow_plaintext,
            camera,
            image_capacity,
            jpeg_quality: cfg.publish.jpeg_quality,
        }
    }
}

/// Counters; every skip and refusal is one of them.
#[derive(Debug, Default)]
pub(crate) struct Counters {
    pub chunk_updates: AtomicU64,
    pub encode_errors: AtomicU64,
    pub poses: AtomicU64,
    pub keyframes: AtomicU64,
    pub images_busy: AtomicU64,
    pub images_replaced: AtomicU64,
    pub accepted: AtomicU64,
    pub refused_full: AtomicU64,
    pub refused_origin: AtomicU64,
    pub timed_out: AtomicU64,
    pub chunks_sent: AtomicU64,
    pub chunk_bytes_sent: AtomicU64,
    pub removals_sent: AtomicU64,
    pub versions_skipped: AtomicU64,
    pub poses_sent: AtomicU64,
    pub poses_skipped: AtomicU64,
    pub images_sent: AtomicU64,
    pub status_sent: AtomicU64,
    pub resyncs: AtomicU64,
    pub send_errors: AtomicU64,
    pub http_requests: AtomicU64,
}

/// What the viewer did, for the statistics and the status.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ViewerReport {
    /// The address it listened on (`https://` when TLS).
    pub url: String,
    /// Pages connected now.
    pub clients: usize,
    /// Pages that connected.
    pub accepted: u64,
    /// Pages refused because `max_clients` were connected.
    pub refused_full: u64,
    /// WebSocket requests refused because they came from another site's page.
    pub refused_origin: u64,
    /// Pages disconnected because one message took longer than `client_timeout_s`.
    pub timed_out: u64,
    /// Chunk versions handed over by the mapper.
    pub chunk_updates: u64,
    /// Chunks that could not be encoded as GLB.
    pub encode_errors: u64,
    /// Live chunks held for pages.
    pub chunks_held: usize,
    /// GLB bytes of those.
    pub chunk_bytes_held: usize,
    /// Chunk versions sent to pages (summed over pages).
    pub chunks_sent: u64,
    /// GLB bytes sent to pages.
    pub chunk_bytes_sent: u64,
    /// Chunk removals sent to pages.
    pub removals_sent: u64,
    /// Versions a slow page never got because a newer one replaced them (summed over pages).
    pub versions_skipped: u64,
    /// Poses handed over by the pipeline.
    pub poses: u64,
    /// Poses sent to pages (summed over pages).
    pub poses_sent: u64,
    /// Poses a slow page skipped (summed over pages).
    pub poses_skipped: u64,
    /// Keyframe images handed over.
    pub keyframes: u64,
    /// Keyframe images sent to pages.
    pub images_sent: u64,
    /// Keyframe images replaced by a newer one before they were encoded.
    pub images_replaced: u64,
    /// Keyframe images skipped because the encoder held the mailbox at that instant.
    pub images_busy: u64,
    /// Status messages sent to pages.
    pub status_sent: u64,
    /// Times a page had to compare its whole map (it missed forgotten removals).
    pub resyncs: u64,
    /// Sends that failed (the page went away).
    pub send_errors: u64,
    /// HTTP requests served.
    pub http_requests: u64,
}

impl std::fmt::Display for ViewerReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "viewer {}: {} page(s) ({} refused, {} timed out), {} chunk versions sent ({} skipped), {} poses sent ({} skipped), {} images",
            self.url,
            self.clients,
            self.refused_full + self.refused_origin,
            self.timed_out,
            self.chunks_sent,
            self.versions_skipped,
            self.poses_sent,
            self.poses_skipped,
            self.images_sent,
        )
    }
}

/// One keyframe image between the pipeline and the encoder.
pub(crate) struct ImageSlot {
    pub full: bool,
    pub id: u32,
    pub stamp: Stamp,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The data are plain values: a panic elsewhere leaves them usable.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A chunk update as GLB bytes; `Ok(None)` for a removal (an empty mesh). `who` names the edge
/// in the warning when it cannot be encoded (counted by the caller).
pub(crate) fn chunk_glb(u: &ChunkUpdate<'_>, who: &str) -> Result<Option<Bytes>, ()> {
    if u.mesh.indices.is_empty() {
        return Ok(None);
    }
    let meta = ChunkMeta { id: u.id, version: u.version, keyframe_id: u.keyframe_id, t_source_s: u.stamp.t_source_s };
    glb(&[(meta, u.mesh)]).map(|b| Some(Bytes::from(b))).map_err(|e| {
        tracing::warn!(chunk = %u.id, "{who}: cannot encode chunk: {e}");
    })
}

/// What became of a keyframe offered to a mailbox.
pub(crate) enum Offer {
    /// Copied in; `replaced`: an image not yet taken was overwritten.
    Stored { replaced: bool },
    /// Not copied: the encoder held the mailbox, or the image is empty or larger than planned.
    Skipped,
}

/// Copies a frame's keyframe image (enhanced when there is one) into `mailbox` without waiting
/// for it and without growing it.
pub(crate) fn offer_keyframe(mailbox: &Mutex<ImageSlot>, f: &Frame) -> Offer {
    let img = if f.enhanced.is_empty() { &f.pre } else { &f.enhanced };
    match mailbox.try_lock() {
        Ok(mut slot) if !img.as_bytes().is_empty() && img.as_bytes().len() <= slot.rgb.capacity() => {
            let replaced = slot.full;
            slot.rgb.clear();
            slot.rgb.extend_from_slice(img.as_bytes());
            (slot.width, slot.height, slot.id, slot.stamp, slot.full) =
                (img.width(), img.height(), f.pose.keyframe_id, f.stamp, true);
            Offer::Stored { replaced }
        }
        _ => Offer::Skipped,
    }
}

/// The state every page's task reads.
pub(crate) struct Shared {
    pub device: String,
    pub camera: Option<CameraModel>,
    pub url: String,
    pub chunks: Mutex<Chunks>,
    pub poses: Mutex<Poses>,
    pub image: Mutex<Option<KeyframeImage>>,
    pub mailbox: Mutex<ImageSlot>,
    pub image_ready: tokio::sync::Notify,
    pub jpeg_quality: u8,
    /// The newest status (JSON text) and its number.
    pub status: Mutex<(u64, Bytes)>,
    /// Bumped on every change; every page's task waits on it.
    pub changed: tokio::sync::watch::Sender<u64>,
    pub closing: AtomicBool,
    pub clients: AtomicUsize,
    pub max_clients: usize,
    pub client_timeout: Duration,
    pub state: AtomicU8,
    pub counters: Counters,
}

impl Shared {
    fn bump(&self) {
        self.changed.send_modify(|g| *g = g.wrapping_add(1));
    }

    fn on_chunk(&self, u: &ChunkUpdate<'_>) {
        self.counters.chunk_updates.fetch_add(1, Relaxed);
        let Ok(glb) = chunk_glb(u, "viewer") else {
            self.counters.encode_errors.fetch_add(1, Relaxed);
            return;
        };
        let t = unix_ns_at(u.stamp.t_capture);
        lock(&self.chunks).update(u.id, u.version, u.keyframe_id, t, glb);
        self.bump();
    }

    fn on_frame(&self, f: &Frame) {
        self.state.store(f.pose.state.code(), Relaxed);
        self.counters.poses.fetch_add(1, Relaxed);
        let t = unix_ns_at(f.stamp.t_capture);
        lock(&self.poses).push(PoseMsg::of(&f.stamp, t, &f.pose));
        if f.pose.keyframe && f.pose.has_pose() {
            self.counters.keyframes.fetch_add(1, Relaxed);
            // The encoder copies out under the mailbox's lock; never wait for it here.
            match offer_keyframe(&self.mailbox, f) {
                Offer::Stored { replaced } => {
                    if replaced {
                        self.counters.images_replaced.fetch_add(1, Relaxed);
                    }
                    self.image_ready.notify_one();
                }
                Offer::Skipped => {
                    self.counters.images_busy.fetch_add(1, Relaxed);
                }
            }
        }
        self.bump();
    }

    pub(crate) fn report(&self) -> ViewerReport {
        let c = &self.counters;
        let (chunks_held, chunk_bytes_held) = {
            let ch = lock(&self.chunks);
            (ch.live(), ch.bytes())
        };
        ViewerReport {
            url: self.url.clone(),
            clients: self.clients.load(Relaxed),
            accepted: c.accepted.load(Relaxed),
            refused_full: c.refused_full.load(Relaxed),
            refused_origin: c.refused_origin.load(Relaxed),
            timed_out: c.timed_out.load(Relaxed),
            chunk_updates: c.chunk_updates.load(Relaxed),
            encode_errors: c.encode_errors.load(Relaxed),
            chunks_held,
            chunk_bytes_held,
            chunks_sent: c.chunks_sent.load(Relaxed),
            chunk_bytes_sent: c.chunk_bytes_sent.load(Relaxed),
            removals_sent: c.removals_sent.load(Relaxed),
            versions_skipped: c.versions_skipped.load(Relaxed),
            poses: c.poses.load(Relaxed),
            poses_sent: c.poses_sent.load(Relaxed),
            poses_skipped: c.poses_skipped.load(Relaxed),
            keyframes: c.keyframes.load(Relaxed),
            images_sent: c.images_sent.load(Relaxed),
            images_replaced: c.images_replaced.load(Relaxed),
            images_busy: c.images_busy.load(Relaxed),
            status_sent: c.status_sent.load(Relaxed),
            resyncs: c.resyncs.load(Relaxed),
            send_errors: c.send_errors.load(Relaxed),
            http_requests: c.http_requests.load(Relaxed),
        }
    }

    /// The status JSON the pages and `/healthz` get: the appliance's newest status with the
    /// viewer's own part.
    pub(crate) fn status_text(&self) -> Bytes {
        lock(&self.status).1.clone()
    }
}

/// Nanoseconds since the Unix epoch now.
pub(crate) fn unix_ns_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// The wall-clock time of a past monotonic instant, Unix nanoseconds.
pub(crate) fn unix_ns_at(t: std::time::Instant) -> u64 {
    let age = u64::try_from(std::time::Instant::now().saturating_duration_since(t).as_nanos()).unwrap_or(u64::MAX);
    unix_ns_now().saturating_sub(age)
}

/// A running viewer.
pub struct Viewer {
    runtime: tokio::runtime::Runtime,
    shared: Arc<Shared>,
    addr: SocketAddr,
    tls: bool,
    stop: Arc<tokio::sync::Notify>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Viewer {
    /// Binds the listening socket (errors name the address or the TLS file) and starts serving.
    pub fn start(opts: ViewerOptions) -> Result<Self, ViewerError> {
        let addr: SocketAddr = opts.listen.parse().map_err(|e: std::net::AddrParseError| ViewerError::Listen {
            listen: opts.listen.clone(),
            reason: e.to_string(),
        })?;
        let tls = match &opts.tls {
            Some((cert, key)) => Some(server::tls_config(cert, key)?),
            None => None,
        };
        if tls.is_none() && !addr.ip().is_loopback() {
            if !opts.allow_plaintext {
                return Err(ViewerError::Plaintext(opts.listen));
            }
            tracing::warn!(listen = %addr, "VIEWER WITHOUT TLS beyond this machine (viewer.allow_plaintext = true): anyone on that network can watch the video and the map");
        }
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .max_blocking_threads(2)
            .thread_name("endo-viewer")
            .on_thread_start(|| endo_core::priority::enter_background("endo-viewer"))
            .enable_all()
            .build()
            .map_err(ViewerError::Runtime)?;
        let std_listener = std::net::TcpListener::bind(addr)
            .and_then(|l| l.set_nonblocking(true).map(|()| l))
            .map_err(|source| ViewerError::Bind { addr: addr.to_string(), source })?;
        let local = std_listener.local_addr().map_err(|source| ViewerError::Bind { addr: addr.to_string(), source })?;
        let scheme = if tls.is_some() { "https" } else { "http" };
        let host = if local.ip().is_unspecified() { "localhost".to_string() } else { local.ip().to_string() };
        let host = if local.is_ipv6() && host != "localhost" { format!("[{host}]") } else { host };
        let url = format!("{scheme}://{host}:{}/", local.port());
        let (changed, _) = tokio::sync::watch::channel(0u64);
        let initial = serde_json::json!({ "device": opts.device, "state": "starting" });
        let shared = Arc::new(Shared {
            device: opts.device,
            camera: opts.camera,
            url,
            chunks: Mutex::new(Chunks::default()),
            poses: Mutex::new(Poses::default()),
            image: Mutex::new(None),
            mailbox: Mutex::new(ImageSlot {
                full: false,
                id: 0,
                stamp: Stamp::now(),
                width: 0,
                height: 0,
                rgb: Vec::with_capacity(opts.image_capacity),
            }),
            image_ready: tokio::sync::Notify::new(),
            jpeg_quality: opts.jpeg_quality.clamp(1, 100),
            status: Mutex::new((0, Bytes::from(initial.to_string()))),
            changed,
            closing: AtomicBool::new(false),
            clients: AtomicUsize::new(0),
            max_clients: opts.max_clients.max(1),
            client_timeout: opts.client_timeout,
            state: AtomicU8::new(0),
            counters: Counters::default(),
        });
        let stop = Arc::new(tokio::sync::Notify::new());
        let has_tls = tls.is_some();
        let tasks = {
            let _guard = runtime.enter();
            let listener = tokio::net::TcpListener::from_std(std_listener)
                .map_err(|source| ViewerError::Bind { addr: addr.to_string(), source })?;
            vec![
                runtime.spawn(server::serve(Arc::clone(&shared), listener, tls, Arc::clone(&stop))),
                runtime.spawn(server::encode_images(Arc::clone(&shared), opts.image_capacity)),
            ]
        };
        Ok(Self { runtime, shared, addr: local, tls: has_tls, stop, tasks })
    }

    /// The address it listens on (the port chosen when `listen` had port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The page's address, for people (`http://127.0.0.1:8080/`).
    pub fn url(&self) -> &str {
        &self.shared.url
    }

    /// True when serving HTTPS.
    pub fn tls(&self) -> bool {
        self.tls
    }

    /// The chunk sink to install on the mapper.
    pub fn chunk_sink(&self) -> ChunkSink {
        let shared = Arc::clone(&self.shared);
        Box::new(move |u: &ChunkUpdate<'_>| shared.on_chunk(u))
    }

    /// The frame sink to install on the pipeline: every frame's pose and keyframe images.
    pub fn frame_sink(&self) -> endo_core::runner::Sink {
        let shared = Arc::clone(&self.shared);
        Box::new(move |f: &Frame| shared.on_frame(f))
    }

    /// The tracking state of the last frame seen.
    pub fn tracking_state(&self) -> &'static str {
        TrackState::from_code(self.shared.state.load(Relaxed)).name()
    }

    /// Hands the pages (and `/healthz`) the appliance's status, with the viewer's own part
    /// added as `viewer`.
    pub fn publish_status(&self, status: &serde_json::Value) {
        let mut v = status.clone();
        if let Some(o) = v.as_object_mut() {
            o.insert("viewer".into(), serde_json::to_value(self.shared.report()).unwrap_or_default());
        }
        {
            let mut s = lock(&self.shared.status);
            s.0 += 1;
            s.1 = Bytes::from(v.to_string());
        }
        self.shared.bump();
    }

    /// The counters as of now.
    pub fn report(&self) -> ViewerReport {
        self.shared.report()
    }

    /// Lets every page receive what is still waiting (at most `grace`), closes their sockets
    /// with "appliance stopped", and stops serving.
    pub fn finish(self, grace: Duration) -> ViewerReport {
        self.shared.closing.store(true, Relaxed);
        self.shared.bump();
        self.shared.image_ready.notify_one();
        let shared = Arc::clone(&self.shared);
        self.runtime.block_on(async {
            let deadline = tokio::time::Instant::now() + grace;
            while shared.clients.load(Relaxed) > 0 && tokio::time::Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
        self.stop.notify_waiters();
        self.stop.notify_one();
        let report = self.shared.report();
        for t in &self.tasks {
            t.abort();
        }
        self.runtime.shutdown_timeout(Duration::from_millis(200));
        report
    }
}
