//! ROS 2 over rmw_zenoh end to end on loopback: simulator → pipeline → mapper → publisher's
//! zenoh session → a ROS 2 subscriber written with the official zenoh Python package and
//! rosbags' Jazzy type store (`tests/interop/ros2_client.py`), which checks keys, type hashes,
//! CDR payloads, attachments, GIDs and liveliness tokens against rmw_zenoh's conventions.

use endo_net::publisher::{Publisher, Ros2Options};
use std::time::Duration;

#[test]
fn a_ros2_subscriber_decodes_every_topic_as_rmw_zenoh_publishes_it() {
    let port = tests::free_port();
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    let mut opts = tests::zenoh_peer_on(port, &[]);
    opts.ros2 =
        Some(Ros2Options { domain_id: 7, namespace: "/or_2/endo".into(), node: "endo_edge".into(), pose_queue: 64 });
    let publisher = Publisher::start(opts).expect("publisher starts");
    let child = tests::start_interop_client(
        "ros2_client.py",
        port,
        &["--domain", "7", "--until-gone", "--timeout", "90"],
        &publisher,
    );
    let frames = 150;
    let state = tests::run_with_publisher(&cfg, &publisher, frames);
    for i in 0..3 {
        publisher.publish_status(&serde_json::json!({
            "device": "tower-1", "frames": frames, "tracking": {"state": "tracking"}, "drops": {"total": i},
        }));
        std::thread::sleep(Duration::from_millis(100));
    }
    // Finishing withdraws the tokens, which ends the client.
    let pr = publisher.finish(Duration::from_secs(5));
    let output = child.wait_with_output().expect("python client ends");
    assert!(output.status.success(), "python client failed: {:?}", output.status);
    let stdout = String::from_utf8_lossy(&output.stdout);
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("one JSON line")).expect("JSON");
    eprintln!("ROS 2 client: {v}\npublisher: {pr:?}");
    let r2 = pr.ros2.expect("the ROS 2 side reports");

    assert_eq!(v["errors"], serde_json::json!([]), "every sample decodes and checks out");
    assert_eq!(v["unannounced"], serde_json::json!([]), "every key has its publisher's token");
    assert_eq!(v["gid_mismatch"], serde_json::json!([]), "GIDs are the hash of the tokens");
    assert_eq!(v["nodes"], serde_json::json!([{"namespace": "/or_2/endo", "name": "endo_edge"}]));
    assert_eq!(v["tokens"], 6, "the node and five publishers: {v}");
    assert_eq!(v["tokens_withdrawn"], 6, "all withdrawn when the publisher finishes: {v}");
    let topics = &v["topics"];
    for (topic, ty) in [
        ("/or_2/endo/pose", "geometry_msgs/msg/PoseStamped"),
        ("/tf", "tf2_msgs/msg/TFMessage"),
        ("/or_2/endo/mesh", "visualization_msgs/msg/Marker"),
        ("/or_2/endo/keyframe/image/compressed", "sensor_msgs/msg/CompressedImage"),
        ("/or_2/endo/status", "diagnostic_msgs/msg/DiagnosticArray"),
    ] {
        let t = &topics[topic];
        assert_eq!(t["type"], ty, "{topic}: {v}");
        assert!(t["count"].as_u64().is_some_and(|n| n > 0), "{topic}: {v}");
        for bad in ["bad_hash", "bad_payload", "bad_attachment"] {
            assert_eq!(t[bad], 0, "{topic} {bad}: {v}");
        }
        assert!(v["publishers"][topic]["type"].is_string(), "{topic} announced: {v}");
    }
    // Poses go with CongestionControl::Drop (the newest matters): a stream, not every one.
    assert!(topics["/or_2/endo/pose"]["count"].as_u64().unwrap_or(0) >= frames / 3, "{v}");
    assert_eq!(topics["/or_2/endo/pose"]["frames"], serde_json::json!(["endo_world"]));
    assert_eq!(topics["/or_2/endo/pose"]["unit_quaternion"], true);
    assert_eq!(topics["/tf"]["frames"], serde_json::json!(["endo_world->endo_camera"]));
    let images = &topics["/or_2/endo/keyframe/image/compressed"];
    assert_eq!(images["jpeg"], images["count"], "every keyframe image is a JPEG");
    assert_eq!(topics["/or_2/endo/status"]["last"]["name"], "endo-edge");
    assert_eq!(topics["/or_2/endo/status"]["last"]["hardware_id"], "tower-1");
    assert_eq!(topics["/or_2/endo/status"]["last"]["level"], 1, "drops make the last status a warning");
    // The markers end as the map: one live marker per chunk, every triangle.
    let list = state.chunk_list();
    let faces: usize = list.iter().map(|(_, m)| m.indices.len() / 3).sum();
    assert_eq!(v["markers_live"].as_u64(), Some(list.len() as u64), "{v}");
    assert_eq!(v["triangles_live"].as_u64(), Some(faces as u64), "{v}");
    assert_eq!(v["marker_msgs"].as_u64(), Some(r2.markers_sent), "every marker sent arrives (reliable, Block)");
    assert_eq!(topics["/or_2/endo/mesh"]["gaps"], 0, "{v}");
    assert_eq!((r2.send_errors, r2.markers_dropped), (0, 0), "{r2:?}");
}
