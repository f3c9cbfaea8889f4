//! `endo-edge subscribe`: receives what towers publish and writes it to disk.
//!
//! For every device it sees (`endo/<device>/...`) it keeps the current mesh chunks and writes
//! each as `DIR/<device>/chunks/<chunk>.glb` when it arrives (removed when the chunk is
//! deleted), appends every pose to `DIR/<device>/trajectory.tum` (TUM format, millimetres, the
//! source clock), keeps the newest status in `DIR/<device>/status.json` and, optionally, the
//! keyframe images in `DIR/<device>/keyframes/<id>.jpg`. When a device's liveliness token
//! appears it asks that device's queryable for the whole map, so joining late loses nothing. At
//! the end it writes the merged map as `DIR/<device>/mesh.glb` and `mesh.ply` and the
//! capture-to-receipt latency of every kind of sample in `DIR/latency.json`.
//!
//! Everything received is checked before use: a GLB that does not decode, a pose that is not
//! the documented JSON or a key outside the layout is counted as invalid, logged with its key,
//! and never written.

use crate::{NetError, WireStamp};
use endo_map::encode::{ChunkMeta, read_glb};
use endo_map::{ChunkId, Mesh};
use hdrhistogram::Histogram;
use std::collections::BTreeMap;
#[cfg(feature = "transport")]
use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};
#[cfg(feature = "transport")]
use std::sync::Arc;
#[cfg(feature = "transport")]
use std::sync::atomic::{AtomicBool, Ordering};
#[cfg(feature = "transport")]
use std::time::Duration;
use std::time::Instant;
#[cfg(feature = "transport")]
use zenoh::sample::{Sample, SampleKind};

/// What the subscriber needs.
#[cfg(feature = "transport")]
#[derive(Debug, Clone)]
pub struct SubscribeOptions {
    /// The zenoh session's configuration.
    pub zenoh: zenoh::Config,
    /// Device to follow, or `*` for every device.
    pub device: String,
    /// Output directory.
    pub out: PathBuf,
    /// Stop after this many seconds.
    pub seconds: Option<f64>,
    /// Stop once every device seen has withdrawn its liveliness token (after a short drain).
    pub until_gone: bool,
    /// Write keyframe images.
    pub keyframes: bool,
    /// Log a progress line every this many seconds (0: never).
    pub progress_s: f64,
}

/// A zenoh configuration for a subscriber that connects to `endpoints` (for example
/// `tcp/127.0.0.1:7447`): a peer that does not listen, with multicast scouting off, retrying
/// the connection until the tower is there.
#[cfg(feature = "transport")]
pub fn connect_config(endpoints: &[String]) -> Result<zenoh::Config, NetError> {
    let mut cfg = crate::zenoh_config_from_str(
        "subscriber",
        r#"{ mode: "peer", listen: { endpoints: [] }, scouting: { multicast: { enabled: false } } }"#,
    )?;
    let list = serde_json::to_string(endpoints).unwrap_or_else(|_| "[]".into());
    crate::set_zenoh_key(&mut cfg, "connect/endpoints", &list, "--connect")?;
    // Start at once, even while the tower is not there yet; the connection follows.
    crate::set_zenoh_key(&mut cfg, "open/return_conditions/connect_scouted", "false", "--connect")?;
    Ok(cfg)
}

/// Latency of one kind of sample, capture to receipt.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Latency {
    /// Samples with a capture stamp.
    pub count: u64,
    /// Median, milliseconds.
    pub p50_ms: f64,
    /// 99th percentile, milliseconds.
    pub p99_ms: f64,
    /// Largest, milliseconds.
    pub max_ms: f64,
}

/// What the subscriber received.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct SubscribeReport {
    /// Devices seen.
    pub devices: Vec<String>,
    /// Mesh chunk samples received live (puts).
    pub mesh_samples: u64,
    /// Mesh chunks received as replies to the late-join query.
    pub mesh_query_replies: u64,
    /// Chunk deletions received.
    pub mesh_deleted: u64,
    /// Chunks held at the end, all devices.
    pub chunks: usize,
    /// Vertices and faces of those chunks.
    pub vertices: usize,
    /// Faces of those chunks.
    pub faces: usize,
    /// Poses received.
    pub poses: u64,
    /// Poses with a position, written to the trajectory.
    pub poses_with_position: u64,
    /// Status messages received.
    pub status: u64,
    /// Keyframe images received.
    pub keyframe_images: u64,
    /// Samples rejected (undecodable payload or unknown key).
    pub invalid: u64,
    /// Capture-to-receipt latency of live mesh chunks.
    pub mesh_latency: Latency,
    /// Capture-to-receipt latency of poses.
    pub pose_latency: Latency,
    /// Capture-to-receipt latency of keyframe images.
    pub keyframe_latency: Latency,
    /// Seconds the subscriber ran.
    pub duration_s: f64,
}

struct Hist(Histogram<u64>);

impl Hist {
    fn new() -> Self {
        // 1 µs to 1 h, 3 significant digits; the bounds are constants, so this cannot fail.
        Self(Histogram::new_with_bounds(1, 3_600_000_000, 3).unwrap_or_else(|_| Histogram::new(3).expect("histogram")))
    }
    fn record_ns(&mut self, ns: u64) {
        let _ = self.0.record((ns / 1000).clamp(1, 3_600_000_000));
    }
    fn summary(&self) -> Latency {
        if self.0.is_empty() {
            return Latency::default();
        }
        Latency {
            count: self.0.len(),
            p50_ms: self.0.value_at_quantile(0.5) as f64 / 1000.0,
            p99_ms: self.0.value_at_quantile(0.99) as f64 / 1000.0,
            max_ms: self.0.max() as f64 / 1000.0,
        }
    }
}

#[derive(Default)]
struct Device {
    chunks: BTreeMap<ChunkId, (ChunkMeta, Mesh)>,
    tum: Option<std::io::BufWriter<std::fs::File>>,
}

struct State {
    out: PathBuf,
    keyframes: bool,
    devices: BTreeMap<String, Device>,
    report: SubscribeReport,
    mesh_h: Hist,
    pose_h: Hist,
    key_h: Hist,
}

/// One received sample, with what every handler needs.
struct Received<'a> {
    key: &'a str,
    device: &'a str,
    /// The device's output folder.
    dir: PathBuf,
    payload: &'a [u8],
    /// Capture to receipt, when the sample carried a stamp.
    age_ns: Option<u64>,
}

#[derive(Clone, Copy, PartialEq)]
enum Origin {
    Live,
    /// A reply to the map query, which only the zenoh session makes.
    #[cfg_attr(not(feature = "transport"), allow(dead_code))]
    Query,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), NetError> {
    let err = |source| NetError::Write { file: path.display().to_string(), source };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    let tmp = path.with_extension("part");
    std::fs::write(&tmp, bytes).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

impl State {
    fn new(out: &Path, keyframes: bool) -> Self {
        Self {
            out: out.to_path_buf(),
            keyframes,
            devices: BTreeMap::new(),
            report: SubscribeReport::default(),
            mesh_h: Hist::new(),
            pose_h: Hist::new(),
            key_h: Hist::new(),
        }
    }

    fn invalid(&mut self, key: &str, why: &str) {
        self.report.invalid += 1;
        if self.report.invalid <= 20 {
            tracing::warn!("subscribe: ignored {key}: {why}");
        }
    }

    #[cfg(feature = "transport")]
    fn on_sample(&mut self, s: &Sample, origin: Origin) -> Result<(), NetError> {
        let attachment = s.attachment().map(|a| a.to_bytes());
        let payload = s.payload().to_bytes();
        let deleted = s.kind() == SampleKind::Delete;
        self.on_message(s.key_expr().as_str(), &payload, attachment.as_deref(), deleted, origin)
    }

    /// One message as it came from the network: its key, payload and attachment.
    fn on_message(
        &mut self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        deleted: bool,
        origin: Origin,
    ) -> Result<(), NetError> {
        let key = key.to_string();
        let parts: Vec<&str> = key.split('/').collect();
        let (device, rest) = match parts.as_slice() {
            ["endo", device, rest @ ..] if !rest.is_empty() => (device.to_string(), rest.to_vec()),
            _ => {
                self.invalid(&key, "not under endo/<device>/");
                return Ok(());
            }
        };
        // The device names a folder under `--out`: only names that pass `device.name`'s rule,
        // so that no key (`endo/../status`, a long name) reaches outside it or fails a write.
        if !config::is_device_name(&device) {
            self.invalid(&key, "device name is not 1 to 64 letters, digits, `-` and `_`");
            return Ok(());
        }
        let stamp = attachment.and_then(WireStamp::from_bytes);
        let age_ns = stamp.map(|st| crate::unix_ns_now().saturating_sub(st.t_capture_unix_ns));
        let dir = self.out.join(&device);
        if !self.devices.contains_key(&device) {
            tracing::info!(device = %device, "subscribe: new device");
            self.devices.insert(device.clone(), Device::default());
        }
        let r = Received { key: &key, device: &device, dir, payload, age_ns };
        match rest.as_slice() {
            ["mesh", chunk] => self.on_mesh(&r, chunk, deleted, origin),
            ["pose"] => self.on_pose(&r),
            ["status"] => {
                if serde_json::from_slice::<serde_json::Value>(payload).is_err() {
                    self.invalid(&key, "status is not JSON");
                    return Ok(());
                }
                self.report.status += 1;
                write_atomic(&r.dir.join("status.json"), payload)
            }
            ["keyframe", id, "image"] => {
                if !payload.starts_with(&[0xFF, 0xD8]) || id.parse::<u32>().is_err() {
                    self.invalid(&key, "not a JPEG keyframe image");
                    return Ok(());
                }
                self.report.keyframe_images += 1;
                if let Some(a) = age_ns {
                    self.key_h.record_ns(a);
                }
                if self.keyframes {
                    write_atomic(&r.dir.join("keyframes").join(format!("{id}.jpg")), payload)?;
                }
                Ok(())
            }
            ["alive"] => Ok(()),
            _ => {
                self.invalid(&key, "unknown key");
                Ok(())
            }
        }
    }

    /// A chunk's new version (or its deletion): decoded, kept unless an older reply to the
    /// late-join query arrives after a newer live one, and written to `chunks/<id>.glb`.
    fn on_mesh(&mut self, r: &Received<'_>, chunk: &str, deleted: bool, origin: Origin) -> Result<(), NetError> {
        let Ok(id) = chunk.parse::<ChunkId>() else {
            self.invalid(r.key, "chunk id is not x_y_z");
            return Ok(());
        };
        let file = r.dir.join("chunks").join(format!("{chunk}.glb"));
        if deleted {
            self.report.mesh_deleted += 1;
            if let Some(d) = self.devices.get_mut(r.device) {
                d.chunks.remove(&id);
            }
            let _ = std::fs::remove_file(&file);
            return Ok(());
        }
        let decoded = match read_glb(r.payload) {
            Ok(d) => d,
            Err(e) => {
                self.invalid(r.key, &e.to_string());
                return Ok(());
            }
        };
        let mut mesh = Mesh::default();
        let mut meta = ChunkMeta { id, version: 0, keyframe_id: 0, t_source_s: 0.0 };
        for (m, part) in &decoded {
            meta.version = meta.version.max(m.version);
            meta.keyframe_id = m.keyframe_id;
            meta.t_source_s = m.t_source_s;
            mesh.append(part);
        }
        match origin {
            Origin::Live => {
                self.report.mesh_samples += 1;
                if let Some(a) = r.age_ns {
                    self.mesh_h.record_ns(a);
                }
            }
            Origin::Query => self.report.mesh_query_replies += 1,
        }
        let Some(d) = self.devices.get_mut(r.device) else {
            return Ok(());
        };
        // A reply to the late-join query may be older than a live sample already here.
        if d.chunks.get(&id).is_some_and(|(m, _)| m.version > meta.version) {
            return Ok(());
        }
        d.chunks.insert(id, (meta, mesh));
        write_atomic(&file, r.payload)
    }

    /// A pose: counted, and its position appended to the device's TUM trajectory.
    fn on_pose(&mut self, r: &Received<'_>) -> Result<(), NetError> {
        let v: serde_json::Value = match serde_json::from_slice(r.payload) {
            Ok(v) => v,
            Err(e) => {
                self.invalid(r.key, &format!("not JSON: {e}"));
                return Ok(());
            }
        };
        self.report.poses += 1;
        if let Some(a) = r.age_ns {
            self.pose_h.record_ns(a);
        }
        let nums = |k: &str, n: usize| -> Option<Vec<f64>> {
            let a = v.get(k)?.as_array()?;
            let x: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
            (x.len() == n && a.len() == n).then_some(x)
        };
        let (Some(t), Some(q), Some(ts)) =
            (nums("position_mm", 3), nums("orientation_xyzw", 4), v.get("t_source_s").and_then(|x| x.as_f64()))
        else {
            return Ok(());
        };
        self.report.poses_with_position += 1;
        let Some(d) = self.devices.get_mut(r.device) else {
            return Ok(());
        };
        let file = r.dir.join("trajectory.tum");
        let err = |source| NetError::Write { file: file.display().to_string(), source };
        if d.tum.is_none() {
            std::fs::create_dir_all(&r.dir)
                .and_then(|_| std::fs::File::create(&file))
                .map(|f| d.tum = Some(std::io::BufWriter::new(f)))
                .map_err(err)?;
        }
        if let Some(w) = d.tum.as_mut() {
            writeln!(w, "{ts:.6} {} {} {} {} {} {} {}", t[0], t[1], t[2], q[0], q[1], q[2], q[3]).map_err(err)?;
        }
        Ok(())
    }

    #[cfg(feature = "transport")]
    fn progress(&self) -> String {
        let chunks: usize = self.devices.values().map(|d| d.chunks.len()).sum();
        let m = self.mesh_h.summary();
        let p = self.pose_h.summary();
        format!(
            "devices {} | chunks {} ({} live, {} from query, {} deleted) p50 {:.1} ms p99 {:.1} ms | poses {} p50 {:.1} ms p99 {:.1} ms | status {} | keyframes {} | invalid {}",
            self.devices.len(),
            chunks,
            self.report.mesh_samples,
            self.report.mesh_query_replies,
            self.report.mesh_deleted,
            m.p50_ms,
            m.p99_ms,
            self.report.poses,
            p.p50_ms,
            p.p99_ms,
            self.report.status,
            self.report.keyframe_images,
            self.report.invalid
        )
    }

    fn finish(mut self, started: Instant) -> Result<SubscribeReport, NetError> {
        let mut r = std::mem::take(&mut self.report);
        for (name, d) in &mut self.devices {
            let dir = self.out.join(name);
            if let Some(w) = d.tum.as_mut() {
                w.flush().map_err(|source| NetError::Write {
                    file: dir.join("trajectory.tum").display().to_string(),
                    source,
                })?;
            }
            let list: Vec<(ChunkMeta, &Mesh)> = d.chunks.values().map(|(m, mesh)| (*m, mesh)).collect();
            r.chunks += list.len();
            r.vertices += list.iter().map(|(_, m)| m.positions.len()).sum::<usize>();
            r.faces += list.iter().map(|(_, m)| m.indices.len() / 3).sum::<usize>();
            if !list.is_empty() {
                std::fs::create_dir_all(&dir)
                    .map_err(|source| NetError::Write { file: dir.display().to_string(), source })?;
                for ext in ["glb", "ply"] {
                    let path = dir.join(format!("mesh.{ext}"));
                    endo_map::encode::write_file(&path, &list).map_err(|e| NetError::Write {
                        file: path.display().to_string(),
                        source: std::io::Error::other(e.to_string()),
                    })?;
                }
            }
        }
        r.devices = self.devices.keys().cloned().collect();
        r.mesh_latency = self.mesh_h.summary();
        r.pose_latency = self.pose_h.summary();
        r.keyframe_latency = self.key_h.summary();
        r.duration_s = started.elapsed().as_secs_f64();
        let json = serde_json::to_vec_pretty(&r).unwrap_or_default();
        write_atomic(&self.out.join("latency.json"), &json)?;
        Ok(r)
    }
}

/// The subscriber's handling of messages without the network: what `run` does with each
/// sample, for messages that come from elsewhere (a capture of the traffic, a fuzzer).
pub struct Handler(State);

impl Handler {
    /// Writes into `out`, keyframe images included when `keyframes`.
    pub fn new(out: &Path, keyframes: bool) -> Self {
        Self(State::new(out, keyframes))
    }

    /// Handles one message as a live sample: its key expression, payload and attachment, and
    /// whether it was a delete. Malformed messages are counted as invalid; only a failure to
    /// write under `out` is an error.
    pub fn handle(
        &mut self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        deleted: bool,
    ) -> Result<(), NetError> {
        self.0.on_message(key, payload, attachment, deleted, Origin::Live)
    }

    /// Writes the merged map and the trajectory and returns what was received.
    pub fn finish(self) -> Result<SubscribeReport, NetError> {
        self.0.finish(Instant::now())
    }
}

/// Runs the subscriber until `stop` is set, `seconds` pass, or (with `until_gone`) every device
/// seen has gone; returns what it received. Fails when the session cannot open or an output file
/// cannot be written.
#[cfg(feature = "transport")]
pub fn run(opts: SubscribeOptions, stop: Arc<AtomicBool>) -> Result<SubscribeReport, NetError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("endo-subscribe")
        .enable_all()
        .build()
        .map_err(NetError::Runtime)?;
    runtime.block_on(run_async(opts, stop))
}

/// Queries `endo/<device>/mesh/**` in a task of its own; the replies (every current chunk) go
/// to `qtx`.
#[cfg(feature = "transport")]
fn ask_for_map(session: &zenoh::Session, device: &str, qtx: &tokio::sync::mpsc::Sender<Sample>) {
    let selector = format!("endo/{device}/mesh/**");
    let session = session.clone();
    let qtx = qtx.clone();
    tokio::spawn(async move {
        let replies = session
            .get(&selector)
            .consolidation(zenoh::query::ConsolidationMode::None)
            // Replies travel with the query's congestion control: large chunks must not be
            // dropped by a busy link.
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .timeout(Duration::from_secs(10))
            .await;
        match replies {
            Ok(replies) => {
                while let Ok(reply) = replies.recv_async().await {
                    if let Ok(sample) = reply.result()
                        && qtx.send(sample.clone()).await.is_err()
                    {
                        break;
                    }
                }
            }
            Err(e) => tracing::warn!("subscribe: query {selector} failed: {e}"),
        }
    });
}

#[cfg(feature = "transport")]
async fn run_async(opts: SubscribeOptions, stop: Arc<AtomicBool>) -> Result<SubscribeReport, NetError> {
    let started = Instant::now();
    std::fs::create_dir_all(&opts.out)
        .map_err(|source| NetError::Write { file: opts.out.display().to_string(), source })?;
    let session = zenoh::open(opts.zenoh.clone())
        .await
        .map_err(|e| NetError::Open { context: "subscriber".into(), reason: e.to_string() })?;
    let pattern = format!("endo/{}/**", opts.device);
    let declare = |what: &str, e: zenoh::Error| NetError::Declare { what: what.into(), reason: e.to_string() };
    let sub = session.declare_subscriber(&pattern).await.map_err(|e| declare(&pattern, e))?;
    let alive_key = format!("endo/{}/alive", opts.device);
    let alive =
        session.liveliness().declare_subscriber(&alive_key).history(true).await.map_err(|e| declare(&alive_key, e))?;
    let (qtx, mut qrx) = tokio::sync::mpsc::channel::<Sample>(4096);
    let mut state = State::new(&opts.out, opts.keyframes);
    let deadline = opts.seconds.map(|s| started + Duration::from_secs_f64(s.max(0.0)));
    let mut seen: HashSet<String> = HashSet::new();
    let mut alive_now: HashSet<String> = HashSet::new();
    let mut gone_since: Option<Instant> = None;
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    let mut next_progress = started + Duration::from_secs_f64(opts.progress_s.max(0.1));
    tracing::info!("subscribe: listening on {pattern}");
    loop {
        tokio::select! {
            s = sub.recv_async() => match s {
                Ok(s) => state.on_sample(&s, Origin::Live)?,
                Err(_) => break,
            },
            a = alive.recv_async() => {
                let Ok(a) = a else { break };
                let key = a.key_expr().as_str();
                let Some(device) = key.strip_prefix("endo/").and_then(|k| k.strip_suffix("/alive")) else { continue };
                if a.kind() == SampleKind::Put {
                    tracing::info!(device, "subscribe: device alive; asking for its map");
                    seen.insert(device.to_string());
                    alive_now.insert(device.to_string());
                    gone_since = None;
                    ask_for_map(&session, device, &qtx);
                } else {
                    tracing::info!(device, "subscribe: device gone");
                    alive_now.remove(device);
                }
            },
            Some(s) = qrx.recv() => state.on_sample(&s, Origin::Query)?,
            _ = tick.tick() => {
                let now = Instant::now();
                if stop.load(Ordering::Relaxed) || deadline.is_some_and(|d| now >= d) {
                    break;
                }
                if opts.until_gone && !seen.is_empty() && alive_now.is_empty() {
                    // Let what was sent before the token went arrive.
                    let since = *gone_since.get_or_insert(now);
                    if now.duration_since(since) >= Duration::from_millis(500) {
                        break;
                    }
                }
                if opts.progress_s > 0.0 && now >= next_progress {
                    tracing::info!("subscribe: {}", state.progress());
                    next_progress += Duration::from_secs_f64(opts.progress_s);
                }
            }
        }
    }
    // Replies still queued belong to the map too.
    while let Ok(s) = qrx.try_recv() {
        state.on_sample(&s, Origin::Query)?;
    }
    let _ = session.close().await;
    state.finish(started)
}

/// What was received, as `endo-edge subscribe` prints it: a headline and one latency row per
/// kind of sample.
impl std::fmt::Display for SubscribeReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "subscribe: {} device(s) {:?} in {:.1} s; {} chunks held ({} vertices, {} faces): ",
            self.devices.len(),
            self.devices,
            self.duration_s,
            self.chunks,
            self.vertices,
            self.faces
        )?;
        writeln!(
            f,
            "{} live, {} from the map query, {} deleted; {} poses ({} with a position), {} status, {} keyframe images, {} invalid",
            self.mesh_samples,
            self.mesh_query_replies,
            self.mesh_deleted,
            self.poses,
            self.poses_with_position,
            self.status,
            self.keyframe_images,
            self.invalid
        )?;
        for (name, l) in
            [("mesh", &self.mesh_latency), ("pose", &self.pose_latency), ("keyframe", &self.keyframe_latency)]
        {
            writeln!(
                f,
                "  {name:<9} {:>6} samples  capture->receipt p50 {:8.2} ms  p99 {:8.2} ms  max {:8.2} ms",
                l.count, l.p50_ms, l.p99_ms, l.max_ms
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_handler_keeps_hostile_keys_out_of_the_folder_and_takes_good_messages() {
        let out = std::env::temp_dir().join(format!("endo-handler-{}", std::process::id()));
        let mut h = Handler::new(&out.join("out"), true);
        let pose =
            br#"{"seq":1,"t_source_s":0.5,"state":"tracking","position_mm":[1,2,3],"orientation_xyzw":[0,0,0,1]}"#;
        h.handle("endo/tower-1/pose", pose, None, false).expect("a pose");
        h.handle("endo/../status", b"{}", None, false).expect("refused, not an error");
        h.handle("endo/tower-1/mesh/1_2_3", b"glTF but not really", None, false).expect("refused");
        h.handle("endo/tower-1/keyframe/7/image", b"not a jpeg", None, false).expect("refused");
        h.handle("elsewhere", b"", Some(b"garbage"), false).expect("refused");
        let r = h.finish().expect("finishes");
        assert_eq!((r.poses, r.poses_with_position, r.invalid), (1, 1, 4), "{r:?}");
        assert!(!out.join("status.json").exists(), "nothing written outside the output folder");
        assert!(out.join("out/tower-1/trajectory.tum").is_file());
        let _ = std::fs::remove_dir_all(&out);
    }
}
