//! Publishing over zenoh end to end on loopback: simulator → pipeline → mapper → publisher →
//! subscriber (in this process, in another process, and the official Python client).

use config::Config;
use endo_map::{ChunkId, MapState};
use endo_net::publisher::{PublishOptions, PublishReport, Publisher};
use endo_net::subscriber::{self, SubscribeOptions, SubscribeReport};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

const DEVICE: &str = "tower-1";

/// The tests here run one at a time: each runs a whole pipeline, and the frozen-subscriber test
/// checks that its real-time pipeline keeps its pace, which two cores shared with three other
/// pipelines could not show.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn lockstep_config() -> Config {
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    cfg
}

fn run_pipeline(cfg: &Config, publisher: &Publisher, frames: u64) -> MapState {
    tests::run_with_publisher(cfg, publisher, frames)
}

fn subscribe_in_thread(port: u16, out: &Path) -> std::thread::JoinHandle<SubscribeReport> {
    let opts = SubscribeOptions {
        zenoh: subscriber::connect_config(&[format!("tcp/127.0.0.1:{port}")]).expect("subscriber config"),
        device: "*".into(),
        out: out.to_path_buf(),
        seconds: Some(120.0),
        until_gone: true,
        keyframes: true,
        progress_s: 0.0,
    };
    std::thread::spawn(move || subscriber::run(opts, Arc::new(AtomicBool::new(false))).expect("subscriber runs"))
}

fn map_ids(state: &MapState) -> BTreeSet<ChunkId> {
    state.chunk_list().iter().map(|(m, _)| m.id).collect()
}

/// Vertices and faces of the map as its GLB chunks carry them (a textured chunk's vertices are
/// copied per primitive: `Mesh::glb_vertices`).
fn map_size(state: &MapState) -> (usize, usize) {
    let list = state.chunk_list();
    (list.iter().map(|(_, m)| m.glb_vertices()).sum(), list.iter().map(|(_, m)| m.indices.len() / 3).sum())
}

fn chunk_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).collect()).unwrap_or_default();
    v.retain(|p| p.extension().is_some_and(|e| e == "glb"));
    v.sort();
    v
}

/// Every sent chunk has gone out of the queue.
fn drained(p: &Publisher) -> bool {
    let r: PublishReport = p.report();
    r.mesh_waiting == 0
        && r.mesh_sent + r.mesh_deleted + r.mesh_dropped + r.mesh_superseded + r.mesh_unrouted >= r.mesh_updates
}

#[test]
fn a_subscriber_receives_the_map_as_valid_glb_chunks_with_poses_and_stamps() {
    let _serial = serial();
    let port = tests::free_port();
    let cfg = lockstep_config();
    let publisher = Publisher::start(tests::zenoh_peer_on(port, &[])).expect("publisher starts");
    let out = tempfile::tempdir().expect("tempdir");
    let sub = subscribe_in_thread(port, out.path());
    assert!(tests::wait_for(Duration::from_secs(20), || publisher.peers() >= 1), "the subscriber connects");
    // Its subscription reaches the publisher with the connection; leave it a moment.
    std::thread::sleep(Duration::from_millis(500));

    let frames = 150;
    let state = run_pipeline(&cfg, &publisher, frames);
    assert!(tests::wait_for(Duration::from_secs(20), || drained(&publisher)), "{:?}", publisher.report());
    let pr = publisher.finish(Duration::from_secs(5));
    let sr = sub.join().expect("subscriber thread");

    // At least K live chunk samples, every one a valid GLB, and the subscriber ends with exactly
    // the map's chunks.
    const K: u64 = 10;
    assert!(sr.mesh_samples >= K, "{sr:?}");
    assert_eq!(sr.invalid, 0, "{sr:?}");
    assert_eq!(pr.send_errors, 0, "{pr:?}");
    assert_eq!(sr.devices, vec![DEVICE.to_string()]);
    let ids = map_ids(&state);
    assert!(!ids.is_empty());
    let dir = out.path().join(DEVICE);
    let files = chunk_files(&dir.join("chunks"));
    let file_ids: BTreeSet<ChunkId> = files
        .iter()
        .map(|f| {
            f.file_stem().and_then(|s| s.to_str()).and_then(|s| s.parse().ok()).expect("chunk file name is its id")
        })
        .collect();
    assert_eq!(file_ids, ids, "one file per current chunk");
    for f in &files {
        let bytes = std::fs::read(f).expect("read chunk");
        let doc = gltf::Gltf::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(doc.blob.is_some(), "{}: binary chunk", f.display());
        assert_eq!(doc.meshes().count(), 1, "{}: one mesh per chunk", f.display());
    }
    assert_eq!((sr.chunks, sr.vertices, sr.faces), (ids.len(), map_size(&state).0, map_size(&state).1));
    // The merged map as PLY has them all.
    let ply = endo_map::encode::read_ply(&dir.join("mesh.ply")).expect("merged PLY");
    assert_eq!(ply.positions.len(), sr.vertices);

    // Every frame's pose was handed over and sent; they travel with CongestionControl::Drop,
    // so under load zenoh may drop some on the way. The trajectory holds every pose received
    // with a position.
    assert_eq!(pr.poses, frames);
    assert_eq!(pr.poses_sent + pr.poses_dropped, frames);
    assert!(sr.poses <= pr.poses_sent && sr.poses as f64 >= 0.3 * frames as f64, "{sr:?} {pr:?}");
    let tum = std::fs::read_to_string(dir.join("trajectory.tum")).expect("trajectory");
    assert_eq!(tum.lines().count() as u64, sr.poses_with_position);
    assert!(tum.lines().all(|l| l.split(' ').count() == 8 && l.split(' ').all(|x| x.parse::<f64>().is_ok())));
    // Keyframe images arrived as JPEG, and every live sample carried its capture stamp.
    assert!(sr.keyframe_images >= 1, "{sr:?}");
    assert!(std::fs::read_dir(dir.join("keyframes")).expect("keyframes").count() >= 1);
    assert_eq!(sr.mesh_latency.count, sr.mesh_samples);
    assert_eq!(sr.pose_latency.count, sr.poses);
    assert!(sr.mesh_latency.p50_ms > 0.0 && sr.mesh_latency.p99_ms < 60_000.0, "{sr:?}");
}

#[test]
fn a_late_subscriber_gets_the_whole_map_from_the_queryable() {
    let _serial = serial();
    let port = tests::free_port();
    let cfg = lockstep_config();
    let publisher = Publisher::start(tests::zenoh_peer_on(port, &[])).expect("publisher starts");
    // The map is built with nobody listening.
    let state = run_pipeline(&cfg, &publisher, 120);
    assert!(tests::wait_for(Duration::from_secs(20), || drained(&publisher)), "{:?}", publisher.report());
    let held = publisher.report().chunks_held;
    assert_eq!(held, map_ids(&state).len(), "the queryable holds every current chunk");

    let out = tempfile::tempdir().expect("tempdir");
    let sub = subscribe_in_thread(port, out.path());
    assert!(
        tests::wait_for(Duration::from_secs(30), || publisher.report().query_replies >= held as u64),
        "the late subscriber's query is answered: {:?}",
        publisher.report()
    );
    std::thread::sleep(Duration::from_millis(300));
    let pr = publisher.finish(Duration::from_secs(5));
    let sr = sub.join().expect("subscriber thread");
    assert!(pr.queries >= 1);
    assert_eq!(sr.mesh_samples, 0, "nothing live after the run: {sr:?}");
    assert_eq!(sr.mesh_query_replies, held as u64, "{sr:?}");
    assert_eq!(sr.invalid, 0);
    let files = chunk_files(&out.path().join(DEVICE).join("chunks"));
    assert_eq!(files.len(), held);
    assert_eq!((sr.chunks, sr.vertices, sr.faces), (held, map_size(&state).0, map_size(&state).1));
}

fn signal(child: &std::process::Child, sig: &str) {
    let ok =
        std::process::Command::new("kill").args([sig, &child.id().to_string()]).status().is_ok_and(|s| s.success());
    assert!(ok, "kill {sig} {}", child.id());
}

#[test]
fn a_frozen_then_killed_subscriber_never_stalls_the_pipeline() {
    let _serial = serial();
    let port = tests::free_port();
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.sim.profile = config::MotionProfile::FastPan;
    // Small socket buffers and one zenoh batch per priority: a frozen reader fills them at once.
    let opts: PublishOptions = tests::zenoh_peer_on(
        port,
        &[
            ("transport/link/tcp/so_sndbuf", "8192"),
            ("transport/link/tx/queue/size/data", "1"),
            ("transport/link/tx/queue/size/data_low", "1"),
            ("transport/link/tx/queue/congestion_control/block/wait_before_close", "3000000"),
        ],
    );
    let publisher = Publisher::start(opts).expect("publisher starts");
    let out = tempfile::tempdir().expect("tempdir");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_subscriber-process"))
        .args([&format!("tcp/127.0.0.1:{port}"), &out.path().display().to_string(), "4096"])
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("subscriber process starts");
    assert!(tests::wait_for(Duration::from_secs(20), || publisher.peers() >= 1), "the subscriber connects");

    let std = endo_graph::standard_pipeline(&cfg, tests::sim_source(&cfg)).expect("standard pipeline");
    let mapper = std.mapping.expect("map");
    mapper.set_sink(publisher.chunk_sink());
    let stop = Arc::new(AtomicBool::new(false));
    let running = std.builder.sink(publisher.frame_sink()).stop_flag(Arc::clone(&stop)).start().expect("starts");
    let frames_at = |t: Duration| {
        std::thread::sleep(t);
        running.monitor().completed()
    };
    let a = frames_at(Duration::from_secs(2));
    let healthy = publisher.report();
    signal(&child, "-STOP");
    let b = frames_at(Duration::from_secs(6));
    let frozen = publisher.report();
    signal(&child, "-KILL");
    let _ = child.wait();
    let c = frames_at(Duration::from_secs(2));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let report = running.join();
    let _ = mapper.join();
    let t = Instant::now();
    let pr = publisher.finish(Duration::from_secs(5));
    let finish_s = t.elapsed().as_secs_f64();
    eprintln!("frames {a} -> {b} -> {c}\nhealthy {healthy:?}\nfrozen  {frozen:?}\nfinal   {pr:?}");

    // The pipeline kept producing frames while the subscriber was frozen and after it died (at
    // least half the nominal 30 fps: a liveness check, not a speed limit).
    assert!(b - a >= 6 * 30 / 2, "frames while frozen: {} ({a} -> {b}); {report:?}", b - a);
    assert!(c - b >= 2 * 30 / 2, "frames after the kill: {} ({b} -> {c})", c - b);
    // The publisher absorbed the frozen reader: it waited on the network, newer versions of
    // chunks replaced waiting ones or pushed the oldest out, and it counted that.
    assert!(healthy.mesh_sent > 0, "chunks went out before the freeze: {healthy:?}");
    let absorbed = |r: &PublishReport| r.mesh_superseded + r.mesh_dropped + r.keyframes_replaced;
    assert!(absorbed(&frozen) > absorbed(&healthy), "drop counters move while frozen: {healthy:?} -> {frozen:?}");
    // Once the frozen reader was gone, the sending task went on (it was not left blocked):
    // with nobody subscribed, what it took from the queue counts as unrouted, not sent.
    let taken = |r: &PublishReport| r.mesh_sent + r.mesh_unrouted;
    assert!(taken(&pr) > taken(&frozen), "sending resumed after the kill: {frozen:?} -> {pr:?}");
    assert!(finish_s < 6.0, "finish is bounded by its grace period: {finish_s} s");
}

#[test]
fn a_malformed_zenoh_config_or_a_taken_port_is_a_clear_start_up_error() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("broken.json5");
    std::fs::write(&file, "{ mode: \"peer\", listen: { endpoints: [\"tcp/127.0.0.1:7447\" }\n").expect("write");
    let mut cfg = Config::default();
    cfg.publish.zenoh_config = file.clone();
    let e = PublishOptions::from_config(&cfg, 0).expect_err("malformed").to_string();
    assert!(e.starts_with(&format!("zenoh configuration {}: ", file.display())), "{e}");

    cfg.publish.zenoh_config = dir.path().join("missing.json5");
    let e = PublishOptions::from_config(&cfg, 0).expect_err("missing").to_string();
    assert!(e.contains("missing.json5") && e.contains("No such file"), "{e}");

    std::fs::write(&file, "{ mode: \"peer\", listen: { endpionts: [\"tcp/127.0.0.1:7447\"] } }").expect("write");
    cfg.publish.zenoh_config = file.clone();
    let e = PublishOptions::from_config(&cfg, 0).expect_err("unknown key").to_string();
    assert!(e.contains("broken.json5") && e.contains("endpionts"), "{e}");

    // Well-formed but unusable: an endpoint of a protocol nobody speaks fails when the session
    // opens, naming the file.
    std::fs::write(&file, "{ mode: \"peer\", listen: { endpoints: [\"carrier-pigeon/roof\"] } }").expect("write");
    let opts = PublishOptions::from_config(&cfg, 0).expect("parses");
    let e = Publisher::start(opts).err().expect("unknown protocol").to_string();
    assert!(e.starts_with("cannot open the zenoh session") && e.contains("broken.json5"), "{e}");

    // A port another process holds: the session does not open, and the error says so.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let port = taken.local_addr().expect("addr").port();
    let e = Publisher::start(tests::zenoh_peer_on(port, &[])).err().expect("port taken").to_string();
    assert!(e.starts_with("cannot open the zenoh session"), "{e}");
}

#[test]
fn the_official_python_zenoh_client_loads_every_mesh() {
    let _serial = serial();
    let port = tests::free_port();
    let cfg = lockstep_config();
    let publisher = Publisher::start(tests::zenoh_peer_on(port, &[])).expect("publisher starts");
    let child = tests::start_interop_client("zenoh_client.py", port, &["--quiet", "3", "--timeout", "90"], &publisher);
    let frames = 150;
    let state = run_pipeline(&cfg, &publisher, frames);
    assert!(tests::wait_for(Duration::from_secs(20), || drained(&publisher)), "{:?}", publisher.report());
    // The client queries after a quiet spell, so the publisher stays up until it is done.
    let output = child.wait_with_output().expect("python client ends");
    let pr = publisher.finish(Duration::from_secs(5));
    assert!(output.status.success(), "python client failed: {:?}", output.status);
    let stdout = String::from_utf8_lossy(&output.stdout);
    let line = stdout.lines().last().expect("one JSON line");
    let v: serde_json::Value = serde_json::from_str(line).expect("JSON");
    eprintln!("python client: {v}\npublisher: {pr:?}");

    let (vertices, faces) = map_size(&state);
    let ids = map_ids(&state);
    assert!(v["live_chunks"].as_u64().expect("live_chunks") >= 10, "{v}");
    assert!(v["live_stamped"].as_u64().expect("stamped") >= 10, "{v}");
    assert_eq!(v["live_failed"], serde_json::json!([]), "every live mesh loads in trimesh");
    assert_eq!(v["queried_failed"], serde_json::json!([]), "every queried mesh loads in trimesh");
    assert_eq!(v["queried_chunks"].as_u64(), Some(ids.len() as u64), "{v}");
    assert_eq!(v["queried_vertices"].as_u64(), Some(vertices as u64), "{v}");
    assert_eq!(v["queried_faces"].as_u64(), Some(faces as u64), "{v}");
    assert_eq!(v["live_faces"].as_u64(), Some(faces as u64), "the live stream ends as the map: {v}");
    let keys: BTreeSet<String> = ids.iter().map(|id| format!("endo/{DEVICE}/mesh/{id}")).collect();
    let got: BTreeSet<String> =
        v["queried_keys"].as_array().expect("keys").iter().filter_map(|k| k.as_str().map(String::from)).collect();
    assert_eq!(got, keys);
    // Poses travel with CongestionControl::Drop (newest matters): under load some may be
    // dropped on the way, so this asks for a stream of valid poses, not every one.
    assert!(v["poses"].as_f64().expect("poses") >= 0.3 * frames as f64, "{v}");
}

#[test]
fn hostile_keys_never_write_outside_the_output_folder() {
    use zenoh::Wait;
    let _serial = serial();
    let port = tests::free_port();
    let peer = zenoh::open(tests::zenoh_peer_on(port, &[]).zenoh).wait().expect("a peer on loopback");
    let root = tempfile::tempdir().expect("tempdir");
    let out = root.path().join("out");
    let opts = SubscribeOptions {
        zenoh: subscriber::connect_config(&[format!("tcp/127.0.0.1:{port}")]).expect("subscriber config"),
        device: "*".into(),
        out: out.clone(),
        seconds: Some(4.0),
        until_gone: false,
        keyframes: true,
        progress_s: 0.0,
    };
    let sub = std::thread::spawn(move || subscriber::run(opts, Arc::new(AtomicBool::new(false))));
    let long = "x".repeat(65);
    let hostile = ["endo/../status".to_string(), format!("endo/{long}/status"), "endo/../keyframe/1/image".into()];
    let end = Instant::now() + Duration::from_millis(2500);
    let mut refused_by_zenoh = 0;
    while Instant::now() < end {
        for key in &hostile {
            if peer.put(key.as_str(), "{}").wait().is_err() {
                refused_by_zenoh += 1;
            }
        }
        peer.put("endo/ok-1/status", "{}").wait().expect("a valid key");
        std::thread::sleep(Duration::from_millis(100));
    }
    let report = sub.join().expect("subscriber thread").expect("the subscriber runs");
    let _ = peer.close().wait();
    assert!(report.status >= 1 && out.join("ok-1/status.json").is_file(), "{report:?}");
    assert!(report.invalid >= 1, "the long device name is refused: {report:?} ({refused_by_zenoh} refused by zenoh)");
    let beside: Vec<_> = std::fs::read_dir(root.path()).expect("list").flatten().map(|e| e.file_name()).collect();
    assert_eq!(beside, ["out"], "nothing is written beside --out");
    let folders: Vec<_> =
        std::fs::read_dir(&out).expect("list").flatten().filter(|e| e.path().is_dir()).map(|e| e.file_name()).collect();
    assert_eq!(folders, ["ok-1"], "only the valid device has a folder");
}
