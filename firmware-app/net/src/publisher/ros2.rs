//! ROS 2 topics over rmw_zenoh, sent on the publisher's own zenoh session (`[ros2]`).
//!
//! The node `<namespace>/<node>` and one publisher per topic are announced with liveliness
//! tokens as rmw_zenoh_cpp announces them, so the ROS 2 graph of an rmw_zenoh machine lists
//! them; every sample goes on the topic's key expression with a CDR payload and rmw_zenoh's
//! attachment (sequence number, source time, publisher GID). Names and payloads come from
//! `endo-ros2`.
//!
//! The hand-over from the pipeline is as for the zenoh keys, with its own bounded structures:
//! a pose ring (oldest dropped, counted), the mesh queue (one waiting `Marker` per chunk, a newer
//! version replaces it, counted), the keyframe JPEG the image task already encodes (a newer one
//! replaces an unsent one, counted) and the newest status.

use super::*;
use endo_ros2::msg::{self, Message};
use endo_ros2::names::{Endpoint, Node, Qos};
use endo_ros2::{convert, types};

/// What `[ros2]` asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ros2Options {
    /// ROS domain id.
    pub domain_id: u32,
    /// The node's namespace.
    pub namespace: String,
    /// The node's name.
    pub node: String,
    /// Poses waiting, at most.
    pub pose_queue: usize,
}

impl Ros2Options {
    /// From `[ros2]`, when enabled.
    pub fn from_config(cfg: &config::Config) -> Option<Self> {
        let r = &cfg.ros2;
        r.enabled.then(|| Self {
            domain_id: r.domain_id,
            namespace: r.namespace.clone(),
            node: r.node.clone(),
            pose_queue: r.pose_queue,
        })
    }
}

/// The topics, relative to the namespace unless absolute.
pub const TOPIC_POSE: &str = "pose";
/// The transform topic (absolute: where RViz2 and tf2 listen).
pub const TOPIC_TF: &str = "/tf";
/// Keyframe images.
pub const TOPIC_IMAGE: &str = "keyframe/image/compressed";
/// The map's chunks as markers.
pub const TOPIC_MESH: &str = "mesh";
/// Diagnostics.
pub const TOPIC_STATUS: &str = "status";

/// Counters of the ROS 2 side.
#[derive(Debug, Default)]
pub(super) struct Ros2Counters {
    poses_sent: AtomicU64,
    tf_sent: AtomicU64,
    poses_dropped: AtomicU64,
    markers_sent: AtomicU64,
    markers_superseded: AtomicU64,
    markers_dropped: AtomicU64,
    images_sent: AtomicU64,
    images_replaced: AtomicU64,
    status_sent: AtomicU64,
    unrouted: AtomicU64,
    send_errors: AtomicU64,
}

/// What the ROS 2 side reports (in the publisher's report, the status message and
/// `--stats-json`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Ros2Report {
    /// The node, `<namespace>/<name>`, and its domain.
    pub node: String,
    /// ROS domain id.
    pub domain_id: u32,
    /// `PoseStamped` messages sent.
    pub poses_sent: u64,
    /// `TFMessage` messages sent.
    pub tf_sent: u64,
    /// Poses dropped because the ring was full.
    pub poses_dropped: u64,
    /// `Marker` messages sent (adds and deletes).
    pub markers_sent: u64,
    /// Markers replaced in the queue by a newer version of the same chunk.
    pub markers_superseded: u64,
    /// Markers pushed out of a full queue.
    pub markers_dropped: u64,
    /// `CompressedImage` messages sent.
    pub images_sent: u64,
    /// Keyframe images replaced by a newer one before they were sent.
    pub images_replaced: u64,
    /// `DiagnosticArray` messages sent.
    pub status_sent: u64,
    /// Messages not sent because no ROS 2 subscriber matched.
    pub unrouted: u64,
    /// Puts that failed.
    pub send_errors: u64,
}

/// The ROS 2 side's hand-over structures.
pub(super) struct Ros2Shared {
    pub(super) opts: Ros2Options,
    pub(super) counters: Ros2Counters,
    poses: ArrayQueue<PoseSample>,
    pose_ready: tokio::sync::Notify,
    mesh: Mutex<MeshQueue<Vec<u8>>>,
    mesh_ready: tokio::sync::Notify,
    /// The newest keyframe JPEG not sent yet, with its capture time (Unix ns).
    image: Mutex<Option<(u64, Vec<u8>)>>,
    image_ready: tokio::sync::Notify,
    /// The newest status not sent yet.
    status: Mutex<Option<(u64, serde_json::Value)>>,
    status_ready: tokio::sync::Notify,
}

impl Ros2Shared {
    pub(super) fn new(opts: Ros2Options, mesh_queue: usize) -> Self {
        Self {
            poses: ArrayQueue::new(opts.pose_queue.max(1)),
            opts,
            counters: Ros2Counters::default(),
            pose_ready: tokio::sync::Notify::new(),
            mesh: Mutex::new(MeshQueue::new(mesh_queue)),
            mesh_ready: tokio::sync::Notify::new(),
            image: Mutex::new(None),
            image_ready: tokio::sync::Notify::new(),
            status: Mutex::new(None),
            status_ready: tokio::sync::Notify::new(),
        }
    }

    /// On the pipeline's thread: queue the frame's pose (when it has one).
    pub(super) fn on_pose(&self, s: PoseSample) {
        if !s.pose.has_pose() {
            return;
        }
        if self.poses.force_push(s).is_some() {
            self.counters.poses_dropped.fetch_add(1, Relaxed);
        }
        self.pose_ready.notify_one();
    }

    /// On the mapper's thread: encode the chunk's marker and queue it.
    pub(super) fn on_chunk(&self, u: &ChunkUpdate<'_>, stamp: WireStamp) {
        let marker = convert::chunk_marker(stamp.t_capture_unix_ns, u.id, u.mesh);
        let payload = msg::encode(&marker, convert::marker_size_hint(u.mesh));
        let pushed = lock(&self.mesh).push(Pending { id: u.id, payload: Some(payload), stamp });
        super::tasks::count_pushed(pushed, &self.counters.markers_superseded, &self.counters.markers_dropped);
        self.mesh_ready.notify_one();
    }

    /// From the image task: a keyframe's JPEG.
    pub(super) fn on_jpeg(&self, capture_unix_ns: u64, jpeg: Vec<u8>) {
        if lock(&self.image).replace((capture_unix_ns, jpeg)).is_some() {
            self.counters.images_replaced.fetch_add(1, Relaxed);
        }
        self.image_ready.notify_one();
    }

    /// From the caller of `publish_status`.
    pub(super) fn on_status(&self, unix_ns: u64, status: &serde_json::Value) {
        *lock(&self.status) = Some((unix_ns, status.clone()));
        self.status_ready.notify_one();
    }

    pub(super) fn wake_all(&self) {
        self.pose_ready.notify_one();
        self.mesh_ready.notify_one();
        self.image_ready.notify_one();
        self.status_ready.notify_one();
    }

    pub(super) fn report(&self) -> Ros2Report {
        let c = &self.counters;
        let ns = self.opts.namespace.trim_end_matches('/');
        Ros2Report {
            node: format!("{ns}/{}", self.opts.node),
            domain_id: self.opts.domain_id,
            poses_sent: c.poses_sent.load(Relaxed),
            tf_sent: c.tf_sent.load(Relaxed),
            poses_dropped: c.poses_dropped.load(Relaxed),
            markers_sent: c.markers_sent.load(Relaxed),
            markers_superseded: c.markers_superseded.load(Relaxed),
            markers_dropped: c.markers_dropped.load(Relaxed),
            images_sent: c.images_sent.load(Relaxed),
            images_replaced: c.images_replaced.load(Relaxed),
            status_sent: c.status_sent.load(Relaxed),
            unrouted: c.unrouted.load(Relaxed),
            send_errors: c.send_errors.load(Relaxed),
        }
    }
}

/// One declared ROS 2 publisher: its names, its zenoh publisher and its sequence counter.
struct RosPub {
    endpoint: Endpoint,
    gid: [u8; 16],
    publisher: zenoh::pubsub::Publisher<'static>,
    seq: i64,
}

impl RosPub {
    async fn declare<M: Message>(
        session: &zenoh::Session,
        node: &Node,
        id: u32,
        topic: &str,
        cc: CongestionControl,
        priority: Priority,
    ) -> Result<(Self, zenoh::liveliness::LivelinessToken), NetError> {
        let hash =
            types::type_hash(M::NAME).map_err(|e| NetError::Declare { what: topic.into(), reason: e.to_string() })?;
        let endpoint = Endpoint {
            node: node.clone(),
            id,
            topic: node.resolve(topic),
            dds_type: types::dds_name(M::NAME),
            type_hash: hash,
            qos: Qos::DEFAULT,
        };
        let key = endpoint.key_expr();
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(cc)
            .priority(priority)
            .express(matches!(priority, Priority::DataHigh))
            .await
            .map_err(|e| NetError::Declare { what: key.clone(), reason: e.to_string() })?;
        let token_key = endpoint.liveliness_key();
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .await
            .map_err(|e| NetError::Declare { what: token_key, reason: e.to_string() })?;
        Ok((Self { gid: endpoint.gid(), endpoint, publisher, seq: 0 }, token))
    }

    /// True when some subscriber matches; counts one unrouted message otherwise.
    async fn routed(&self, c: &Ros2Counters) -> bool {
        if super::tasks::matched(&self.publisher).await {
            return true;
        }
        c.unrouted.fetch_add(1, Relaxed);
        false
    }

    async fn put(&mut self, payload: Vec<u8>, c: &Ros2Counters, sent: &AtomicU64) {
        self.seq += 1;
        let now = i64::try_from(crate::unix_ns_now()).unwrap_or(i64::MAX);
        let attachment = endo_ros2::names::attachment(self.seq, now, &self.gid);
        match self.publisher.put(payload).attachment(attachment).await {
            Ok(()) => {
                sent.fetch_add(1, Relaxed);
            }
            Err(e) => {
                if c.send_errors.fetch_add(1, Relaxed) < 5 {
                    tracing::warn!(topic = %self.endpoint.topic, "ROS 2: send failed: {e}");
                }
            }
        }
    }
}

/// Declares the node and its publishers on `session` and starts their tasks; the liveliness
/// tokens are returned to be kept (and withdrawn at the end).
pub(super) async fn start(
    shared: &Arc<Shared>,
    session: &zenoh::Session,
) -> Result<(Vec<zenoh::liveliness::LivelinessToken>, Vec<tokio::task::JoinHandle<()>>), NetError> {
    let Some(r2) = shared.ros2.clone() else { return Ok((Vec::new(), Vec::new())) };
    let o = r2.opts.clone();
    let node = Node {
        domain: o.domain_id,
        zid: session.zid().to_string(),
        id: 0,
        namespace: o.namespace.clone(),
        name: o.node.clone(),
    };
    let node_key = node.liveliness_key();
    let node_token = session
        .liveliness()
        .declare_token(node_key.clone())
        .await
        .map_err(|e| NetError::Declare { what: node_key, reason: e.to_string() })?;
    let (pose, t1) =
        RosPub::declare::<msg::PoseStamped>(session, &node, 1, TOPIC_POSE, CongestionControl::Drop, Priority::DataHigh)
            .await?;
    let (tf, t2) =
        RosPub::declare::<msg::TfMessage>(session, &node, 2, TOPIC_TF, CongestionControl::Drop, Priority::DataHigh)
            .await?;
    let (mesh, t3) =
        RosPub::declare::<msg::Marker>(session, &node, 3, TOPIC_MESH, CongestionControl::Block, Priority::Data).await?;
    let (image, t4) = RosPub::declare::<msg::CompressedImage>(
        session,
        &node,
        4,
        TOPIC_IMAGE,
        CongestionControl::Block,
        Priority::DataLow,
    )
    .await?;
    let (status, t5) = RosPub::declare::<msg::DiagnosticArray>(
        session,
        &node,
        5,
        TOPIC_STATUS,
        CongestionControl::Drop,
        Priority::Data,
    )
    .await?;
    tracing::info!(
        node = %node.resolve(&o.node),
        domain = o.domain_id,
        "ROS 2 over rmw_zenoh: publishing {}, /tf, {}, {}, {}",
        node.resolve(TOPIC_POSE),
        node.resolve(TOPIC_IMAGE),
        node.resolve(TOPIC_MESH),
        node.resolve(TOPIC_STATUS)
    );
    let tasks = vec![
        tokio::spawn(pose_task(Arc::clone(shared), Arc::clone(&r2), pose, tf)),
        tokio::spawn(mesh_task(Arc::clone(shared), Arc::clone(&r2), mesh)),
        tokio::spawn(image_task(Arc::clone(shared), Arc::clone(&r2), image)),
        tokio::spawn(status_task(Arc::clone(shared), Arc::clone(&r2), status)),
    ];
    Ok((vec![node_token, t1, t2, t3, t4, t5], tasks))
}

async fn pose_task(shared: Arc<Shared>, r2: Arc<Ros2Shared>, mut pose: RosPub, mut tf: RosPub) {
    while let Some(s) = super::tasks::next(&shared.closing, &r2.pose_ready, || r2.poses.pop()).await {
        let t = crate::unix_ns_at(s.stamp.t_capture);
        if pose.routed(&r2.counters).await
            && let Some(m) = convert::pose_stamped(t, &s.pose)
        {
            pose.put(msg::encode(&m, 128), &r2.counters, &r2.counters.poses_sent).await;
        }
        if tf.routed(&r2.counters).await
            && let Some(m) = convert::tf(t, &s.pose)
        {
            tf.put(msg::encode(&m, 160), &r2.counters, &r2.counters.tf_sent).await;
        }
    }
}

async fn mesh_task(shared: Arc<Shared>, r2: Arc<Ros2Shared>, mut mesh: RosPub) {
    while let Some(p) = super::tasks::next(&shared.closing, &r2.mesh_ready, || lock(&r2.mesh).pop()).await {
        let Some(payload) = p.payload else { continue };
        if mesh.routed(&r2.counters).await {
            mesh.put(payload, &r2.counters, &r2.counters.markers_sent).await;
        }
    }
}

async fn image_task(shared: Arc<Shared>, r2: Arc<Ros2Shared>, mut image: RosPub) {
    while let Some((t, jpeg)) = super::tasks::next(&shared.closing, &r2.image_ready, || lock(&r2.image).take()).await {
        if image.routed(&r2.counters).await {
            let len = jpeg.len();
            let m = convert::keyframe_image(t, jpeg);
            image.put(msg::encode(&m, len + 64), &r2.counters, &r2.counters.images_sent).await;
        }
    }
}

async fn status_task(shared: Arc<Shared>, r2: Arc<Ros2Shared>, mut status: RosPub) {
    while let Some((t, value)) = super::tasks::next(&shared.closing, &r2.status_ready, || lock(&r2.status).take()).await
    {
        if status.routed(&r2.counters).await {
            let device = value.get("device").and_then(|d| d.as_str()).unwrap_or("endo-edge").to_string();
            let m = convert::diagnostics(t, &device, &value);
            status.put(msg::encode(&m, 4096), &r2.counters, &r2.counters.status_sent).await;
        }
    }
}
