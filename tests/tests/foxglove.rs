//! The Foxglove WebSocket server and its MCAP recording, read by Foxglove's own libraries
//! (`@foxglove/ws-protocol` for the live connection with the `foxglove.sdk.v1` subprotocol,
//! `@mcap/core` for the file; protobufjs decodes with the schemas the server advertises) during a
//! lockstep run on the simulator: `tests/browser/foxglove.mjs`.

use endo_viewer::foxglove::{FoxgloveOptions, FoxgloveServer};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

fn script() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    assert!(
        root.join("browser/node_modules/@foxglove/ws-protocol").exists(),
        "tests/browser/node_modules: missing; ./scripts/setup.sh installs the npm packages"
    );
    root.join("browser/foxglove.mjs")
}

fn json_of(out: std::process::Output, who: &str) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{who} failed: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(stdout.lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{who}: {e}: {stdout}"))
}

#[test]
fn foxglove_clients_and_the_recording_get_the_map_camera_keyframes_and_status() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let mcap = tmp.path().join("run.mcap");
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    let opts = FoxgloveOptions {
        listen: "127.0.0.1:0".into(),
        mcap: Some(mcap.clone()),
        allow_plaintext: false,
        image_capacity: 640 * 480 * 3,
        jpeg_quality: 85,
    };
    let server = FoxgloveServer::start(opts.clone()).expect("starts");
    let again = FoxgloveServer::start(FoxgloveOptions { listen: "127.0.0.1:0".into(), ..opts.clone() });
    let e = again.err().expect("an existing recording is never overwritten").to_string();
    assert!(e.starts_with("foxglove.mcap = ") && e.contains("run.mcap"), "{e}");
    let e = FoxgloveServer::start(FoxgloveOptions { listen: "0.0.0.0:0".into(), mcap: None, ..opts })
        .err()
        .expect("beyond loopback needs consent")
        .to_string();
    assert!(e.contains("foxglove.allow_plaintext"), "{e}");

    let client = Command::new("node")
        .arg(script())
        .args(["--url", &format!("ws://{}", server.local_addr()), "--seconds", "120"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("node runs (./scripts/setup.sh installs nodejs)");
    assert!(tests::wait_for(Duration::from_secs(30), || server.report().clients >= 1), "the client connects");
    std::thread::sleep(Duration::from_millis(500));
    server.publish_status(&serde_json::json!({ "device": "tower-1", "fps": 30.0 }));
    let frames = 150;
    let map = tests::run_with_sinks(&cfg, server.chunk_sink(), server.frame_sink(), frames);
    // A client that joins after the map was built gets all of it when it subscribes.
    let late = Command::new("node")
        .arg(script())
        .args(["--url", &format!("ws://{}", server.local_addr()), "--seconds", "120"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("node runs");
    assert!(tests::wait_for(Duration::from_secs(30), || server.report().clients >= 2), "the late client connects");
    assert!(
        tests::wait_for(Duration::from_secs(30), || server.report().resent_entities > 0),
        "the late client is sent the map"
    );
    std::thread::sleep(Duration::from_millis(1000));
    let report = server.finish(Duration::from_secs(3));
    let live = json_of(client.wait_with_output().expect("ends"), "the live client");
    let late = json_of(late.wait_with_output().expect("ends"), "the late client");

    let expect: BTreeMap<String, u64> = map
        .chunks
        .iter()
        .filter(|(_, e)| !e.mesh.indices.is_empty())
        .map(|(id, e)| (id.to_string(), u64::from(e.version)))
        .collect();
    assert!(!expect.is_empty());
    assert_eq!(live["protocol"], "foxglove.sdk.v1");
    let schemas: BTreeMap<String, String> = live["advertised"]
        .as_array()
        .expect("advertised")
        .iter()
        .map(|c| (c["topic"].as_str().unwrap_or("").into(), c["schemaName"].as_str().unwrap_or("").into()))
        .collect();
    for (topic, schema) in [
        ("/endo/scene", "foxglove.SceneUpdate"),
        ("/endo/camera", "foxglove.FrameTransform"),
        ("/endo/keyframe", "foxglove.CompressedImage"),
        ("/endo/status", "endo_edge.Status"),
    ] {
        assert_eq!(schemas.get(topic).map(String::as_str), Some(schema), "{schemas:?}");
    }
    for (what, v) in [
        ("live", &live),
        (
            "recorded",
            &json_of(
                Command::new("node").arg(script()).arg("--mcap").arg(&mcap).output().expect("node runs"),
                "the MCAP reader",
            ),
        ),
    ] {
        assert_eq!(v["decode_errors"], serde_json::json!([]), "{what}: {v}");
        assert_eq!(v["glb_bad"], serde_json::json!([]), "{what}: every GLB parses: {v}");
        let ids: BTreeMap<String, u64> =
            v["ids"].as_object().expect("ids").iter().map(|(k, n)| (k.clone(), n.as_u64().unwrap_or(0))).collect();
        assert_eq!(ids, expect, "{what}: the scene ends as the map, every chunk at its newest version");
        assert_eq!(v["frames"], serde_json::json!(["endo_world>endo_camera"]), "{what}");
        assert!(v["transforms"].as_u64().unwrap_or(0) >= frames * 9 / 10, "{what}: a transform per tracked frame: {v}");
        assert!(v["images"].as_u64().unwrap_or(0) >= 1 && v["images"] == v["jpeg_ok"], "{what}: JPEG keyframes: {v}");
        assert!(v["status_ok"].as_u64().unwrap_or(0) >= 1, "{what}: the status: {v}");
    }
    assert_eq!(report.poses_dropped, 0, "{report}");
    let late_ids: BTreeMap<String, u64> =
        late["ids"].as_object().expect("ids").iter().map(|(k, n)| (k.clone(), n.as_u64().unwrap_or(0))).collect();
    assert_eq!(late_ids, expect, "the late client holds the whole map: {late}");
    assert_eq!(late["glb_bad"], serde_json::json!([]));
    assert_eq!(report.resent_entities as usize, expect.len(), "{report}");
}
