//! The OpenIGTLink TCP server: an acceptor thread, and per client a writer and a reader thread.

use crate::codec::{self, Attribute, CodecError, Header, ImageHeader, Status, TRANSFORM_MESSAGE, status_code};
use endo_core::frame::{Frame, Stamp, TrackState};
use endo_core::runner::Sink;
use endo_map::{ChunkId, ChunkSink, ChunkUpdate, Mesh};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Device name of the camera pose (`TRANSFORM`).
pub const CAMERA_DEVICE: &str = "endo-camera";
/// Device name of keyframe images (`IMAGE`).
pub const IMAGE_DEVICE: &str = "endo-keyframe";
/// Device name of the appliance's health (`STATUS`).
pub const STATUS_DEVICE: &str = "endo-edge";
/// The most body bytes a client's message may have; the requests this server answers have
/// empty bodies, so a larger one means the stream is not OpenIGTLink and the client is closed.
const MAX_CLIENT_BODY: u64 = 1 << 20;
/// How often blocked threads look at the stop flag.
const POLL: Duration = Duration::from_millis(50);

/// Device name of a chunk's model: `chunk_<x>_<y>_<z>`.
pub fn chunk_device(id: ChunkId) -> String {
    format!("chunk_{id}")
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum IgtlError {
    /// `igtl.listen` is not an address and port.
    #[error("igtl.listen = `{value}`: {reason}")]
    Address {
        /// The value.
        value: String,
        /// Why it is not one.
        reason: String,
    },
    /// A non-loopback address without `igtl.allow_plaintext`.
    #[error(
        "igtl.listen = {0}: OpenIGTLink has no encryption, so anyone on that network could read the video and the map; \
         listen on 127.0.0.1 (and reach it through a tunnel), or set igtl.allow_plaintext = true"
    )]
    Plaintext(SocketAddr),
    /// The port could not be bound.
    #[error("igtl.listen = {addr}: cannot listen: {source}")]
    Listen {
        /// The address.
        addr: SocketAddr,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

/// What the server needs to start.
#[derive(Debug, Clone)]
pub struct IgtlOptions {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Most clients at once.
    pub max_clients: usize,
    /// Most chunk versions waiting per client; beyond it the client is resent the whole map
    /// once it catches up (counted as dropped).
    pub queue: usize,
    /// A client that reads nothing for this long is disconnected.
    pub client_timeout: Duration,
    /// Send keyframe images.
    pub images: bool,
    /// Distance from the camera at which keyframe images are placed (mm).
    pub image_distance_mm: f64,
    /// The raw frame's focal length in pixels when the configuration gives it; otherwise each
    /// frame's ground-truth intrinsics are used, and images without either are placed at 1 mm
    /// per pixel.
    pub focal_px: Option<f64>,
}

impl IgtlOptions {
    /// Options from `[igtl]`. Fails on an address that does not parse, and on one beyond
    /// loopback unless `igtl.allow_plaintext` (then it warns).
    pub fn from_config(cfg: &config::Config) -> Result<Self, IgtlError> {
        let c = &cfg.igtl;
        let listen: SocketAddr = c.listen.parse().map_err(|e: std::net::AddrParseError| IgtlError::Address {
            value: c.listen.clone(),
            reason: e.to_string(),
        })?;
        if !listen.ip().is_loopback() {
            if !c.allow_plaintext {
                return Err(IgtlError::Plaintext(listen));
            }
            tracing::warn!(
                "igtl: listening on {listen} without encryption (igtl.allow_plaintext = true): anyone on that network can read the video and the map"
            );
        }
        let focal_px = (cfg.camera.intrinsics == config::IntrinsicsSource::Config).then_some(cfg.camera.fx);
        Ok(Self {
            listen,
            max_clients: c.max_clients,
            queue: c.queue,
            client_timeout: Duration::from_secs_f64(c.client_timeout_s),
            images: c.images,
            image_distance_mm: c.image_distance_mm,
            focal_px,
        })
    }
}

/// Counters of one client.
#[derive(Debug, Default)]
struct ClientCounters {
    sent: AtomicU64,
    bytes: AtomicU64,
    poses_replaced: AtomicU64,
    images_replaced: AtomicU64,
    chunks_superseded: AtomicU64,
    chunks_dropped: AtomicU64,
    requests: AtomicU64,
    crc_errors: AtomicU64,
    ignored: AtomicU64,
}

/// One client's figures.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ClientReport {
    /// The client's address.
    pub peer: String,
    /// Messages sent to it.
    pub sent: u64,
    /// Bytes sent to it.
    pub bytes: u64,
    /// Poses replaced by a newer one before it read them.
    pub poses_replaced: u64,
    /// Keyframe images replaced by a newer one before it read them.
    pub images_replaced: u64,
    /// Chunk versions replaced by a newer version before it read them.
    pub chunks_superseded: u64,
    /// Chunk versions dropped from a full queue (the whole map is resent when it catches up).
    pub chunks_dropped: u64,
    /// Requests (`GET_*`) it sent.
    pub requests: u64,
    /// Its messages whose CRC was wrong.
    pub crc_errors: u64,
    /// Its messages of types this server does not answer.
    pub ignored: u64,
    /// Messages waiting for it now (chunks, pose, status, image, replies).
    pub waiting: usize,
}

impl ClientReport {
    /// What it missed: poses and images replaced, chunk versions dropped.
    pub fn drops(&self) -> u64 {
        self.poses_replaced + self.images_replaced + self.chunks_dropped
    }
}

/// The server's figures.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct IgtlReport {
    /// Where it listens.
    pub listen: String,
    /// Clients accepted so far.
    pub accepted: u64,
    /// Clients refused because `igtl.max_clients` were connected.
    pub refused: u64,
    /// Clients disconnected because they read nothing for `igtl.client_timeout_s`.
    pub timed_out: u64,
    /// Messages that could not be encoded (a device name too long, say).
    pub encode_errors: u64,
    /// Chunks held for clients that join.
    pub chunks_held: usize,
    /// Clients connected now, with their figures.
    pub clients: Vec<ClientReport>,
    /// Figures of the clients that have left, summed (`peer` is `left`).
    pub departed: ClientReport,
}

impl std::fmt::Display for IgtlReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "igtl {}: {} client(s)", self.listen, self.clients.len())?;
        if !self.clients.is_empty() {
            let drops: Vec<String> = self.clients.iter().map(|c| c.drops().to_string()).collect();
            write!(f, " (drops {})", drops.join("/"))?;
        }
        write!(f, ", {} accepted", self.accepted)?;
        for (n, what) in
            [(self.refused, "refused"), (self.timed_out, "timed out"), (self.encode_errors, "encode errors")]
        {
            if n > 0 {
                write!(f, ", {n} {what}")?;
            }
        }
        Ok(())
    }
}

/// What waits for one client: the newest of each kind, and the set of changed chunks.
#[derive(Default)]
struct Pending {
    pose: Option<[u8; TRANSFORM_MESSAGE]>,
    status: Option<Arc<Vec<u8>>>,
    image: Option<Arc<Vec<u8>>>,
    replies: VecDeque<Arc<Vec<u8>>>,
    chunks: VecDeque<ChunkId>,
    dirty: HashSet<ChunkId>,
    /// Chunk versions were dropped: resend every chunk once the queue is empty.
    resync: bool,
    closed: bool,
}

impl Pending {
    fn is_empty(&self) -> bool {
        self.pose.is_none()
            && self.status.is_none()
            && self.image.is_none()
            && self.replies.is_empty()
            && self.chunks.is_empty()
            && !self.resync
    }
}

struct Client {
    peer: SocketAddr,
    pending: Mutex<Pending>,
    ready: Condvar,
    counters: ClientCounters,
    /// A handle on the connection to shut it down from outside: a writer blocked on a frozen
    /// client returns at once when the server stops.
    socket: TcpStream,
}

impl Client {
    fn close(&self) {
        lock(&self.pending).closed = true;
        self.ready.notify_all();
        let _ = self.socket.shutdown(Shutdown::Both);
    }

    fn mark_chunk(&self, p: &mut Pending, id: ChunkId, queue: usize) {
        if p.dirty.contains(&id) {
            self.counters.chunks_superseded.fetch_add(1, Relaxed);
        } else if p.chunks.len() >= queue {
            self.counters.chunks_dropped.fetch_add(1, Relaxed);
            p.resync = true;
        } else {
            p.dirty.insert(id);
            p.chunks.push_back(id);
        }
    }

    fn report(&self) -> ClientReport {
        let c = &self.counters;
        let waiting = {
            let p = lock(&self.pending);
            p.chunks.len()
                + p.replies.len()
                + usize::from(p.pose.is_some())
                + usize::from(p.status.is_some())
                + usize::from(p.image.is_some())
                + usize::from(p.resync)
        };
        ClientReport {
            waiting,
            peer: self.peer.to_string(),
            sent: c.sent.load(Relaxed),
            bytes: c.bytes.load(Relaxed),
            poses_replaced: c.poses_replaced.load(Relaxed),
            images_replaced: c.images_replaced.load(Relaxed),
            chunks_superseded: c.chunks_superseded.load(Relaxed),
            chunks_dropped: c.chunks_dropped.load(Relaxed),
            requests: c.requests.load(Relaxed),
            crc_errors: c.crc_errors.load(Relaxed),
            ignored: c.ignored.load(Relaxed),
        }
    }
}

/// The newest of everything, for clients that join or ask.
#[derive(Default)]
struct Store {
    pose: Option<[u8; TRANSFORM_MESSAGE]>,
    chunks: BTreeMap<ChunkId, Arc<Vec<u8>>>,
    image: Option<Arc<Vec<u8>>>,
    status: Option<Arc<Vec<u8>>>,
}

/// A keyframe image between the pipeline and the image encoder.
struct ImageSlot {
    full: bool,
    rgb: Vec<u8>,
    width: u32,
    height: u32,
    matrix: [[f32; 3]; 4],
    stamp: Stamp,
}

struct Shared {
    opts: IgtlOptions,
    listen: SocketAddr,
    stop: AtomicBool,
    clients: Mutex<Vec<Arc<Client>>>,
    store: Mutex<Store>,
    image: Mutex<ImageSlot>,
    image_ready: Condvar,
    accepted: AtomicU64,
    refused: AtomicU64,
    timed_out: AtomicU64,
    encode_errors: AtomicU64,
    departed: Mutex<ClientReport>,
    /// The last frame's tracking state (see [`IgtlServer::tracking_state`]).
    state: std::sync::atomic::AtomicU8,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere never takes the server down with it: the data is plain values.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn stamp_of(s: &Stamp) -> u64 {
    codec::timestamp(unix_ns_at(s.t_capture))
}

fn unix_ns_at(t: Instant) -> u64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    let age = u64::try_from(Instant::now().saturating_duration_since(t).as_nanos()).unwrap_or(u64::MAX);
    now.saturating_sub(age)
}

/// The `POLYDATA` message of a chunk (empty when removed), colours as a three-component point
/// scalar `RGB` in [0, 1].
///
/// The protocol also defines an RGBA attribute type, but the reference library (1.11 as in
/// Debian, and its current master) sizes attributes of that type as nine-component tensors
/// when it unpacks them, so a message carrying one fails to decode in every client built on
/// it; a scalar attribute of three components decodes everywhere.
fn chunk_message(id: ChunkId, mesh: &Mesh, stamp: u64) -> Result<Vec<u8>, CodecError> {
    let attributes = if mesh.colours.len() == mesh.positions.len() && !mesh.positions.is_empty() {
        let data = mesh.colours.iter().flat_map(|c| c.map(|v| v as f32 / 255.0)).collect();
        vec![Attribute { kind: codec::ATTR_POINT_SCALAR, components: 3, name: "RGB".into(), data }]
    } else {
        Vec::new()
    };
    let body = codec::polydata_body(&mesh.positions, &mesh.indices, &attributes)?;
    codec::message("POLYDATA", &chunk_device(id), stamp, &body)
}

impl Shared {
    fn clients(&self) -> Vec<Arc<Client>> {
        lock(&self.clients).clone()
    }

    fn on_chunk(&self, u: &ChunkUpdate<'_>) {
        let msg = match chunk_message(u.id, u.mesh, stamp_of(&u.stamp)) {
            Ok(m) => Arc::new(m),
            Err(e) => {
                self.encode_errors.fetch_add(1, Relaxed);
                tracing::warn!(chunk = %u.id, "igtl: cannot encode the chunk: {e}");
                return;
            }
        };
        {
            let mut store = lock(&self.store);
            if u.mesh.indices.is_empty() {
                store.chunks.remove(&u.id);
            } else {
                store.chunks.insert(u.id, msg);
            }
        }
        for c in self.clients() {
            let mut p = lock(&c.pending);
            c.mark_chunk(&mut p, u.id, self.opts.queue);
            drop(p);
            c.ready.notify_one();
        }
    }

    fn on_frame(&self, f: &Frame) {
        self.state.store(f.pose.state.code(), Relaxed);
        if !f.pose.has_pose() {
            return;
        }
        let iso = &f.pose.world_from_camera;
        let r = iso.rotation.to_rotation_matrix();
        let r = r.matrix();
        let t = iso.translation.vector;
        let m = [
            r[(0, 0)],
            r[(1, 0)],
            r[(2, 0)],
            r[(0, 1)],
            r[(1, 1)],
            r[(2, 1)],
            r[(0, 2)],
            r[(1, 2)],
            r[(2, 2)],
            t.x,
            t.y,
            t.z,
        ]
        .map(|v| v as f32);
        let mut msg = [0u8; TRANSFORM_MESSAGE];
        if codec::transform_message(&mut msg, CAMERA_DEVICE, stamp_of(&f.stamp), &m).is_err() {
            self.encode_errors.fetch_add(1, Relaxed);
            return;
        }
        lock(&self.store).pose = Some(msg);
        let clients = lock(&self.clients);
        for c in clients.iter() {
            let mut p = lock(&c.pending);
            if p.pose.replace(msg).is_some() {
                c.counters.poses_replaced.fetch_add(1, Relaxed);
            }
            drop(p);
            c.ready.notify_one();
        }
        drop(clients);
        if self.opts.images && f.pose.keyframe {
            self.hand_over_image(f, &m);
        }
    }

    /// Copies a keyframe's image into the encoder's slot (allocated at start; an image larger
    /// than planned is skipped), with where it lies: a plane `image_distance_mm` in front of
    /// the camera, facing it, at the spacing that makes it cover the camera's view there.
    fn hand_over_image(&self, f: &Frame, m: &[f32; 12]) {
        let img = if f.enhanced.is_empty() { &f.pre } else { &f.enhanced };
        let bytes = img.as_bytes();
        let focal_raw = self.opts.focal_px.or((f.truth.valid).then_some(f.truth.intrinsics.fx));
        let d = self.opts.image_distance_mm as f32;
        let spacing = match focal_raw {
            Some(fx) if fx > 0.0 && f.pre.width() > 0 => {
                let fx_img = fx * img.width() as f64 / f.pre.width() as f64;
                (self.opts.image_distance_mm / fx_img) as f32
            }
            _ => 1.0,
        };
        let col = |k: usize| [m[3 * k], m[3 * k + 1], m[3 * k + 2]];
        let (i, j, k) = (col(0), col(1), col(2));
        let centre = [m[9] + k[0] * d, m[10] + k[1] * d, m[11] + k[2] * d];
        let matrix = [i.map(|v| v * spacing), j.map(|v| v * spacing), k, centre];
        let Ok(mut slot) = self.image.try_lock() else { return };
        if bytes.is_empty()
            || bytes.len() > slot.rgb.capacity()
            || img.width() > u16::MAX as u32
            || img.height() > u16::MAX as u32
        {
            return;
        }
        slot.rgb.clear();
        slot.rgb.extend_from_slice(bytes);
        slot.width = img.width();
        slot.height = img.height();
        slot.matrix = matrix;
        slot.stamp = f.stamp;
        slot.full = true;
        drop(slot);
        self.image_ready.notify_one();
    }

    fn on_status(&self, msg: Arc<Vec<u8>>) {
        lock(&self.store).status = Some(Arc::clone(&msg));
        for c in self.clients() {
            lock(&c.pending).status = Some(Arc::clone(&msg));
            c.ready.notify_one();
        }
    }

    fn report(&self) -> IgtlReport {
        IgtlReport {
            listen: self.listen.to_string(),
            accepted: self.accepted.load(Relaxed),
            refused: self.refused.load(Relaxed),
            timed_out: self.timed_out.load(Relaxed),
            encode_errors: self.encode_errors.load(Relaxed),
            chunks_held: lock(&self.store).chunks.len(),
            clients: self.clients().iter().map(|c| c.report()).collect(),
            departed: lock(&self.departed).clone(),
        }
    }

    fn remove(&self, client: &Arc<Client>) {
        lock(&self.clients).retain(|c| !Arc::ptr_eq(c, client));
        let r = client.report();
        let mut d = lock(&self.departed);
        d.peer = "left".into();
        d.sent += r.sent;
        d.bytes += r.bytes;
        d.poses_replaced += r.poses_replaced;
        d.images_replaced += r.images_replaced;
        d.chunks_superseded += r.chunks_superseded;
        d.chunks_dropped += r.chunks_dropped;
        d.requests += r.requests;
        d.crc_errors += r.crc_errors;
        d.ignored += r.ignored;
    }
}

/// A running OpenIGTLink server.
pub struct IgtlServer {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl IgtlServer {
    /// Binds `opts.listen` and starts accepting clients. Fails naming the address when it
    /// cannot be bound.
    pub fn start(opts: IgtlOptions, image_capacity: usize) -> Result<Self, IgtlError> {
        let listener =
            TcpListener::bind(opts.listen).map_err(|source| IgtlError::Listen { addr: opts.listen, source })?;
        let listen = listener.local_addr().map_err(|source| IgtlError::Listen { addr: opts.listen, source })?;
        listener.set_nonblocking(true).map_err(|source| IgtlError::Listen { addr: opts.listen, source })?;
        let images = opts.images;
        let shared = Arc::new(Shared {
            opts,
            listen,
            stop: AtomicBool::new(false),
            clients: Mutex::new(Vec::new()),
            store: Mutex::new(Store::default()),
            image: Mutex::new(ImageSlot {
                full: false,
                rgb: Vec::with_capacity(if images { image_capacity } else { 0 }),
                width: 0,
                height: 0,
                matrix: [[0.0; 3]; 4],
                stamp: Stamp::now(),
            }),
            image_ready: Condvar::new(),
            accepted: AtomicU64::new(0),
            refused: AtomicU64::new(0),
            timed_out: AtomicU64::new(0),
            encode_errors: AtomicU64::new(0),
            departed: Mutex::new(ClientReport::default()),
            state: std::sync::atomic::AtomicU8::new(0),
        });
        // Background threads (endo_core::priority); a client's threads, started by the accept
        // thread, inherit its priority.
        let spawn = |name: &'static str, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(name.into())
                .spawn(move || {
                    endo_core::priority::enter_background(name);
                    f()
                })
                .map_err(|source| IgtlError::Listen { addr: listen, source })
        };
        let s = Arc::clone(&shared);
        let mut threads = vec![spawn("igtl-accept", Box::new(move || accept_loop(&s, &listener)))?];
        if images {
            let s = Arc::clone(&shared);
            threads.push(spawn("igtl-image", Box::new(move || image_loop(&s)))?);
        }
        tracing::info!(listen = %listen, "igtl: OpenIGTLink server listening");
        Ok(Self { shared, threads })
    }

    /// The address it listens on (with the port chosen when `igtl.listen` named port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.shared.listen
    }

    /// The chunk sink to install on the mapper, beside the zenoh publisher's.
    pub fn chunk_sink(&self) -> ChunkSink {
        let shared = Arc::clone(&self.shared);
        Box::new(move |u: &ChunkUpdate<'_>| shared.on_chunk(u))
    }

    /// The frame sink to install on the pipeline: every frame's pose, and keyframe images.
    pub fn frame_sink(&self) -> Sink {
        let shared = Arc::clone(&self.shared);
        Box::new(move |f: &Frame| shared.on_frame(f))
    }

    /// Sends the appliance's health as `STATUS` (`endo-edge`): code OK while tracking, "not
    /// ready" otherwise, the tracking state as the error name, `status` (JSON) as the text.
    pub fn publish_status(&self, tracking: &str, status: &serde_json::Value) {
        let code = if tracking == "tracking" { status_code::OK } else { status_code::NOT_READY };
        let s = Status {
            code,
            subcode: 0,
            error_name: tracking.chars().take(codec::DEVICE_LEN).collect(),
            message: status.to_string(),
        };
        let now = codec::timestamp(unix_ns_at(Instant::now()));
        match s.encode().and_then(|body| codec::message("STATUS", STATUS_DEVICE, now, &body)) {
            Ok(m) => self.shared.on_status(Arc::new(m)),
            Err(e) => {
                self.shared.encode_errors.fetch_add(1, Relaxed);
                tracing::warn!("igtl: cannot encode the status: {e}");
            }
        }
    }

    /// The tracking state of the last frame seen: `not-run`, `initialised`, `tracking` or
    /// `lost`.
    pub fn tracking_state(&self) -> &'static str {
        TrackState::from_code(self.shared.state.load(Relaxed)).name()
    }

    /// The figures as of now.
    pub fn report(&self) -> IgtlReport {
        self.shared.report()
    }

    /// Stops accepting, sends each client what is still waiting (at most `grace`), says
    /// "shutting down" with a last `STATUS`, closes every connection and joins the threads.
    pub fn finish(mut self, grace: Duration) -> IgtlReport {
        let bye = Status {
            code: status_code::SHUTTING_DOWN,
            subcode: 0,
            error_name: "shutting-down".into(),
            message: "endo-edge is stopping".into(),
        };
        let now = codec::timestamp(unix_ns_at(Instant::now()));
        if let Ok(m) = bye.encode().and_then(|b| codec::message("STATUS", STATUS_DEVICE, now, &b)) {
            self.shared.on_status(Arc::new(m));
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline && self.shared.clients().iter().any(|c| !lock(&c.pending).is_empty()) {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.shared.stop.store(true, Relaxed);
        self.shared.image_ready.notify_all();
        for c in self.shared.clients() {
            c.close();
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        self.shared.report()
    }
}

impl Drop for IgtlServer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Relaxed);
        self.shared.image_ready.notify_all();
        for c in self.shared.clients() {
            c.close();
        }
    }
}

fn accept_loop(shared: &Arc<Shared>, listener: &TcpListener) {
    let mut workers: Vec<JoinHandle<()>> = Vec::new();
    while !shared.stop.load(Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                if let Some(w) = admit(shared, stream, peer) {
                    workers.extend(w);
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => {
                tracing::warn!("igtl: accept failed: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        workers.retain(|w| !w.is_finished());
    }
    for w in workers {
        let _ = w.join();
    }
}

/// Takes a new connection: refused beyond `max_clients`; otherwise it gets the whole current
/// map, the newest pose, status and image, and its writer and reader threads.
fn admit(shared: &Arc<Shared>, stream: TcpStream, peer: SocketAddr) -> Option<[JoinHandle<()>; 2]> {
    if lock(&shared.clients).len() >= shared.opts.max_clients {
        shared.refused.fetch_add(1, Relaxed);
        tracing::warn!(%peer, "igtl: client refused: {} clients are connected (igtl.max_clients)", shared.opts.max_clients);
        let _ = stream.shutdown(Shutdown::Both);
        return None;
    }
    let setup = || -> std::io::Result<(TcpStream, TcpStream, TcpStream)> {
        stream.set_nonblocking(false)?;
        stream.set_nodelay(true)?;
        stream.set_write_timeout(Some(shared.opts.client_timeout))?;
        stream.set_read_timeout(Some(POLL))?;
        Ok((stream.try_clone()?, stream.try_clone()?, stream))
    };
    let (read_half, socket, write_half) = match setup() {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(%peer, "igtl: cannot set up the connection: {e}");
            return None;
        }
    };
    let client = Arc::new(Client {
        peer,
        pending: Mutex::new(Pending::default()),
        ready: Condvar::new(),
        counters: ClientCounters::default(),
        socket,
    });
    {
        let store = lock(&shared.store);
        let mut p = lock(&client.pending);
        p.pose = store.pose;
        p.status = store.status.clone();
        p.image = store.image.clone();
        for &id in store.chunks.keys() {
            client.mark_chunk(&mut p, id, shared.opts.queue);
        }
    }
    lock(&shared.clients).push(Arc::clone(&client));
    shared.accepted.fetch_add(1, Relaxed);
    tracing::info!(%peer, "igtl: client connected");
    let (s1, c1) = (Arc::clone(shared), Arc::clone(&client));
    let (s2, c2) = (Arc::clone(shared), Arc::clone(&client));
    let w = std::thread::Builder::new().name("igtl-write".into()).spawn(move || write_loop(&s1, &c1, write_half));
    let r = std::thread::Builder::new().name("igtl-read".into()).spawn(move || read_loop(&s2, &c2, read_half));
    match (w, r) {
        (Ok(w), Ok(r)) => Some([w, r]),
        (w, r) => {
            tracing::warn!(%peer, "igtl: cannot start the client's threads");
            client.close();
            shared.remove(&client);
            for h in [w.ok(), r.ok()].into_iter().flatten() {
                let _ = h.join();
            }
            None
        }
    }
}

/// One message on its way to a client, without a copy of shared bytes.
enum Out {
    Pose([u8; TRANSFORM_MESSAGE]),
    Shared(Arc<Vec<u8>>),
    Owned(Vec<u8>),
}

impl Out {
    fn bytes(&self) -> &[u8] {
        match self {
            Out::Pose(b) => b.as_slice(),
            Out::Shared(b) => b,
            Out::Owned(b) => b,
        }
    }
}

/// The next message for a client, newest pose first, then replies, status, chunks (read from
/// the store now, so the newest version goes) and images; `None` when the client is closed.
fn next_message(shared: &Shared, client: &Client) -> Option<Out> {
    let mut p = lock(&client.pending);
    loop {
        if p.closed {
            return None;
        }
        if let Some(pose) = p.pose.take() {
            return Some(Out::Pose(pose));
        }
        if let Some(r) = p.replies.pop_front() {
            return Some(Out::Shared(r));
        }
        if let Some(s) = p.status.take() {
            return Some(Out::Shared(s));
        }
        if let Some(id) = p.chunks.pop_front() {
            p.dirty.remove(&id);
            drop(p);
            let held = lock(&shared.store).chunks.get(&id).cloned();
            return Some(match held {
                Some(m) => Out::Shared(m),
                // Removed since it was marked: an empty model says so.
                None => {
                    Out::Owned(chunk_message(id, &Mesh::default(), codec::timestamp(unix_ns_at(Instant::now()))).ok()?)
                }
            });
        }
        if p.resync {
            p.resync = false;
            // The store is locked before a client's queue everywhere, never inside it.
            drop(p);
            let ids: Vec<ChunkId> = lock(&shared.store).chunks.keys().copied().collect();
            p = lock(&client.pending);
            for id in ids {
                client.mark_chunk(&mut p, id, shared.opts.queue);
            }
            continue;
        }
        if let Some(img) = p.image.take() {
            return Some(Out::Shared(img));
        }
        if shared.stop.load(Relaxed) {
            return None;
        }
        p = client.ready.wait_timeout(p, POLL).map_or_else(|e| e.into_inner().0, |(g, _)| g);
    }
}

fn write_loop(shared: &Arc<Shared>, client: &Arc<Client>, mut stream: TcpStream) {
    let peer = client.peer;
    while let Some(out) = next_message(shared, client) {
        let msg = out.bytes();
        match stream.write_all(msg) {
            Ok(()) => {
                client.counters.sent.fetch_add(1, Relaxed);
                client.counters.bytes.fetch_add(msg.len() as u64, Relaxed);
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                shared.timed_out.fetch_add(1, Relaxed);
                tracing::warn!(%peer, "igtl: client read nothing for {:?} (igtl.client_timeout_s): disconnected", shared.opts.client_timeout);
                break;
            }
            Err(e) => {
                tracing::info!(%peer, "igtl: client left ({e})");
                break;
            }
        }
    }
    client.close();
    let _ = stream.shutdown(Shutdown::Both);
    shared.remove(client);
}

/// Reads exactly `buf.len()` bytes; `false` when the client closed, the server stops, or the
/// connection failed.
fn read_full(shared: &Shared, client: &Client, stream: &mut TcpStream, buf: &mut [u8]) -> bool {
    let mut at = 0;
    while at < buf.len() {
        if shared.stop.load(Relaxed) || lock(&client.pending).closed {
            return false;
        }
        match stream.read(&mut buf[at..]) {
            Ok(0) => return false,
            Ok(n) => at += n,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {}
            Err(_) => return false,
        }
    }
    true
}

fn read_loop(shared: &Arc<Shared>, client: &Arc<Client>, mut stream: TcpStream) {
    let peer = client.peer;
    let mut head = [0u8; codec::HEADER_SIZE];
    let mut body = Vec::new();
    loop {
        if !read_full(shared, client, &mut stream, &mut head) {
            break;
        }
        let header = match Header::parse(&head) {
            Ok(h) => h,
            Err(e) => {
                tracing::warn!(%peer, "igtl: not an OpenIGTLink message ({e}): disconnected");
                break;
            }
        };
        if header.body_size > MAX_CLIENT_BODY {
            tracing::warn!(%peer, "igtl: {header}: larger than the {MAX_CLIENT_BODY} bytes accepted from clients: disconnected");
            break;
        }
        body.resize(header.body_size as usize, 0);
        if !read_full(shared, client, &mut stream, &mut body) {
            break;
        }
        if let Err(e) = header.check_body(&body) {
            client.counters.crc_errors.fetch_add(1, Relaxed);
            tracing::warn!(%peer, "igtl: {e}; message ignored");
            continue;
        }
        answer(shared, client, &header);
    }
    lock(&client.pending).closed = true;
    client.ready.notify_all();
}

/// Queues the answer to a request: `GET_TRANS` (the transform request's name on the wire: type
/// names have 12 bytes, and the reference library sends this one; `GET_TRANSFOR`, what a
/// client that truncates `GET_TRANSFORM` sends, is taken too), `GET_POLYDATA` (empty device
/// name: the whole map), `GET_IMAGE`, `GET_STATUS`. A device this server does not have gets a
/// `STATUS` "not found"; other message types are counted and ignored.
fn answer(shared: &Shared, client: &Client, h: &Header) {
    let kind = match h.type_name.as_str() {
        "GET_TRANS" | "GET_TRANSFOR" => "GET_TRANSFORM",
        "GET_POLYDATA" | "GET_IMAGE" | "GET_STATUS" => h.type_name.as_str(),
        _ => {
            client.counters.ignored.fetch_add(1, Relaxed);
            tracing::debug!(peer = %client.peer, "igtl: {h} ignored");
            return;
        }
    };
    client.counters.requests.fetch_add(1, Relaxed);
    let store = lock(&shared.store);
    let mut p = lock(&client.pending);
    let found = match kind {
        "GET_TRANSFORM" if h.device.is_empty() || h.device == CAMERA_DEVICE => {
            store.pose.map(|m| p.replies.push_back(Arc::new(m.to_vec()))).is_some()
        }
        "GET_IMAGE" if h.device.is_empty() || h.device == IMAGE_DEVICE => {
            store.image.clone().map(|m| p.replies.push_back(m)).is_some()
        }
        "GET_STATUS" if h.device.is_empty() || h.device == STATUS_DEVICE => {
            store.status.clone().map(|m| p.replies.push_back(m)).is_some()
        }
        "GET_POLYDATA" if h.device.is_empty() => {
            for &id in store.chunks.keys() {
                client.mark_chunk(&mut p, id, shared.opts.queue);
            }
            true
        }
        "GET_POLYDATA" => match store.chunks.keys().find(|id| chunk_device(**id) == h.device) {
            Some(&id) => {
                client.mark_chunk(&mut p, id, shared.opts.queue);
                true
            }
            None => false,
        },
        _ => false,
    };
    if !found {
        let s = Status {
            code: status_code::NOT_FOUND,
            subcode: 0,
            error_name: "not-found".into(),
            message: format!("{h}: nothing of that name"),
        };
        let now = codec::timestamp(unix_ns_at(Instant::now()));
        if let Ok(m) = s.encode().and_then(|b| codec::message("STATUS", &h.device, now, &b)) {
            p.replies.push_back(Arc::new(m));
        }
    }
    // Replies are few (one per request); a client that floods requests without reading is
    // bounded by its queue like chunks are.
    while p.replies.len() > shared.opts.queue {
        p.replies.pop_front();
    }
    drop(p);
    client.ready.notify_one();
}

/// Encodes keyframe images off the pipeline's threads, then hands each to every client.
fn image_loop(shared: &Arc<Shared>) {
    let mut rgb: Vec<u8> = Vec::with_capacity(lock(&shared.image).rgb.capacity());
    loop {
        let taken = {
            let mut slot = lock(&shared.image);
            while !slot.full && !shared.stop.load(Relaxed) {
                slot = shared.image_ready.wait_timeout(slot, POLL).map_or_else(|e| e.into_inner().0, |(g, _)| g);
            }
            if shared.stop.load(Relaxed) {
                return;
            }
            slot.full = false;
            std::mem::swap(&mut slot.rgb, &mut rgb);
            (slot.width, slot.height, slot.matrix, slot.stamp)
        };
        let (w, h, matrix, stamp) = taken;
        let header =
            ImageHeader { components: 3, scalar_type: codec::SCALAR_UINT8, size: [w as u16, h as u16, 1], matrix };
        let msg = header.encode(&rgb).and_then(|body| codec::message("IMAGE", IMAGE_DEVICE, stamp_of(&stamp), &body));
        match msg {
            Ok(m) => {
                let m = Arc::new(m);
                lock(&shared.store).image = Some(Arc::clone(&m));
                for c in shared.clients() {
                    if lock(&c.pending).image.replace(Arc::clone(&m)).is_some() {
                        c.counters.images_replaced.fetch_add(1, Relaxed);
                    }
                    c.ready.notify_one();
                }
            }
            Err(e) => {
                shared.encode_errors.fetch_add(1, Relaxed);
                tracing::warn!("igtl: cannot encode the keyframe image: {e}");
            }
        }
    }
}
