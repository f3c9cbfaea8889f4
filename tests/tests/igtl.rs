//! OpenIGTLink checked by clients nobody here wrote, during a real pipeline run on the
//! simulator: the reference C++ library (Debian's `libopenigtlink-dev`, the library 3D Slicer's
//! OpenIGTLinkIF builds on) in a small client compiled from `tests/interop/igtl_client.cxx`,
//! and pyigtl (PyPI) from `tests/interop/igtl_pyigtl.py`. `scripts/setup.sh` installs both.

use config::Config;
use endo_igtl::{IgtlOptions, IgtlServer, chunk_device};
use endo_map::MapState;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Compiles the reference-library client into `target/interop-igtl/` (again when its source
/// is newer).
fn reference_client() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let src = root.join("interop/igtl_client.cxx");
    let include = Path::new("/usr/include/openigtlink");
    assert!(
        include.join("igtlPolyDataMessage.h").exists(),
        "{}: missing; ./scripts/setup.sh installs libopenigtlink-dev (the OpenIGTLink reference library)",
        include.display()
    );
    let out_dir = root.join("../target/interop-igtl");
    std::fs::create_dir_all(&out_dir).expect("target/interop-igtl");
    let bin = out_dir.join("igtl_client");
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    if modified(&bin) < modified(&src) {
        let out = Command::new("c++")
            .args(["-O1", "-std=c++11", "-I/usr/include/openigtlink"])
            .arg(&src)
            .args(["-L/usr/lib", "-lOpenIGTLink", "-o"])
            .arg(&bin)
            .output()
            .expect("c++ runs (./scripts/setup.sh installs g++)");
        assert!(out.status.success(), "igtl_client does not compile:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    bin
}

fn config() -> Config {
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    cfg
}

fn options() -> IgtlOptions {
    IgtlOptions {
        listen: "127.0.0.1:0".parse().expect("addr"),
        max_clients: 8,
        queue: 4096,
        client_timeout: Duration::from_secs(10),
        images: true,
        image_distance_mm: 50.0,
        focal_px: None,
    }
}

fn run_pipeline(cfg: &Config, server: &IgtlServer, frames: u64) -> MapState {
    let std = endo_graph::standard_pipeline(cfg, tests::sim_source(cfg)).expect("standard pipeline");
    let mapper = std.mapping.expect("the map runs by default");
    mapper.set_sink(server.chunk_sink());
    let report = std.builder.max_frames(Some(frames)).sink(server.frame_sink()).start().expect("starts").join();
    assert_eq!(report.completed, frames, "lockstep processes every frame");
    mapper.join().expect("the mapper stops cleanly")
}

fn json_of(child: Child, who: &str) -> serde_json::Value {
    let out = child.wait_with_output().expect("the client ends");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{who} failed ({:?}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout.lines().last().unwrap_or_else(|| panic!("{who} printed nothing"));
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{who}: {e}: {line}"))
}

#[test]
fn the_reference_library_and_pyigtl_decode_every_message_of_a_run() {
    let client = reference_client();
    let python = tests::interop_python();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("interop/igtl_pyigtl.py");
    let cfg = config();
    let server = IgtlServer::start(options(), 320 * 240 * 3 * 4).expect("starts");
    let port = server.local_addr().port().to_string();
    let cxx = Command::new(&client).args(["127.0.0.1", &port, "120"]).stdout(Stdio::piped()).spawn().expect("starts");
    let py = Command::new(&python)
        .arg(&script)
        .args(["127.0.0.1", &port, "120"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("starts");
    assert!(tests::wait_for(Duration::from_secs(30), || server.report().clients.len() == 2), "both clients connect");
    server.publish_status("not-run", &serde_json::json!({ "frames": 0 }));

    let frames = 150;
    let state = run_pipeline(&cfg, &server, frames);
    server.publish_status("tracking", &serde_json::json!({ "frames": frames }));
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        tests::wait_for(Duration::from_secs(30), || server.report().clients.iter().all(|c| c.waiting == 0)),
        "{:?}",
        server.report()
    );
    let report = server.finish(Duration::from_secs(5));
    let c = json_of(cxx, "igtl_client (reference library)");
    let p = json_of(py, "igtl_pyigtl.py");
    eprintln!("reference client: {c}\npyigtl: {p}\nserver: {report:?}");

    // Every message passed the reference library's CRC check and decoded.
    assert_eq!((c["crc_errors"].as_u64(), c["bad"].as_u64(), c["other"].as_u64()), (Some(0), Some(0), Some(0)), "{c}");
    assert!(c["transforms"].as_u64().unwrap_or(0) >= 30, "a stream of poses: {c}");
    assert!(c["max_rotation_error"].as_f64().unwrap_or(1.0) < 1e-4, "{c}");
    assert!(c["images"].as_u64().unwrap_or(0) >= 1, "{c}");
    assert_eq!(c["image_components"], 3);
    assert_eq!(c["image_scalar"], 3, "uint8");
    assert_eq!(c["image_size"][2], 1);
    assert!(c["statuses"].as_u64().unwrap_or(0) >= 2, "{c}");
    assert_eq!(c["last_status_code"], 19, "the last status says the appliance is shutting down: {c}");
    assert_eq!(c["colours_ok"], true, "{c}");
    // The models the reference library decoded are the map, chunk by chunk.
    let list = state.chunk_list();
    assert!(list.len() >= 5, "the run builds a map");
    assert_eq!(c["nonempty_models"].as_u64(), Some(list.len() as u64), "{c}");
    for (meta, mesh) in &list {
        let got = &c["per_model"][chunk_device(meta.id)];
        assert_eq!(
            (got[0].as_u64(), got[1].as_u64()),
            (Some(mesh.positions.len() as u64), Some(mesh.indices.len() as u64 / 3)),
            "chunk {}: points and polygons",
            meta.id
        );
    }
    assert_eq!(c["triangles"], c["polygons"], "every polygon is a triangle");

    // pyigtl: every CRC checked with its own CRC-64, TRANSFORM and IMAGE decoded by its classes.
    assert_eq!(p["crc_errors"], 0, "{p}");
    assert!(p["counts"]["TRANSFORM"].as_u64().unwrap_or(0) >= 30, "{p}");
    assert!(p["counts"]["IMAGE"].as_u64().unwrap_or(0) >= 1, "{p}");
    assert!(p["counts"]["POLYDATA"].as_u64().unwrap_or(0) >= list.len() as u64, "{p}");
    assert_eq!(p["orthonormal"], true, "{p}");
    let shape = &p["image_shape"];
    assert_eq!((shape[0].as_u64(), shape[3].as_u64()), (Some(1), Some(3)), "one slice of RGB: {p}");
    assert!(p["image_spacing"][0].as_f64().is_some_and(|s| s > 0.0 && s < 5.0), "a spacing from the lens: {p}");
    for r in &report.clients {
        assert_eq!(r.crc_errors, 0, "{r:?}");
    }
}
